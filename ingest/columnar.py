"""Columnar decoders for the high-rate channels: all payloads of one chunk at once.

Each decoder takes one piece (a chunk's buffer and the starts, lengths and log times of
one channel's payloads in it) and returns a :class:`Part`: the canonical rows of the
messages it could decode, the message each row came from, the reasons for messages it
lost, and a mask of the messages it would not vouch for (irregular layout, anything the
vectorised reader does not model). Those go through the per-message decoder, so that
both paths give the same rows and the same reasons for every message.

ROS 2 CDR (``geometry_msgs/PoseStamped``, ``sensor_msgs/JointState``) is walked here with
numpy: fields are read at per-message cursors that advance in lockstep, so frame ids of
any length, joint names that vary and empty ``velocity`` / ``effort`` sequences stay on
the columnar path.
"""

from __future__ import annotations

from collections import Counter
from typing import NamedTuple

import numpy as np
import numpy.typing as npt
import pyarrow as pa

from . import wellknown as wk
from .fastscan import gather_rows
from .schema import SCHEMAS, Role

NS = 1_000_000_000
I64 = npt.NDArray[np.int64]
U8 = npt.NDArray[np.uint8]
F64 = npt.NDArray[np.float64]
Mask = npt.NDArray[np.bool_]
Piece = tuple[U8, I64, I64, I64]


class Part(NamedTuple):
    """What a columnar decoder made of one piece."""

    table: pa.Table
    row_msg: I64  # for each row (not message), the index of its message in the piece
    lost: Counter[str]
    irregular: Mask  # messages left to the per-message decoder


class Irregular(Exception):
    """The whole piece is beyond the columnar reader (left to the per-message path)."""


# --------------------------------------------------------------------------- helpers
def gather(buf: U8, at: I64, width: int) -> U8:
    """``buf[at[i] : at[i] + width]`` for every i, as an (n, width) array."""
    return gather_rows(buf, at, width)


def u32(buf: U8, at: I64) -> I64:
    return gather(buf, at, 4).view("<u4").ravel().astype(np.int64)


def f64(buf: U8, at: I64) -> F64:
    return gather(buf, at, 8).view("<f8").ravel()


def strings(buf: U8, starts: I64, lengths: I64) -> pa.Array:
    """The UTF-8 strings ``buf[s : s + n]`` as one Arrow array; raises Irregular on bad
    UTF-8 (the per-message decoders then name it per message)."""
    n = starts.size
    offsets = np.zeros(n + 1, dtype=np.int32)
    np.cumsum(lengths, out=offsets[1:])
    total = int(offsets[-1])
    if total and bool(np.all(lengths == lengths[0])):  # one length (one frame id, often)
        data = gather_rows(buf, starts, int(lengths[0])).reshape(-1)
    elif total:
        idx = np.arange(total, dtype=np.int64) + np.repeat(starts - offsets[:-1], lengths)
        data = buf[idx]
    else:
        data = np.empty(0, dtype=np.uint8)
    data = np.ascontiguousarray(data)
    arr = pa.StringArray.from_buffers(n, pa.py_buffer(offsets), pa.py_buffer(data))
    if data.size and int(data.max()) < 0x80 and bool(np.all(lengths >= 0)):
        return arr  # ASCII is UTF-8, and the offsets climb: Arrow's full check not needed
    try:
        arr.validate(full=True)
    except pa.ArrowInvalid as exc:
        raise Irregular("invalid UTF-8") from exc
    return arr


def arrow(values: npt.NDArray[np.generic], mask: Mask | None = None) -> pa.Array:
    """A numpy array as an Arrow array without a copy (``pa.array`` would import pandas
    to look for a Series: a fifth of a second at the first call)."""
    if values.dtype.kind == "b":
        return _bools(values.astype(np.bool_))
    values = np.ascontiguousarray(
        values, dtype=np.float64 if values.dtype.kind == "f" else np.int64
    )
    kind = pa.float64() if values.dtype.kind == "f" else pa.int64()
    validity = None
    nulls = 0
    if mask is not None and mask.any():
        validity = pa.py_buffer(np.packbits(~mask, bitorder="little").tobytes())
        nulls = int(mask.sum())
    return pa.Array.from_buffers(kind, values.size, [validity, pa.py_buffer(values)], nulls)


def _bools(values: Mask) -> pa.Array:
    bits = pa.py_buffer(np.packbits(values, bitorder="little").tobytes())
    return pa.Array.from_buffers(pa.bool_(), values.size, [None, bits])


def repeat_str(value: str, n: int) -> pa.Array:
    """``value`` ``n`` times as a string array, built from its buffers (a dictionary cast
    costs twice as much, and ``pa.array`` imports pandas at its first call)."""
    data = value.encode("utf-8")
    if n * len(data) >= 2**31:  # beyond int32 offsets: a dictionary array, cast
        one = pa.StringArray.from_buffers(
            1, pa.py_buffer(np.array([0, len(data)], np.int32)), pa.py_buffer(data)
        )
        indices = arrow(np.zeros(n, dtype=np.int64))
        return pa.DictionaryArray.from_arrays(indices, one).cast(pa.string())
    offsets = np.arange(n + 1, dtype=np.int32) * np.int32(len(data))
    return pa.StringArray.from_buffers(n, pa.py_buffer(offsets), pa.py_buffer(data * n))


def align(o: I64, a: int) -> I64:
    """CDR alignment, relative to the body (after the 4-byte encapsulation header)."""
    return 4 + ((o - 4 + a - 1) // a) * a


def cdr_le(buf: U8, starts: I64, lengths: I64) -> Mask:
    """Payloads a little-endian CDR reader takes (kind's low bit set), 4+ bytes long."""
    ok = lengths >= 4
    kind = buf[np.where(ok, starts + 1, 0)]
    ok &= (kind & 1) == 1
    return ok


# --------------------------------------------------------------------------- TCP rows
def tcp_rows(
    stamp: I64, frames: pa.Array, v: F64, log_times: I64, topic: str
) -> tuple[pa.Table, Mask, Counter[str]]:
    """Canonical TCP rows from (stamp, frame, (n, 7) [x y z qx qy qz qw] in metres, log
    time), with the checks of the per-message decoder in its order: coordinates first,
    then the quaternion (its norm summed w, x, y, z as there, so values match bit for
    bit). Returns the table, the kept-message mask and the reasons for the rest."""
    lost: Counter[str] = Counter()
    vt = v.T
    with np.errstate(over="ignore"):  # 1e308 m: lost below as non-finite, not warned about
        pos = vt[:3] * wk.MM_PER_M
    x, y, z, w = vt[3], vt[4], vt[5], vt[6]
    norm = np.sqrt(w * w + x * x + y * y + z * z)
    finite = np.isfinite(pos).all(axis=0)
    unit = finite & np.isfinite(norm) & (np.abs(norm - 1.0) <= 1e-3)
    if not unit.all():
        if (~finite).any():
            lost["non-finite coordinates"] += int((~finite).sum())
        if (finite & ~unit).any():
            lost["orientation is not a unit quaternion"] += int((finite & ~unit).sum())
        pos, norm = pos[:, unit], norm[unit]
        x, y, z, w = x[unit], y[unit], z[unit], w[unit]
        stamp, log_times = stamp[unit], log_times[unit]
        frames = frames.filter(arrow(unit))
    cols = [
        arrow(log_times),
        arrow(stamp),
        frames,
        arrow(pos[0]),
        arrow(pos[1]),
        arrow(pos[2]),
        arrow(w / norm),
        arrow(x / norm),
        arrow(y / norm),
        arrow(z / norm),
        repeat_str(topic, int(stamp.size)),
    ]
    return pa.Table.from_arrays(cols, schema=SCHEMAS[Role.TCP_POSE]), unit, lost


def tcp_part(
    n: int,
    ok: Mask,
    stamp: I64,
    frames: pa.Array,
    v: F64,
    log_times: I64,
    topic: str,
) -> Part:
    """A TCP Part from the columns of the regular messages (``ok`` of ``n``)."""
    index = np.flatnonzero(ok)
    table, kept, lost = tcp_rows(stamp, frames, v, log_times, topic)
    return Part(table, index[kept], lost, ~ok)


# --------------------------------------------------------------------------- CDR
_POSE_FLOATS = 7


def cdr_pose_stamped(piece: Piece, topic: str) -> Part:
    """Little-endian CDR ``geometry_msgs/PoseStamped``: int32 sec, uint32 nanosec,
    frame id (uint32 length L, L bytes, NUL included), padding to 8, 7 float64."""
    buf, starts, lengths, log_times = piece
    n = starts.size
    ok = cdr_le(buf, starts, lengths) & (lengths >= 16)
    s = np.where(ok, starts, 0)
    flen = u32(buf, s + 12)
    ok &= flen <= lengths  # no overflow below
    float_off = align(np.minimum(flen, lengths) + 16, 8)
    ok &= float_off + 8 * _POSE_FLOATS <= lengths
    s = starts[ok]
    head = gather(buf, s + 4, 8).view("<u4").reshape(-1, 2)
    stamp = head[:, 0].view(np.int32).astype(np.int64) * NS + head[:, 1].astype(np.int64)
    fl = flen[ok]
    frames = strings(buf, s + 16, np.maximum(fl - 1, 0))
    v = gather(buf, s + float_off[ok], 8 * _POSE_FLOATS).view("<f8").reshape(-1, 7)
    return tcp_part(n, ok, stamp, frames, v, log_times[ok], topic)


def cdr_joint_state(piece: Piece, topic: str) -> Part:
    """Little-endian CDR ``sensor_msgs/JointState``: header (stamp, frame id), then the
    ``name`` strings and the ``position``, ``velocity``, ``effort`` float64 sequences.

    The cursors of all messages advance together, one joint name per step, so names and
    counts may differ between messages. As in the per-message decoder, a ``velocity`` or
    ``effort`` whose length differs from the names' gives nulls; a ``position`` whose
    length differs loses the message.
    """
    buf, starts, lengths, log_times = piece
    n = starts.size
    ok = cdr_le(buf, starts, lengths) & (lengths >= 20)
    s = np.where(ok, starts, 0)
    end = s + np.where(ok, lengths, 0)
    flen = u32(buf, s + 12)
    ok &= flen <= lengths
    # Cursors are absolute; alignment is relative to the payload start.
    o = np.where(ok, s + align(16 + flen, 4), s)  # the names' count
    ok &= o + 4 <= end
    count = np.where(ok, u32(buf, np.where(ok, o, s)), 0)
    ok &= count * 5 <= lengths  # each name takes at least 4 + 1 bytes: bounds the loop
    count = np.where(ok, count, 0)
    o = o + 4
    max_j = int(count.max()) if n else 0
    name_start = np.zeros((n, max_j), dtype=np.int64)
    name_len = np.zeros((n, max_j), dtype=np.int64)
    for j in range(max_j):
        act = ok & (j < count)
        rel = align(o - s, 4)
        o = np.where(act, s + rel, o)
        act &= o + 4 <= end
        ok &= ~((j < count) & ~act)
        length = np.where(act, u32(buf, np.where(act, o, s)), 0)
        act &= o + 4 + length <= end
        ok &= ~((j < count) & ~act)
        name_start[:, j] = o + 4
        name_len[:, j] = np.maximum(length - 1, 0)
        o = np.where(act, o + 4 + length, o)
    seqs: list[tuple[I64, I64]] = []  # (count, start of the doubles) of each sequence
    for _ in range(3):
        o = np.where(ok, s + align(o - s, 4), o)
        ok &= o + 4 <= end
        k = np.where(ok, u32(buf, np.where(ok, o, s)), 0)
        o = o + 4
        data = np.where(k > 0, s + align(o - s, 8), o)
        ok &= (k <= lengths) & (data + 8 * k <= end)
        k = np.where(ok, k, 0)
        seqs.append((k, data))
        o = np.where(ok, data + 8 * k, o)
    (kp, dp), (kv, dv), (ke, de) = seqs
    # A position count that differs from the names' loses the message, with the reason
    # the per-message decoder gives: leave those to it.
    ok &= kp == count
    idx = np.flatnonzero(ok)
    cnt = count[idx]
    rows = int(cnt.sum())
    jmask = np.arange(max_j)[None, :] < cnt[:, None]
    names = strings(buf, name_start[idx][jmask], name_len[idx][jmask])
    strings(buf, starts[idx] + 16, np.maximum(flen[idx] - 1, 0))  # the frame id: UTF-8?

    def values(k: I64, data: I64) -> tuple[F64, Mask]:
        present = np.repeat(k[idx] == cnt, cnt)
        base = np.repeat(data[idx], cnt) + 8 * (
            np.arange(rows) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        )
        at = np.where(present, base, 0)
        return np.where(present, f64(buf, at), 0.0), present

    pos, _ = values(kp, dp)
    vel, has_v = values(kv, dv)
    eff, has_e = values(ke, de)
    head = gather(buf, starts[idx] + 4, 8).view("<u4").reshape(-1, 2)
    stamp = head[:, 0].view(np.int32).astype(np.int64) * NS + head[:, 1].astype(np.int64)
    table, kept, lost = joint_rows(
        stamp, log_times[idx], cnt, names, pos, (vel, has_v), (eff, has_e), topic
    )
    return Part(table, np.repeat(idx[kept], cnt[kept]), lost, ~ok)


def joint_rows(
    stamp: I64,
    log_times: I64,
    counts: I64,
    names: pa.Array,
    position: F64,
    velocity: tuple[F64, Mask],
    effort: tuple[F64, Mask],
    topic: str,
) -> tuple[pa.Table, Mask, Counter[str]]:
    """:func:`joint_rows` with velocity and effort given as (values, present)."""
    lost: Counter[str] = Counter()
    msg_of_row = np.repeat(np.arange(counts.size), counts)
    finite = np.ones(counts.size, dtype=bool)
    bad_row = ~np.isfinite(position)
    (vel, has_v), (eff, has_e) = velocity, effort
    if bad_row.any():
        finite[msg_of_row[bad_row]] = False
        lost["non-finite joint position"] = int((~finite).sum())
        keep = finite[msg_of_row]
        msg_of_row, position = msg_of_row[keep], position[keep]
        names = names.filter(arrow(keep))
        vel, has_v, eff, has_e = vel[keep], has_v[keep], eff[keep], has_e[keep]
    rows = msg_of_row.size
    cols = [
        arrow(log_times[msg_of_row]),
        arrow(stamp[msg_of_row]),
        names,
        arrow(position),
        arrow(vel, ~has_v),
        arrow(eff, ~has_e),
        repeat_str(topic, rows),
    ]
    return pa.Table.from_arrays(cols, schema=SCHEMAS[Role.JOINT_STATE]), finite, lost

"""A vectorised protobuf wire-format reader for ``foxglove.PoseInFrame`` payloads.

All messages of a piece are read together: one cursor per message, advanced in lockstep
with numpy, one field per step. At each step the tag varint at every cursor is read, the
field's payload skipped or kept by its wire type (varints decoded in numpy, fixed64
positions kept for one gather of the doubles at the end, length-delimited spans kept for
the next level), and fields are matched by (number, wire type) with masks. The levels of
the message (``PoseInFrame`` → ``Timestamp`` / ``Pose`` → ``Vector3`` / ``Quaternion``)
are walked one after the other over the spans the level above found.

Protobuf semantics: unknown fields of wire types 0, 1, 2 and 5 are skipped; a scalar or
string field given twice takes its last value; an omitted field is its default (0, "",
0.0). Anything else a parser could read differently (group wire types, a known field
with another wire type, a sub-message given twice, which protobuf merges, a malformed
varint, a length past the end, field number 0, invalid UTF-8, a stamp near the int64 ns
bounds) is left to the per-message decoder, message by message.

The descriptor embedded in the file is checked against the layout read here (names,
numbers, types, singular, no defaults, no oneofs); a file whose schema differs is left
to the upb path of :mod:`ingest.protoscan`.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt
import pyarrow as pa

from .columnar import NS, Part, Piece, arrow, tcp_part

I64 = npt.NDArray[np.int64]
U64 = npt.NDArray[np.uint64]
U8 = npt.NDArray[np.uint8]
Mask = npt.NDArray[np.bool_]

WT_VARINT, WT_I64, WT_LEN, WT_I32 = 0, 1, 2, 5

# Field number → (name, wire type, FieldDescriptor type) of each level's known fields.
_DOUBLE, _STRING, _MESSAGE, _INT64, _INT32 = 1, 9, 11, 3, 5
LAYOUT: dict[str, dict[int, tuple[str, int, int, str | None]]] = {
    "PoseInFrame": {
        1: ("timestamp", WT_LEN, _MESSAGE, "google.protobuf.Timestamp"),
        2: ("frame_id", WT_LEN, _STRING, None),
        3: ("pose", WT_LEN, _MESSAGE, "Pose"),
    },
    "google.protobuf.Timestamp": {
        1: ("seconds", WT_VARINT, _INT64, None),
        2: ("nanos", WT_VARINT, _INT32, None),
    },
    "Pose": {
        1: ("position", WT_LEN, _MESSAGE, "Vector3"),
        2: ("orientation", WT_LEN, _MESSAGE, "Quaternion"),
    },
    "Vector3": {i + 1: (k, WT_I64, _DOUBLE, None) for i, k in enumerate("xyz")},
    "Quaternion": {i + 1: (k, WT_I64, _DOUBLE, None) for i, k in enumerate("xyzw")},
}
# |seconds| below this: seconds * 1e9 + any int32 nanos stays inside int64.
_SAFE_SECONDS = 9_223_372_030
_SHIFTS = (np.arange(10, dtype=np.uint64) * np.uint64(7)).astype(np.uint64)
_W10 = np.arange(10, dtype=np.int64)


def layout_matches(desc: Any, level: str = "PoseInFrame") -> bool:
    """Whether a message descriptor (upb or pure Python) is the layout read here."""
    want = LAYOUT[level]
    fields = list(desc.fields)
    if len(fields) != len(want) or len(desc.oneofs):
        return False
    for f in fields:
        spec = want.get(f.number)
        if spec is None:
            return False
        name, _wt, kind, sub = spec
        if f.name != name or f.type != kind or f.is_repeated or f.is_required:
            return False
        if f.has_default_value or f.containing_oneof is not None:
            return False
        if sub is not None:
            full = f.message_type.full_name
            if sub.startswith("google."):
                if full != sub:
                    return False
            elif full.rsplit(".", 1)[-1] != sub:
                return False
            if not layout_matches(f.message_type, sub):
                return False
    return True


def varints(buf: U8, at: I64, end: I64) -> tuple[U64, I64, Mask]:
    """The varints at ``at`` (each to end before ``end``): values, byte lengths, and
    which are well formed (at most 10 bytes, the 10th 0 or 1, inside their bound).

    One byte per step for the varints still going: most are 1 byte (lengths, tags),
    stamps 5."""
    last = buf.size - 1
    b = buf[np.minimum(at, last)]
    value = (b & 0x7F).astype(np.uint64)
    length = np.ones(at.size, dtype=np.int64)
    ok = np.ones(at.size, dtype=bool)
    go = np.flatnonzero(b >= 0x80)
    for k in range(1, 10):
        if not go.size:
            break
        bk = buf[np.minimum(at[go] + k, last)]
        if k == 9:
            ok[go[bk > 1]] = False
        value[go] |= (bk & 0x7F).astype(np.uint64) << np.uint64(7 * k)
        length[go] += 1
        go = go[bk >= 0x80]
    ok[go] = False  # more than 10 bytes
    ok &= at + length <= end
    return value, length, ok


_FIXED = np.array([0, 8, 0, 0, 0, 4, 0, 0], dtype=np.int64)  # payload bytes by wire type
_MODELLED = np.array([1, 1, 1, 0, 0, 1, 0, 0], dtype=bool)  # no groups, no 6 and 7


class Level:
    """The fields of one message level read from spans ``[start, end)``: for each known
    field, how many times it occurred and its last value (a varint's value, a fixed64's
    byte position, a length-delimited field's payload start and length).

    Columns of ``value`` / ``size`` / ``count`` are the known fields by number (column 0
    takes the unknown ones)."""

    def __init__(self, buf: U8, start: I64, end: I64, known: dict[int, int]) -> None:
        n = start.size
        top = max(known) + 1
        # slot of (field number, wire type) for field numbers below ``top``; -1: a known
        # field of another wire type (not modelled), 0: unknown (skipped).
        lut = np.zeros((top, 8), dtype=np.int64)
        for f, w in known.items():
            lut[f, :] = -1
            lut[f, w] = f
        lut[0, :] = -1  # field number 0 is invalid
        self.bad = start > end
        self.value = np.zeros((n, top), dtype=np.uint64)
        self.size = np.zeros((n, top), dtype=np.int64)
        self.count = np.zeros((n, top), dtype=np.int64)
        act = np.flatnonzero(start < end)
        cur, e = start[act], end[act]
        while act.size:
            tag = buf[cur].astype(np.int64)
            at = cur + 1
            ok = np.ones(act.size, dtype=bool)
            multi = np.flatnonzero(tag >= 0x80)
            if multi.size:
                v, ln, good = varints(buf, cur[multi], e[multi])
                good &= v < np.uint64(2**32)
                tag[multi] = np.where(good, v, 0).astype(np.int64)
                at[multi] += ln - 1
                ok[multi] = good
            wt = tag & 7
            fn = tag >> 3
            slot = lut[np.minimum(fn, top - 1), wt]
            slot[fn >= top] = 0
            ok &= (slot >= 0) & _MODELLED[wt]
            nxt = at + _FIXED[wt]
            val = at.astype(np.uint64)
            size = np.zeros(act.size, dtype=np.int64)
            for kind in (WT_VARINT, WT_LEN):
                sel = np.flatnonzero((wt == kind) & ok)
                if not sel.size:
                    continue
                v, ln, good = varints(buf, at[sel], e[sel])
                if kind == WT_VARINT:
                    val[sel] = v
                    nxt[sel] = at[sel] + ln
                else:
                    good &= v <= np.uint64(2**31)
                    length = np.where(good, v, 0).astype(np.int64)
                    val[sel] = (at[sel] + ln).astype(np.uint64)
                    size[sel] = length
                    nxt[sel] = at[sel] + ln + length
                ok[sel] = good
            ok &= nxt <= e
            sel = np.flatnonzero(ok & (slot > 0))
            if sel.size:
                rows, cols = act[sel], slot[sel]
                self.value[rows, cols] = val[sel]
                self.size[rows, cols] = size[sel]
                self.count[rows, cols] += 1
            if not ok.all():
                self.bad[act[~ok]] = True
            go = ok & (nxt < e)
            act, cur, e = act[go], nxt[go], e[go]


def _sub(buf: U8, parent: Level, f: int, known: dict[int, int]) -> tuple[I64, Level]:
    """The level under field ``f`` of ``parent`` (given once) for the spans that have it;
    a sub-message given twice (merged by protobuf) marks its span bad."""
    count = parent.count[:, f]
    parent.bad |= count > 1
    has = np.flatnonzero((count == 1) & ~parent.bad)
    start = parent.value[has, f].astype(np.int64)
    return has, Level(buf, start, start + parent.size[has, f], known)


def _doubles(buf: U8, level: Level, fields: range, n: int, rows: I64) -> npt.NDArray[np.float64]:
    """The fixed64 fields of ``level`` (spans ``rows`` of ``n``) as (n, k) doubles, 0.0
    where omitted."""
    out = np.zeros((n, len(fields)), dtype=np.float64)
    for j, f in enumerate(fields):
        present = level.count[:, f] > 0
        at = level.value[present, f].astype(np.int64)
        if at.size:
            # at + 8 <= end was checked: the gather stays in the buffer.
            raw = buf[at[:, None] + np.arange(8)]
            out[rows[present], j] = raw.view("<f8").ravel()
    return out


def _frames(buf: U8, start: I64, length: I64) -> tuple[pa.Array, Mask]:
    """Frame ids as one string array from their byte spans, and the spans whose bytes
    are not valid UTF-8 (empty strings in the array; those messages go one by one)."""
    n = start.size
    offsets = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(length, out=offsets[1:])
    total = int(offsets[-1])
    bad = np.zeros(n, dtype=bool)
    if total >= 2**31:
        raise ValueError("frame ids beyond int32 offsets")
    if total:
        idx = np.arange(total, dtype=np.int64) + np.repeat(start - offsets[:-1], length)
        data = buf[idx]
    else:
        data = np.empty(0, dtype=np.uint8)

    def build(off: I64, d: U8) -> pa.Array:
        return pa.StringArray.from_buffers(
            n, pa.py_buffer(off.astype(np.int32)), pa.py_buffer(d.tobytes())
        )

    arr = build(offsets, data)
    try:
        arr.validate(full=True)
    except pa.ArrowInvalid:
        # Halves validated by Arrow down to the invalid ids: a few calls per bad one.
        pending = [(0, n)]
        while pending:
            lo, hi = pending.pop()
            try:
                arr.slice(lo, hi - lo).validate(full=True)
            except pa.ArrowInvalid:
                if hi - lo == 1:
                    bad[lo] = True
                else:
                    mid = (lo + hi) // 2
                    pending += [(lo, mid), (mid, hi)]
        keep = np.repeat(~bad, length)
        length = np.where(bad, 0, length)
        offsets = np.zeros(n + 1, dtype=np.int64)
        np.cumsum(length, out=offsets[1:])
        arr = build(offsets, data[keep])
    return arr, bad


_TOP = {1: WT_LEN, 2: WT_LEN, 3: WT_LEN}
_TIME = {1: WT_VARINT, 2: WT_VARINT}
_POSE = {1: WT_LEN, 2: WT_LEN}
_VEC = {1: WT_I64, 2: WT_I64, 3: WT_I64}
_QUAT = {1: WT_I64, 2: WT_I64, 3: WT_I64, 4: WT_I64}


def read_pose_in_frame(piece: Piece, topic: str) -> Part:
    """The TCP Part of a piece of ``foxglove.PoseInFrame`` payloads."""
    buf, starts, lengths, log_times = piece
    n = starts.size
    top = Level(buf, starts, starts + lengths, _TOP)
    t_rows, ts = _sub(buf, top, 1, _TIME)
    p_rows, pose = _sub(buf, top, 3, _POSE)
    pos_rows, position = _sub(buf, pose, 1, _VEC)
    ori_rows, orientation = _sub(buf, pose, 2, _QUAT)
    bad = top.bad
    bad[t_rows[ts.bad]] = True
    bad[p_rows[pose.bad]] = True
    bad[p_rows[pos_rows[position.bad]]] = True
    bad[p_rows[ori_rows[orientation.bad]]] = True

    seconds = np.zeros(n, dtype=np.int64)
    nanos = np.zeros(n, dtype=np.int64)
    seconds[t_rows] = ts.value[:, 1].view(np.int64)
    nanos[t_rows] = (ts.value[:, 2] & np.uint64(0xFFFFFFFF)).astype(np.uint32).view(np.int32)
    bad |= np.abs(seconds) > _SAFE_SECONDS  # near the int64 ns bounds: one by one

    v = np.zeros((n, 7), dtype=np.float64)
    v[p_rows, :3] = _doubles(buf, position, range(1, 4), p_rows.size, pos_rows)
    v[p_rows, 3:] = _doubles(buf, orientation, range(1, 5), p_rows.size, ori_rows)

    has_frame = top.count[:, 2] > 0
    f_start = np.where(has_frame, top.value[:, 2].astype(np.int64), 0)
    f_len = np.where(has_frame & ~bad, top.size[:, 2], 0)
    ok = ~bad
    frames, bad_utf8 = _frames(buf, f_start[ok], f_len[ok])
    if bad_utf8.any():
        idx = np.flatnonzero(ok)
        ok[idx[bad_utf8]] = False
        frames = frames.filter(arrow(~bad_utf8))
    stamp = seconds[ok] * NS + nanos[ok]
    return tcp_part(n, ok, stamp, frames, v[ok], log_times[ok], topic)

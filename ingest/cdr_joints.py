"""``sensor_msgs/JointState`` by layout: messages that share one template's bytes.

A robot controller publishes the same joint names, the same frame id and the same
sequence counts in every message, so in one chunk most messages have one layout: every
field at the same offset. A template (the first message not yet placed) is walked once
in Python; the messages of the piece with its length and its bytes in the header, names
and count words are read with fixed-offset gathers (a strided copy where messages sit at
a constant stride), and their names are the template's, repeated. Up to
``_MAX_LAYOUTS`` templates per piece; whatever no template takes goes through the
lockstep walker of :func:`ingest.columnar.cdr_joint_state`, whose results these match
row for row (tests/ingest/test_fastpaths.py, tests/ingest/test_cdr_joints.py).
"""

from __future__ import annotations

import struct
from collections import Counter
from typing import NamedTuple

import numpy as np
import pyarrow as pa

from .columnar import (
    F64,
    I64,
    NS,
    U8,
    Irregular,
    Mask,
    Part,
    Piece,
    arrow,
    cdr_joint_state,
    gather,
    joint_rows,
    strings,
)

_MAX_LAYOUTS = 4
_MIN_SHARE = 2  # a template that takes fewer messages than this is not worth its walk


class _Layout(NamedTuple):
    """Offsets of one message's fields, relative to its payload start."""

    length: int
    names: list[bytes]
    same: list[tuple[int, int]]  # byte ranges that must equal the template's
    position: int  # start of the position doubles
    velocity: int | None  # start of the velocity doubles, None: not one per name
    effort: int | None


def _align(o: int, a: int) -> int:
    return 4 + ((o - 4 + a - 1) // a) * a


def _layout(payload: bytes) -> _Layout | None:
    """The template's layout, or None where the lockstep walker must decide (not little-
    endian, a position count that differs from the names', anything out of bounds)."""
    size = len(payload)
    if size < 20 or payload[1] & 1 != 1:
        return None
    u32 = struct.Struct("<I").unpack_from
    (flen,) = u32(payload, 12)
    o = _align(16 + flen, 4)
    if o + 4 > size:
        return None
    (count,) = u32(payload, o)
    o += 4
    names = []
    for _ in range(count):
        o = _align(o, 4)
        if o + 4 > size:
            return None
        (n,) = u32(payload, o)
        if n < 1 or o + 4 + n > size:
            return None
        names.append(payload[o + 4 : o + 3 + n])
        o += 4 + n
    same = [(0, 4), (12, o)]  # encapsulation, frame id, names (and their padding)
    starts: list[int | None] = []
    for _ in range(3):
        o = _align(o, 4)
        if o + 4 > size:
            return None
        (k,) = u32(payload, o)
        same.append((o, o + 4))
        o += 4
        data = _align(o, 8) if k > 0 else o
        if data + 8 * k > size:
            return None
        starts.append(data if k == count else None)
        o = data + 8 * k
    if starts[0] is None:
        return None
    return _Layout(size, names, same, starts[0], starts[1], starts[2])


def _matching(buf: U8, starts: I64, lengths: I64, payload: bytes, lay: _Layout) -> Mask:
    """The messages whose length and compared bytes are the template's."""
    ok: Mask = lengths == lay.length
    at = np.where(ok, starts, starts[np.argmax(ok)])
    for a, b in lay.same:
        want = np.frombuffer(payload, dtype=np.uint8, count=b - a, offset=a)
        same: Mask = (gather(buf, at + a, b - a) == want).all(axis=1)
        ok &= same
    return ok


def _repeat_names(names: list[bytes], m: int) -> pa.Array:
    """The template's names ``m`` times over (their UTF-8 checked once, as the lockstep
    walker checks every message's)."""
    k = len(names)
    lens = np.array([len(n) for n in names], dtype=np.int64)
    joined = b"".join(names)
    strings(np.frombuffer(joined, np.uint8), np.cumsum(lens) - lens, lens)  # Irregular?
    offsets = np.zeros(m * k + 1, dtype=np.int64)
    np.cumsum(np.tile(lens, m), out=offsets[1:])
    if offsets[-1] >= 2**31:
        raise Irregular("joint names beyond int32 offsets")
    return pa.StringArray.from_buffers(
        m * k, pa.py_buffer(offsets.astype(np.int32)), pa.py_buffer(joined * m)
    )


def _doubles(buf: U8, at: I64, k: int) -> F64:
    return gather(buf, at, 8 * k).view("<f8").reshape(-1)


def _by_layout(piece: Piece, lay: _Layout, idx: I64, topic: str) -> Part:
    buf, starts, _, log_times = piece
    s = starts[idx]
    m, k = idx.size, len(lay.names)
    head = gather(buf, s + 4, 8).view("<u4").reshape(-1, 2)
    stamp = head[:, 0].view(np.int32).astype(np.int64) * NS + head[:, 1].astype(np.int64)
    pos = _doubles(buf, s + lay.position, k) if k else np.empty(0)
    present = np.ones(m * k, dtype=bool)
    absent = np.zeros(m * k, dtype=bool)
    none = (np.zeros(m * k), absent)
    vel = (_doubles(buf, s + lay.velocity, k), present) if lay.velocity and k else none
    eff = (_doubles(buf, s + lay.effort, k), present) if lay.effort and k else none
    counts = np.full(m, k, dtype=np.int64)
    table, kept, lost = joint_rows(
        stamp, log_times[idx], counts, _repeat_names(lay.names, m), pos, vel, eff, topic
    )
    return Part(table, np.repeat(idx[kept], k), lost, np.zeros(m, dtype=bool))


def cdr_joint_state_by_layout(piece: Piece, topic: str) -> Part:
    """:func:`ingest.columnar.cdr_joint_state`, faster where messages share layouts."""
    buf, starts, lengths, log_times = piece
    n = starts.size
    rest = np.ones(n, dtype=bool)  # not placed by a layout
    candidates = rest.copy()  # not yet tried as a template either
    parts: list[Part] = []
    for _ in range(2 * _MAX_LAYOUTS):
        if len(parts) == _MAX_LAYOUTS or not candidates.any():
            break
        first = int(np.argmax(candidates))
        candidates[first] = False
        a, b = int(starts[first]), int(starts[first] + lengths[first])
        payload = buf[a:b].tobytes()
        lay = _layout(payload)
        if lay is None:
            continue
        take = rest & _matching(buf, starts, lengths, payload, lay)
        if int(take.sum()) < _MIN_SHARE:
            continue
        candidates &= ~take
        # The frame id is part of the compared bytes: its UTF-8 is checked once here.
        flen = struct.unpack_from("<I", payload, 12)[0]
        strings(np.frombuffer(payload, np.uint8), np.array([16]), np.array([max(flen - 1, 0)]))
        parts.append(_by_layout(piece, lay, np.flatnonzero(take), topic))
        rest &= ~take
    if not parts:
        return cdr_joint_state(piece, topic)
    irregular = np.zeros(n, dtype=bool)
    if rest.any():
        which = np.flatnonzero(rest)
        sub = (buf, starts[which], lengths[which], log_times[which])
        other = cdr_joint_state(sub, topic)
        irregular[which] = other.irregular
        parts.append(other._replace(row_msg=which[other.row_msg]))
    lost: Counter[str] = Counter()
    for p in parts:
        lost.update(p.lost)
    if len(parts) == 1:
        return parts[0]._replace(lost=lost, irregular=irregular)
    row_msg = np.concatenate([p.row_msg for p in parts])
    order = np.argsort(row_msg, kind="stable")
    table = pa.concat_tables([p.table for p in parts]).take(arrow(order))
    return Part(table, row_msg[order], lost, irregular)

"""Columnar CDR for flat messages: posetrail's own ``PartEvent`` and ``FeatureMeasurement``,
and any message without sequences (a cell's probe result, ``std_msgs/String``).

Both are a stamp followed by a fixed sequence of strings and float64s, so every field of
every message in a piece is located by one cursor per message that advances field by
field (a string: align 4, uint32 length L with its NUL, L bytes; a float64: align 8),
all messages at once with numpy. Only messages that decode cleanly and pass every check
of the per-message decoder take this path; anything else (a bad length, an event that is
neither start nor end, an empty part id, a non-finite value) is marked irregular and
goes through the per-message decoder, which gives its row or its reason. A schema whose
definition differs from posetrail's own (a cell's message of the same name) is never
read here.

:func:`flat_leaves` lays out any ROS 2 message whose fields are primitives, strings and
fixed arrays of those (nested messages included) as its wire-order leaves, and
:func:`read_flat` walks all messages of a piece along them with the same per-message
cursors, keeping the leaves asked for: the mapped channels' columnar path
(:mod:`ingest.mapped`), which sends whatever this reader does not vouch for to the
per-message decoder.
"""

from __future__ import annotations

import re
from collections import Counter
from collections.abc import Callable
from typing import Final, NamedTuple

import numpy as np
import numpy.typing as npt
import pyarrow as pa

from . import wellknown as wk
from .columnar import (
    F64,
    I64,
    NS,
    U8,
    Irregular,
    Mask,
    Part,
    Piece,
    align,
    arrow,
    cdr_le,
    f64,
    gather,
    repeat_str,
    strings,
    u32,
)
from .msgpath import Kind, Node, Step
from .schema import SCHEMAS, Role

_STR, _F64 = "s", "d"
# Field kinds after the stamp, in wire order.
_PART_EVENT = (_STR,) * 5  # part_id, job_id, program_id, fixture_id, event
_FEATURE = (_STR, _STR, *(_F64,) * 7, _STR)  # part, feature, nominal, measured, sigma, sensor


def _normal(text: str) -> tuple[str, ...]:
    """A .msg definition as its significant lines (comments and blanks dropped)."""
    lines = (re.sub(r"#.*", "", line).strip() for line in text.splitlines())
    return tuple(" ".join(line.split()) for line in lines if line)


_OWN = {name: _normal(wk.ROS2_MSGDEFS[name]) for name in wk.ROS2_MSGDEFS}


def _walk(piece: Piece, kinds: tuple[str, ...]) -> tuple[Mask, list[tuple[I64, I64]], list[F64]]:
    """Per message: readable (mask); the (starts, lengths) of each string field and the
    values of each float64 field, in wire order (zero where not readable)."""
    buf, starts, lengths, _ = piece
    if buf.size < 16:
        raise Irregular("buffer too short to gather from")
    ok = cdr_le(buf, starts, lengths) & (lengths >= 12)
    s = np.where(ok, starts, 0)
    end = s + np.where(ok, lengths, 0)
    o = s + 12  # after the encapsulation header and the stamp
    texts: list[tuple[I64, I64]] = []
    values: list[F64] = []
    for kind in kinds:
        if kind == _STR:
            o = s + align(o - s, 4)
            ok &= o + 4 <= end
            n = np.where(ok, u32(buf, np.where(ok, o, 0)), 0)
            # L = 0 (no NUL) is legal for mcap_ros2, unusual for writers: per message.
            ok &= (n >= 1) & (o + 4 + n <= end)
            texts.append((o + 4, np.where(ok, n - 1, 0)))
            o = np.where(ok, o + 4 + n, o)
        else:
            o = s + align(o - s, 8)
            ok &= o + 8 <= end
            values.append(np.where(ok, f64(buf, np.where(ok, o, 0)), 0.0))
            o = o + 8
    return ok, texts, values


def _equals(buf: U8, at: I64, n: I64, literal: bytes) -> Mask:
    """Strings ``buf[at : at + n]`` equal to ``literal``."""
    got = gather(buf, np.where(n == len(literal), at, 0), len(literal))
    same: Mask = (n == len(literal)) & (got == np.frombuffer(literal, np.uint8)).all(axis=1)
    return same


def _stamp(buf: U8, starts: I64) -> I64:
    head = gather(buf, starts + 4, 8).view("<u4").reshape(-1, 2)
    return head[:, 0].view(np.int32).astype(np.int64) * NS + head[:, 1].astype(np.int64)


def _part(role: Role, piece: Piece, ok: Mask, cols: list[pa.Array], topic: str) -> Part:
    buf, starts, _, log_times = piece
    idx = np.flatnonzero(ok)
    head = [arrow(log_times[idx]), arrow(_stamp(buf, starts[idx]))]
    table = pa.Table.from_arrays([*head, *cols, repeat_str(topic, idx.size)], schema=SCHEMAS[role])
    return Part(table, idx, Counter(), ~ok)


def _text(buf: U8, field: tuple[I64, I64], idx: I64) -> pa.Array:
    at, n = field
    return strings(buf, at[idx], n[idx])


def cdr_part_event(piece: Piece, topic: str) -> Part:
    """``posetrail_msgs/msg/PartEvent``: stamp, part_id, job_id, program_id, fixture_id,
    event."""
    buf = piece[0]
    ok, texts, _ = _walk(piece, _PART_EVENT)
    ok &= texts[0][1] > 0  # an empty part_id is lost, with its reason, one by one
    ev_at, ev_n = texts[4]
    start = _equals(buf, ev_at, ev_n, wk.EVENT_START.encode())
    ok &= start | _equals(buf, ev_at, ev_n, wk.EVENT_END.encode())
    idx = np.flatnonzero(ok)
    return _part(Role.PART_EVENT, piece, ok, [_text(buf, f, idx) for f in texts], topic)


def cdr_feature(piece: Piece, topic: str) -> Part:
    """``posetrail_msgs/msg/FeatureMeasurement``: stamp, part_id, feature_id, nominal and
    measured points, sigma_mm, sensor_id (a point feature: null normal)."""
    buf = piece[0]
    ok, texts, values = _walk(piece, _FEATURE)
    ok &= texts[0][1] > 0
    xyz, sigma = np.stack(values[:6]), values[6]
    ok &= np.isfinite(xyz).all(axis=0) & np.isfinite(sigma) & (sigma >= 0)
    idx = np.flatnonzero(ok)
    no_normal = arrow(np.zeros(idx.size), np.ones(idx.size, dtype=bool))
    cols = [
        _text(buf, texts[0], idx),
        _text(buf, texts[1], idx),
        *(arrow(np.ascontiguousarray(v[idx])) for v in xyz),
        arrow(np.ascontiguousarray(sigma[idx])),
        no_normal,
        no_normal,
        no_normal,
        _text(buf, texts[2], idx),
    ]
    return _part(Role.FEATURE, piece, ok, cols, topic)


_DECODERS: dict[tuple[Role, str], Callable[[Piece, str], Part]] = {
    (Role.PART_EVENT, "posetrail_msgs/msg/PartEvent"): cdr_part_event,
    (Role.FEATURE, "posetrail_msgs/msg/FeatureMeasurement"): cdr_feature,
}


def flat_decoder(
    role: Role, schema_name: str, schema_data: bytes
) -> Callable[[Piece, str], Part] | None:
    """The columnar decoder for posetrail's own flat message, if the channel's schema is
    exactly its definition (comments and spacing aside)."""
    fast = _DECODERS.get((role, schema_name))
    if fast is None:
        return None
    try:
        text = schema_data.decode("utf-8")
    except UnicodeDecodeError:
        return None
    return fast if _normal(text) == _OWN[schema_name] else None


# --------------------------------------------------------------------------- any flat message
# ROS 2 primitive → (numpy dtype, CDR size = alignment)
PRIMITIVES: Final = {
    "bool": ("u1", 1),
    "byte": ("u1", 1),
    "char": ("u1", 1),
    "int8": ("i1", 1),
    "uint8": ("u1", 1),
    "int16": ("<i2", 2),
    "uint16": ("<u2", 2),
    "int32": ("<i4", 4),
    "uint32": ("<u4", 4),
    "int64": ("<i8", 8),
    "uint64": ("<u8", 8),
    "float32": ("<f4", 4),
    "float64": ("<f8", 8),
}
STRING: Final = "string"
MAX_LEAVES: Final = 4096  # a flat message wider than this is read message by message


class Leaf(NamedTuple):
    """One wire field of a flat message: its path from the root and its type."""

    steps: tuple[Step, ...]
    type_name: str  # a key of PRIMITIVES, or STRING


def flat_leaves(tree: Node) -> tuple[Leaf, ...] | None:
    """The wire-order leaves of a ROS 2 message with no sequence, or None when any field
    is a sequence, a ``wstring``, an empty or unexpanded message (recursive, undefined)."""
    out: list[Leaf] = []

    def walk(node: Node, steps: tuple[Step, ...]) -> bool:
        if len(out) > MAX_LEAVES:
            return False
        if node.kind is Kind.STRING:
            if node.type_name.split("<=")[0] != STRING:
                return False
            out.append(Leaf(steps, STRING))
            return True
        if node.kind is Kind.SCALAR:
            if node.type_name not in PRIMITIVES:
                return False
            out.append(Leaf(steps, node.type_name))
            return True
        if node.kind is Kind.ARRAY:
            if node.length is None or node.element is None:
                return False
            element = node.element
            return all(walk(element, (*steps, i)) for i in range(node.length))
        if node.note or not node.children:
            return False
        return all(walk(c, (*steps, c.name)) for c in node.children)

    return tuple(out) if walk(tree, ()) else None


class FlatRead(NamedTuple):
    """The leaves asked for of every message of a piece, as :func:`read_flat` found them."""

    ok: Mask  # messages read in full; the others are zero here
    values: dict[int, npt.NDArray[np.generic]]  # leaf index → its value per message
    texts: dict[int, tuple[I64, I64]]  # leaf index → (start, length) of its text


def read_flat(piece: Piece, leaves: tuple[Leaf, ...], wanted: frozenset[int]) -> FlatRead:
    """Walk every message of ``piece`` along ``leaves`` at once (little-endian CDR, as
    mcap_ros2 reads it: an empty string may be length 0 or 1, trailing bytes are
    ignored). The per-message decoder decodes every string, wanted or not, and loses a
    message with one that is not UTF-8: a message with a non-ASCII string is not vouched
    for here, so that it gets its row or its reason there. Raises Irregular for a buffer
    too short to gather from."""
    buf, starts, lengths, _ = piece
    if buf.size < 16:
        raise Irregular("buffer too short to gather from")
    ok = cdr_le(buf, starts, lengths)
    s = np.where(ok, starts, 0)
    size_of = np.where(ok, lengths, 0)
    end = s + size_of
    # While every message's cursor sits at the same offset from its payload's start
    # (strings so far of one length, the usual case) the cursor is that one number:
    # alignment and bounds in Python, one gather a field. Else, one cursor a message.
    rel: int | None = 4  # after the encapsulation header
    o = s + 4
    ramp = np.arange(8, dtype=np.int64)
    values: dict[int, npt.NDArray[np.generic]] = {}
    texts: dict[int, tuple[I64, I64]] = {}
    spans: list[tuple[I64, I64]] = []
    for i, leaf in enumerate(leaves):
        string = leaf.type_name == STRING
        dtype, size = ("<u4", 4) if string else PRIMITIVES[leaf.type_name]
        if rel is not None:
            rel = _align_rel(rel, size)
            ok &= size_of >= rel + size
            at = s + rel
        else:
            if size > 1:
                o = s + align(o - s, size)
            ok &= o + size <= end
            at = o
        value = _at(buf, np.where(ok, at, 0), ramp[:size], dtype)
        if not string:
            if i in wanted:
                values[i] = value
            if rel is not None:
                rel += size
            else:
                o = at + size
            continue
        n = np.where(ok, value, 0).astype(np.int64)
        ok &= at + 4 + n <= end
        spans.append((at + 4, np.maximum(n - 1, 0)))  # the NUL is not part of the text
        if i in wanted:
            texts[i] = spans[-1]
        lens = n[ok]
        if rel is not None and (lens.size == 0 or bool((lens == lens[0]).all())):
            rel += 4 + (int(lens[0]) if lens.size else 0)
        else:
            o = np.where(ok, at + 4 + n, at)
            rel = None
    if spans:
        ok &= _ascii(buf, spans, ok)
    texts = {i: (at, np.where(ok, n, 0)) for i, (at, n) in texts.items()}
    return FlatRead(ok, values, texts)


def _align_rel(rel: int, size: int) -> int:
    """:func:`ingest.columnar.align` of one payload offset."""
    return rel if size == 1 else 4 + (rel - 4 + size - 1) // size * size


def _at(buf: U8, at: I64, ramp: I64, dtype: str) -> npt.NDArray[np.generic]:
    """The ``dtype`` value at each offset (a few messages a piece: one fancy index)."""
    out: npt.NDArray[np.generic] = buf[at[:, None] + ramp].view(dtype).ravel()
    return out


def ascii_strings(buf: U8, at: I64, n: I64, null: Mask | None = None) -> pa.Array:
    """The strings ``buf[at : at + n]``, known to be ASCII (:func:`read_flat` checked),
    as one Arrow array without a UTF-8 validation pass; ``null`` marks nulls."""
    offsets = np.zeros(at.size + 1, dtype=np.int32)
    np.cumsum(n, out=offsets[1:])
    total = int(offsets[-1])
    idx = np.arange(total, dtype=np.int64) + np.repeat(at - offsets[:-1], n)
    validity, nulls = None, 0
    if null is not None and null.any():
        validity = pa.py_buffer(np.packbits(~null, bitorder="little").tobytes())
        nulls = int(np.count_nonzero(null))
    return pa.StringArray.from_buffers(
        at.size, pa.py_buffer(offsets), pa.py_buffer(buf[idx].tobytes()), validity, nulls
    )


def _ascii(buf: U8, spans: list[tuple[I64, I64]], ok: Mask) -> Mask:
    """Messages whose strings (``(start, length)`` per message, for each string field)
    are all ASCII; only the messages still ``ok`` are looked at."""
    at = np.concatenate([a[ok] for a, _ in spans])
    n = np.concatenate([m[ok] for _, m in spans])
    msg = np.tile(np.flatnonzero(ok), len(spans))
    total = int(n.sum())
    out = np.ones(ok.size, bool)
    if total == 0:
        return out
    first = np.cumsum(n) - n
    idx = np.arange(total, dtype=np.int64) + np.repeat(at - first, n)
    high = buf[idx] >= 0x80
    if high.any():
        out[np.repeat(msg, n)[high]] = False
    return out

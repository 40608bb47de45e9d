"""JSON TCP poses whose payloads repeat one byte shape, read without a JSON parser.

A writer serialises every message of a channel the same way: the same keys in the same
order, the same separators and white space; only the numbers (and the frame id) differ,
in width as well as value. The template is taken from one payload of the piece (a tiny
tokenizer in Python): the literal text between the ten values, and after which colon
each value starts. For every payload the colons are found once, with numpy over the
whole chunk buffer; a payload with the template's number of colons has its value spans
where the template says, and it is *regular* when every literal sits, byte for byte,
between them. Numbers are then parsed by Arrow (string view over the chunk buffer →
float64 / int64: correctly rounded, as Python's ``float``), after checks that reduce
what Arrow accepts to JSON's grammar (no ``+1``, ``01``, ``.5``, ``1.``, ``1.e5``,
``inf``; ``NaN``, ``Infinity``, ``-Infinity`` as Python's ``json`` reads them; an integer
``-0`` is 0, not -0.0). A frame id with an escape, a quote or a control byte is not
regular. Whatever is not regular is left to the caller.
"""

from __future__ import annotations

import re
from typing import NamedTuple

import numpy as np
import numpy.typing as npt
import pyarrow as pa
import pyarrow.compute as pc

from .columnar import I64, U8, Mask, arrow

# The leaves a TCP pose needs, in the order of the decoder's columns.
LEAVES = (
    ("timestamp", "sec"),
    ("timestamp", "nsec"),
    ("frame_id",),
    ("pose", "position", "x"),
    ("pose", "position", "y"),
    ("pose", "position", "z"),
    ("pose", "orientation", "x"),
    ("pose", "orientation", "y"),
    ("pose", "orientation", "z"),
    ("pose", "orientation", "w"),
)
_INTS = (0, 1)
_FRAME = 2
_FLOATS = (3, 4, 5, 6, 7, 8, 9)
_CONTAINERS = {(), ("timestamp",), ("pose",), ("pose", "position"), ("pose", "orientation")}

_TOKEN = re.compile(
    rb'\s*(?:(?P<open>\{)|(?P<close>\})|(?P<comma>,)|(?P<colon>:)|"(?P<str>[^"\\\x00-\x1f]*)"'
    rb"|(?P<num>-?(?:0|[1-9][0-9]*)(?:\.[0-9]+)?(?:[eE][-+]?[0-9]+)?))"
)
_COLON = 58
_DIGIT = np.zeros(256, dtype=bool)
_DIGIT[48:58] = True


class Template(NamedTuple):
    """The byte shape of one payload: literals between the values (``lits[j]`` before
    value j, ``lits[10]`` after the last), which colon each value follows (and the
    white space between), the number of colons, and which leaf each value is."""

    lits: tuple[bytes, ...]
    after_colon: tuple[int, ...]
    gap: tuple[int, ...]
    colons: int
    leaf: tuple[int, ...]  # leaf index (into LEAVES) of the j-th value in byte order


def template(payload: bytes) -> Template | None:
    """The template of one payload, or None when it is not exactly a PoseInFrame with
    the ten leaves (an extra key, an array, a missing field: no template)."""
    pos, key = 0, None
    stack: list[tuple[str, ...]] = []
    path: tuple[str, ...] = ()
    expect_key = False
    spans: dict[int, tuple[int, int, int]] = {}  # leaf → (start, end, colon number)
    colons = 0
    last_colon = -1
    while pos < len(payload):
        m = _TOKEN.match(payload, pos)
        if m is None:
            if payload[pos:].strip():
                return None
            break
        kind = m.lastgroup
        start = m.start(kind or 0)
        pos = m.end()
        if kind == "open":
            if key is None and stack:
                return None
            path = (*path, key) if key is not None else path
            if path not in _CONTAINERS:
                return None
            stack.append(path)
            key, expect_key = None, True
        elif kind == "close":
            if not stack:
                return None
            stack.pop()
            path = stack[-1] if stack else ()
        elif kind == "comma":
            expect_key = True
        elif kind == "colon":
            colons += 1
            last_colon = start
        elif kind == "str" and expect_key:
            key, expect_key = m.group("str").decode(), False
        elif kind in ("str", "num") and key is not None:
            leaf = (*path, key)
            if leaf not in LEAVES:
                return None
            i = LEAVES.index(leaf)
            if i in spans or (kind == "str") != (i == _FRAME):
                return None
            s, e = (m.start("str"), m.end("str")) if kind == "str" else (start, pos)
            spans[i] = (s, e, colons - 1)
            if s - last_colon - 1 < 0:
                return None
            key = None
        else:
            return None
    if stack or len(spans) != len(LEAVES):
        return None
    order = sorted(spans, key=lambda i: spans[i][0])
    lits: list[bytes] = []
    prev = 0
    for i in order:
        s, e, _ = spans[i]
        lits.append(payload[prev:s])
        prev = e
    lits.append(payload[prev:])
    colon_at = [payload.index(b":", 0)]
    while len(colon_at) < colons:
        colon_at.append(payload.index(b":", colon_at[-1] + 1))
    return Template(
        tuple(lits),
        tuple(spans[i][2] for i in order),
        tuple(spans[i][0] - colon_at[spans[i][2]] - 1 for i in order),
        colons,
        tuple(order),
    )


_WORD_MASK = np.array([0, 0xFF, 0xFFFF, 0xFFFFFF, 0xFFFFFFFF], dtype=np.uint32)
_PAD = 32  # bytes a scan may read past a payload's end


def _u64(buf: U8) -> npt.NDArray[np.uint64]:
    """The 8-byte little-endian word at every byte offset (an unaligned view)."""
    return np.ndarray(shape=(buf.size - 7,), dtype="<u8", buffer=buf, strides=(1,))


def _u32(buf: U8) -> npt.NDArray[np.uint32]:
    return np.ndarray(shape=(buf.size - 3,), dtype="<u4", buffer=buf, strides=(1,))


def _literal_ok(w64: npt.NDArray[np.uint64], at: I64, lit: bytes) -> Mask:
    """``buf[at : at + len(lit)] == lit`` for every offset, 8 bytes at a time."""
    ok = np.ones(at.size, dtype=bool)
    for k in range(0, len(lit), 8):
        part = lit[k : k + 8]
        word = int.from_bytes(part.ljust(8, b"\0"), "little")
        got = w64[at + k]
        if len(part) < 8:
            got = got & np.uint64((1 << (8 * len(part))) - 1)
        ok &= got == np.uint64(word)
    return ok


def _views(w32: npt.NDArray[np.uint32], data: pa.Buffer, starts: I64, widths: I64) -> pa.Array:
    """``buf[s : s + w]`` as a string view array over ``data`` (the buffer): values of
    up to 12 bytes inline, longer ones by offset."""
    m = starts.size
    v = np.empty((m, 4), dtype="<u4")
    v[:, 0] = widths
    long = widths > 12
    for k in range(3):
        word = w32[starts + 4 * k] & _WORD_MASK[np.minimum(np.maximum(widths - 4 * k, 0), 4)]
        if k == 0:
            v[:, 1] = word
        else:
            v[:, k + 1] = np.where(long, 0 if k == 1 else starts, word)
    return pa.Array.from_buffers(pa.string_view(), m, [None, pa.py_buffer(v), data])


def _cast(arr: pa.Array, kind: pa.DataType, ok: Mask) -> np.ndarray:
    """``arr`` cast to ``kind``; elements Arrow rejects are found by halving, marked
    False in ``ok`` and given 0."""
    try:
        return np.asarray(pc.cast(arr, kind).to_numpy(zero_copy_only=False))
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError):
        pass
    n = len(arr)
    if n == 1:
        ok[0] = False
        return np.zeros(1, dtype=np.int64 if pa.types.is_integer(kind) else np.float64)
    h = n // 2
    return np.concatenate([_cast(arr.slice(0, h), kind, ok[:h]), _cast(arr.slice(h), kind, ok[h:])])


def _special(buf: U8, starts: I64, widths: I64) -> Mask:
    """Spans that are exactly ``NaN``, ``Infinity`` or ``-Infinity`` (few: per span)."""
    out = np.zeros(starts.size, dtype=bool)
    for k, (s, w) in enumerate(zip(starts.tolist(), widths.tolist(), strict=True)):
        out[k] = buf[s : s + w].tobytes() in (b"NaN", b"Infinity", b"-Infinity")
    return out


def _number_ok(
    buf: U8, w32: npt.NDArray[np.uint32], starts: I64, widths: I64, integer: bool
) -> Mask:
    """The checks that, with Arrow accepting the span, make it a JSON number: an
    optional minus, a digit, no leading zero, a digit last (``NaN``/``Infinity`` for
    floats); ``.e`` and ``.E`` are looked for in the whole buffer by the caller."""
    head = w32[starts]
    b0, b1, b2 = head & 0xFF, (head >> 8) & 0xFF, (head >> 16) & 0xFF
    neg = b0 == 45
    d0 = np.where(neg, b1, b0)
    d1 = np.where(neg, b2, b1)
    body = widths - neg
    ok: Mask = (body >= 1) & _DIGIT[d0] & _DIGIT[buf[starts + widths - 1]]
    lead0 = (d0 == 48) & (body > 1)
    ok &= ~lead0 if integer else ~(lead0 & ~((d1 == 46) | (d1 == 69) | (d1 == 101)))
    if not integer and not ok.all():
        bad = np.flatnonzero(~ok)
        ok[bad] = _special(buf, starts[bad], widths[bad])
    return ok


def scan(
    buf: U8, starts: I64, lengths: I64, tpl: Template
) -> tuple[Mask, I64, I64, pa.Array, npt.NDArray[np.float64]]:
    """The regular payloads of a piece (mask), and their sec, nsec, frame ids and
    (m, 7) values (x y z qx qy qz qw), in message order."""
    n = starts.size
    ends = starts + lengths
    if n and int(ends.max()) + _PAD > buf.size:  # word reads past the last payload
        buf = np.concatenate([buf, np.zeros(_PAD, dtype=np.uint8)])
    w64, w32 = _u64(buf), _u32(buf)
    colon = np.flatnonzero(buf == _COLON)
    lo = np.searchsorted(colon, starts)
    idx = np.flatnonzero(np.searchsorted(colon, ends) - lo == tpl.colons)
    lits = tpl.lits
    s0, e0 = starts[idx], ends[idx]
    c = colon[lo[idx][:, None] + np.asarray(tpl.after_colon)[None, :]]
    vstart = c + 1 + np.asarray(tpl.gap)[None, :]
    vend = np.empty_like(vstart)  # value j ends where literal j + 1 begins
    vend[:, :-1] = vstart[:, 1:] - np.asarray([len(x) for x in lits[1:-1]])[None, :]
    vend[:, -1] = e0 - len(lits[-1])
    width = vend - vstart
    good = (vstart[:, 0] - s0 == len(lits[0])) & (width >= 0).all(axis=1)
    for j, lit in enumerate(lits):
        if lit:
            good &= _literal_ok(w64, np.where(good, s0 if j == 0 else vend[:, j - 1], 0), lit)
    # "1.e5" and "1.E5": Arrow takes them, JSON does not (a frame id with one of them
    # is left to the caller too).
    dot_e = (buf[:-1] == 46) & ((buf[1:] | 32) == 101)
    if dot_e.any():
        hits = np.flatnonzero(dot_e)
        at = np.searchsorted(s0, hits, side="right") - 1
        inside = (at >= 0) & (hits < e0[np.maximum(at, 0)])
        good[at[inside]] = False
    slot = {leaf: j for j, leaf in enumerate(tpl.leaf)}
    ij = [slot[i] for i in _INTS]
    fj = [slot[i] for i in _FLOATS]
    keep = np.flatnonzero(good)
    for cols, integer in ((ij, True), (fj, False)):
        vs, w = vstart[keep][:, cols], width[keep][:, cols]
        fine = _number_ok(buf, w32, vs.ravel(), w.ravel(), integer)
        good[keep] &= fine.reshape(-1, len(cols)).all(axis=1)
    jf = slot[_FRAME]
    keep = np.flatnonzero(good)
    fs, fw = vstart[keep, jf], width[keep, jf]
    off = np.zeros(keep.size + 1, dtype=np.int64)
    np.cumsum(fw, out=off[1:])
    total = int(off[-1])
    raw = buf[np.arange(total, dtype=np.int64) + np.repeat(fs - off[:-1], fw)]
    fine = np.ones(keep.size, dtype=bool)
    bad_byte = (raw < 32) | (raw == 34) | (raw == 92)  # a JSON string without escapes
    if bad_byte.any():
        fine[np.searchsorted(off, np.flatnonzero(bad_byte), side="right") - 1] = False
    frames = pa.StringArray.from_buffers(
        keep.size, pa.py_buffer(off.astype(np.int32)), pa.py_buffer(raw)
    )
    try:
        frames.validate(full=True)
    except pa.ArrowInvalid:  # invalid UTF-8: the frames Python's decoder rejects
        for r in range(keep.size):
            try:
                raw[off[r] : off[r + 1]].tobytes().decode("utf-8")
            except UnicodeDecodeError:
                fine[r] = False
        frames = pa.StringArray.from_buffers(
            keep.size,
            pa.py_buffer(off.astype(np.int32)),
            pa.py_buffer(raw),
            pa.py_buffer(np.packbits(fine, bitorder="little")),
            int((~fine).sum()),
        )
    vs, w = vstart[keep], width[keep]
    m = keep.size
    pbuf = pa.py_buffer(buf)
    ints_ok = np.ones(2 * m, dtype=bool)
    ints = _cast(
        _views(w32, pbuf, vs[:, ij].T.ravel(), w[:, ij].T.ravel()), pa.int64(), ints_ok
    ).reshape(2, m)
    fstart, fwid = vs[:, fj].T.ravel(), w[:, fj].T.ravel()
    fl_ok = np.ones(7 * m, dtype=bool)
    floats = _cast(_views(w32, pbuf, fstart, fwid), pa.float64(), fl_ok)
    # An integer -0 is Python's int 0, hence +0.0; Arrow reads the text as -0.0.
    neg0 = (fwid == 2) & ((w32[fstart] & 0xFFFF) == 0x302D)
    if neg0.any():
        floats = np.where(neg0, 0.0, floats)
    floats = floats.reshape(7, m)
    fine &= ints_ok.reshape(2, m).all(axis=0) & fl_ok.reshape(7, m).all(axis=0)
    regular = np.zeros(n, dtype=bool)
    regular[idx[keep[fine]]] = True
    if not fine.all():
        sel = np.flatnonzero(fine)
        ints, floats = ints[:, sel], floats[:, sel]
        frames = frames.filter(arrow(fine))
    return regular, ints[0], ints[1], frames, np.ascontiguousarray(floats.T)

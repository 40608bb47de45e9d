"""JSON TCP poses whose payloads repeat one byte shape, read without a JSON parser.

A writer serialises every message of a channel the same way: the same keys in the same
order, the same separators and white space; only the numbers (and the frame id) differ,
in width as well as value. The template is taken from one payload of the piece (a tiny
tokenizer in Python): the literal text between the ten values, and after which colon
each value starts. For every payload the colons are found once, with numpy over the
whole chunk buffer; a payload with the template's number of colons has its value spans
where the template says. Its bytes are then one string array over the chunk buffer, 22
segments a message (literal, value, …, literal, the gap to the next message), no copy:
it is *regular* when every literal segment equals the template's, byte for byte (one
Arrow comparison), and its numbers are parsed by Arrow where they lie (the other
segments null → float64 / int64: correctly rounded, as Python's ``float``), after
checks that reduce what Arrow accepts to JSON's grammar (no ``+1``, ``01``, ``.5``,
``1.``, ``1.e5``, ``inf``; ``NaN``, ``Infinity``, ``-Infinity`` as Python's ``json``
reads them; an integer ``-0`` is 0, not -0.0). A frame id with an escape, a quote or a
control byte is not regular. Whatever is not regular is left to the caller.
"""

from __future__ import annotations

import functools
import json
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
INTS = _INTS = (0, 1)  # leaves that are integers, the frame id, the floats
FRAME = _FRAME = 2
FLOATS = _FLOATS = (3, 4, 5, 6, 7, 8, 9)
_CONTAINERS = {(), ("timestamp",), ("pose",), ("pose", "position"), ("pose", "orientation")}

_TOKEN = re.compile(
    # JSON's white space is exactly these four: \s would also take \x0b and \x0c
    rb"[ \t\n\r]*(?:(?P<open>\{)|(?P<close>\})|(?P<comma>,)|(?P<colon>:)"
    rb'|"(?P<str>[^"\\\x00-\x1f]*)"'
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
    the ten leaves (an extra key, an array, a missing field: no template) or not JSON
    (``json.loads`` refuses it). A payload with the template's literals and other values
    of the same kinds is JSON of the same shape too."""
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
            if payload[pos:].strip(b" \t\n\r"):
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
            try:
                key, expect_key = m.group("str").decode(), False
            except UnicodeDecodeError:  # not JSON text: the other paths say why
                return None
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
    try:  # the tokenizer takes a missing colon or comma: the payload must be JSON itself
        json.loads(payload)
    except ValueError:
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


_PAD = 64  # a buffer shorter than this is padded
_SEGS = 22  # a message's segments: literal 0, value 0, …, value 9, literal 10, the gap
_LITS = slice(0, 21, 2)


class _Plan(NamedTuple):
    """What a template's scan needs as arrays: per value (byte order) its colon and gap,
    the literal lengths, the rows of the numbers (sec, nsec, x … qw) and of the frame
    id, and their segments among a message's 22."""

    after: npt.NDArray[np.int64]
    gap1: npt.NDArray[np.int64]
    litlen: npt.NDArray[np.int64]
    nums: npt.NDArray[np.int64]
    frame: int
    int_segs: npt.NDArray[np.int64]  # segment of sec, nsec
    float_segs: npt.NDArray[np.int64]  # segment of x y z qx qy qz qw
    lit_valid: Mask  # (22,) which segments are literals
    int_valid: Mask  # which segments the int cast reads
    float_valid: Mask


@functools.lru_cache(maxsize=64)
def _plan(tpl: Template) -> _Plan:
    slot = {leaf: j for j, leaf in enumerate(tpl.leaf)}
    int_segs = np.asarray([2 * slot[i] + 1 for i in _INTS], dtype=np.int64)
    float_segs = np.asarray([2 * slot[i] + 1 for i in _FLOATS], dtype=np.int64)
    valid = np.zeros((3, _SEGS), dtype=bool)
    valid[0, _LITS] = True
    valid[1, int_segs] = True
    valid[2, float_segs] = True
    return _Plan(
        np.asarray(tpl.after_colon, dtype=np.int64),
        np.asarray(tpl.gap, dtype=np.int64) + 1,
        np.asarray([len(x) for x in tpl.lits], dtype=np.int64),
        np.asarray([slot[i] for i in (*_INTS, *_FLOATS)], dtype=np.int64),
        slot[_FRAME],
        int_segs,
        float_segs,
        valid[0],
        valid[1],
        valid[2],
    )


_expected: dict[Template, pa.Array] = {}


def _literals(tpl: Template, k: int, kind: pa.DataType) -> pa.Array:
    """The template's literals as the literal segments of ``k`` messages (the other
    segments null): what :func:`pc.equal` compares a chunk's segments with. Kept per
    template for the largest ``k`` asked so far, sliced."""
    have = _expected.get(tpl)
    if have is None or len(have) < _SEGS * k:
        n = max(k, 2 * len(have) // _SEGS if have is not None else 1024)
        one = np.zeros(_SEGS, dtype=np.int64)
        one[_LITS] = [len(x) for x in tpl.lits]
        off = np.zeros(_SEGS * n + 1, dtype=np.int32)
        np.cumsum(np.tile(one, n), out=off[1:])
        bits = np.packbits(np.tile(_plan(tpl).lit_valid, n), bitorder="little")
        have = pa.Array.from_buffers(
            pa.string(),
            _SEGS * n,
            [pa.py_buffer(bits), pa.py_buffer(off), pa.py_buffer(b"".join(tpl.lits) * n)],
        )
        if len(_expected) > 64:
            _expected.clear()
        _expected[tpl] = have
    out = have.slice(0, _SEGS * k)
    return out if kind == out.type else out.cast(kind)


def cast_numbers(arr: pa.Array, kind: pa.DataType, ok: Mask) -> np.ndarray:
    """``arr`` cast to ``kind``; elements Arrow rejects are found by halving, marked
    False in ``ok`` and given 0."""
    dtype = np.int64 if pa.types.is_integer(kind) else np.float64
    try:
        got = pc.cast(arr, kind)
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError):
        pass
    else:  # the values buffer as it is (to_numpy would import pandas)
        return np.frombuffer(got.buffers()[1], dtype=dtype, count=len(got), offset=got.offset * 8)
    n = len(arr)
    if n == 1:
        ok[0] = False
        return np.zeros(1, dtype=dtype)
    h = n // 2
    return np.concatenate(
        [cast_numbers(arr.slice(0, h), kind, ok[:h]), cast_numbers(arr.slice(h), kind, ok[h:])]
    )


def _special(buf: U8, starts: I64, widths: I64) -> Mask:
    """Spans that are exactly ``NaN``, ``Infinity`` or ``-Infinity`` (few: per span)."""
    out = np.zeros(starts.size, dtype=bool)
    for k, (s, w) in enumerate(zip(starts.tolist(), widths.tolist(), strict=True)):
        out[k] = buf[s : s + w].tobytes() in (b"NaN", b"Infinity", b"-Infinity")
    return out


def _numbers_ok(buf: U8, starts: I64, widths: I64, head: npt.NDArray[np.uint32], last: U8) -> Mask:
    """(9, m) spans of sec, nsec, x … qw (``head`` their first four bytes, ``last``
    their last byte): the checks that, with Arrow accepting the span, make it a JSON
    number: an optional minus, a digit, no leading zero, a digit last
    (``NaN``/``Infinity`` for the floats); ``.e`` and ``.E`` are looked for in the whole
    buffer by the caller."""
    neg = (head & 0xFF) == 45
    h = np.where(neg, head >> 8, head)
    d0 = h & 0xFF
    body = widths - neg
    ok: Mask = (body >= 1) & (d0 - 48 < 10) & (last - 48 < 10)
    lead0 = (d0 == 48) & (body > 1)
    ok[: len(_INTS)] &= ~lead0[: len(_INTS)]
    d1 = (h[len(_INTS) :] >> 8) & 0xFF
    ok[len(_INTS) :] &= ~(lead0[len(_INTS) :] & ~((d1 == 46) | ((d1 | 32) == 101)))
    fl = ok[len(_INTS) :]
    if not fl.all():
        bad = np.nonzero(~fl)
        fl[bad] = _special(buf, starts[len(_INTS) :][bad], widths[len(_INTS) :][bad])
    return np.asarray(ok.all(axis=0), dtype=bool)


def _segments(lstart: I64, vstart: I64, e0: I64) -> tuple[pa.DataType, pa.Buffer]:
    """The offsets of the candidates' bytes as 22 segments a message (literal 0, value
    0, literal 1, …, value 9, literal 10, the gap to the next message): a string array
    over the chunk buffer with them has each literal and each value as an element, with
    no copy of the bytes. Boundaries must not decrease (the caller makes sure)."""
    k = lstart.shape[1]
    end = int(e0[-1])
    off = np.empty(_SEGS * k + 1, dtype=np.int64 if end >= 2**31 else np.int32)
    grid = off[:-1].reshape(k, _SEGS)
    grid[:, 0:21:2] = lstart.T
    grid[:, 1:21:2] = vstart.T
    grid[:, 21] = e0
    off[-1] = end
    return pa.large_string() if end >= 2**31 else pa.string(), pa.py_buffer(off)


def _view(
    data: pa.Buffer, segs: tuple[pa.DataType, pa.Buffer], k: int, valid: Mask | None = None
) -> pa.Array:
    """The ``k`` messages' segments as a string array, those not ``valid`` (k, 22) null."""
    bits = None if valid is None else pa.py_buffer(np.packbits(valid.ravel(), bitorder="little"))
    return pa.Array.from_buffers(segs[0], _SEGS * k, [bits, segs[1], data])


def _bits(arr: pa.Array) -> Mask:
    """The values of a boolean array (whatever its nulls hide) as numpy bools."""
    raw = np.frombuffer(arr.buffers()[1], dtype=np.uint8)
    out = np.unpackbits(raw, count=arr.offset + len(arr), bitorder="little")[arr.offset :]
    return np.asarray(out.view(bool), dtype=bool)


def _dot_e(buf: U8) -> I64:
    """Where ``.e`` or ``.E`` starts in the buffer (Arrow takes ``1.e5``, JSON does not):
    the dots, then the byte after each."""
    dots = np.flatnonzero(buf[:-1] == 46)
    hits: I64 = dots[(buf[dots + 1] | 32) == 101]
    return hits


def empty_result() -> tuple[I64, I64, pa.Array, npt.NDArray[np.float64]]:
    """No sec, nsec, frame ids or values."""
    e = np.empty(0, dtype=np.int64)
    return e, e, pa.array([], pa.string()), np.empty((0, 7))


def scan(
    buf: U8, starts: I64, lengths: I64, tpl: Template
) -> tuple[Mask, I64, I64, pa.Array, npt.NDArray[np.float64]]:
    """The regular payloads of a piece (mask), and their sec, nsec, frame ids and
    (m, 7) values (x y z qx qy qz qw), in message order."""
    n = starts.size
    regular = np.zeros(n, dtype=bool)
    if buf.size < _PAD:
        buf = np.concatenate([buf, np.zeros(_PAD, dtype=np.uint8)])
    plan = _plan(tpl)
    ends = starts + lengths
    colon = np.flatnonzero(buf == _COLON)
    lo = np.searchsorted(colon, starts)
    idx = np.flatnonzero(np.searchsorted(colon, ends) - lo == tpl.colons)
    s0, e0 = starts[idx], ends[idx]
    # (10, k): value j of every candidate, in byte order
    vstart = colon[plan.after[:, None] + lo[idx][None, :]] + plan.gap1[:, None]
    lstart = np.empty((len(tpl.lits), idx.size), dtype=np.int64)  # literal j's start
    lstart[0] = s0
    lstart[1:-1] = vstart[1:] - plan.litlen[1:-1, None]
    lstart[-1] = e0 - plan.litlen[-1]
    width = lstart[1:] - vstart  # value j ends where literal j + 1 begins
    good = (vstart[0] - s0 == plan.litlen[0]) & (width >= 0).all(axis=0)
    if idx.size > 1:  # in buffer order, apart: the segments never go back
        good[1:] &= s0[1:] >= np.maximum.accumulate(e0[:-1])
    # "1.e5" and "1.E5": Arrow takes them, JSON does not (a frame id with one of them
    # is left to the caller too).
    hits = _dot_e(buf)
    if hits.size:
        at1 = np.searchsorted(s0, hits, side="right") - 1
        inside = (at1 >= 0) & (hits < e0[np.maximum(at1, 0)])
        good[at1[inside]] = False
    if not good.all():
        keep = np.flatnonzero(good)
        idx, e0, vstart, lstart, width = (
            idx[keep],
            e0[keep],
            vstart[:, keep],
            lstart[:, keep],
            width[:, keep],
        )
    k = idx.size
    if k == 0:
        return regular, *empty_result()
    data = pa.py_buffer(buf)
    segs = _segments(lstart, vstart, e0)
    # Every literal byte for byte (Arrow compares the literal segments with the
    # template's), every number's first four bytes and last byte.
    same = pc.equal(
        _view(data, segs, k, np.broadcast_to(plan.lit_valid, (k, _SEGS))),
        _literals(tpl, k, segs[0]),
    )
    good = _bits(same).reshape(k, _SEGS)[:, _LITS].all(axis=1)
    vs, w = vstart[plan.nums], width[plan.nums]
    w32 = np.ndarray(shape=(buf.size - 3,), dtype="<u4", buffer=buf, strides=(1,))
    at = np.minimum(vs, w32.size - 1)
    head = w32[at]
    if int(vs.max()) > w32.size - 1:  # a number within 3 bytes of the buffer's end
        head >>= (8 * (vs - at)).astype(np.uint32)
    last = buf[vs + w - 1]
    good &= _numbers_ok(buf, vs, w, head, last)
    # The frame ids of the good ones, one Arrow string array.
    named = np.flatnonzero(good)
    frames = _view(data, segs, k).take(arrow(named * _SEGS + 2 * plan.frame + 1))
    raw = np.frombuffer(frames.buffers()[2] or b"", dtype=np.uint8)
    fo = np.frombuffer(frames.buffers()[1], dtype=np.int32, count=len(frames) + 1)
    fine = np.ones(named.size, dtype=bool)
    bad_byte = (raw < 32) | (raw == 34) | (raw == 92)  # a JSON string without escapes
    if bad_byte.any():
        fine[np.searchsorted(fo, np.flatnonzero(bad_byte), side="right") - 1] = False
    try:
        frames.validate(full=True)
    except pa.ArrowInvalid:  # invalid UTF-8: the frames Python's decoder rejects
        for r in range(named.size):
            try:
                raw[fo[r] : fo[r + 1]].tobytes().decode("utf-8")
            except UnicodeDecodeError:
                fine[r] = False
    good[named[~fine]] = False
    # The numbers of the good ones, cast where they lie in the chunk buffer.
    ok = np.ones(_SEGS * k, dtype=bool)
    ints = cast_numbers(_view(data, segs, k, good[:, None] & plan.int_valid), pa.int64(), ok)
    floats = cast_numbers(_view(data, segs, k, good[:, None] & plan.float_valid), pa.float64(), ok)
    if not ok.all():
        good &= ok.reshape(k, _SEGS).all(axis=1)
    sel = np.flatnonzero(good)
    sec_nsec = ints.reshape(k, _SEGS)[sel[None, :], plan.int_segs[:, None]]
    # An integer -0 is Python's int 0, hence +0.0; Arrow reads the text as -0.0.
    neg0 = (w[len(_INTS) :] == 2) & ((head[len(_INTS) :] & 0xFFFF) == 0x302D)
    v = floats.reshape(k, _SEGS)[sel[:, None], plan.float_segs[None, :]]
    if neg0.any():
        v[neg0.T[sel]] = 0.0
    if sel.size < named.size:
        frames = frames.filter(arrow(good[named]))
    regular[idx[sel]] = True
    return regular, sec_nsec[0], sec_nsec[1], frames, v

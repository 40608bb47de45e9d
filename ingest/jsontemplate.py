"""JSON TCP poses whose payloads repeat one byte shape, read without a JSON parser.

A writer serialises every message of a channel the same way: the same keys in the same
order, the same separators and white space; only the numbers (and the frame id) differ,
in width as well as value. The template is taken from one payload of the piece (a tiny
tokenizer in Python): the literal text between the ten values, and after which colon
each value starts. For every payload the colons are found once, with numpy over the
whole chunk buffer; a payload with the template's number of colons has its value spans
where the template says, and it is *regular* when every literal sits, byte for byte,
between them. Numbers are then parsed by Arrow where they lie (a string array over the
chunk buffer whose elements are the literals and values, all but the numbers null →
float64 / int64: correctly rounded, as Python's ``float``), after checks that reduce
what Arrow accepts to JSON's grammar (no ``+1``, ``01``, ``.5``, ``1.``, ``1.e5``,
``inf``; ``NaN``, ``Infinity``, ``-Infinity`` as Python's ``json`` reads them; an integer
``-0`` is 0, not -0.0). A frame id with an escape, a quote or a control byte is not
regular. Whatever is not regular is left to the caller.
"""

from __future__ import annotations

import functools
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


_PAD = 64  # a buffer shorter than this is padded (the 16-byte windows)


class _Plan(NamedTuple):
    """What a template's scan needs as arrays: per value (byte order) its colon and gap,
    the literal lengths, the 16-byte windows that cover the literals (which literal,
    offset from its start, masks and expected words), where in them each value's first
    four bytes and last byte are, the rows of the numbers (sec, nsec, x … qw) and of the
    frame id, and the segments of the numbers in a message's 21 (literal, value, …,
    literal) segments."""

    after: npt.NDArray[np.int64]
    gap1: npt.NDArray[np.int64]
    litlen: npt.NDArray[np.int64]
    wlit: npt.NDArray[np.int64]
    woff: npt.NDArray[np.int64]
    wmask: npt.NDArray[np.uint64]  # (windows, 2)
    want: npt.NDArray[np.uint64]
    head: npt.NDArray[np.int64]  # window whose bytes 12..15 are value j's first four
    last: npt.NDArray[np.int64]  # window, half and shift of value j's last byte
    last_half: npt.NDArray[np.int64]
    last_shift: npt.NDArray[np.uint64]
    nums: npt.NDArray[np.int64]
    frame: int
    int_segs: npt.NDArray[np.int64]  # segment of sec, nsec
    float_segs: npt.NDArray[np.int64]  # segment of x y z qx qy qz qw
    int_valid: Mask  # (21,) which segments the int cast reads
    float_valid: Mask


@functools.lru_cache(maxsize=64)
def _plan(tpl: Template) -> _Plan:
    """Literal j is read with the byte before it (value j - 1's last) and the four after
    it (value j's first): 16-byte windows from that range's start, the last one ending
    at its end. Every window of a candidate whose values have widths >= 0 lies inside
    the buffer (the first literal is at least 13 bytes: ``{"frame_id":"``)."""
    wlit: list[int] = []
    woff: list[int] = []
    masks: list[bytes] = []
    wants: list[bytes] = []
    head: list[int] = []
    last: list[tuple[int, int]] = []
    nv = len(tpl.lits) - 1
    for j, lit in enumerate(tpl.lits):
        n = len(lit)
        lo, hi = (-1 if j else 0), (n + 4 if j < nv else n)
        offs = [*range(lo, hi - 16, 16), hi - 16]
        for o in offs:
            rel = range(o, o + 16)
            masks.append(bytes(255 if 0 <= r < n else 0 for r in rel))
            wants.append(bytes(lit[r] if 0 <= r < n else 0 for r in rel))
            wlit.append(j)
            woff.append(o)
        if j:
            last.append((len(wlit) - len(offs), -1 - offs[0]))
        if j < nv:
            head.append(len(wlit) - 1)

    def words(rows: list[bytes]) -> npt.NDArray[np.uint64]:
        return np.frombuffer(b"".join(rows), dtype="<u8").reshape(-1, 2).astype(np.uint64)

    slot = {leaf: j for j, leaf in enumerate(tpl.leaf)}
    int_segs = np.asarray([2 * slot[i] + 1 for i in _INTS], dtype=np.int64)
    float_segs = np.asarray([2 * slot[i] + 1 for i in _FLOATS], dtype=np.int64)
    int_valid = np.zeros(2 * nv + 1, dtype=bool)
    int_valid[int_segs] = True
    float_valid = np.zeros(2 * nv + 1, dtype=bool)
    float_valid[float_segs] = True
    return _Plan(
        np.asarray(tpl.after_colon, dtype=np.int64),
        np.asarray(tpl.gap, dtype=np.int64) + 1,
        np.asarray([len(x) for x in tpl.lits], dtype=np.int64),
        np.asarray(wlit, dtype=np.int64),
        np.asarray(woff, dtype=np.int64),
        words(masks),
        words(wants),
        np.asarray(head, dtype=np.int64),
        np.asarray([w for w, _ in last], dtype=np.int64),
        np.asarray([q // 8 for _, q in last], dtype=np.int64),
        np.asarray([8 * (q % 8) for _, q in last], dtype=np.uint64),
        np.asarray([slot[i] for i in (*_INTS, *_FLOATS)], dtype=np.int64),
        slot[_FRAME],
        int_segs,
        float_segs,
        int_valid,
        float_valid,
    )


def _cast(arr: pa.Array, kind: pa.DataType, ok: Mask) -> np.ndarray:
    """``arr`` cast to ``kind``; elements Arrow rejects are found by halving, marked
    False in ``ok`` and given 0."""
    dtype = np.int64 if pa.types.is_integer(kind) else np.float64
    try:
        got = pc.cast(arr, kind)
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError):
        pass
    else:  # no nulls: the values buffer as it is (to_numpy would import pandas)
        return np.frombuffer(got.buffers()[1], dtype=dtype, count=len(got), offset=got.offset * 8)
    n = len(arr)
    if n == 1:
        ok[0] = False
        return np.zeros(1, dtype=dtype)
    h = n // 2
    return np.concatenate([_cast(arr.slice(0, h), kind, ok[:h]), _cast(arr.slice(h), kind, ok[h:])])


def _special(buf: U8, starts: I64, widths: I64) -> Mask:
    """Spans that are exactly ``NaN``, ``Infinity`` or ``-Infinity`` (few: per span)."""
    out = np.zeros(starts.size, dtype=bool)
    for k, (s, w) in enumerate(zip(starts.tolist(), widths.tolist(), strict=True)):
        out[k] = buf[s : s + w].tobytes() in (b"NaN", b"Infinity", b"-Infinity")
    return out


def _numbers_ok(
    buf: U8, starts: I64, widths: I64, head: npt.NDArray[np.uint64], last: npt.NDArray[np.uint64]
) -> Mask:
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


def _offsets(lstart: I64, vstart: I64, end: int) -> tuple[pa.DataType, pa.Buffer]:
    """The offsets of the candidates' bytes as 21 segments a message (literal 0, value 0,
    literal 1, …, value 9, literal 10 and the gap to the next message), ending at
    ``end``: a string array over the chunk buffer with them has each number as an element
    (no copy of the bytes). Boundaries must not decrease (the caller makes sure)."""
    k = lstart.shape[1]
    off = np.empty(21 * k + 1, dtype=np.int64 if end >= 2**31 else np.int32)
    grid = off[:-1].reshape(k, 21)
    grid[:, 0::2] = lstart.T
    grid[:, 1::2] = vstart.T
    off[-1] = end
    return pa.large_string() if end >= 2**31 else pa.string(), pa.py_buffer(off)


def _numbers(
    data: pa.Buffer,
    offsets: tuple[pa.DataType, pa.Buffer],
    valid: Mask,
    kind: pa.DataType,
    ok: Mask,
) -> np.ndarray:
    """The ``valid`` (k, 21) segments cast to ``kind`` (the others skipped as nulls);
    ``ok`` as in :func:`_cast`."""
    bits = pa.py_buffer(np.packbits(valid.ravel(), bitorder="little"))
    arr = pa.Array.from_buffers(offsets[0], valid.size, [bits, offsets[1], data])
    return _cast(arr, kind, ok.ravel()).reshape(valid.shape)


def _dot_e(buf: U8) -> I64:
    """Where ``.e`` or ``.E`` starts in the buffer (Arrow takes ``1.e5``, JSON does not):
    the dots, then the byte after each."""
    dots = np.flatnonzero(buf[:-1] == 46)
    hits: I64 = dots[(buf[dots + 1] | 32) == 101]
    return hits


def _none() -> tuple[I64, I64, pa.Array, npt.NDArray[np.float64]]:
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
    w128 = np.ndarray(shape=(buf.size - 15,), dtype="V16", buffer=buf, strides=(1,))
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
    # in buffer order, apart (the segments of the cast must not go back)
    if idx.size > 1:
        good[1:] &= s0[1:] >= np.maximum.accumulate(e0[:-1])
    if not good.all():  # the windows of the others now lie inside the buffer
        keep = np.flatnonzero(good)
        idx, s0, e0, vstart, lstart, width = (
            idx[keep],
            s0[keep],
            e0[keep],
            vstart[:, keep],
            lstart[:, keep],
            width[:, keep],
        )
    k = idx.size
    if k == 0:
        return regular, *_none()
    at = lstart[plan.wlit]
    at += plan.woff[:, None]
    np.minimum(at, w128.size - 1, out=at)  # a last value of width 0 at the buffer's end
    got = w128[at].view("<u8").reshape(-1, k, 2)
    lo_w, hi_w = got[:, :, 0], got[:, :, 1]
    good = ((lo_w & plan.wmask[:, 0, None]) == plan.want[:, 0, None]).all(axis=0)
    good &= ((hi_w & plan.wmask[:, 1, None]) == plan.want[:, 1, None]).all(axis=0)
    head = hi_w[plan.head] >> np.uint64(32)
    last = got[plan.last[:, None], np.arange(k)[None, :], plan.last_half[:, None]]
    last >>= plan.last_shift[:, None]
    last &= np.uint64(0xFF)
    # "1.e5" and "1.E5": Arrow takes them, JSON does not (a frame id with one of them
    # is left to the caller too).
    hits = _dot_e(buf)
    if hits.size:
        at1 = np.searchsorted(s0, hits, side="right") - 1
        inside = (at1 >= 0) & (hits < e0[np.maximum(at1, 0)])
        good[at1[inside]] = False
    if not good.all():
        keep = np.flatnonzero(good)
        idx, e0, vstart, lstart, width, head, last = (
            idx[keep],
            e0[keep],
            vstart[:, keep],
            lstart[:, keep],
            width[:, keep],
            head[:, keep],
            last[:, keep],
        )
    k = idx.size
    if k == 0:
        return regular, *_none()
    vs, w = vstart[plan.nums], width[plan.nums]
    good = _numbers_ok(buf, vs, w, head[plan.nums], last[plan.nums])
    # The frame ids of the good ones, one Arrow string array.
    named = np.flatnonzero(good)
    fs, fw = vstart[plan.frame, named], width[plan.frame, named]
    m = named.size
    off = np.zeros(m + 1, dtype=np.int64)
    np.cumsum(fw, out=off[1:])
    total = int(off[-1])
    if m and fw.min() == fw.max():  # one width (the usual: one frame id)
        raw = buf[(fs[:, None] + np.arange(fw[0])).ravel()]
    else:
        raw = buf[np.arange(total, dtype=np.int64) + np.repeat(fs - off[:-1], fw)]
    fine = np.ones(m, dtype=bool)
    bad_byte = (raw < 32) | (raw == 34) | (raw == 92)  # a JSON string without escapes
    if bad_byte.any():
        fine[np.searchsorted(off, np.flatnonzero(bad_byte), side="right") - 1] = False
    offsets = pa.py_buffer(off.astype(np.int32))
    frames = pa.StringArray.from_buffers(m, offsets, pa.py_buffer(raw))
    try:
        frames.validate(full=True)
    except pa.ArrowInvalid:  # invalid UTF-8: the frames Python's decoder rejects
        for r in range(m):
            try:
                raw[off[r] : off[r + 1]].tobytes().decode("utf-8")
            except UnicodeDecodeError:
                fine[r] = False
        frames = pa.StringArray.from_buffers(
            m,
            offsets,
            pa.py_buffer(raw),
            pa.py_buffer(np.packbits(fine, bitorder="little")),
            int((~fine).sum()),
        )
    good[named[~fine]] = False
    # The numbers of the good ones, cast where they lie in the chunk buffer.
    data = pa.py_buffer(buf)
    offsets = _offsets(lstart, vstart, int(e0[-1]))
    ok = np.ones((k, 21), dtype=bool)
    got_i = _numbers(data, offsets, good[:, None] & plan.int_valid, pa.int64(), ok)
    got_f = _numbers(data, offsets, good[:, None] & plan.float_valid, pa.float64(), ok)
    # An integer -0 is Python's int 0, hence +0.0; Arrow reads the text as -0.0.
    neg0 = (w[2:] == 2) & ((head[plan.nums[2:]] & 0xFFFF) == 0x302D)
    if neg0.any():
        got_f[:, plan.float_segs] = np.where(neg0.T, 0.0, got_f[:, plan.float_segs])
    if not ok.all():
        good &= ok.all(axis=1)
    sel = np.flatnonzero(good)
    ints = got_i[sel[None, :], plan.int_segs[:, None]]
    floats = got_f[sel[:, None], plan.float_segs[None, :]]
    if sel.size < m:
        frames = frames.filter(arrow(good[named]))
    regular[idx[sel]] = True
    return regular, ints[0], ints[1], frames, floats

"""JSON TCP poses in a template's byte shape, walked byte by byte by a compiled kernel.

The same acceptance as :func:`ingest.jsontemplate.scan` (a payload is *regular* when it
is, byte for byte, the template's literals with a value between each two), found in one
pass over each payload instead of numpy passes over the whole chunk: the kernel compares
each literal, then reads the value after it by JSON's grammar (a number: an optional
minus, ``0`` or a digit 1–9 and digits, an optional fraction and exponent, each with at
least one digit, and for the seven floats also ``NaN``, ``Infinity``, ``-Infinity`` as
Python's ``json`` reads them; the two integers without fraction or exponent; the frame
id: bytes up to the closing quote, no escape, no control byte), and the payload must
end where the last literal does. The kernel also gives the numbers it can make exactly:
integers of up to 18 digits, and floats of up to 19 significant digits, by Clinger's fast
path or else by the Eisel-Lemire algorithm (both the value Python's correctly rounded
``float`` gives); the others (more digits, ``NaN`` and the infinities, the rare numbers
Eisel-Lemire cannot decide) are parsed by Arrow where they lie (one string array over the
chunk buffer, 20 segments a message: each value, then the bytes up to the next;
correctly rounded too). An integer ``-0`` is 0, not -0.0. Frame ids are
checked as UTF-8. Whatever is not regular is left to the caller.

The kernel is compiled with numba (cached on disk); without numba, :func:`kernel` is
None and the caller uses the numpy scan. (Splitting a piece across two threads, the
kernel releasing the GIL, was measured slower on the shared 2-core machine: the part
that waits for a core holds up the piece.)
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import NamedTuple, cast

import numpy as np
import numpy.typing as npt
import pyarrow as pa

from . import jsontemplate as jt
from .columnar import F64, I64, U8, Mask, arrow

_INT, _FLOAT, _STR = 0, 1, 2
_NV = len(jt.LEAVES)
_SEGS = 2 * _NV  # a message's segments: value 0, bytes to value 1, …, value 9, bytes on

Kernel = Callable[..., tuple[int, bool]]

# The kernel indexes its arrays with unsigned integers (every index is >= 0): numba
# then leaves out the negative-index wraparound it adds to each signed index (a compare
# and a select an access; the kernel measured 24 % faster without them).
_U = np.uint64

# Eisel-Lemire (as in fast_float and Rust's core::num::dec2flt): the double nearest
# w * 10**q from the leading 128 bits of 5**q. The constants typed, so that the compiled
# kernel's integer arithmetic stays in uint64 (numba would take a uint64 mixed with an
# int64 to float64).
_ZERO, _ONE, _TEN = np.uint64(0), np.uint64(1), np.uint64(10)
_MAX64 = np.uint64(2**64 - 1)
_LO32 = np.uint64(2**32 - 1)
_S32 = np.uint64(32)
_THREE = np.uint64(3)
_LOW9 = np.uint64(2**9 - 1)  # the product's bits below the 55 the rounding needs
_TWO53 = np.uint64(2**53)
_HIDDEN = np.uint64(2**52)
_SIGN = np.uint64(2**63)
_INF_BITS = np.uint64(0x7FF << 52)
_Q_MIN, _Q_MAX = -342, 308  # below: 0 for every w < 2**64; above: infinity


def _pow5_table() -> npt.NDArray[np.uint64]:
    """For q in -342…308, the leading 128 bits of 5**q (truncated; for q < 0 those of
    2**b / 5**-q, the floor plus one), high word first: fast_float's table, from
    Python's exact integers."""
    words = []
    for q in range(_Q_MIN, _Q_MAX + 1):
        if q < 0:
            p = 5**-q
            z = p.bit_length()
            c = (1 << (z + 127 if q >= -27 else 2 * z + 128)) // p + 1
            c >>= max(0, c.bit_length() - 128)
        else:
            c = 5**q
            c <<= max(0, 128 - c.bit_length())
            c >>= max(0, c.bit_length() - 128)
        words += [c >> 64, c & (2**64 - 1)]
    return np.asarray(words, dtype=np.uint64)


_POW5 = _pow5_table()


def _mul128(a: np.uint64, b: np.uint64) -> tuple[np.uint64, np.uint64]:
    """The 128-bit product of two 64-bit words (high, low), from 32-bit halves (no
    partial sum overflows)."""
    a0, a1, b0, b1 = a & _LO32, a >> _S32, b & _LO32, b >> _S32
    p00, p01, p10, p11 = a0 * b0, a0 * b1, a1 * b0, a1 * b1
    mid = (p00 >> _S32) + (p01 & _LO32) + (p10 & _LO32)
    lo = ((mid & _LO32) << _S32) | (p00 & _LO32)
    hi = p11 + (p01 >> _S32) + (p10 >> _S32) + (mid >> _S32)
    return hi, lo


def _lemire(w: np.uint64, q: int, pow5: npt.NDArray[np.uint64]) -> tuple[bool, np.uint64]:
    """The bits of the double nearest ``w * 10**q`` (``w`` < 2**64, ties to even), and
    whether the algorithm could decide: when the truncated product leaves the rounding
    open (its low word all ones outside ``5**q`` exact, q in -27…55), False and the
    caller parses the text the slow way. Plain Python as well as the kernel's callee."""
    if w == _ZERO or q < _Q_MIN:
        return True, _ZERO
    if q > _Q_MAX:
        return True, _INF_BITS
    lz = 0  # normalise: the top bit set
    for k in (32, 16, 8, 4, 2, 1):
        if (w >> np.uint64(64 - k)) == _ZERO:
            w = w << np.uint64(k)
            lz += k
    at = 2 * (q - _Q_MIN)
    hi, lo = _mul128(w, pow5[_U(at)])
    if (hi & _LOW9) == _LOW9:  # the bits that decide may carry in from the low word
        hi2, _ = _mul128(w, pow5[_U(at + 1)])
        if hi2 > _MAX64 - lo:
            lo = hi2 - (_MAX64 - lo) - _ONE
            hi = hi + _ONE
        else:
            lo = lo + hi2
    if lo == _MAX64 and not -27 <= q <= 55:
        return False, _ZERO
    upper = np.int64(hi >> np.uint64(63))
    shift = np.uint64(9 + upper)
    mant = hi >> shift
    power2 = ((217706 * q) >> 16) + 63 + upper - lz + 1023
    if power2 <= 0:  # subnormal (or 0)
        if 1 - power2 >= 64:
            return True, _ZERO
        mant = mant >> np.uint64(1 - power2)
        mant = (mant + (mant & _ONE)) >> _ONE
        return True, mant  # 2**52 after rounding up: the smallest normal's bits
    if lo <= _ONE and -4 <= q <= 23 and (mant & _THREE) == _ONE and (mant << shift) == hi:
        mant = mant ^ _ONE  # exactly halfway, the lower neighbour even: round down
    mant = (mant + (mant & _ONE)) >> _ONE
    if mant >= _TWO53:
        mant = _HIDDEN
        power2 += 1
    if power2 >= 0x7FF:
        return True, _INF_BITS
    return True, (np.uint64(power2) << np.uint64(52)) | (mant ^ _HIDDEN)


# Digits 8 at a time in a word (SWAR): each byte's '0', 0x7F and 0x76 (whose sum with a
# byte's low 7 bits sets its top bit past '9'), the top bits; pairs' and quads' lanes.
_H30 = np.uint64(0x3030303030303030)
_H7F = np.uint64(0x7F7F7F7F7F7F7F7F)
_H76 = np.uint64(0x7676767676767676)
_H80 = np.uint64(0x8080808080808080)
_L8 = np.uint64(0x00FF00FF00FF00FF)
_L16 = np.uint64(0x0000FFFF0000FFFF)
_TAIL = np.asarray([(1 << (8 * r)) - 1 for r in range(8)], dtype=np.uint64)  # r low bytes
_P10U = np.asarray([10**k for k in range(9)], dtype=np.uint64)


def _lead_digits(word: np.uint64) -> int:
    """How many of the 8 bytes of ``word`` (little-endian: first byte lowest) are ASCII
    digits before the first that is not (8: all)."""
    t = word ^ _H30  # a digit: 0-9 in its byte
    other = (((t & _H7F) + _H76) | t) & _H80  # the top bit of each byte that is no digit
    if other == _ZERO:
        return 8
    k = 0  # the lowest set bit's byte (no byte carries into the next: no overflow)
    if (other & _LO32) == _ZERO:
        k = 4
        other = other >> _S32
    if (other & np.uint64(0xFFFF)) == _ZERO:
        k += 2
        other = other >> np.uint64(16)
    if (other & np.uint64(0xFF)) == _ZERO:
        k += 1
    return k


def _digits_value(word: np.uint64, k: int) -> np.uint64:
    """The integer the first ``k`` (1-8) bytes of ``word`` write, all digits: shifted to
    the top (the bytes after them out, zero digits in), then pairs, quads, the eight
    combined (SWAR; no product leaves 64 bits)."""
    s = np.uint64(64 - 8 * k)
    v = (word << s) - (_H30 << s)
    v = (v * _TEN + (v >> np.uint64(8))) & _L8
    v = (v * np.uint64(100) + (v >> np.uint64(16))) & _L16
    return (v * np.uint64(10000) + (v >> _S32)) & _LO32


def _spans(
    buf: U8,
    buf64: npt.NDArray[np.uint64],
    starts: I64,
    lengths: I64,
    first: int,
    stop: int,
    lits: U8,
    lits64: npt.NDArray[np.uint64],
    lit_off: I64,
    kinds: I64,
    column: I64,
    pow10: F64,
    pow5: npt.NDArray[np.uint64],
    vstart: I64,
    width: I64,
    ok: Mask,
    slow: Mask,
    ints: I64,
    floats: F64,
    fbits: npt.NDArray[np.uint64],
) -> tuple[int, bool]:
    """For each payload ``first`` to ``stop``: whether it is regular (``ok``; also in
    buffer order and apart from the payloads before it: the string views over the buffer
    never go back), where each value starts and how wide it is (``vstart``, ``width``:
    (n, 10), byte order), and the numbers' values (``ints`` (2, n), ``floats`` (7, n);
    ``column``: each value's row there) where they are exact here; the others are marked
    in ``slow`` (n, 10), for Arrow to parse. Returns how many those are, and whether
    every frame id the kernel read has the same bytes. A float written as an integer of
    more than 308 digits is not regular: ``json`` reads it as an ``int``, which ``float``
    may refuse (OverflowError) and ``int`` may refuse to read
    (``sys.get_int_max_str_digits``, 640 at least), where Arrow would give inf.

    Exact here: an integer of up to 18 digits; a float whose digits (leading zeros
    dropped) are at most 19, an integer M < 10**19 with a power of ten E: when M <= 2**53
    and ``|E| <= 22``, M and 10**|E| are exact doubles and one multiplication or
    division rounds once (Clinger's fast path), else :func:`_lemire` (``pow5``); both
    give Python's correctly rounded ``float``. ``fbits`` is ``floats`` as uint64 words
    (Eisel-Lemire's results are bits). An integer ``-0`` is 0 and +0.0, as ``json``
    reads it.

    ``buf64`` and ``lits64`` are the 8-byte words at every byte offset of ``buf`` and
    of ``lits`` padded with 8 zero bytes (:func:`_words`): literals are compared a word
    at a time (a literal shorter than 8 bytes as the first bytes of one), a fraction's
    digits 8 at a time (:func:`_lead_digits`, :func:`_digits_value`; byte by byte in a
    payload's last 7), an integer part's (short, as a rule) byte by byte. Plain Python
    (the kernel's source, compiled by :func:`kernel`); every read is inside the payload,
    every index is cast to unsigned (``_U``)."""
    n_slow = 0
    nv = kinds.size
    ref_s = -1  # the first frame id seen: its start and width
    ref_w = -1
    same = True  # every frame id seen is the first one
    reach = 0  # the furthest any payload so far reaches
    for i in range(first, stop):
        p = starts[_U(i)]
        e = p + lengths[_U(i)]
        good = p >= reach
        reach = max(reach, e)
        j = 0
        while good:
            a = lit_off[_U(j)]
            n = lit_off[_U(j + 1)] - a
            if p + n > e:
                good = False
                break
            if n >= 8:  # words (``buf64``, ``lits64``: at every byte), the last overlapping
                t = 0
                while t + 8 < n:
                    if buf64[_U(p + t)] != lits64[_U(a + t)]:
                        good = False
                        break
                    t += 8
                if good and buf64[_U(p + n - 8)] != lits64[_U(a + n - 8)]:
                    good = False
            elif p + 8 <= e:  # one word, its first n bytes (``lits64``: padded)
                if ((buf64[_U(p)] ^ lits64[_U(a)]) & _TAIL[_U(n)]) != _ZERO:
                    good = False
            else:
                for t in range(n):
                    if buf[_U(p + t)] != lits[_U(a + t)]:
                        good = False
                        break
            if not good:
                break
            p += n
            if j == nv:
                break
            q = p
            kind = kinds[_U(j)]
            slow[_U(i), _U(j)] = False
            if kind == _STR:
                while q < e and buf[_U(q)] != 34:  # '"'
                    if buf[_U(q)] < 32 or buf[_U(q)] == 92:  # a control byte, '\\'
                        good = False
                        break
                    q += 1
                if not good:
                    break
                vstart[_U(i), _U(j)] = p
                width[_U(i), _U(j)] = q - p
                if ref_w < 0:
                    ref_s, ref_w = p, q - p
                elif same:
                    if q - p != ref_w:
                        same = False
                    else:
                        for t in range(ref_w):
                            if buf[_U(p + t)] != buf[_U(ref_s + t)]:
                                same = False
                                break
                p = q
                j += 1
                continue
            neg = q < e and buf[_U(q)] == 45  # '-'
            if neg:
                q += 1
            m = _ZERO  # the first 19 significant digits, exactly (below 10**19 < 2**64)
            nd = 0  # significant digits, all of them
            exp10 = 0  # the value is m * 10**exp10 while nd <= 19
            special = False
            if q < e and buf[_U(q)] == 48:  # '0'
                q += 1
            elif q < e and 49 <= buf[_U(q)] <= 57:
                while q < e and 48 <= buf[_U(q)] <= 57:  # (short, as a rule: byte by byte)
                    if nd < 19:
                        m = m * _TEN + np.uint64(int(buf[_U(q)]) - 48)
                    else:
                        exp10 += 1
                    nd += 1
                    q += 1
            elif (  # 'NaN' (not '-NaN'), 'Infinity', '-Infinity': floats only, by Arrow
                kind == _FLOAT
                and not neg
                and q + 3 <= e
                and buf[_U(q)] == 78
                and buf[_U(q + 1)] == 97
                and buf[_U(q + 2)] == 78
            ):
                q += 3
                special = True
            elif (
                kind == _FLOAT
                and q + 8 <= e
                and buf[_U(q)] == 73
                and buf[_U(q + 1)] == 110
                and buf[_U(q + 2)] == 102
                and buf[_U(q + 3)] == 105
                and buf[_U(q + 4)] == 110
                and buf[_U(q + 5)] == 105
                and buf[_U(q + 6)] == 116
                and buf[_U(q + 7)] == 121
            ):
                q += 8
                special = True
            else:
                good = False
                break
            integer = True
            if not special and q < e and buf[_U(q)] == 46:  # '.'
                q += 1
                if not (q < e and 48 <= buf[_U(q)] <= 57):
                    good = False
                    break
                if nd == 0:  # leading zeros: not significant
                    while q < e and buf[_U(q)] == 48:
                        exp10 -= 1
                        q += 1
                while q + 8 <= e:
                    word = buf64[_U(q)]
                    k = _lead_digits(word)
                    if k == 0:
                        break
                    keep = min(k, 19 - nd) if nd < 19 else 0
                    if keep > 0:
                        m = m * _P10U[_U(keep)] + _digits_value(word, keep)
                        exp10 -= keep
                    nd += k
                    q += k
                    if k < 8:
                        break
                while q < e and 48 <= buf[_U(q)] <= 57:
                    if nd < 19:
                        m = m * _TEN + np.uint64(int(buf[_U(q)]) - 48)
                        exp10 -= 1
                    nd += 1
                    q += 1
                integer = False
            if not special and q < e and (buf[_U(q)] == 101 or buf[_U(q)] == 69):  # 'e', 'E'
                q += 1
                eneg = q < e and buf[_U(q)] == 45
                if q < e and (buf[_U(q)] == 43 or buf[_U(q)] == 45):
                    q += 1
                if not (q < e and 48 <= buf[_U(q)] <= 57):
                    good = False
                    break
                x = 0
                while q < e and 48 <= buf[_U(q)] <= 57:
                    if x < 100000:
                        x = 10 * x + (int(buf[_U(q)]) - 48)
                    q += 1
                exp10 += -x if eneg else x
                integer = False
            if kind == _INT and not integer:
                good = False
                break
            if kind == _FLOAT and integer and nd > 308:
                good = False
                break
            c = column[_U(j)]
            if kind == _INT:
                if nd <= 18:
                    ints[_U(c), _U(i)] = -np.int64(m) if neg else np.int64(m)
                else:
                    slow[_U(i), _U(j)] = True
                    n_slow += 1
            elif special or nd > 19:
                slow[_U(i), _U(j)] = True
                n_slow += 1
            elif m <= _TWO53 and -22 <= exp10 <= 22:  # Clinger's fast path
                v = float(m)
                v = v * pow10[_U(exp10)] if exp10 >= 0 else v / pow10[_U(-exp10)]
                floats[_U(c), _U(i)] = -v if neg and not (integer and m == _ZERO) else v
            else:
                exact, bits = _lemire(m, exp10, pow5)
                if exact:
                    fbits[_U(c), _U(i)] = bits | _SIGN if neg else bits
                else:
                    slow[_U(i), _U(j)] = True
                    n_slow += 1
            vstart[_U(i), _U(j)] = p
            width[_U(i), _U(j)] = q - p
            p = q
            j += 1
        ok[_U(i)] = good and p == e
    return n_slow, same and ref_w >= 0


@functools.cache
def kernel() -> Kernel | None:
    """:func:`_spans` compiled (cached on disk next to this module), or None without
    numba."""
    try:
        import numba
    except ImportError:  # pragma: no cover - numba is a dependency; a platform without it
        return None
    from numba.extending import register_jitable

    for callee in (_mul128, _lemire, _lead_digits, _digits_value):  # the kernel's callees
        register_jitable(callee)
    return cast(Kernel, numba.njit(nogil=True, cache=True, boundscheck=False)(_spans))


def _words(buf: U8) -> npt.NDArray[np.uint64]:
    """The 8-byte little-endian word at every byte offset (an unaligned view; empty for
    fewer than 8 bytes)."""
    return np.ndarray(shape=(max(buf.size - 7, 0),), dtype="<u8", buffer=buf, strides=(1,))


_POW10 = np.asarray([10.0**k for k in range(23)], dtype=np.float64)  # exact doubles


class _Spans(NamedTuple):
    """The kernel's outputs (see :func:`_spans`)."""

    vstart: I64
    width: I64
    ok: Mask
    slow: Mask
    ints: I64  # (2, n)
    floats: F64  # (7, n)
    n_slow: int
    same: bool


class _Shape:
    """A template as the kernel's arrays (kept per template)."""

    def __init__(self, tpl: jt.Template) -> None:
        joined = b"".join(tpl.lits)
        self.lits = np.frombuffer(joined, dtype=np.uint8)
        # a word at every byte of the literals (the last ones padded: masked compares)
        self.lits64 = _words(np.frombuffer(joined + bytes(8), dtype=np.uint8))
        self.lit_off = np.zeros(len(tpl.lits) + 1, dtype=np.int64)
        np.cumsum([len(x) for x in tpl.lits], out=self.lit_off[1:])
        kind = dict.fromkeys(jt.INTS, _INT) | dict.fromkeys(jt.FLOATS, _FLOAT) | {jt.FRAME: _STR}
        self.kinds = np.asarray([kind[leaf] for leaf in tpl.leaf], dtype=np.int64)
        col = {i: c for c, i in enumerate(jt.INTS)} | {i: c for c, i in enumerate(jt.FLOATS)}
        self.column = np.asarray([col.get(leaf, 0) for leaf in tpl.leaf], dtype=np.int64)
        slot = {leaf: j for j, leaf in enumerate(tpl.leaf)}
        self.int_slots = np.asarray([slot[i] for i in jt.INTS], dtype=np.int64)
        self.float_slots = np.asarray([slot[i] for i in jt.FLOATS], dtype=np.int64)
        self.frame_slot = slot[jt.FRAME]


@functools.lru_cache(maxsize=64)
def _shape(tpl: jt.Template) -> _Shape:
    return _Shape(tpl)


def _run(run: Kernel, buf: U8, starts: I64, lengths: I64, shape: _Shape) -> _Spans:
    """The kernel over the piece. Every array it gets has one layout, whatever the
    caller's (one compiled specialisation)."""
    n = starts.size
    out = _Spans(
        np.empty((n, _NV), dtype=np.int64),
        np.empty((n, _NV), dtype=np.int64),
        np.empty(n, dtype=bool),
        np.empty((n, _NV), dtype=bool),
        np.empty((len(jt.INTS), n), dtype=np.int64),
        np.empty((len(jt.FLOATS), n), dtype=np.float64),
        0,
        False,
    )
    view = buf.view()
    view.flags.writeable = False
    n_slow, same = run(
        view,
        _words(view),
        np.ascontiguousarray(starts, dtype=np.int64),
        np.ascontiguousarray(lengths, dtype=np.int64),
        0,
        n,
        shape.lits,
        shape.lits64,
        shape.lit_off,
        shape.kinds,
        shape.column,
        _POW10,
        _POW5,
        *out[:6],
        out.floats.view(np.uint64),
    )
    return out._replace(n_slow=int(n_slow), same=bool(same))


def fits(buf: U8, start: int, length: int, tpl: jt.Template) -> bool:
    """Whether the payload ``buf[start : start + length]`` is regular by the template (its
    layout: the numbers are not parsed further)."""
    run = kernel()
    if run is None or start < 0 or length < 0 or start + length > buf.size:
        return False
    got = _run(run, buf, np.array([start]), np.array([length]), _shape(tpl))
    return bool(got.ok[0])


def _repeated(buf: U8, start: int, width: int, k: int) -> pa.Array | None:
    """The frame id ``buf[start : start + width]`` ``k`` times (the usual: one writer,
    one frame), or None beyond int32 offsets. Its UTF-8 not checked here."""
    if width * k >= 2**31:
        return None
    return pa.StringArray.from_buffers(
        k,
        pa.py_buffer(np.arange(k + 1, dtype=np.int32) * np.int32(width)),
        pa.py_buffer(buf[start : start + width].tobytes() * k),
    )


def scan(
    buf: U8, starts: I64, lengths: I64, tpl: jt.Template, run: Kernel | None = None
) -> tuple[Mask, I64, I64, pa.Array, npt.NDArray[np.float64]]:
    """:func:`ingest.jsontemplate.scan`'s result, by the kernel (``run``: another
    implementation of :func:`_spans`, e.g. itself uncompiled; default: :func:`kernel`)."""
    run = run or kernel()
    if run is None:
        raise RuntimeError("no compiled JSON span kernel (numba missing)")
    n = starts.size
    regular = np.zeros(n, dtype=bool)
    if n == 0:
        return regular, *jt.empty_result()
    ends = starts + lengths
    if starts.min() < 0 or lengths.min() < 0 or ends.max() > buf.size:
        raise ValueError("payload spans outside the buffer")
    shape = _shape(tpl)
    got = _run(run, buf, starts, lengths, shape)
    idx = np.flatnonzero(got.ok)  # regular, and in buffer order, apart (the kernel's)
    k = idx.size
    if k == 0:
        return regular, *jt.empty_result()
    every = k == n
    vs, w = (got.vstart, got.width) if every else (got.vstart[idx], got.width[idx])
    f = shape.frame_slot
    frames = _repeated(buf, int(vs[0, f]), int(w[0, f]), k) if got.same else None
    if frames is None or got.n_slow:  # one string array over the values where they lie
        end = int(vs[-1, -1] + w[-1, -1])
        off = np.empty(_SEGS * k + 1, dtype=np.int64 if end >= 2**31 else np.int32)
        grid = off[:-1].reshape(k, _NV, 2)
        grid[:, :, 0] = vs
        grid[:, :, 1] = vs + w
        off[-1] = end
        segs = (pa.large_string() if end >= 2**31 else pa.string(), pa.py_buffer(off))
        data = pa.py_buffer(buf)

    def view(valid: Mask | None) -> pa.Array:
        bits = None if valid is None else pa.py_buffer(np.packbits(valid, bitorder="little"))
        return pa.Array.from_buffers(segs[0], _SEGS * k, [bits, segs[1], data])

    good = np.ones(k, dtype=bool)
    if frames is None:
        frames = view(None).take(arrow(np.arange(k) * _SEGS + 2 * f))
    try:
        (frames.slice(0, 1) if got.same else frames).validate(full=True)
    except pa.ArrowInvalid:  # invalid UTF-8: the frames Python's decoder rejects
        for r, name in enumerate(frames.cast(pa.binary()).to_pylist()):
            try:
                name.decode("utf-8")
            except UnicodeDecodeError:
                good[r] = False
        frames = frames.cast(pa.binary()).filter(arrow(good)).cast(pa.string())
        named = np.flatnonzero(good)
    else:
        named = np.arange(k)
    ints, floats = (got.ints, got.floats) if every else (got.ints[:, idx], got.floats[:, idx])
    if got.n_slow:  # the numbers the kernel left, parsed by Arrow where they lie
        slow = (got.slow if every else got.slow[idx]) & good[:, None]
        cast_ok = np.ones(_SEGS * k, dtype=bool)
        for kind, cols, into in (
            (pa.int64(), shape.int_slots, ints.T),
            (pa.float64(), shape.float_slots, floats.T),
        ):
            valid = np.zeros((k, _NV, 2), dtype=bool)
            valid[:, cols, 0] = slow[:, cols]
            if not valid.any():
                continue
            got_k = jt.cast_numbers(view(valid.ravel()), kind, cast_ok).reshape(k, _NV, 2)
            rows, at = np.nonzero(slow[:, cols])
            into[rows, shape.column[cols][at]] = got_k[rows, cols[at], 0]
        if not cast_ok.all():
            good &= cast_ok.reshape(k, _SEGS).all(axis=1)
    sel = np.flatnonzero(good)
    if sel.size < k:
        ints, floats = ints[:, sel], floats[:, sel]
    if sel.size < named.size:
        frames = frames.filter(arrow(good[named]))
    regular[idx[sel]] = True
    # the floats (m, 7) in Fortran order (the kernel's rows): tcp_rows reads them by column
    return regular, ints[0], ints[1], frames, floats.T

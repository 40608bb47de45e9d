"""The JSON kernel's float parsing (Eisel-Lemire in ingest.jsonspans) against ``float``.

Every number the kernel makes must be Python's correctly rounded ``float(text)`` bit for
bit; the ones it cannot decide go to Arrow's cast, which must agree too. The decimal
strings come in every shape a writer (or a fuzzer) gives: 1-19 significant digits and
more, exponents across the whole range (zero and infinity past it), exact halfway cases
between two doubles and their neighbours (ties to even), subnormals, values near powers
of two and near the largest double, and the 17-digit ``repr`` of random doubles.
"""

from __future__ import annotations

import json
import random
import struct
from decimal import Decimal
from fractions import Fraction

import numpy as np
import pytest

from ingest import jsonspans
from ingest import jsontemplate as jt

_PAYLOAD = (
    '{{"timestamp":{{"sec":1765000000,"nsec":5}},"frame_id":"base",'
    '"pose":{{"position":{{"x":{},"y":{},"z":{}}},'
    '"orientation":{{"x":{},"y":{},"z":{},"w":{}}}}}}}'
)
TPL = jt.template(_PAYLOAD.format(*["1.5"] * 7).encode())


def _bits(x: float) -> int:
    return int(struct.unpack("<Q", struct.pack("<d", x))[0])


def _double(bits: int) -> float:
    return float(struct.unpack("<d", struct.pack("<Q", bits))[0])


def _render(rng: random.Random, digits: str, q: int) -> str:
    """The number ``digits * 10**q`` (digits without leading zeros) in one of JSON's
    forms: an integer, a point inside, leading zeros, trailing zeros, an exponent
    written ``e``, ``E``, ``e+`` …"""
    nd = len(digits)
    form = rng.randrange(6)
    if form == 0 and 0 <= q <= 30:  # an integer, maybe with a zero fraction
        return digits + "0" * q + rng.choice(["", ".0", ".000"])
    if form == 1 and -nd - 30 <= q < 0:  # a fraction, no exponent
        if -q < nd:
            return digits[: nd + q] + "." + digits[nd + q :]
        return "0." + "0" * (-q - nd) + digits
    if form == 2:  # leading zeros after the point, then an exponent
        z = rng.randrange(4)
        e = q + nd + z
        return "0." + "0" * z + digits + _exp(rng, e)
    if form == 3:  # trailing zeros (more digits than significant)
        k = rng.randint(1, nd)
        tail = "0" * rng.randrange(1, 4)
        return digits[:k] + "." + digits[k:] + tail + _exp(rng, q + nd - k)
    k = rng.randint(1, nd)  # a point after k digits (none after all of them)
    body = digits[:k] + ("." + digits[k:] if k < nd else "")
    return body + _exp(rng, q + nd - k, always=k == nd)


def _exp(rng: random.Random, e: int, always: bool = True) -> str:
    if e == 0 and not always and rng.random() < 0.5:
        return ""
    mark = rng.choice(["e", "E"])
    sign = "-" if e < 0 else rng.choice(["", "+"])
    return f"{mark}{sign}{'0' * rng.randrange(2)}{abs(e)}"


def _decimal(v: Fraction, rng: random.Random) -> str:
    """An exact decimal of a dyadic rational ``v`` > 0 (all its digits)."""
    num, den = v.numerator, v.denominator  # den a power of two: v = num * 5**t / 10**t
    t = den.bit_length() - 1
    digits = str(num * 5**t)
    q = -t
    stripped = digits.rstrip("0")
    return _render(rng, stripped, q + len(digits) - len(stripped))


def _numbers(rng: random.Random, n: int) -> list[str]:
    """``n`` decimal strings of the shapes above, mixed, with random signs."""
    out: list[str] = []
    while len(out) < n:
        kind = rng.randrange(10)
        if kind <= 2:  # random significant digits, 1-19 (some more), any exponent
            nd = rng.randint(1, 19) if rng.random() < 0.95 else rng.randint(20, 26)
            digits = str(rng.randrange(10 ** (nd - 1), 10**nd)).rstrip("0") or "1"
            q = rng.randint(-345, 310) if rng.random() < 0.6 else rng.randint(-30, 30)
            out.append(_render(rng, digits, q - len(digits)))
        elif kind == 3:  # the repr of a random double (uniform bits), finite
            b = rng.getrandbits(63)
            if b >> 52 != 0x7FF:
                out.append(repr(_double(b)))
        elif kind == 4:  # the writer's values: repr of a gaussian at some scale
            out.append(repr(rng.gauss(0, 1) * 10 ** rng.randint(-10, 10)))
        elif kind == 5:  # exact halfway: an odd 54-bit k * 2**t, and its neighbours
            k = rng.randrange(2**53, 2**54) | 1
            t = rng.randint(-4, 70) if rng.random() < 0.8 else rng.randint(-1100, 960)
            mid = Fraction(k) * Fraction(2) ** t
            text = _decimal(mid, rng)
            out.append(text)
            d = Decimal(text)
            for nd in (17, 18, 19):  # near it: rounded to nd digits, and one unit off
                near = f"{d:.{nd - 1}e}"
                e = near.partition("e")[2]
                unit = Decimal(1).scaleb(int(e) - nd + 1)
                for y in (Decimal(near), Decimal(near) + unit, Decimal(near) - unit):
                    if y > 0:
                        out.append(f"{y:.{nd - 1}e}")
        elif kind == 6:  # subnormals and the smallest normals
            b = rng.randrange(1, 2**52) if rng.random() < 0.7 else rng.randrange(2**52, 2**54)
            out.append(repr(_double(b)))
            nd = rng.randint(1, 19)
            digits = str(rng.randrange(10 ** (nd - 1), 10**nd))
            out.append(f"{digits}e{rng.randint(-345, -300) - nd}")
        elif kind == 7:  # near a power of two (the spacing halves below it)
            p = rng.randint(-1074, 1023)
            two = Fraction(2) ** p
            below = Fraction(_double(_bits(float(two)) - 1)) if p > -1074 else Fraction(0)
            for v in (two, (two + below) / 2):
                d = Decimal(v.numerator) / Decimal(v.denominator) if v else Decimal(0)
                for nd in (15, 17, 19):
                    if d:
                        out.append(f"{d:.{nd - 1}e}")
            out.append(repr(float(two)))
            if below:
                out.append(repr(float(below)))
        elif kind == 8:  # round-to-even ties of integers past 2**53
            s = rng.randint(53, 63)  # halfway in [2**s, 2**(s + 1)): an odd multiple of 2**(s - 53)
            v = (rng.randrange(2**52, 2**53) << (s - 52)) | (1 << (s - 53))
            for w in (v, v - 1, v + 1):
                if w < 10**19:
                    digits = str(w).rstrip("0")
                    out.append(_render(rng, digits, len(str(w)) - len(digits)))
        else:  # near the largest double and past it; the smallest and past it
            out.append(
                rng.choice(
                    [
                        "1.7976931348623157e308", "1.7976931348623158e308",
                        "1.7976931348623159e308", "1.797693134862315807e308",
                        "1.797693134862315708e308", "1.797693134862315808e308",
                        "179769313486231570000e288", "1e309", "9999999999999999999e290",
                        "4.9406564584124654e-324", "2.4703282292062327e-324",
                        "2.4703282292062328e-324", "2.4703282292062328e-324", "1e-325",
                        "2.2250738585072011e-308", "2.2250738585072012e-308",
                        "2.2250738585072014e-308", "9007199254740993", "9007199254740995",
                        "18014398509481987", "0.1", "0.3", "1e23", "8.98846567431158e307",
                    ]
                )
            )  # fmt: skip
    out = out[:n]
    return [s if s[0] == "-" or rng.random() < 0.6 else "-" + s for s in out]


def _significant(text: str) -> int:
    """Digits from the first non-zero one on, trailing zeros included."""
    mant = text.lstrip("-").replace("E", "e").partition("e")[0]
    return len(mant.replace(".", "").lstrip("0"))


def check(texts: list[str], run: object = None) -> tuple[int, int]:
    """The strings through the kernel (seven a payload), each value what ``json`` reads,
    bit for bit (``float(text)``; an integer ``-0`` is 0); returns (values, those left
    to Arrow's cast)."""
    assert TPL is not None
    texts = texts + ["0"] * (-len(texts) % 7)
    payloads = [_PAYLOAD.format(*texts[i : i + 7]).encode() for i in range(0, len(texts), 7)]
    lengths = np.asarray([len(p) for p in payloads], dtype=np.int64)
    starts = np.zeros(lengths.size, dtype=np.int64)
    np.cumsum(lengths[:-1], out=starts[1:])
    buf = np.frombuffer(b"".join(payloads), dtype=np.uint8)
    regular, _, _, _, v = jsonspans.scan(buf, starts, lengths, TPL, run=run)  # type: ignore[arg-type]
    assert regular.all(), [payloads[i] for i in np.flatnonzero(~regular)[:3]]
    want = np.asarray([_bits(float(json.loads(t))) for t in texts], dtype=np.uint64)
    got = np.ascontiguousarray(v).reshape(-1).view(np.uint64)
    bad = np.flatnonzero(got != want)
    assert bad.size == 0, [(texts[i], hex(int(got[i])), hex(int(want[i]))) for i in bad[:5]]
    kernel = run or jsonspans.kernel()
    assert kernel is not None
    got_spans = jsonspans._run(kernel, buf, starts, lengths, jsonspans._shape(TPL))  # type: ignore[arg-type]
    return len(texts), got_spans.n_slow


def test_pow5_table() -> None:
    """The table's 128-bit words: 5**q's leading bits, truncated (q >= 0), or those of
    the reciprocal, the floor plus one (q < 0); fast_float's first and last entries."""
    t = jsonspans._POW5.reshape(-1, 2)
    assert t.shape == (651, 2)
    assert [int(x) for x in t[0]] == [0xEEF453D6923BD65A, 0x113FAA2906A13B3F]
    assert [int(x) for x in t[-1]] == [0x8E679C2F5E44FF8F, 0x570F09EAA7EA7648]
    for q in range(-342, 309):
        c = (int(t[q + 342, 0]) << 64) | int(t[q + 342, 1])
        assert c >> 127 == 1
        s = c.bit_length()
        if q >= 0:  # c = floor(5**q * 2**(128 - bits(5**q)))
            exact = Fraction(5**q) * Fraction(2) ** (s - (5**q).bit_length())
            assert c <= exact < c + 1
        else:  # c = floor(2**b / 5**-q) + 1 (past q = -27 taken to 128 bits after the +1)
            b = 127 + (5**-q).bit_length()
            r = Fraction(2**b, 5**-q)
            assert c - 1 <= r < (c if q >= -27 else c + 1)


@pytest.mark.parametrize("seed", range(3))
def test_lemire_against_float(seed: int) -> None:
    """The compiled algorithm alone on 100,000 (w, q): every 1-19 digit w, exponents past
    both ends; decided exactly as ``float(f"{w}e{q}")`` rounds."""
    import numba

    assert jsonspans.kernel() is not None  # registers _lemire for compiled callers

    @numba.njit
    def many(w, q, pow5, bits, ok):  # type: ignore[no-untyped-def]
        for i in range(w.size):
            ok[i], bits[i] = jsonspans._lemire(w[i], q[i], pow5)

    rng = random.Random(seed)
    ws, qs = [], []
    for _ in range(100_000):
        nd = rng.randint(1, 19)
        ws.append(rng.randrange(10 ** (nd - 1), 10**nd))
        qs.append(rng.randint(-350, 320))
    w, q = np.asarray(ws, dtype=np.uint64), np.asarray(qs, dtype=np.int64)
    bits, ok = np.zeros(w.size, dtype=np.uint64), np.zeros(w.size, dtype=bool)
    many(w, q, jsonspans._POW5, bits, ok)
    want = np.asarray([_bits(float(f"{a}e{b}")) for a, b in zip(ws, qs, strict=True)])
    assert ok.mean() > 0.999
    assert np.array_equal(bits[ok], want[ok].astype(np.uint64))
    # and the plain-Python source on a sample of them
    for i in range(0, w.size, 200):
        assert jsonspans._lemire(w[i], int(q[i]), jsonspans._POW5) == (
            bool(ok[i]),
            bits[i],
        )


@pytest.mark.parametrize("seed", range(3))
def test_kernel_floats_against_float(seed: int) -> None:
    """120,000 decimal strings a seed (of every shape above) through the compiled kernel."""
    texts = _numbers(random.Random(seed), 120_000)
    n, slow = check(texts)
    # decided in the kernel unless more than 19 significant digits (those: Arrow's)
    long = sum(_significant(t) > 19 for t in texts)
    assert long < 0.1 * n
    assert long <= slow <= long + n // 10_000


def test_python_source_floats_against_float() -> None:
    """The kernel's plain-Python source on the same shapes."""
    check(_numbers(random.Random(99), 2_100), run=jsonspans._spans)


def test_hand_picked_floats() -> None:
    cases = [
        "9007199254740993", "9007199254740995", "9007199254740993.0", "9.007199254740993e15",
        "4503599627370496.5", "4503599627370497.5", "2251799813685248.25",
        "1.7976931348623157e308", "1.7976931348623158e308", "1.7976931348623159e308",
        "2.2250738585072014e-308", "2.2250738585072011e-308", "4.9406564584124654e-324",
        "2.4703282292062327e-324", "2.4703282292062328e-324", "1e-324", "1e-400", "1e400",
        "0.1", "0.2", "0.3", "1e23", "8.98846567431158e307", "5e-324", "1.5e-323",
        "0.30000000000000004", "123456789012345678e-20", "1234567890123456789e-300",
        "-0.0", "-0", "0e-999", "0.000000000000000000000000000000001",
        "7.2057594037927933e16", "1e22", "1e-22", "4.35e-22", "1e-23", "3.0517578125e-05",
    ]  # fmt: skip
    assert check(cases)[1] == 0  # none left to Arrow


def test_digit_words() -> None:
    """The kernel's 8-digits-a-word helpers (compiled and plain Python) against counting
    and ``int``: words of k digits then any bytes, the neighbours of '0' and '9' and the
    digits with the top bit set among them."""
    import numba

    assert jsonspans.kernel() is not None  # registers the helpers for compiled callers

    @numba.njit
    def many(words, lead, value):  # type: ignore[no-untyped-def]
        for i in range(words.size):
            lead[i] = jsonspans._lead_digits(words[i])
            if lead[i]:
                value[i] = jsonspans._digits_value(words[i], lead[i])

    rng = random.Random(5)
    near = b"/:\x00\xff\xb0\xb9\xba\xaf" + bytes(range(0x30, 0x3A))
    texts = []
    for _ in range(20_000):
        k = rng.randint(0, 8)
        head = bytes(rng.choice(b"0123456789") for _ in range(k))
        tail = bytes(
            rng.choice(near) if rng.random() < 0.5 else rng.randrange(256) for _ in range(8 - k)
        )
        texts.append(head + tail)
    words = np.asarray([int.from_bytes(t, "little") for t in texts], dtype=np.uint64)
    lead = np.zeros(words.size, dtype=np.int64)
    value = np.zeros(words.size, dtype=np.uint64)
    many(words, lead, value)
    want = [len(t) - len(t.lstrip(b"0123456789")) for t in texts]
    assert lead.tolist() == want
    for i, t in enumerate(texts):
        if want[i]:
            assert int(value[i]) == int(t[: want[i]])
        if i % 20 == 0:  # the plain-Python source
            assert jsonspans._lead_digits(words[i]) == want[i]
            if want[i]:
                assert jsonspans._digits_value(words[i], want[i]) == value[i]

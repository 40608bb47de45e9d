"""The compiled JSON span kernel (ingest.jsonspans) against Python's ``json``.

A payload the kernel calls regular must be one ``json.loads`` reads, with the very same
values (bits of -0.0 and NaN included); a payload in the writer's shape must be regular
(else the fast path would be off without anyone noticing). Both the compiled kernel and
its plain-Python source are checked, on hand-made odd inputs and on seeded fuzz.
"""

from __future__ import annotations

import json
import math
import random
import sys
from pathlib import Path

import numpy as np
import pytest

from ingest import jsonscan, jsonspans
from ingest import jsontemplate as jt

RUNS = {"compiled": None, "python": jsonspans._spans}


def _text(
    x: str = "1.5",
    frame: str = "base",
    sec: str = "1765000000",
    nsec: str = "5",
    w: str = "1.0",
    sep: str = "",
) -> bytes:
    return (
        (
            f'{{"timestamp":{{"sec":{sec},"nsec":{nsec}}},"frame_id":"{frame}",'
            f'"pose":{{"position":{{"x":{x},"y":2.5,"z":-3}},'
            f'"orientation":{{"x":0,"y":0.0,"z":0.0,"w":{w}}}}}}}'
        )
        .replace(",", "," + sep)
        .encode()
    )


def _expect(p: bytes) -> tuple[int, int, str, list[float]] | None:
    """What ``json`` makes of a payload: sec, nsec, frame id, values; None when the
    per-message decoder would not read it as a pose (so it must not be regular)."""
    try:
        m = json.loads(p)
        ts, pose, frame = m["timestamp"], m["pose"], m["frame_id"]
        sec, nsec = ts["sec"], ts["nsec"]
        raw = [pose["position"][k] for k in "xyz"] + [pose["orientation"][k] for k in "xyzw"]
        if any(type(v) not in (int, float) for v in raw):
            return None
        values = [float(v) for v in raw]  # an int past DBL_MAX: OverflowError
    except (ValueError, KeyError, TypeError, OverflowError):
        return None
    if type(sec) is not int or type(nsec) is not int or not isinstance(frame, str):
        return None
    if any(abs(t) >= 2**63 for t in (sec, nsec)):
        return None
    return sec, nsec, frame, values


def _piece(payloads: list[bytes], rng: random.Random) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The payloads in one buffer with random bytes between (none before the first, none
    after the last: both buffer edges are exercised)."""
    blob, starts = b"", []
    for i, p in enumerate(payloads):
        if i:
            blob += bytes(rng.randrange(256) for _ in range(rng.randrange(0, 12)))
        starts.append(len(blob))
        blob += p
    return (
        np.frombuffer(blob, dtype=np.uint8),
        np.asarray(starts, dtype=np.int64),
        np.asarray([len(p) for p in payloads], dtype=np.int64),
    )


def _check(payloads: list[bytes], tpl: jt.Template, run: object, seed: int = 0) -> np.ndarray:
    """Scan the payloads; every regular one equals json's reading. Returns the mask."""
    buf, starts, lengths = _piece(payloads, random.Random(seed))
    regular, sec, nsec, frames, v = jsonspans.scan(buf, starts, lengths, tpl, run=run)
    assert v.shape == (int(regular.sum()), 7)
    names = frames.to_pylist()
    for r, i in enumerate(np.flatnonzero(regular)):
        want = _expect(payloads[i])
        assert want is not None, payloads[i]
        assert (int(sec[r]), int(nsec[r]), names[r]) == want[:3], payloads[i]
        got = np.asarray(v[r], dtype=np.float64)
        assert np.array_equal(got.view(np.uint64), np.asarray(want[3]).view(np.uint64)), (
            payloads[i],
            got,
            want[3],
        )
    return regular


NUMBERS_OK = [
    "0", "-0", "7", "-7", "1.5", "-1.5e-7", "1e5", "1E-5", "1.5e+3", "-0.0", "-0e0", "0e0",
    "123456789012345678901234567890", "0.1", "1e400", "-1e400", "5e-324", "1e-400",
    "9007199254740993", "9007199254740992", "0.30000000000000004", "1.7976931348623157e308",
    "2.2250738585072014e-308", "123456789012345678", "1234567890123456789", "0.000001",
    "100000000000000000000000", "1e22", "1e23", "4.35e-22", "NaN", "Infinity", "-Infinity",
    "12345678901234567.0", "0.12345678901234567890123",
]  # fmt: skip
NUMBERS_BAD = [
    "+1", "01", "-01", "00", ".5", "1.", "1.e5", "1.E5", "inf", "nan", "-NaN", "0x10", "1e",
    "1e+", "--1", "null", '"1.5"', "true", "[1]", "1 ", " 1", "", "-", "1.5.3", "1e5e5",
    "Infinit", "NaNa", "1_000",
]  # fmt: skip


@pytest.mark.parametrize("which", RUNS)
def test_numbers_as_json_reads_them(which: str) -> None:
    tpl = jt.template(_text())
    assert tpl is not None
    payloads = [_text(x=x) for x in NUMBERS_OK + NUMBERS_BAD]
    payloads += [_text(w=x) for x in NUMBERS_OK + NUMBERS_BAD]  # the last value
    payloads += [_text(sec=s) for s in ("0", "-0", "1.0", "1e9", "01", "-5", "9" * 19, "NaN")]
    payloads += [_text(nsec=s) for s in ("999999999", "-0", "00", "1e3", "9223372036854775808")]
    regular = _check(payloads, tpl, RUNS[which])
    n = len(NUMBERS_OK) + len(NUMBERS_BAD)
    ok_x = regular[: len(NUMBERS_OK)]
    assert ok_x.all(), [x for x, r in zip(NUMBERS_OK, ok_x, strict=True) if not r]
    assert not regular[len(NUMBERS_OK) : n].any()
    assert regular[n : n + len(NUMBERS_OK)].all()
    assert not regular[n + len(NUMBERS_OK) : 2 * n].any()
    # sec / nsec: integers only (int64), as the per-message decoder takes them
    secs = [True, True, False, False, False, True, False, False]
    nsecs = [True, True, False, False, False]
    assert regular[2 * n :].tolist() == secs + nsecs


@pytest.mark.parametrize("which", RUNS)
def test_integer_minus_zero_is_plus_zero(which: str) -> None:
    tpl = jt.template(_text())
    assert tpl is not None
    payloads = [_text(x=x) for x in ("-0", "-0.0", "-0e0", "0", "-0E+0")]
    buf, starts, lengths = _piece(payloads, random.Random(1))
    regular, _, _, _, v = jsonspans.scan(buf, starts, lengths, tpl, run=RUNS[which])
    assert regular.all()
    assert np.signbit(v[:, 0]).tolist() == [False, True, True, False, True]


@pytest.mark.parametrize("which", RUNS)
def test_frame_ids(which: str) -> None:
    tpl = jt.template(_text())
    assert tpl is not None
    frames = ["", "a", "Werkstück", "工具", "a,b", "a}b", "ns:frame", "x.e", "a" * 70, "\x7f"]
    bad = ['a\\"b', "tab\\tx", "q\\u00e9", "raw\x01ctl", "nl\nx"]
    payloads = [_text(frame=f) for f in frames + bad]
    payloads.append(_text().replace(b'"base"', b'"ba\xffse"'))  # invalid UTF-8
    payloads.append(_text().replace(b'"base"', b'"ba\xed\xa0\x80se"'))  # a UTF-8 surrogate
    regular = _check(payloads, tpl, RUNS[which])
    assert regular.tolist() == [True] * len(frames) + [False] * (len(bad) + 2)
    # all the same frame id, of every width: the repeated-string path
    for f in ["", "b", "base_link", "a" * 16, "a" * 17, "ü" * 40]:
        assert _check([_text(frame=f)] * 5, tpl, RUNS[which]).all()


@pytest.mark.parametrize("which", RUNS)
def test_shapes_not_the_template(which: str) -> None:
    tpl = jt.template(_text())
    assert tpl is not None
    good = _text()
    payloads = [
        good,
        good + b" ",
        b" " + good,
        good[:-1],
        good + b"}",
        good.replace(b'"sec"', b'"sec","sec":1'),
        good.replace(b'"x":1.5', b'"x": 1.5'),
        good.replace(b'"frame_id"', b'"frame_ID"'),
        _text(sep=" "),
        b"",
        b"{}",
        good[:40],
    ]
    regular = _check(payloads, tpl, RUNS[which])
    assert regular.tolist() == [True] + [False] * (len(payloads) - 1)
    spaced = jt.template(_text(sep=" "))  # another writer's shape: its own template
    assert spaced is not None
    assert _check([_text(sep=" "), good], spaced, RUNS[which]).tolist() == [True, False]


def test_long_integers_left_to_json() -> None:
    """A float written as an integer is an ``int`` to ``json``: past 308 digits ``float``
    may refuse it (OverflowError) and past ``sys.get_int_max_str_digits()`` ``int`` does,
    where Arrow gives inf: not regular. With a fraction it is a float (inf), regular."""
    tpl = jt.template(_text())
    assert tpl is not None
    payloads = [_text(x="9" * 309), _text(x="9" * 5000 + ".5"), _text(x="9" * 308)]
    payloads.append(_text(x="1" * (sys.get_int_max_str_digits() + 1)))
    with pytest.raises((OverflowError, ValueError)):
        float(json.loads(payloads[0])["pose"]["position"]["x"])
    for run in RUNS.values():
        assert _check(payloads, tpl, run).tolist() == [False, True, True, False]


def _mutants(seed: int, n: int) -> list[list[bytes]]:
    rng = random.Random(seed)
    base = [
        _text(
            x=repr(rng.gauss(0, 1) * 10 ** rng.randint(-8, 8)),
            nsec=str(rng.randrange(10**9)),
            frame=rng.choice(["base", "tool0", "Werkstück"]),
            w=rng.choice(["1.0", "1", "0.9999999999999999"]),
        )
        for _ in range(50)
    ]
    alphabet = b'0123456789.eE+-:,"{} \t\n\\NaIfinty\x00\xff\xc3\xa9x\x7f'
    cases = []
    for _ in range(n):
        out = []
        for p in rng.sample(base, rng.randint(1, 20)):
            q = bytearray(p)
            for _ in range(rng.choice([0, 0, 1, 1, 2, 3])):
                op, i = rng.randrange(3), rng.randrange(len(q))
                if op == 0:
                    q[i] = rng.choice(alphabet)
                elif op == 1:
                    del q[i]
                else:
                    q.insert(i, rng.choice(alphabet))
            out.append(bytes(q))
        cases.append(out)
    return cases


@pytest.mark.parametrize("seed", range(3))
def test_fuzz_against_json(seed: int) -> None:
    """Mutated payloads (digits, signs, dots, exponents, quotes, escapes, invalid UTF-8
    dropped in, bytes deleted or inserted): compiled and pure-Python kernels agree with
    each other and every regular payload is json's reading."""
    tpl = jt.template(_text())
    assert tpl is not None
    regular = total = 0
    for k, payloads in enumerate(_mutants(seed, 150)):
        a = _check(payloads, tpl, None, seed=k)
        if k % 5 == 0:
            assert np.array_equal(a, _check(payloads, tpl, jsonspans._spans, seed=k))
        regular += int(a.sum())
        total += len(payloads)
    assert 0.2 * total < regular < 0.9 * total  # the fuzz reaches both sides


def test_agrees_with_numpy_scan() -> None:
    """Where the numpy template scan calls a payload regular, so does the kernel, with the
    same values (the kernel may take more: a frame id with a colon)."""
    tpl = jt.template(_text())
    assert tpl is not None
    for k, payloads in enumerate(_mutants(7, 100)):
        buf, starts, lengths = _piece(payloads, random.Random(k))
        a = jt.scan(buf, starts, lengths, tpl)
        b = jsonspans.scan(buf, starts, lengths, tpl)
        assert not (a[0] & ~b[0]).any()
        keep = a[0][b[0]]  # the kernel's regular rows the numpy scan also took
        assert np.array_equal(a[1], b[1][keep]) and np.array_equal(a[2], b[2][keep])
        assert a[3].to_pylist() == [f for f, t in zip(b[3].to_pylist(), keep, strict=True) if t]
        assert np.array_equal(
            a[4].view(np.uint64), np.ascontiguousarray(b[4][keep]).view(np.uint64)
        )


@pytest.mark.parametrize("which", RUNS)
def test_unordered_or_overlapping_spans_left_to_the_caller(which: str) -> None:
    """Payload spans out of buffer order or overlapping one before are not regular (the
    cast's segments never go back); spans outside the buffer raise (the caller falls
    back per message)."""
    tpl = jt.template(_text())
    assert tpl is not None
    a, b = _text(x="1"), _text(x="2")
    buf = np.frombuffer(a + b, dtype=np.uint8)
    starts = np.asarray([len(a), 0], dtype=np.int64)
    lengths = np.asarray([len(b), len(a)], dtype=np.int64)
    regular, *_ = jsonspans.scan(buf, starts, lengths, tpl, run=RUNS[which])
    assert regular.tolist() == [True, False]
    twice = np.asarray([0, 0, len(a)], dtype=np.int64)  # the same span twice, then b
    regular, *_ = jsonspans.scan(buf, twice, np.asarray([len(a)] * 3), tpl, run=RUNS[which])
    assert regular.tolist() == [True, False, True]
    with pytest.raises(ValueError, match="outside"):
        jsonspans.scan(buf, np.asarray([1]), np.asarray([buf.size]), tpl)


@pytest.mark.parametrize("which", RUNS)
def test_one_frame_id_in_every_payload(which: str) -> None:
    """Every payload naming the same frame (one string repeated, its UTF-8 checked once):
    with numbers left to Arrow among them; an invalid UTF-8 frame id in all of them (none
    regular); one frame id that differs late in its bytes or in its width (each one's own)."""
    tpl = jt.template(_text())
    assert tpl is not None
    odd = ["NaN", "1.5", "0.12345678901234567890123", "-Infinity", "1" * 25, "2e-400"]
    assert _check([_text(x=x, frame="tool0") for x in odd], tpl, RUNS[which]).all()
    bad = _text().replace(b'"base"', b'"ba\xffse"')
    assert not _check([bad] * 4, tpl, RUNS[which]).any()
    assert _check([_text(), bad, _text()], tpl, RUNS[which]).tolist() == [True, False, True]
    for other in ("basf", "bas", "base_", "Base"):
        mixed = [_text(), _text(), _text(frame=other), _text()]
        assert _check(mixed, tpl, RUNS[which]).all()


def test_template_reused_only_when_it_fits() -> None:
    """The last pieces' template is taken when the first payload fits it; a piece of
    another writer's shape gets its own."""
    compact, spaced = _text(), _text(sep=" ")
    for first in (compact, spaced, compact):
        buf, starts, lengths = _piece([first, compact, spaced], random.Random(0))
        tpl = jsonscan._template_of((buf, starts, lengths, starts), jsonspans.scan)
        assert tpl is not None
        assert tpl == jt.template(first)


def test_nan_and_infinity_bits() -> None:
    tpl = jt.template(_text())
    assert tpl is not None
    regular = _check([_text(x="NaN"), _text(x="-Infinity"), _text(w="Infinity")], tpl, None)
    assert regular.all()
    assert math.isnan(json.loads(_text(x="NaN"))["pose"]["position"]["x"])


@pytest.mark.parametrize("kernel", ["compiled", "numpy scan"])
def test_log_columnar_equals_per_message(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, kernel: str
) -> None:
    """Through the reader: every payload of a log (the writer's shape, numbers of every
    form, odd frame ids, other shapes, garbage) gives the per-message decoder's rows and
    reasons, with the kernel and with the numpy scan it falls back to without numba."""
    from tests.ingest.test_fastpaths import _compare, _json_log

    if kernel == "numpy scan":
        monkeypatch.setattr(jsonspans, "kernel", lambda: None)
    else:  # the kernel from the first message (not only past KERNEL_AFTER or the hint's)
        monkeypatch.setattr(jsonscan, "_scanned", jsonscan.KERNEL_AFTER)
        monkeypatch.setattr(jsonscan, "KERNEL_FROM_HINT", 0)
        scanners: list[object] = []
        real = jsonscan._scanner

        def spy(n: int = 0, topic: str | None = None) -> object:
            scanners.append(got := real(n, topic))
            return got

        monkeypatch.setattr(jsonscan, "_scanner", spy)
    rng = random.Random(11)
    payloads = [_text(x=repr(rng.gauss(0, 1)), nsec=str(i)) for i in range(300)]
    payloads += [_text(x=x) for x in NUMBERS_OK + NUMBERS_BAD]
    payloads += [_text(frame=f) for f in ("", "Werkstück", "ns:frame", 'a\\"b', "raw\x01")]
    payloads += [_text(x="9" * 309), _text(w="-0"), _text(sep=" "), b"not json", b"{}"]
    payloads += [p for case in _mutants(3, 20) for p in case]
    path = tmp_path / "tcp.json.mcap"
    _json_log(path, payloads)
    slow = _compare(path)
    assert 0 < next(iter(slow.values())) < len(payloads) // 2
    if kernel == "compiled":
        assert scanners and all(s is jsonspans.scan for s in scanners)


def test_arrow_reader_path_edges() -> None:
    """The other shapes' path (Arrow's JSON reader): a payload at the buffer's first byte
    is read (its first byte kept); ``-NaN``, ``Inf`` and an integer past DBL_MAX, which
    Arrow's reader takes and ``json`` refuses, are left to the per-message decoder."""
    spaced = [_text(sep=" "), _text(sep=" ", x="-NaN"), _text(sep=" ", x="Inf")]
    spaced.append(_text(sep=" ", x="9" * 400))
    buf, starts, lengths = _piece(spaced, random.Random(2))
    assert starts[0] == 0
    ok, _, _, v = jsonscan._arrow_tcp((buf, starts, lengths, starts))
    assert ok.tolist() == [True, False, False, False]
    assert v[0, 0] == 1.5


def test_kernel_loaded_only_past_a_count(monkeypatch: pytest.MonkeyPatch) -> None:
    """A process without numba loaded scans its first KERNEL_AFTER messages with numpy
    (a small log never pays numba's import), then the kernel."""
    monkeypatch.setattr(jsonscan, "_scanned", 0)
    monkeypatch.delitem(sys.modules, "numba", raising=False)
    assert jsonscan._scanner(jsonscan.KERNEL_AFTER - 1) is jt.scan
    assert jsonscan._scanner(10) is jt.scan
    assert jsonscan._scanner(10) is jsonspans.scan


def test_a_logs_announced_count_decides_the_kernel_at_once(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """With the summary's count of a JSON pose topic the reader's hint decides before
    the first piece: numba's load (~0.55 s) for KERNEL_FROM_HINT poses or more, the
    numpy scan below, whatever the process scanned before; without a count, the
    per-process rule. A process that has numba uses the kernel."""
    from ingest.reader import read_log
    from tests.ingest.test_fastpaths import TOPIC, _json_log

    monkeypatch.setattr(jsonscan, "_scanned", jsonscan.KERNEL_AFTER)  # past the count
    monkeypatch.setattr(jsonscan, "_hints", {})
    monkeypatch.delitem(sys.modules, "numba", raising=False)
    jsonscan.hint("/tcp", jsonscan.KERNEL_FROM_HINT - 1)
    assert jsonscan._scanner(10, "/tcp") is jt.scan
    assert jsonscan._scanner(10, "/other") is jsonspans.scan  # no count: the process's rule
    jsonscan.hint("/tcp", jsonscan.KERNEL_FROM_HINT)
    assert jsonscan._scanner(10, "/tcp") is jsonspans.scan
    jsonscan.hint("/tcp", None)
    assert "/tcp" not in jsonscan._hints
    monkeypatch.setitem(sys.modules, "numba", object())
    jsonscan.hint("/tcp", 5)
    assert jsonscan._scanner(10, "/tcp") is jsonspans.scan
    # the reader gives the hint from the log's summary
    path = tmp_path / "tcp.json.mcap"
    _json_log(path, [_text(nsec=str(i)) for i in range(7)])
    read_log(path)
    assert TOPIC != "/tcp" and jsonscan._hints[TOPIC] == 7

"""Column-wise decoding of ROS 2 ``tf2_msgs/msg/TFMessage`` (CDR, little-endian).

A ``/tf`` channel from ``robot_state_publisher`` repeats one shape: the same transforms,
with the same frame names, in every message. The byte layout of a TFMessage follows from
its frame names alone, so every message that shares a layout with an already parsed one
(same length, same name bytes at the same offsets) is decoded by gathering its stamps and
doubles at known offsets — no Python per message. Each message's CDR body is gathered
once, as rows padded to whole 8-byte words: its name bytes are compared a word at a time
and its doubles (8-aligned in CDR) are read in place, as strided columns of that gather.
A channel may interleave a few layouts (``map → odom`` at 2 Hz between the arm's links
at 250 Hz): each is found once. Messages that fit no layout (or come after 16 layouts
and 16 irregular ones) go to the per-message decoder.

Layout after the 4-byte encapsulation header (CDR alignment counts from there)::

    uint32 n
    n × { int32 sec, uint32 nanosec, uint32 len, frame_id[len] (NUL included),
          align 4, uint32 len, child_frame_id[len], align 8, float64 × 7 }
"""

from __future__ import annotations

import functools
import struct
from collections import Counter
from collections.abc import Callable
from typing import Final, NamedTuple, Protocol

import numpy as np
import numpy.typing as npt
import pyarrow as pa

from . import cdr_tf_kernel as ck
from . import wellknown as wk
from .arrowbuild import empty_table, numbers, strings_of
from .fastscan import gather_rows
from .schema import SCHEMAS, Role
from .tf import clean_quaternions

__all__ = ["Layouts", "LinkBlock", "LinkSink", "decode_tf_columnar", "decode_tf_links"]

U8 = npt.NDArray[np.uint8]
U64 = npt.NDArray[np.uint64]
I64 = npt.NDArray[np.int64]
F64 = npt.NDArray[np.float64]
Bool = npt.NDArray[np.bool_]

MAX_LAYOUTS: Final = 16
MAX_ODD: Final = 16  # irregular messages looked at before the rest goes per message
_HEAD: Final = 4  # encapsulation header
_NS: Final = 1_000_000_000
_UNIT_TOL: Final = 1e-3
_ALL: Final = (1 << 64) - 1  # a word whose every byte is checked


Link = tuple[str, str]


class _Layout(NamedTuple):
    size: int  # payload bytes
    stamp_at: tuple[int, ...]  # payload offsets of each transform's sec
    values_at: tuple[int, ...]  # payload offsets of each transform's 7 doubles
    check: tuple[tuple[int, bytes], ...]  # (offset, bytes) that must match: counts, names
    links: tuple[Link, ...]  # (parent, child) of each transform


def _align(pos: int, k: int) -> int:
    return (pos + k - 1) // k * k


def _layout(payload: bytes) -> _Layout | None:
    """The layout of one payload, or None when it is not a plain little-endian TFMessage."""
    if len(payload) < _HEAD + 4 or payload[:2] != b"\x00\x01":
        return None
    body = memoryview(payload)[_HEAD:]
    try:
        (n,) = struct.unpack_from("<I", body, 0)
        pos = 4
        if n == 0 or n > len(body) // 72:
            return None
        stamps, values, check, parents, children = [], [], [(_HEAD, bytes(body[0:4]))], [], []
        for _ in range(n):
            pos = _align(pos, 4)
            stamps.append(_HEAD + pos)
            pos += 8
            names = []
            for _which in range(2):
                pos = _align(pos, 4)
                (length,) = struct.unpack_from("<I", body, pos)
                if length == 0 or pos + 4 + length > len(body):
                    return None
                check.append((_HEAD + pos, bytes(body[pos : pos + 4 + length])))
                names.append(bytes(body[pos + 4 : pos + 4 + length - 1]).decode("utf-8"))
                pos += 4 + length
            pos = _align(pos, 8)
            values.append(_HEAD + pos)
            pos += 56
            parents.append(names[0])
            children.append(names[1])
        if _HEAD + pos != len(payload):
            return None
    except (struct.error, UnicodeDecodeError):
        return None
    return _Layout(
        len(payload),
        tuple(stamps),
        tuple(values),
        tuple(check),
        tuple(zip(parents, children, strict=True)),
    )


Piece = tuple[U8, I64, I64, I64]


class _Words(NamedTuple):
    """A layout's checks as 8-byte words of the CDR body (after the encapsulation header)."""

    width: int  # body bytes gathered per message, a whole number of words
    cols: tuple[int, ...]  # the words holding checked bytes
    mask: tuple[int, ...]  # which of their bytes are checked
    want: tuple[int, ...]  # and what those bytes must be


def _words(layout: _Layout) -> _Words:
    width = _align(layout.size - _HEAD, 8)
    want = np.zeros(width, np.uint8)
    mask = np.zeros(width, np.uint8)
    for off, expect in layout.check:
        at = off - _HEAD
        want[at : at + len(expect)] = np.frombuffer(expect, np.uint8)
        mask[at : at + len(expect)] = 0xFF
    m64, w64 = mask.view("<u8"), want.view("<u8")
    cols = np.flatnonzero(m64)
    return _Words(width, tuple(cols.tolist()), tuple(m64[cols].tolist()), tuple(w64[cols].tolist()))


def _body_rows(buf: U8, starts: I64, layout: _Layout, words: _Words) -> U8:
    """Every message's CDR body as one row of ``words.width`` bytes; the bytes past a
    message's end are the next record's (or zero at the end of the buffer): never read."""
    at = starts + _HEAD
    over = at + words.width > buf.size
    if not over.any():
        return gather_rows(buf, at, words.width)
    rows = np.zeros((at.size, words.width), np.uint8)
    inside = ~over
    rows[inside] = gather_rows(buf, at[inside], words.width)
    rows[over, : layout.size - _HEAD] = gather_rows(buf, at[over], layout.size - _HEAD)
    return rows


def _fits(rows: U8, words: _Words) -> Bool:
    """Which messages have the layout's counts and names, a word at a time."""
    r64 = rows.view("<u8")
    ok = np.ones(rows.shape[0], bool)
    for col, mask, want in zip(words.cols, words.mask, words.want, strict=True):
        word = r64[:, col] if mask == _ALL else r64[:, col] & np.uint64(mask)
        ok &= word == np.uint64(want)
    return ok


class _Found(NamedTuple):
    """The messages of one piece that fit one layout, and their gathered bodies."""

    layout: _Layout
    hit: I64  # message indices within the piece, increasing
    rows: U8  # (len(hit), width) CDR bodies


class Layouts:
    """The layouts already found on one channel, by payload size: a later piece's
    message that matches one (encapsulation header, counts and names) is not parsed
    again. Which messages fit which layout is decided as without it."""

    def __init__(self) -> None:
        self._by_size: dict[int, list[tuple[_Layout, _Words]]] = {}

    def of(self, payload: bytes) -> tuple[_Layout, _Words] | None:
        """``payload``'s layout and its words, or None when it has none."""
        for known in self._by_size.get(len(payload), ()):
            if payload[:2] == b"\x00\x01" and all(
                payload[off : off + len(want)] == want for off, want in known[0].check
            ):
                return known
        layout = _layout(payload)
        if layout is None:
            return None
        got = (layout, _words(layout))
        same = self._by_size.setdefault(layout.size, [])
        if len(same) < MAX_LAYOUTS:
            same.append(got)
        return got


def _walk_layouts(
    piece: Piece, known: Layouts | None, fit: Callable[[_Layout, _Words, I64], I64]
) -> I64:
    """The layouts of a piece's messages, one at a time: ``fit(layout, words, same)`` for
    the messages not yet taken whose size is the layout's (``same``, indexes into the
    piece) returns those it took. Returns the messages no layout describes (for the
    per-message decoder), in order."""
    buf, starts, lengths, _ = piece
    known = Layouts() if known is None else known
    todo = np.ones(starts.size, bool)
    odd: list[int] = []
    left = np.arange(starts.size)
    for _ in range(MAX_LAYOUTS + MAX_ODD):
        if left.size == 0:
            break
        i = int(left[0])
        got = known.of(buf[starts[i] : starts[i] + lengths[i]].tobytes())
        if got is None:
            odd.append(i)
            todo[i] = False
            left = left[1:]
            continue
        layout, words = got
        todo[fit(layout, words, left[lengths[left] == layout.size])] = False
        left = left[todo[left]]
    if not odd and left.size == 0:
        return left
    return np.sort(np.concatenate([np.asarray(odd, np.int64), left]))


def _layouts(piece: Piece, known: Layouts | None = None) -> tuple[list[_Found], I64]:
    """The layouts of a piece's messages, and the messages no layout describes (for the
    per-message decoder)."""
    buf, starts = piece[0], piece[1]
    found: list[_Found] = []

    def fit(layout: _Layout, words: _Words, same: I64) -> I64:
        rows = _body_rows(buf, starts[same], layout, words)  # one gather per layout
        fits = _fits(rows, words)
        if fits.all():
            hit = same
        else:
            hit, rows = same[fits], rows[fits]
        found.append(_Found(layout, hit, rows))
        return hit

    rest = _walk_layouts(piece, known, fit)
    return found, rest


class _Rows(NamedTuple):
    """Decoded TRANSFORMS rows of one piece, in message order (transforms in wire order)."""

    log_time: I64
    stamp: I64
    link: npt.NDArray[np.int32]  # code of each row's (parent, child)
    v: F64  # (7, rows): x y z (mm), qw qx qy qz (normalised)


def _decode(piece: Piece, found: list[_Found], links: dict[Link, int], lost: Counter[str]) -> _Rows:
    """The rows of every message that fits a layout; a message with any non-finite or
    non-unit transform is lost whole, with its first failing transform's reason."""
    log_times = piece[3]
    per_msg = np.zeros(log_times.size, np.int64)  # transforms of each decoded message
    for f in found:
        per_msg[f.hit] = len(f.layout.links)
    first_row = np.cumsum(per_msg) - per_msg
    n = int(per_msg.sum())
    log_t = np.repeat(log_times, per_msg)
    stamp = np.empty(n, np.int64)
    link = np.empty(n, np.int32)
    v = np.empty((7, n))
    bad = np.zeros(log_times.size, bool)  # messages lost
    non_finite = np.zeros(log_times.size, bool)  # ... and why: their first failing transform
    for f in found:
        f64, u32 = f.rows.view("<f8"), f.rows.view("<u4")
        for j, (s_at, v_at, pc_) in enumerate(
            zip(f.layout.stamp_at, f.layout.values_at, f.layout.links, strict=True)
        ):
            at = first_row[f.hit] + j
            s, b = (s_at - _HEAD) // 4, (v_at - _HEAD) // 8  # CDR alignment: in place
            stamp[at] = u32[:, s].view(np.int32).astype(np.int64) * _NS + u32[:, s + 1]
            link[at] = links.setdefault(pc_, len(links))
            # one column at a time: numpy's loops are slow over a short inner axis
            x, y, z = (f64[:, b + k] * wk.MM_PER_M for k in range(3))
            qx, qy, qz, qw = f64[:, b + 3], f64[:, b + 4], f64[:, b + 5], f64[:, b + 6]
            norm = np.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
            for k, col in enumerate((x, y, z)):
                v[k, at] = col
            for k, col in enumerate((qw, qx, qy, qz)):
                v[3 + k, at] = col / norm
            finite = np.isfinite(x) & np.isfinite(y) & np.isfinite(z)
            # NaN and ±inf norms fail the comparison too
            fail = ~(finite & (np.abs(norm - 1.0) <= _UNIT_TOL))
            if fail.any():
                first = fail & ~bad[f.hit]
                non_finite[f.hit[first]] = ~finite[first]
                bad[f.hit[fail]] = True
    if not bad.any():
        return _Rows(log_t, stamp, link, v)
    lost["non-finite coordinates"] += int(np.count_nonzero(bad & non_finite))
    lost["orientation is not a unit quaternion"] += int(np.count_nonzero(bad & ~non_finite))
    keep = ~np.repeat(bad, per_msg)
    return _Rows(log_t[keep], stamp[keep], link[keep], v[:, keep])


def decode_tf_columnar(
    pieces: list[Piece] | tuple[Piece, ...], topic: str
) -> tuple[pa.Table, Counter[str], list[Piece]]:
    """Canonical TRANSFORMS rows of every message that fits a layout, the reasons of the
    messages lost among them, and the pieces of the messages left for the per-message
    decoder. A message with any non-finite or non-unit transform is lost whole, with the
    per-message decoder's reason."""
    got: list[_Rows] = []
    rest: list[Piece] = []
    lost: Counter[str] = Counter()
    links: dict[Link, int] = {}  # every (parent, child) of the call, coded once
    for piece in pieces:
        found, left = _layouts(piece)
        if found:
            got.append(_decode(piece, found, links, lost))
        if left.size:
            buf, starts, lengths, log_times = piece
            rest.append((buf, starts[left], lengths[left], log_times[left]))
    schema = SCHEMAS[Role.TRANSFORM]
    if not got:
        return empty_table(schema), lost, rest
    rows = (
        got[0]
        if len(got) == 1
        else _Rows(*(np.concatenate(c, axis=-1) for c in zip(*got, strict=True)))
    )
    # Built from buffers (ingest.arrowbuild): pa.array / pa.table of numpy import pandas.
    n = rows.log_time.size
    names = list(links)
    code = numbers(rows.link, pa.int32())
    cols: dict[str, pa.Array] = {
        "log_time_ns": numbers(rows.log_time, pa.int64()),
        "stamp_ns": numbers(rows.stamp, pa.int64()),
        "parent_frame": strings_of([p for p, _ in names]).take(code),
        "child_frame": strings_of([c for _, c in names]).take(code),
    }
    for k, name in enumerate(("x_mm", "y_mm", "z_mm", "qw", "qx", "qy", "qz")):
        cols[name] = numbers(rows.v[k], pa.float64())
    cols["topic"] = strings_of([topic]).take(numbers(np.zeros(n, np.int32), pa.int32()))
    return pa.Table.from_arrays([cols[f.name] for f in schema], schema=schema), lost, rest


class LinkBlock(NamedTuple):
    """One link's samples from one piece: the messages of one layout, one transform slot."""

    parent: str
    child: str
    log_time: I64  # (m,) in message order
    v: F64  # (7, m): x y z (mm), qw qx qy qz (normalised), each row contiguous


class LinkSink(Protocol):
    """Where one link's samples are written as they are decoded (``ingest.resolve``)."""

    def reserve(self, m: int) -> tuple[I64, F64]:
        """Room for ``m`` samples after those reserved before: their log times (m,) and
        values (7, m), to be filled before the next reservation."""
        ...

    def commit(self, m: int, keep: Bool | None) -> None:
        """The oldest reservation (``m`` samples) is written; ``keep`` those kept (None:
        all)."""
        ...


def _slot(f64: F64, b: int, v: F64) -> tuple[Bool, Bool]:
    """One transform slot's values into ``v`` (7, m): metres to mm, the quaternion
    normalised; which messages fail (non-finite or non-unit), and which are finite.
    Hostile values (1e308 m, a zero quaternion) become inf / NaN quietly: they are lost
    with their reason, not warned about."""
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        for k in range(3):
            np.multiply(f64[:, b + k], wk.MM_PER_M, out=v[k])
        qx, qy, qz, qw = f64[:, b + 3], f64[:, b + 4], f64[:, b + 5], f64[:, b + 6]
        norm = np.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
        for k, col in enumerate((qw, qx, qy, qz)):
            np.divide(col, norm, out=v[3 + k])
    finite = np.isfinite(v[0]) & np.isfinite(v[1]) & np.isfinite(v[2])
    fail = ~(finite & (np.abs(norm - 1.0) <= _UNIT_TOL))
    return fail, finite


class _Checks(NamedTuple):
    """A layout as the compiled pass reads it: its checked words and each transform's
    values, as payload offsets."""

    at: I64
    mask: U64
    want: U64
    values_at: I64


@functools.lru_cache(maxsize=256)
def _checks(layout: _Layout) -> _Checks:
    words = _words(layout)
    return _Checks(
        _HEAD + 8 * np.asarray(words.cols, np.int64),
        np.asarray(words.mask, np.uint64),
        np.asarray(words.want, np.uint64),
        np.asarray(layout.values_at, np.int64),
    )


def _sink_compiled(
    piece: Piece,
    sink_for: Callable[[str, str], LinkSink],
    known: Layouts | None,
    lost: Counter[str],
    run: ck.Kernel,
) -> I64:
    """:func:`_layouts` and the sink path of :func:`decode_tf_links` for one piece in one
    compiled pass a layout (``ingest.cdr_tf_kernel``): the same messages fit, are kept
    or lost, in the same order, with the same values. Returns the messages no layout
    describes."""
    buf, starts, _, log_times = piece
    shape = (max(buf.size - 7, 0),)  # the 8 bytes at every offset, unaligned views
    f8 = np.ndarray(shape=shape, dtype="<f8", buffer=buf, strides=(1,))
    w8 = np.ndarray(shape=shape, dtype="<u8", buffer=buf, strides=(1,))

    def fit(layout: _Layout, words: _Words, same: I64) -> I64:
        at = starts[same]
        if int(at.max()) + layout.size > buf.size:  # not within its buffer: a caller bug
            raise ValueError("TF message past the end of its buffer")
        c = _checks(layout)
        out_t = np.empty(same.size, np.int64)
        out_v = np.empty((7 * c.values_at.size, same.size))
        status = np.empty(same.size, np.int8)
        times = log_times[same]
        k = run(
            buf,
            f8,
            w8,
            at,
            c.at,
            c.mask,
            c.want,
            c.values_at,
            times,
            wk.MM_PER_M,
            _UNIT_TOL,
            out_t,
            out_v,
            status,
        )
        for j, (parent, child) in enumerate(layout.links):  # in slot order, as the blocks
            sink = sink_for(parent, child)
            rt, rv = sink.reserve(k)
            rt[...] = out_t[:k]
            rv[...] = out_v[7 * j : 7 * j + 7, :k]
            sink.commit(k, None)
        if k < same.size:
            lost["non-finite coordinates"] += int(np.count_nonzero(status == ck.NON_FINITE))
            lost["orientation is not a unit quaternion"] += int(
                np.count_nonzero(status == ck.NOT_UNIT)
            )
        taken: I64 = same[status != ck.NO_FIT]  # lost ones too: they fitted
        return taken

    return _walk_layouts(piece, known, fit)


def decode_tf_links(
    pieces: list[Piece] | tuple[Piece, ...],
    sink_for: Callable[[str, str], LinkSink] | None = None,
    known: Layouts | None = None,
    *,
    compiled: bool | None = False,
) -> tuple[list[LinkBlock], Counter[str], list[Piece]]:
    """:func:`decode_tf_columnar` for a TF tree alone (``ingest.tf.TfTree.from_parts``):
    each link's samples as they sit in the messages of a layout, with no TRANSFORMS
    table and no regrouping by link afterwards. The same messages are decoded, lost
    (with the same reasons) or left to the per-message decoder.

    With ``sink_for`` the samples are written straight into each link's sink instead
    (in the order the blocks would come), their quaternions cleaned once more as the
    tree cleans them (``ingest.tf.clean_quaternions``, while they are in cache), and no
    blocks come back. ``compiled``: the sink path in one compiled pass a layout
    (``ingest.cdr_tf_kernel``: the same values, bit for bit) — True waits for the
    kernel to load, None takes it once it has loaded in the background (column-wise
    until then), False never; column-wise too without numba. ``known``: the
    channel's layouts so far."""
    blocks: list[LinkBlock] = []
    rest: list[Piece] = []
    lost: Counter[str] = Counter()
    run = None
    if sink_for is not None and compiled is not False:
        run = ck.kernel() if compiled else ck.kernel_soon()
    for piece in pieces:
        log_times = piece[3]
        if run is not None and sink_for is not None:
            left = _sink_compiled(piece, sink_for, known, lost, run)
            if left.size:
                buf, starts, lengths, _ = piece
                rest.append((buf, starts[left], lengths[left], log_times[left]))
            continue
        found, left = _layouts(piece, known)
        for f in found:
            f64 = f.rows.view("<f8")
            m = f.hit.size
            slots = []
            bad = np.zeros(m, bool)
            non_finite = np.zeros(m, bool)
            sinks = None if sink_for is None else [sink_for(p, c) for p, c in f.layout.links]
            for j, v_at in enumerate(f.layout.values_at):
                if sinks is not None:
                    t_out, v = sinks[j].reserve(m)
                    np.take(log_times, f.hit, out=t_out)
                else:
                    v = np.empty((7, m))
                fail, finite = _slot(f64, (v_at - _HEAD) // 8, v)  # CDR alignment: in place
                if sinks is not None:
                    clean_quaternions(v)
                if fail.any():  # the message's first failing transform gives its reason
                    first = fail & ~bad
                    non_finite[first] = ~finite[first]
                    bad |= fail
                slots.append(v)
            if bad.any():
                lost["non-finite coordinates"] += int(np.count_nonzero(bad & non_finite))
                lost["orientation is not a unit quaternion"] += int(
                    np.count_nonzero(bad & ~non_finite)
                )
            if sinks is not None:
                for sink in sinks:
                    sink.commit(m, ~bad if bad.any() else None)
                continue
            t = log_times[f.hit]
            if bad.any():
                t, slots = t[~bad], [v[:, ~bad] for v in slots]
            if t.size:
                blocks.extend(
                    LinkBlock(p, c, t, v) for (p, c), v in zip(f.layout.links, slots, strict=True)
                )
        if left.size:
            buf, starts, lengths, _ = piece
            rest.append((buf, starts[left], lengths[left], log_times[left]))
    return blocks, lost, rest

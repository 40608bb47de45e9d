"""JSON TCP poses (``foxglove.PoseInFrame``) parsed in bulk by Arrow's JSON reader.

The payloads of one chunk are laid out as newline-delimited JSON in a copy of the chunk
buffer (every byte that is not one of the channel's payloads becomes a space, a newline
before each payload; a newline inside a JSON text can only be white space, so it becomes
a space too) and read with an explicit schema, extra keys ignored. A message with a
missing or null field is left to the per-message decoder; when the reader rejects the
chunk (a malformed or mistyped message), the chunk is halved until the messages it
rejects are found, and only those go through the per-message decoder.
"""

from __future__ import annotations

import io
import sys
from collections.abc import Callable

import numpy as np
import pyarrow as pa
import pyarrow.json as pj

from . import jsonspans
from . import jsontemplate as jt
from .columnar import I64, NS, Mask, Part, Piece, arrow, tcp_part
from .schema import Role

_Scan = Callable[[np.ndarray, I64, I64, jt.Template], tuple[Mask, I64, I64, pa.Array, np.ndarray]]
_SMALLEST = 1  # halve a rejected run down to the single messages the reader rejects
_TS = pa.struct([("sec", pa.int64()), ("nsec", pa.int64())])
_POSE = pa.struct(
    [
        ("position", pa.struct([(k, pa.float64()) for k in "xyz"])),
        ("orientation", pa.struct([(k, pa.float64()) for k in "xyzw"])),
    ]
)
_POSE_IN_FRAME = pa.schema([("timestamp", _TS), ("frame_id", pa.string()), ("pose", _POSE)])
_PARSE = pj.ParseOptions(explicit_schema=_POSE_IN_FRAME, unexpected_field_behavior="ignore")
_READ = pj.ReadOptions(block_size=1 << 22)


def _ndjson(buf: np.ndarray, starts: I64, lengths: I64) -> bytes:
    """The payloads as NDJSON, in one copy of the chunk buffer: the gaps between them
    (record headers, other channels' records) become spaces."""
    out = buf.copy()
    out[out == 10] = 32
    ends = starts + lengths
    gap_from = np.concatenate([[0], ends])
    gap_len = np.concatenate([starts, [buf.size]]) - gap_from
    total = int(gap_len.sum())
    if total:
        off = np.zeros(gap_len.size, dtype=np.int64)
        np.cumsum(gap_len[:-1], out=off[1:])
        out[np.arange(total, dtype=np.int64) + np.repeat(gap_from - off, gap_len)] = 32
    out[starts[starts > 0] - 1] = 10  # (a payload at 0 keeps its first byte)
    if starts.size and starts[0] == 0:
        out = np.concatenate([[np.uint8(10)], out])
    return out.tobytes()


def _utf8(piece: Piece) -> I64:
    """The messages whose payload is valid UTF-8 (Arrow's reader would take the others,
    Python's ``json`` does not)."""
    buf, starts, lengths, _ = piece
    good = []
    for i, (s, k) in enumerate(zip(starts.tolist(), lengths.tolist(), strict=True)):
        try:
            buf[s : s + k].tobytes().decode("utf-8")
        except UnicodeDecodeError:
            continue
        good.append(i)
    return np.asarray(good, dtype=np.int64)


def _read(piece: Piece, which: I64, ok: Mask, out: list[tuple[I64, pa.Table]]) -> None:
    buf, starts, lengths, _ = piece
    try:
        table = pj.read_json(
            io.BytesIO(_ndjson(buf, starts[which], lengths[which])),
            read_options=_READ,
            parse_options=_PARSE,
        )
        if table.num_rows != which.size:
            raise pa.ArrowInvalid("row count")
    except (pa.ArrowInvalid, pa.ArrowTypeError, pa.ArrowNotImplementedError):
        if which.size <= _SMALLEST:
            return
        half = which.size // 2
        _read(piece, which[:half], ok, out)
        _read(piece, which[half:], ok, out)
        return
    ok[which] = True
    out.append((which, table))


_recent: list[jt.Template] = []  # the templates of the last pieces, latest first


# numba's import and the cached kernel cost ~0.55 s once a process (most of it holding
# the GIL), ~0.8 µs a message saved after that. A log whose summary announces its JSON
# poses on a topic decides at once: the kernel from KERNEL_FROM_HINT poses, the numpy
# scan below. Without the count, a process scans its first KERNEL_AFTER poses with
# numpy, then loads the kernel. A process that has numba already uses it.
KERNEL_FROM_HINT = 700_000
KERNEL_AFTER = 200_000
_scanned = 0
_hints: dict[str, int] = {}


def hint(topic: str, announced: int | None) -> None:
    """The JSON pose messages the file being read announces on ``topic`` (its summary's
    count; None or 0: unknown), given by the reader when the channel's first pieces
    come; it holds until the next file's."""
    if announced:
        _hints[topic] = announced
    else:
        _hints.pop(topic, None)


def _scanner(n: int = 0, topic: str | None = None) -> _Scan:
    """The compiled kernel's scan, or the numpy one (see ``KERNEL_FROM_HINT``, and
    without numba at all); ``n``: the messages about to be scanned."""
    global _scanned  # noqa: PLW0603 - the process's count, only ever raised
    if "numba" not in sys.modules:
        announced = _hints.get(topic) if topic is not None else None
        if announced is not None:
            if announced < KERNEL_FROM_HINT:
                return jt.scan
        elif _scanned < KERNEL_AFTER:
            _scanned += n
            return jt.scan
    return jsonspans.scan if jsonspans.kernel() is not None else jt.scan


def _template_of(piece: Piece, scan: _Scan | None = None) -> jt.Template | None:
    """The byte shape of the piece's first payloads: one of the last pieces' when the
    first payload is regular by it (a tokenizer pass saved per piece), else the first
    of three payloads that has one."""
    buf, starts, lengths, _ = piece
    if starts.size == 0:
        return None
    scan = scan or _scanner()
    for last in list(_recent):
        if (
            jsonspans.fits(buf, int(starts[0]), int(lengths[0]), last)
            if scan is jsonspans.scan
            else scan(buf, starts[:1], lengths[:1], last)[0][0]
        ):
            return last
    for i in range(min(3, starts.size)):
        s, k = int(starts[i]), int(lengths[i])
        tpl = jt.template(buf[s : s + k].tobytes())
        if tpl is not None:
            _recent.insert(0, tpl)
            del _recent[4:]
            return tpl
    return None


def _json_tcp(piece: Piece, topic: str) -> Part:
    """Payloads of the piece's template shape by the template scan, the others (other
    key orders, white space, extra keys) by Arrow's JSON reader."""
    buf, starts, lengths, log_times = piece
    n = starts.size
    scan = _scanner(n, topic)
    tpl = _template_of(piece, scan)
    if tpl is None:
        ok, stamp, frames, v = _arrow_tcp(piece)
        return tcp_part(n, ok, stamp, frames, v, log_times[ok], topic)
    regular, sec, nsec, frames, v = scan(buf, starts, lengths, tpl)
    stamp = sec * NS + nsec
    rest = np.flatnonzero(~regular)
    if rest.size:
        ok2, stamp2, frames2, v2 = _arrow_tcp((buf, starts[rest], lengths[rest], log_times[rest]))
        if ok2.any():
            got = np.concatenate([np.flatnonzero(regular), rest[ok2]])
            order = np.argsort(got, kind="stable")
            take = arrow(order)
            stamp = np.concatenate([stamp, stamp2])[order]
            v = np.concatenate([v, v2])[order]
            frames = pa.concat_arrays([frames, frames2]).take(take)
            regular[rest[ok2]] = True
    return tcp_part(n, regular, stamp, frames, v, log_times[regular], topic)


def _arrow_tcp(piece: Piece) -> tuple[Mask, I64, pa.Array, np.ndarray]:
    """The piece by Arrow's JSON reader: the mask of the messages it read, and their
    stamps, frame ids and (m, 7) values in message order."""
    n = piece[1].size
    ok = np.zeros(n, dtype=bool)
    got: list[tuple[I64, pa.Table]] = []
    _read(piece, _utf8(piece), ok, got)
    if not got:
        return ok, np.empty(0, np.int64), pa.array([], pa.string()), np.empty((0, 7))
    which = np.concatenate([w for w, _ in got])
    flat = pa.concat_tables([t for _, t in got]).flatten().flatten().flatten()
    names = [
        "timestamp.sec",
        "timestamp.nsec",
        "pose.position.x",
        "pose.position.y",
        "pose.position.z",
        "pose.orientation.x",
        "pose.orientation.y",
        "pose.orientation.z",
        "pose.orientation.w",
        "frame_id",
    ]
    cols = [flat.column(c).combine_chunks() for c in names]
    valid = np.ones(which.size, dtype=bool)
    for c in cols:
        if c.null_count:
            valid &= c.is_valid().to_numpy(zero_copy_only=False)
    # A value that is not finite may be text Python's ``json`` refuses and Arrow's reader
    # takes (``-NaN``, ``Inf``; an integer past DBL_MAX, as inf): the per-message decoder
    # says which (such a message is lost anyway).
    for c in cols[2:9]:
        valid &= np.isfinite(c.fill_null(0.0).to_numpy(zero_copy_only=False))
    ok[which[~valid]] = False
    keep = np.flatnonzero(valid)
    order = np.argsort(which[keep], kind="stable")
    rows = keep[order]
    take = pa.array(rows)

    def num(c: pa.Array) -> np.ndarray:
        return np.asarray(c.take(take).fill_null(0).to_numpy(zero_copy_only=False))

    sec, nsec = num(cols[0]).astype(np.int64), num(cols[1]).astype(np.int64)
    v = np.column_stack([num(c).astype(np.float64) for c in cols[2:9]])
    frames = cols[9].take(take)
    return ok, sec * NS + nsec, frames, v


_DECODERS: dict[Role, Callable[[Piece, str], Part]] = {Role.TCP_POSE: _json_tcp}


def json_decoder(role: Role) -> Callable[[Piece, str], Part] | None:
    """The bulk decoder for a JSON channel of this role, if there is one."""
    return _DECODERS.get(role)

"""Column-wise decoding of ROS 2 ``tf2_msgs/msg/TFMessage`` (CDR, little-endian).

A ``/tf`` channel from ``robot_state_publisher`` repeats one shape: the same transforms,
with the same frame names, in every message. The byte layout of a TFMessage follows from
its frame names alone, so every message that shares a layout with an already parsed one
(same length, same name bytes at the same offsets) is decoded by gathering its stamps and
doubles at known offsets — no Python per message. A channel may interleave a few layouts
(``map → odom`` at 2 Hz between the arm's links at 250 Hz): each is found once. Messages
that fit no layout (or come after 16 layouts and 16 irregular ones) go to the per-message
decoder.

Layout after the 4-byte encapsulation header (CDR alignment counts from there)::

    uint32 n
    n × { int32 sec, uint32 nanosec, uint32 len, frame_id[len] (NUL included),
          align 4, uint32 len, child_frame_id[len], align 8, float64 × 7 }
"""

from __future__ import annotations

import struct
from collections import Counter
from typing import Final, NamedTuple

import numpy as np
import numpy.typing as npt
import pyarrow as pa

from . import wellknown as wk
from .fastscan import gather_rows
from .schema import SCHEMAS, Role

__all__ = ["decode_tf_columnar"]

U8 = npt.NDArray[np.uint8]
I64 = npt.NDArray[np.int64]
F64 = npt.NDArray[np.float64]

MAX_LAYOUTS: Final = 16
MAX_ODD: Final = 16  # irregular messages looked at before the rest goes per message
_HEAD: Final = 4  # encapsulation header
_NS: Final = 1_000_000_000
_UNIT_TOL: Final = 1e-3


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


def _matches(rows: U8, layout: _Layout) -> npt.NDArray[np.bool_]:
    """Which messages (rows of their whole bytes) have the layout's counts and names."""
    ok = np.ones(rows.shape[0], bool)
    for off, expect in layout.check:
        want = np.frombuffer(expect, np.uint8)
        ok &= (rows[:, off : off + want.size] == want).all(axis=1)
    return ok


class TfBatch(NamedTuple):
    """Decoded rows of the messages that fit one layout, message-major."""

    order: I64  # a global message order key of each row (for message-order output)
    log_time: I64
    stamp: I64
    link: npt.NDArray[np.int32]  # code of each row's (parent, child) in ``links``
    values: F64  # (rows, 7): x y z (m), qx qy qz qw


Piece = tuple[U8, I64, I64, I64]


def _decode_layout(
    rows: U8, log_times: I64, idx: I64, layout: _Layout, base: int, links: dict[Link, int]
) -> TfBatch:
    """Stamps and doubles of messages that fit ``layout``, from their bytes ``rows``."""
    m, k = idx.size, len(layout.stamp_at)
    stamp = np.empty((m, k), np.int64)
    values = np.empty((m, k, 7), np.float64)
    for j in range(k):  # per transform of the layout: a few per message
        s, v = layout.stamp_at[j], layout.values_at[j]
        head = np.ascontiguousarray(rows[:, s : s + 8]).view("<u4")
        stamp[:, j] = head[:, 0].view(np.int32).astype(np.int64) * _NS + head[:, 1]
        values[:, j] = np.ascontiguousarray(rows[:, v : v + 56]).view("<f8")
    codes = np.array([links.setdefault(pc_, len(links)) for pc_ in layout.links], np.int32)
    return TfBatch(
        np.repeat(idx + base, k),
        np.repeat(log_times[idx], k),
        stamp.ravel(),
        np.tile(codes, m),
        values.reshape(m * k, 7),
    )


def _layouts(piece: Piece, base: int, links: dict[Link, int]) -> tuple[list[TfBatch], I64]:
    buf, starts, lengths, log_times = piece
    left = np.arange(starts.size, dtype=np.int64)
    odd: list[int] = []  # messages no layout describes: the per-message decoder's
    batches: list[TfBatch] = []
    for _ in range(MAX_LAYOUTS + MAX_ODD):
        if left.size == 0:
            break
        i = int(left[0])
        layout = _layout(buf[starts[i] : starts[i] + lengths[i]].tobytes())
        if layout is None:
            odd.append(i)
            left = left[1:]
            continue
        same = left[lengths[left] == layout.size]
        rows = gather_rows(buf, starts[same], layout.size)  # one gather per layout
        fits = _matches(rows, layout)
        hit = same[fits]
        batches.append(_decode_layout(rows[fits], log_times, hit, layout, base, links))
        left = np.setdiff1d(left, hit, assume_unique=True)
    return batches, np.sort(np.concatenate([np.asarray(odd, np.int64), left]))


def decode_tf_columnar(
    pieces: list[Piece] | tuple[Piece, ...], topic: str
) -> tuple[pa.Table, Counter[str], list[Piece]]:
    """Canonical TRANSFORMS rows of every message that fits a layout, the reasons of the
    messages lost among them, and the pieces of the messages left for the per-message
    decoder. A message with any non-finite or non-unit transform is lost whole, with the
    per-message decoder's reason."""
    batches: list[TfBatch] = []
    rest: list[Piece] = []
    base = 0
    links: dict[Link, int] = {}  # every (parent, child) of the call, coded once
    for piece in pieces:
        got, left = _layouts(piece, base, links)
        batches.extend(got)
        if left.size:
            buf, starts, lengths, log_times = piece
            rest.append((buf, starts[left], lengths[left], log_times[left]))
        base += piece[1].size
    lost: Counter[str] = Counter()
    schema = SCHEMAS[Role.TRANSFORM]
    if not batches:
        return schema.empty_table(), lost, rest
    order = np.concatenate([b.order for b in batches])
    log_t = np.concatenate([b.log_time for b in batches])
    stamp = np.concatenate([b.stamp for b in batches])
    v = np.concatenate([b.values for b in batches])
    link = np.concatenate([b.link for b in batches])
    pos = v[:, :3] * wk.MM_PER_M
    q = v[:, 3:7]
    norm = np.sqrt((q * q).sum(axis=1))
    finite: npt.NDArray[np.bool_] = np.asarray(np.isfinite(pos).all(axis=1), bool)
    unit = np.isfinite(norm) & (np.abs(norm - 1.0) <= _UNIT_TOL)
    good = finite & unit
    if not good.all():
        # A message is lost whole; its reason is its first failing transform's.
        bad = np.flatnonzero(~good)
        first = np.unique(order[bad], return_index=True)[1]
        why = np.where(finite[bad[first]], 1, 0)
        lost["non-finite coordinates"] += int(np.count_nonzero(why == 0))
        lost["orientation is not a unit quaternion"] += int(np.count_nonzero(why == 1))
        keep = ~np.isin(order, order[bad])
        order, log_t, stamp, pos, q, norm = (
            order[keep],
            log_t[keep],
            stamp[keep],
            pos[keep],
            q[keep],
            norm[keep],
        )
        link = link[keep]
    q = q / norm[:, None]
    sort = np.argsort(order, kind="stable")
    k = sort.size
    names = list(links)
    code = pa.array(link[sort])
    parent = pa.DictionaryArray.from_arrays(code, pa.array([n[0] for n in names]))
    child = pa.DictionaryArray.from_arrays(code, pa.array([n[1] for n in names]))
    table = pa.table(
        {
            "log_time_ns": log_t[sort],
            "stamp_ns": stamp[sort],
            "parent_frame": parent.cast(pa.string()),
            "child_frame": child.cast(pa.string()),
            "x_mm": pos[sort, 0],
            "y_mm": pos[sort, 1],
            "z_mm": pos[sort, 2],
            "qw": q[sort, 3],
            "qx": q[sort, 0],
            "qy": q[sort, 1],
            "qz": q[sort, 2],
            "topic": pa.DictionaryArray.from_arrays(
                pa.array(np.zeros(k, dtype=np.int32)), pa.array([topic])
            ).cast(pa.string()),
        },
        schema=schema,
    )
    return table, lost, rest

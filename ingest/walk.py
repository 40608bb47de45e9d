"""The record walk of one MCAP file: schemas, channels and each channel's messages, as
:class:`RawLog` pieces (a chunk's buffer, payload starts and lengths, log times), with
everything that could not be read counted.

The walk decompresses chunks itself (one damaged chunk, a bad CRC or one that does not
decompress, is skipped and counted instead of ending the read), up to four ahead on two
threads while the last one is taken apart and decoded, reads a chunk's messages by its
message indexes where they agree with it, and keeps everything before a cut (a recorder
killed mid-write), saying where reading stopped. :mod:`ingest.reader` decodes the
pieces as they come.
"""

from __future__ import annotations

import functools
import mmap
import os
import struct
from collections import Counter
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from mcap.records import Channel, Schema

from . import fastscan as fs
from .errors import UnreadableLogError

MAGIC = b"\x89MCAP0\r\n"
I64 = npt.NDArray[np.int64]

Piece = tuple[
    npt.NDArray[np.uint8], npt.NDArray[np.int64], npt.NDArray[np.int64], npt.NDArray[np.int64]
]


@dataclass
class _ChannelBuf:
    """One channel's messages: per chunk, (buffer, payload starts, lengths, log times)."""

    channel: Channel
    pieces: list[Piece] = field(default_factory=list)

    def __len__(self) -> int:
        return sum(p[1].size for p in self.pieces)

    @property
    def log_times(self) -> list[int]:
        return [int(t) for p in self.pieces for t in p[3]]

    @property
    def payloads(self) -> list[bytes]:
        return [
            buf[s : s + n].tobytes()
            for buf, starts, lengths, _ in self.pieces
            for s, n in zip(starts.tolist(), lengths.tolist(), strict=True)
        ]


@dataclass
class RawLog:
    """Every record ingest found in a file, before any decoding."""

    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, _ChannelBuf] = field(default_factory=dict)
    # Messages whose channel was never defined, and messages in chunks that failed.
    orphans: Counter[int] = field(default_factory=Counter)
    lost_in_chunks: Counter[tuple[int, str]] = field(default_factory=Counter)
    problems: list[str] = field(default_factory=list)
    truncated: bool = False
    damaged: bool = False
    stopped_at_byte: int | None = None
    saw_footer: bool = False
    pending: dict[int, list[Piece]] = field(default_factory=dict)
    # messages per channel id as the file's summary states them: a hint, never trusted
    expected: dict[int, int] = field(default_factory=dict)
    size: int = 0  # bytes in the file
    walked: int = 0  # ... walked so far (at the last yield of walk)

    def add_messages(
        self, buf: npt.NDArray[np.uint8], channel: I64, log_time: I64, start: I64, length: I64
    ) -> None:
        if channel.size == 0:
            return
        first = channel[0]
        if not (channel != first).any():
            self.pending.setdefault(int(first), []).append((buf, start, length, log_time))
            return
        # by channel in ascending id, each in message order: one stable sort, not a mask
        # a channel (half the time of np.unique and the masks, a chunk of four channels)
        order = np.argsort(channel, kind="stable")
        by = channel[order]
        cut = (np.flatnonzero(by[1:] != by[:-1]) + 1).tolist()
        bounds = [0, *cut, by.size]
        for cid, a, b in zip(by[[0, *cut]].tolist(), bounds[:-1], bounds[1:], strict=True):
            idx = order[a:b]
            self.pending.setdefault(cid, []).append((buf, start[idx], length[idx], log_time[idx]))

    def finish(self) -> None:
        """Attach messages to channels (defined anywhere in the file) or count orphans."""
        for cid, pieces in self.pending.items():
            buf = self.channels.get(cid)
            if buf is None:
                self.orphans[cid] += sum(p[1].size for p in pieces)
            else:
                buf.pieces.extend(pieces)
        self.pending.clear()


_KNOWN_OPS = frozenset(range(0x01, 0x10))


def _register(raw: RawLog, op: int, data: Any, body: int) -> None:
    if op == fs.OP_SCHEMA:
        schema = fs.parse_schema(data, body)
        raw.schemas.setdefault(schema.id, schema)
    elif op == fs.OP_CHANNEL:
        channel = fs.parse_channel(data, body)
        raw.channels.setdefault(channel.id, _ChannelBuf(channel))


def _walk_into(raw: RawLog, data: bytes, records: list[tuple[int, int, int]]) -> None:
    """Register schemas and channels and collect messages from walked records."""
    cids: list[int] = []
    times: list[int] = []
    starts: list[int] = []
    lens: list[int] = []
    for op, body, length in records:
        if op == fs.OP_MESSAGE:
            cid, t, start, n = fs.loose_message(data, body, length)
            cids.append(cid)
            times.append(t)
            starts.append(start)
            lens.append(n)
        else:
            _register(raw, op, data, body)
    if cids:
        raw.add_messages(
            np.frombuffer(data, dtype=np.uint8),
            np.asarray(cids, dtype=np.int64),
            np.asarray(times, dtype=np.int64),
            np.asarray(starts, dtype=np.int64),
            np.asarray(lens, dtype=np.int64),
        )


def _take_chunk(raw: RawLog, data: bytes, index: list[tuple[int, I64, I64]]) -> None:
    """Messages of one decompressed chunk, located by its indexes where they agree."""
    if index:
        offsets = np.sort(np.concatenate([off for _, _, off in index]))
        hdr = fs.indexed_messages(data, offsets)
    else:
        hdr = None
    if hdr is None:
        _walk_into(raw, data, fs.walk_records(data, 0, len(data)))
        return
    channel, log_time, start, length = hdr
    ends = start + length
    # Walk only the gaps between indexed messages: schemas, channels, unindexed records.
    gap_from = np.concatenate([[0], ends])
    gap_to = np.concatenate([offsets, [len(data)]])
    has_gap = gap_to > gap_from
    records: list[tuple[int, int, int]] = []
    for a, b in zip(gap_from[has_gap].tolist(), gap_to[has_gap].tolist(), strict=True):
        records.extend(fs.walk_records(data, a, b))
    _walk_into(raw, data, records)
    raw.add_messages(np.frombuffer(data, dtype=np.uint8), channel, log_time, start, length)


def scan(path: str | os.PathLike[str]) -> RawLog:
    """Walk a file's records; keep every message, count what could not be read."""
    raw = RawLog()
    for _ in walk(Path(path), raw):
        pass
    return raw


def _release(mm: mmap.mmap, start: int, stop: int) -> None:
    """Drop the mapped pages already read: file pages would otherwise count as resident
    memory for as long as the file is mapped, so RSS would grow with the log."""
    start -= start % mmap.PAGESIZE
    stop -= stop % mmap.PAGESIZE
    if stop > start and hasattr(mmap, "MADV_DONTNEED"):
        mm.madvise(mmap.MADV_DONTNEED, start, stop - start)


def _recover_partial_chunk(raw: RawLog, mm: mmap.mmap, pos: int, size: int) -> None:
    """The complete messages of a chunk the recorder was still writing when it died."""
    data = fs.decompress_partial_chunk(mm, pos + 9, size)
    records = fs.complete_records(data) if data else []
    n = sum(1 for op, _b, _l in records if op == fs.OP_MESSAGE)
    if not records:
        return
    try:
        _walk_into(raw, data, records)
    except (ValueError, struct.error, UnicodeDecodeError) as exc:
        raw.problems.append(f"partial chunk at byte {pos} unusable: {exc}")
        return
    raw.problems.append(f"recovered {n} complete message(s) from the partial chunk at byte {pos}")


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - platforms without affinity
        return os.cpu_count() or 1


MAX_THREADS = 2  # more gave nothing on two cores: the walk's own thread is the limit


def threads_for(cores: int | None) -> int:
    """Decompression threads for a reader given ``cores`` (None: the machine's)."""
    return max(1, min(MAX_THREADS, cores if cores is not None else _cores()))


@functools.cache
def _pool(threads: int) -> ThreadPoolExecutor:
    """The threads that decompress the chunks ahead while the walk takes the last one
    apart and its caller decodes it (zstd and the CRC release the GIL): on two, a
    1M-pose JSON log no longer waits 0.39 s of its 1.0 s for one."""
    return ThreadPoolExecutor(threads, thread_name_prefix="decompress")


class _Ahead:
    """Chunks decompressed ahead of the walk: the record headers after the walk's are
    read, ``DEPTH`` chunks at most (fewer where they would decompress to more than
    ``BYTES``: one at least), and each chunk's decompression is handed to the pool.
    The look stops at what the walk itself must judge (a record running past the end of
    the file, the data's end, the footer); a chunk not looked at is decompressed by the
    walk when it gets there, as is one whose decompression failed (to the same error)."""

    DEPTH = 4
    BYTES = 32 << 20  # recorders write chunks of 1-4 MiB; some, of tens of MiB

    def __init__(self, mm: mmap.mmap, size: int, threads: int = 1) -> None:
        self.mm, self.size = mm, size
        self.pool = _pool(threads)
        self.at = len(MAGIC)  # the next record header to look at
        self.done = False
        # chunk body position -> (its records, their size)
        self.futures: dict[int, tuple[Future[bytes], int]] = {}

    def fill(self, pos: int) -> None:
        """Look ahead from ``pos`` (the walk's next record) for as many chunks as fit."""
        self.at = max(self.at, pos)
        while not self.done and len(self.futures) < self.DEPTH:
            if self.at + 9 > self.size:
                self.done = True
                break
            op, length = struct.unpack_from("<BQ", self.mm, self.at)
            end = self.at + 9 + length
            if end > self.size or op in (fs.OP_DATA_END, fs.OP_FOOTER):
                self.done = True
                break
            if op == fs.OP_CHUNK:
                body = self.at + 9
                usize = struct.unpack_from("<Q", self.mm, body + 16)[0] if length >= 24 else 0
                held = sum(n for _, n in self.futures.values())
                if self.futures and held + usize > self.BYTES:
                    break  # looked at again once the walk has taken some
                future = self.pool.submit(fs.decompress_chunk, self.mm, body, length)
                self.futures[body] = (future, usize)
            self.at = end

    def take(self, body: int, length: int) -> bytes:
        """The records of the chunk at ``body``; raises fs.ChunkError."""
        got = self.futures.pop(body, None)
        return got[0].result() if got else fs.decompress_chunk(self.mm, body, length)

    def close(self) -> None:
        """Drop what the walk did not reach (it stopped early, or its caller did)."""
        for future, _ in self.futures.values():
            future.cancel()
        self.futures.clear()


def walk(path: Path, raw: RawLog, threads: int = 1) -> Iterator[int]:
    """Walk a file's records into ``raw``, yielding after each chunk its start time;
    ``threads`` decompress the chunks ahead (:func:`threads_for`).

    Between yields the caller may take messages out of ``raw.pending`` (those of channels
    already defined) to decode them as it goes; at the end the rest is attached to the
    channels (``raw.finish``).
    """
    try:
        mm, size = fs.open_map(path)
    except (OSError, ValueError) as exc:
        raise UnreadableLogError(str(path), f"cannot be read: {exc}") from exc
    if mm[: len(MAGIC)] != MAGIC:
        raise UnreadableLogError(str(path), "not an MCAP file (bad magic)")
    raw.expected = fs.channel_message_counts(mm, size)
    raw.size = size
    ahead = _Ahead(mm, size, threads)
    try:
        yield from _records(raw, mm, size, ahead)
    finally:
        ahead.close()


def _records(raw: RawLog, mm: mmap.mmap, size: int, ahead: _Ahead) -> Iterator[int]:
    """:func:`walk`'s loop over the records of the mapped file."""
    pos = len(MAGIC)
    chunk: bytes | None = None
    chunk_start = 0
    flushed: int | None = None
    released = 0
    index: list[tuple[int, I64, I64]] = []
    lost_reason: str | None = None  # while the MessageIndex records of a bad chunk follow

    def flush() -> None:
        nonlocal chunk, flushed
        if chunk is not None:
            try:
                _take_chunk(raw, chunk, index)
            except (ValueError, struct.error, UnicodeDecodeError) as exc:
                raw.damaged = True
                raw.problems.append(f"chunk records malformed: {exc}")
            chunk = None
            flushed = chunk_start
        index.clear()

    while True:
        if pos + 9 > size:
            raw.truncated = True
            raw.stopped_at_byte = pos
            where = "with no footer" if pos == size else f"inside a record header at {pos}"
            raw.problems.append(f"file ends at byte {size} {where}")
            break
        op, length = struct.unpack_from("<BQ", mm, pos)
        body, end = pos + 9, pos + 9 + length
        if op not in _KNOWN_OPS and op != 0x80 and end > size:
            raw.damaged = True
            raw.stopped_at_byte = pos
            raw.problems.append(f"garbage record (opcode 0x{op:02x}) at byte {pos}: reading stops")
            break
        if end > size:
            raw.truncated = True
            raw.stopped_at_byte = pos
            raw.problems.append(f"record at byte {pos} runs past the end of the file ({size})")
            if op == fs.OP_CHUNK:
                flush()
                _recover_partial_chunk(raw, mm, pos, size)
            break
        try:
            if op == fs.OP_MESSAGE_INDEX:
                cid, times, offs = fs.message_index_entries(mm, body, length)
                if lost_reason is not None:
                    raw.lost_in_chunks[(cid, lost_reason)] += offs.size
                elif chunk is not None:
                    index.append((cid, times, offs))
                pos = end
                continue
            flush()
            if flushed is not None:
                _release(mm, released, pos)
                released = pos - pos % mmap.PAGESIZE
                ahead.fill(pos)  # decompressed (GIL released) while the last decodes
                raw.walked = pos
                yield flushed
                flushed = None
            lost_reason = None
            if op == fs.OP_CHUNK:
                try:
                    (chunk_start,) = struct.unpack_from("<Q", mm, body)
                    ahead.fill(end)
                    chunk = ahead.take(body, length)
                except fs.ChunkError as exc:
                    raw.damaged = True
                    lost_reason = f"damaged chunk at byte {pos}: {exc}"
                    raw.problems.append(lost_reason)
            elif op == fs.OP_MESSAGE:
                data = mm[body:end]
                cid, t, start, n = fs.loose_message(data, 0, length)
                raw.add_messages(
                    np.frombuffer(data, dtype=np.uint8),
                    np.asarray([cid], dtype=np.int64),
                    np.asarray([t], dtype=np.int64),
                    np.asarray([start], dtype=np.int64),
                    np.asarray([n], dtype=np.int64),
                )
            elif op in (fs.OP_SCHEMA, fs.OP_CHANNEL):
                _register(raw, op, mm, body)
            elif op == fs.OP_FOOTER:
                raw.saw_footer = True
                break
        except (ValueError, struct.error, UnicodeDecodeError) as exc:
            raw.damaged = True
            raw.problems.append(f"malformed record (opcode 0x{op:02x}) at byte {pos}: {exc}")
        pos = end
    flush()
    raw.walked = size
    if flushed is not None:
        yield flushed
    raw.finish()

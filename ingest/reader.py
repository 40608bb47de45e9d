"""Read one MCAP log: every record accounted for, every contract channel decoded.

The reader walks the file's records in order with the official ``mcap`` stream reader,
decompressing chunks itself so that one damaged chunk (bad CRC, does not decompress)
is skipped and counted instead of ending the read. A file cut off mid-record (a recorder
killed mid-write) keeps everything before the cut and says where reading stopped.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
from mcap.exceptions import McapError
from mcap.records import Channel, Chunk, DataEnd, Footer, Message, MessageIndex, Schema
from mcap.stream_reader import StreamReader, breakup_chunk

from . import wellknown as wk
from .decode import decode_channel, supported
from .errors import UnreadableLogError
from .schema import INGEST_REPORT, SCHEMAS, TOPIC_REPORT, Role
from .validate import check_features

_MAGIC = b"\x89MCAP0\r\n"


@dataclass(frozen=True)
class TopicStats:
    topic: str
    schema_name: str
    message_encoding: str
    role: Role | None
    messages_read: int
    messages_decoded: int
    messages_ignored: int
    messages_lost: int
    reasons: tuple[tuple[str, int], ...]


@dataclass(frozen=True)
class FileReport:
    """The account of one input file: read == decoded + ignored + lost."""

    source_file: str
    source_sha256: str
    messages_read: int
    messages_decoded: int
    messages_ignored: int
    messages_lost: int
    truncated: bool
    damaged: bool
    stopped_at_byte: int | None
    reader: str
    topics: tuple[TopicStats, ...]
    problems: tuple[str, ...] = ()

    def row(self, version: str) -> dict[str, Any]:
        return {
            "source_file": self.source_file,
            "source_sha256": self.source_sha256,
            "messages_read": self.messages_read,
            "messages_decoded": self.messages_decoded,
            "messages_ignored": self.messages_ignored,
            "messages_lost": self.messages_lost,
            "truncated": self.truncated,
            "damaged": self.damaged,
            "stopped_at_byte": self.stopped_at_byte,
            "reader": self.reader,
            "posetrail_version": version,
        }


@dataclass(frozen=True)
class IngestResult:
    tables: dict[Role, pa.Table]
    report: FileReport


def report_tables(reports: list[FileReport], version: str) -> tuple[pa.Table, pa.Table]:
    """The `ingest/` table (one row per file) and the per-topic accounting table."""
    files = pa.Table.from_pylist([r.row(version) for r in reports], schema=INGEST_REPORT)
    topics = pa.Table.from_pylist(
        [
            {
                "source_file": r.source_file,
                "topic": t.topic,
                "schema_name": t.schema_name,
                "message_encoding": t.message_encoding,
                "role": t.role.value if t.role else None,
                "messages_read": t.messages_read,
                "messages_decoded": t.messages_decoded,
                "messages_ignored": t.messages_ignored,
                "messages_lost": t.messages_lost,
                "reasons": "; ".join(f"{n}× {why}" for why, n in t.reasons),
            }
            for r in reports
            for t in r.topics
        ],
        schema=TOPIC_REPORT,
    )
    return files, topics


def sha256_of(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


@dataclass
class _ChannelBuf:
    channel: Channel
    log_times: list[int] = field(default_factory=list)
    payloads: list[bytes] = field(default_factory=list)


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


def _records(reader: StreamReader) -> Iterator[tuple[Any, int]]:
    stream = reader._stream  # position after each record, for stopped_at_byte
    for record in reader.records:
        yield record, stream.count


def scan(path: str | os.PathLike[str]) -> RawLog:
    """Walk a file's records; keep every message, count what could not be read."""
    path = Path(path)
    size = path.stat().st_size
    raw = RawLog()
    pending_lost: str | None = None  # reason, while MessageIndex records of a bad chunk follow
    with path.open("rb") as fh:
        if fh.read(len(_MAGIC)) != _MAGIC:
            raise UnreadableLogError(str(path), "not an MCAP file (bad magic)")
        fh.seek(0)
        reader = StreamReader(fh, emit_chunks=True, validate_crcs=False)
        position = len(_MAGIC)
        it = _records(reader)
        while True:
            try:
                record, position_after = next(it)
            except StopIteration:
                break
            except Exception as exc:  # cut off or garbage: keep what came before
                at_end = size - position < 64 * 1024 or isinstance(exc, EOFError)
                raw.truncated = raw.truncated or at_end or "EndOfFile" in type(exc).__name__
                raw.damaged = raw.damaged or not raw.truncated
                raw.stopped_at_byte = position
                raw.problems.append(
                    f"reading stopped at byte {position} of {size}: {type(exc).__name__} {exc}"
                )
                break
            position = position_after
            if isinstance(record, MessageIndex):
                if pending_lost is not None:
                    n = len(record.records)
                    raw.lost_in_chunks[(record.channel_id, pending_lost)] += n
                continue
            pending_lost = None
            if isinstance(record, Chunk):
                try:
                    inner = breakup_chunk(record, validate_crc=True)
                except (McapError, Exception) as exc:
                    raw.damaged = True
                    reason = f"damaged chunk at byte ~{position}: {type(exc).__name__}"
                    raw.problems.append(reason)
                    pending_lost = reason
                    continue
                for r in inner:
                    _take(raw, r)
                continue
            if isinstance(record, Footer):
                raw.saw_footer = True
            if isinstance(record, DataEnd):
                continue
            _take(raw, record)
    if not raw.saw_footer and not raw.truncated:
        raw.truncated = True
        raw.stopped_at_byte = position
        raw.problems.append(f"no footer: file ends at byte {position}")
    return raw


def _take(raw: RawLog, record: Any) -> None:
    if isinstance(record, Schema):
        raw.schemas.setdefault(record.id, record)
    elif isinstance(record, Channel):
        if record.id not in raw.channels:
            raw.channels[record.id] = _ChannelBuf(record)
    elif isinstance(record, Message):
        buf = raw.channels.get(record.channel_id)
        if buf is None:
            raw.orphans[record.channel_id] += 1
        else:
            buf.log_times.append(record.log_time)
            buf.payloads.append(record.data)


def read_log(path: str | os.PathLike[str]) -> IngestResult:
    """Ingest one MCAP file into canonical tables plus its account."""
    p = Path(path)
    if not p.exists():
        raise UnreadableLogError(str(p), "no such file")
    if p.is_dir():
        return _read_bag_dir(p)
    size = p.stat().st_size
    if size < len(_MAGIC):
        raise UnreadableLogError(str(p), f"too short to be MCAP ({size} bytes)")
    raw = scan(p)
    digest = sha256_of(p)

    parts: dict[Role, list[pa.Table]] = {role: [] for role in Role}
    topics: list[TopicStats] = []
    for buf in raw.channels.values():
        ch = buf.channel
        schema = raw.schemas.get(ch.schema_id)
        schema_name = schema.name if schema else ""
        role = wk.role_of(schema.encoding, schema.name) if schema else None
        n = len(buf.payloads)
        chunk_lost = {why: k for (cid, why), k in raw.lost_in_chunks.items() if cid == ch.id and k}
        reasons: Counter[str] = Counter(chunk_lost)
        decoded = ignored = lost = 0
        if role is None:
            ignored = n
            if n:
                reasons["ignored: no contract schema" if schema else "ignored: no schema"] += n
        elif not supported(ch.message_encoding):
            lost = n
            reasons[f"unsupported message encoding {ch.message_encoding!r}"] += n
        else:
            assert schema is not None
            got = decode_channel(
                role,
                ch.message_encoding,
                schema.name,
                schema.data,
                ch.topic,
                np.asarray(buf.log_times, dtype=np.int64),
                buf.payloads,
            )
            parts[role].append(got.table)
            lost = got.n_lost
            decoded = n - lost
            reasons.update(got.lost)
        lost += sum(chunk_lost.values())
        topics.append(
            TopicStats(
                topic=ch.topic,
                schema_name=schema_name,
                message_encoding=ch.message_encoding,
                role=role,
                messages_read=n + sum(chunk_lost.values()),
                messages_decoded=decoded,
                messages_ignored=ignored,
                messages_lost=lost,
                reasons=tuple(sorted(reasons.items(), key=lambda kv: -kv[1])),
            )
        )
    # Chunk losses on channels that were never defined anywhere readable.
    known = set(raw.channels)
    for (cid, why), k in raw.lost_in_chunks.items():
        if cid not in known:
            raw.orphans[cid] += 0
            topics.append(TopicStats(f"<channel {cid}>", "", "", None, k, 0, 0, k, ((why, k),)))
    for cid, k in raw.orphans.items():
        if k:
            topics.append(
                TopicStats(
                    f"<channel {cid}>", "", "", None, k, 0, 0, k, (("channel never defined", k),)
                )
            )
    tables = {role: _concat_sorted(role, chunks) for role, chunks in parts.items()}
    tables[Role.FEATURE], semantic_lost = check_features(tables)
    if semantic_lost:
        topics = [_move_to_lost(t, semantic_lost) for t in topics]
    report = FileReport(
        source_file=str(p),
        source_sha256=digest,
        messages_read=sum(t.messages_read for t in topics),
        messages_decoded=sum(t.messages_decoded for t in topics),
        messages_ignored=sum(t.messages_ignored for t in topics),
        messages_lost=sum(t.messages_lost for t in topics),
        truncated=raw.truncated,
        damaged=raw.damaged,
        stopped_at_byte=raw.stopped_at_byte,
        reader="stream",
        topics=tuple(topics),
        problems=tuple(raw.problems),
    )
    return IngestResult(tables, report)


def _concat_sorted(role: Role, chunks: list[pa.Table]) -> pa.Table:
    schema = SCHEMAS[role]
    if not chunks:
        return schema.empty_table()
    table = pa.concat_tables(chunks) if len(chunks) > 1 else chunks[0]
    order = np.argsort(table.column("log_time_ns").to_numpy(), kind="stable")
    return table.take(pa.array(order))


def _move_to_lost(t: TopicStats, lost: Counter[tuple[str, str]]) -> TopicStats:
    """Move rows that failed a cross-message check from decoded to lost, with reasons."""
    if t.role is not Role.FEATURE:
        return t
    mine = {why: k for (topic, why), k in lost.items() if topic == t.topic}
    if not mine:
        return t
    n = sum(mine.values())
    reasons = Counter(dict(t.reasons))
    reasons.update(mine)
    return dataclasses.replace(
        t,
        messages_decoded=t.messages_decoded - n,
        messages_lost=t.messages_lost + n,
        reasons=tuple(sorted(reasons.items(), key=lambda kv: -kv[1])),
    )


def bag_files(directory: Path) -> list[Path]:
    """The MCAP files of a rosbag2 directory (``metadata.yaml`` beside them), in order."""
    if not (directory / "metadata.yaml").is_file():
        raise UnreadableLogError(
            str(directory), "is a directory without metadata.yaml, not a ROS 2 bag"
        )
    files = sorted(directory.glob("*.mcap"))
    if not files:
        kinds = sorted({f.suffix for f in directory.iterdir() if f.is_file()} - {".yaml"})
        hint = (
            " (a sqlite3 bag: convert it to MCAP with `ros2 bag convert`)"
            if ".db3" in kinds
            else ""
        )
        raise UnreadableLogError(str(directory), f"ROS 2 bag holds no .mcap file{hint}")
    return files


def _read_bag_dir(directory: Path) -> IngestResult:
    """A rosbag2 directory: its MCAP files read in order and accounted as one log."""
    results = [read_log(f) for f in bag_files(directory)]
    if len(results) == 1:
        only = results[0]
        return IngestResult(
            only.tables, dataclasses.replace(only.report, source_file=str(directory))
        )
    tables = {role: _concat_sorted(role, [r.tables[role] for r in results]) for role in Role}
    digest = hashlib.sha256("".join(r.report.source_sha256 for r in results).encode()).hexdigest()
    reports = [r.report for r in results]
    stopped = [r.stopped_at_byte for r in reports if r.stopped_at_byte is not None]
    report = FileReport(
        source_file=str(directory),
        source_sha256=digest,
        messages_read=sum(r.messages_read for r in reports),
        messages_decoded=sum(r.messages_decoded for r in reports),
        messages_ignored=sum(r.messages_ignored for r in reports),
        messages_lost=sum(r.messages_lost for r in reports),
        truncated=any(r.truncated for r in reports),
        damaged=any(r.damaged for r in reports),
        stopped_at_byte=stopped[0] if stopped else None,
        reader="rosbag2",
        topics=tuple(t for r in reports for t in r.topics),
        problems=tuple(f"{Path(r.source_file).name}: {p}" for r in reports for p in r.problems),
    )
    return IngestResult(tables, report)

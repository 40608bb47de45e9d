"""Read one MCAP log: every record accounted for, every contract channel decoded.

The reader walks the file's records in order (:mod:`ingest.walk`: one damaged chunk is
skipped and counted instead of ending the read; a file cut off mid-record keeps
everything before the cut and says where reading stopped), decodes each channel's
messages in batches as they come, cuts the log into segments at part starts and
accounts for every message: decoded, ignored or lost, and why.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import hashlib
import os
import re
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pyarrow as pa
import pyarrow.compute as pc
from mcap.records import Channel, Schema

from . import wellknown as wk
from .arrowbuild import empty_table, int64_values, numbers, table_from_rows
from .decode import Decoded, decode_channel, supported
from .errors import UnreadableLogError
from .mapped import MAPPED_FEATURES, MappedDecoder
from .mapping import LogMapping
from .resolve import Resolver
from .schema import INGEST_REPORT, SCHEMAS, TOPIC_REPORT, Role
from .validate import check_features
from .walk import MAGIC, Piece, RawLog, threads_for, walk

I64 = npt.NDArray[np.int64]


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
    # Messages that went through the per-message decoder rather than a columnar one.
    messages_slow_path: int = 0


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
            "problems": "; ".join(self.problems),
        }


@dataclass(frozen=True)
class IngestResult:
    tables: dict[Role, pa.Table]
    report: FileReport


def report_tables(reports: list[FileReport], version: str) -> tuple[pa.Table, pa.Table]:
    """The `ingest/` table (one row per file) and the per-topic accounting table."""
    files = table_from_rows([r.row(version) for r in reports], INGEST_REPORT)
    topics = table_from_rows(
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
                "messages_slow_path": t.messages_slow_path,
            }
            for r in reports
            for t in r.topics
        ],
        TOPIC_REPORT,
    )
    return files, topics


def sha256_of(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


@dataclass
class _Account:
    """What became of one channel's messages, fed chunk by chunk."""

    channel: Channel
    schema: Schema | None
    role: Role | None
    read: int = 0
    lost: int = 0
    ignored: int = 0
    slow: int = 0  # messages decoded one by one
    reasons: Counter[str] = field(default_factory=Counter)
    decoder: MappedDecoder | None = None  # a channel selected by the mapping
    ignore_reason: str | None = None
    # A mapped log's CDR TF channel: its messages go to the resolver's tree (Resolver.tf_sink)
    tf_sink: Callable[[list[Piece], str], tuple[Counter[str], list[Piece]]] | None = None

    @property
    def defers(self) -> bool:
        """Whether this channel's messages may wait and be decoded many chunks at once:
        a decoded channel other than TRANSFORMS (a TF channel feeds the tree it is read
        into, or its columnar reader works chunk by chunk) whose rows can be bounded."""
        return (
            self.role is not None
            and self.role is not Role.TRANSFORM
            and self.schema is not None
            and self.tf_sink is None
            and supported(self.channel.message_encoding)
            and (self.role is not Role.JOINT_STATE or self._joint_bytes() is not None)
        )

    def row_bound(self, messages: int, payload_bytes: int) -> int:
        """The most rows of a high-rate role these messages can decode to (0 for the other
        roles): one a TCP pose message, one a joint per so many payload bytes."""
        if self.role is Role.TCP_POSE:
            return messages
        if self.role is Role.JOINT_STATE:
            per = self._joint_bytes()
            return payload_bytes // per if per else payload_bytes
        return 0

    def _joint_bytes(self) -> int | None:
        """Payload bytes a JointState row takes at least: a name and a position. CDR: a
        string (4+ bytes) and a float64 when the schema says so (the per-message decoder
        follows the file's schema), else an element of 1+ byte each; JSON: an object with
        both keys (24+); protobuf: a repeated message (2+, proto3 omits defaults)."""
        encoding = self.channel.message_encoding
        if encoding == wk.ENCODING_CDR and self.schema is not None:
            return 12 if _standard_joint_fields(self.schema.data) else 2
        return {wk.ENCODING_JSON: 12, wk.ENCODING_PROTOBUF: 2}.get(encoding)

    @classmethod
    def for_channel(
        cls, raw: RawLog, channel: Channel, mapping: LogMapping | None = None
    ) -> _Account:
        schema = raw.schemas.get(channel.schema_id)
        entry = mapping.channel_for(channel.topic, schema.name) if mapping and schema else None
        if entry is not None and schema is not None:
            decoder = MappedDecoder(
                entry, channel.message_encoding, schema.name, schema.data, channel.topic
            )
            return cls(channel, schema, entry.role, decoder=decoder)
        role = wk.role_of(schema.encoding, schema.name) if schema else None
        frames = mapping.frames if mapping else None
        if role is Role.TCP_POSE and frames is not None and frames.tcp is not None:
            why = f"ignored: the TCP comes from the TF tree ({frames.world} → {frames.tcp})"
            return cls(channel, schema, None, ignore_reason=why)
        return cls(channel, schema, role)

    @property
    def schema_name(self) -> str:
        return self.schema.name if self.schema else ""

    def feed(self, pieces: list[Piece]) -> pa.Table | None:
        """Account for these messages; the decoded rows, if the channel has a role."""
        n = sum(p[1].size for p in pieces)
        if n == 0:
            return None
        self.read += n
        if self.role is None or self.schema is None:
            self.ignored += n
            why = self.ignore_reason or (
                "ignored: no contract schema" if self.schema else "ignored: no schema"
            )
            self.reasons[why] += n
            return None
        if not supported(self.channel.message_encoding):
            self.lost += n
            self.reasons[f"unsupported message encoding {self.channel.message_encoding!r}"] += n
            return None
        if self.tf_sink is not None and self.channel.message_encoding == wk.ENCODING_CDR:
            lost, pieces = self.tf_sink(pieces, self.channel.topic)
            self.lost += sum(lost.values())
            self.reasons.update(lost)
            if not pieces:  # the rest (irregular messages) are decoded one by one below
                return None
        if self.decoder is not None:
            before = self.decoder.one_by_one
            decoded = self.decoder.decode(pieces)
            return self._count_mapped(decoded, self.decoder.one_by_one - before)
        return self._count(self._decode(pieces))

    def feed_batch(self, groups: Sequence[list[Piece]]) -> pa.Table | None:
        """Account for the messages of several chunks at once (``groups``: each chunk's
        pieces, in file order), decoded in one call: the rows, counts and reasons of
        ``feed`` of each group in turn. A reason's place in the report (among reasons of
        the same count) is where it first came: a batch that brings two or more reasons
        new to the channel, whose order the one call does not tell, is decoded chunk by
        chunk instead (damaged logs only, and seldom twice on one channel)."""
        assert self.defers
        pieces = [p for g in groups for p in g if p[1].size]
        if len(pieces) <= 1:
            return _concat_some([self.feed(g) for g in groups])
        merged = merge_pieces(pieces)
        n = merged[1].size
        if self.decoder is not None:
            saved = _snapshot(self.decoder)
            before = self.decoder.one_by_one
            table, lost, ignored = self.decoder.decode([merged])
            if len({*lost, *ignored} - self.reasons.keys()) > 1:
                self.decoder = saved
                return _concat_some([self.feed(g) for g in groups])
            self.read += n
            return self._count_mapped((table, lost, ignored), self.decoder.one_by_one - before)
        got = self._decode(pieces, merged)
        if len(got.lost.keys() - self.reasons.keys()) > 1:
            return _concat_some([self.feed(g) for g in groups])
        self.read += n
        return self._count(got)

    def _decode(self, pieces: list[Piece], merged: Piece | None = None) -> Decoded:
        assert self.role is not None and self.schema is not None
        return decode_channel(
            self.role,
            self.channel.message_encoding,
            self.schema.name,
            self.schema.data,
            self.channel.topic,
            pieces,
            merged=merged,
        )

    def _count(self, got: Decoded) -> pa.Table:
        """The rows of one decode call, its losses and slow-path messages counted."""
        self.lost += got.n_lost
        self.slow += got.slow
        self.reasons.update(got.lost)
        return got.table

    def _count_mapped(
        self, decoded: tuple[pa.Table, Counter[str], Counter[str]], slow: int
    ) -> pa.Table:
        """The same for a mapped channel's decoder (its losses and its ignored rows)."""
        table, lost, ignored = decoded
        self.slow += slow
        self.lost += sum(lost.values())
        self.ignored += sum(ignored.values())
        self.reasons.update(lost)
        self.reasons.update(ignored)
        return table


_HIGH_RATE = (Role.TCP_POSE, Role.JOINT_STATE)

# ----------------------------------------------------------------- decoding in batches
# A channel's messages wait, a chunk's pieces after another, and are decoded in one call
# once it holds BATCH_MESSAGES messages or BATCH_BYTES bytes of buffers, when a segment
# decision needs them, and at the end: the columnar decoders' cost is mostly per call
# for the low-rate channels (a handful of part events a chunk), so these are decoded a
# few times a segment instead of once a chunk.
BATCH_MESSAGES = 65_536
BATCH_BYTES = 4 << 20
# A piece whose payloads take under 1/_SPARSE of its chunk's buffer is copied out as it
# waits (the chunk is then free once the other channels are done with it).
_SPARSE = 8
_PAD = 256  # zero bytes after the payloads of a buffer merge_pieces makes
_FEW = 256  # messages merged one slice each (numpy's calls cost more for so few)


def merge_pieces(pieces: Sequence[Piece]) -> Piece:
    """The messages of ``pieces`` in one piece, in order, over one new buffer: each
    piece's payloads as rows of its longest payload's width (each row holding the bytes
    that follow its payload in the piece's buffer, as there), or the span from its first
    payload to the end of its last where that is smaller; zeros after the last."""
    if sum(p[1].size for p in pieces) <= _FEW:
        return _merge_few(pieces)
    plans: list[tuple[int, int, int]] = []  # (row width or 0 for the span, span start, size)
    total = 0
    for buf, starts, lengths, _ in pieces:
        if starts.size == 0:
            plans.append((0, 0, 0))
            continue
        width = int(lengths.max())
        lo, hi = int(starts.min()), int((starts + lengths).max())
        rows = starts.size * width
        if width > 0 and rows < hi - lo and int(starts.max()) + width <= buf.size:
            plans.append((width, lo, rows))
            total += rows
        else:
            plans.append((0, lo, hi - lo))
            total += hi - lo
    out = np.empty(total + _PAD, dtype=np.uint8)
    out[total:] = 0
    at = 0
    new_starts: list[I64] = []
    for (buf, starts, _, _), (width, lo, size) in zip(pieces, plans, strict=True):
        if width:
            # every window of ``width`` bytes as one item: one memcpy a row (fastscan)
            windows = np.ndarray(
                shape=(buf.size - width + 1,),
                dtype=np.dtype((np.void, width)),
                buffer=buf,
                strides=(1,),
            )
            out[at : at + size].view(windows.dtype)[:] = windows[starts]  # (np.take: 300x)
            new_starts.append(at + np.arange(starts.size, dtype=np.int64) * width)
        else:
            out[at : at + size] = buf[lo : lo + size]
            new_starts.append(starts - (lo - at))
        at += size
    return (
        out,
        np.concatenate(new_starts) if new_starts else np.empty(0, np.int64),
        np.concatenate([p[2] for p in pieces]),
        np.concatenate([p[3] for p in pieces]),
    )


def _merge_few(pieces: Sequence[Piece]) -> Piece:
    """:func:`merge_pieces` of a few payloads (a chunk's part events): a slice each, as
    rows of the longest payload's width (zeros past the end of a piece's buffer)."""
    out = bytearray()
    at: list[int] = []
    for buf, starts, lengths, _ in pieces:
        if starts.size == 0:
            continue
        width = int(lengths.max())
        view = buf.data
        for s in starts.tolist():
            at.append(len(out))
            row = view[s : s + width]
            out += row
            if len(row) < width:
                out += bytes(width - len(row))
    out += bytes(_PAD)
    return (
        np.frombuffer(out, dtype=np.uint8),
        np.asarray(at, dtype=np.int64),
        np.concatenate([p[2] for p in pieces]),
        np.concatenate([p[3] for p in pieces]),
    )


def _significant(text: str) -> list[str]:
    lines = (re.sub(r"#.*", "", line).strip() for line in text.splitlines())
    return [" ".join(line.split()) for line in lines if line]


@functools.lru_cache(maxsize=64)
def _standard_joint_fields(schema_data: bytes) -> bool:
    """Whether a JointState schema declares ``string[] name`` and ``float64[] position``
    (its own section, before any ``====`` of the definitions it uses)."""
    try:
        text = schema_data.decode("utf-8")
    except UnicodeDecodeError:
        return False
    own = _significant(re.split(r"^=+\s*$", text, maxsplit=1, flags=re.M)[0])
    return "string[] name" in own and "float64[] position" in own


def _snapshot(obj: Any) -> Any:
    """A copy of a decoder's state (a dataclass), its containers copied one level down."""
    saved = copy.copy(obj)
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if isinstance(value, dict | list | set):
            setattr(saved, f.name, copy.copy(value))
    return saved


def _concat_some(tables: list[pa.Table | None]) -> pa.Table | None:
    kept = [t for t in tables if t is not None and t.num_rows]
    if not kept:
        return next((t for t in tables if t is not None), None)
    return pa.concat_tables(kept) if len(kept) > 1 else kept[0]


@dataclass
class _Waiting:
    """One channel's messages not decoded yet: per chunk, the chunk's number, the
    channel's place among that chunk's channels, and its pieces."""

    groups: list[tuple[int, int, list[Piece]]] = field(default_factory=list)
    messages: int = 0
    held: int = 0  # bytes of the buffers the pieces keep
    rows: int = 0  # the most high-rate rows they can decode to

    def add(self, acc: _Account, chunk: int, place: int, pieces: list[Piece]) -> None:
        kept: list[Piece] = []
        for piece in pieces:
            n = piece[1].size
            if n == 0:
                continue
            payload = int(piece[2].sum())
            held = piece
            if payload * _SPARSE <= piece[0].size:
                held = merge_pieces([piece])  # a few payloads: copied out of the chunk
            self.held += held[0].size
            self.messages += n
            self.rows += acc.row_bound(n, payload)
            kept.append(held)
        if kept:
            self.groups.append((chunk, place, kept))

    @property
    def full(self) -> bool:
        return self.messages >= BATCH_MESSAGES or self.held >= BATCH_BYTES


class LogReader:
    """One log read as a sequence of segments, each cut just before a part's start.

    ``segments()`` yields canonical tables holding the rows of each segment (programs
    and transforms included once, where they were logged: a consumer that needs the
    latest program keeps those itself). With ``segment_rows`` set, a segment is closed
    once that many high-rate rows (TCP poses, joint states) are waiting and a part has
    started since the last cut, so memory holds one segment's columns, not the log's.
    The cut time is never after the start time of the chunk just read: with chunks in
    log-time order, as recorders write them, no row of a later chunk belongs before it.
    After the last segment, ``report`` holds the account of the whole file.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        segment_rows: int | None = None,
        mapping: LogMapping | None = None,
        sha256: str | None = None,
        cores: int | None = None,
    ) -> None:
        """``sha256``: the file's digest when the caller has computed it already (a
        batch hashes every log first, to skip the current ones). ``cores``: what the
        read may use (its chunks decompressed on up to two threads; None: the
        machine's cores)."""
        p = Path(path)
        if not p.exists():
            raise UnreadableLogError(str(p), "no such file")
        if not p.is_dir():
            size = p.stat().st_size
            if size < len(MAGIC):
                raise UnreadableLogError(str(p), f"too short to be MCAP ({size} bytes)")
        self.path = p
        self.threads = threads_for(cores)
        self.segment_rows = segment_rows
        self.mapping = mapping if mapping else None
        self.report: FileReport | None = None
        self.n_segments = 0
        # True from the moment the last segment is handed out (a consumer may finish early)
        self.last_segment = False
        # Known before any segment, so that outputs can be keyed by it as they are written.
        if sha256 is None:
            sha256 = sha256_of(p) if not p.is_dir() else _bag_digest(bag_files(p))
        self.sha256 = sha256

    def segments(self) -> Iterator[dict[Role, pa.Table]]:
        if self.path.is_dir():
            whole = _read_bag_dir(self.path, self.mapping)
            self.report = whole.report
            self.n_segments = 1
            self.last_segment = True
            yield whole.tables
            return
        accounts: dict[int, _Account] = {}
        pending: dict[Role, list[pa.Table]] = {role: [] for role in Role}
        semantic_lost: Counter[tuple[str, str]] = Counter()
        raw = RawLog()
        mapping = self.mapping
        resolver = Resolver(mapping) if mapping is not None else None
        mapped: list[pa.Table] = []  # mapped features, resolved segment by segment

        def open_account(cid: int, pieces: list[Piece]) -> _Account:
            acc = accounts.get(cid)
            if acc is None:
                channel = raw.channels[cid].channel
                acc = accounts[cid] = _Account.for_channel(raw, channel, mapping)
                if acc.role is Role.TCP_POSE and channel.message_encoding == "json":
                    from . import jsonscan  # JSON logs only

                    jsonscan.hint(channel.topic, raw.expected.get(cid))  # numba or not
                if resolver is not None and acc.role is Role.TRANSFORM and acc.decoder is None:
                    acc.tf_sink = resolver.tf_sink
                    # room for the channel's samples at once: the summary's count, else
                    # a guess from the share of the file walked so far
                    n = raw.expected.get(cid) or _guess_total(raw, sum(p[1].size for p in pieces))
                    resolver.expected[channel.topic] = resolver.expected.get(channel.topic, 0) + n
            return acc

        def keep(acc: _Account, table: pa.Table | None) -> None:
            if table is None or acc.role is None or not table.num_rows:
                return
            if acc.decoder is not None and acc.role is Role.FEATURE:
                mapped.append(table)
            else:
                pending[acc.role].append(table)

        def account(cid: int, pieces: list[Piece]) -> None:
            acc = open_account(cid, pieces)
            keep(acc, acc.feed(pieces))

        # Messages not decoded yet, by channel; a channel's rows go to ``mapped`` (mapped
        # features) or to ``pending[role]``: its destination, as ``keep`` says.
        waiting: dict[int, _Waiting] = {}

        def destination(acc: _Account) -> Role | None:
            return None if acc.decoder is not None and acc.role is Role.FEATURE else acc.role

        def decode_waiting(where: Role | None) -> None:
            """Decode the waiting messages of every channel whose rows go ``where``. One
            channel: one call. Two or more: chunk by chunk, in the order of the walk, so
            that their tables come in the order they always did (rows of the same log
            time from two channels keep that order through the sort)."""
            cids = [c for c, w in waiting.items() if w.groups and destination(accounts[c]) == where]
            if not cids:
                return
            if len(cids) == 1:
                acc = accounts[cids[0]]
                keep(acc, acc.feed_batch([g for _, _, g in waiting[cids[0]].groups]))
            else:
                chunks = [(k, at, c, g) for c in cids for k, at, g in waiting[c].groups]
                for _, _, c, group in sorted(chunks, key=lambda x: (x[0], x[1])):
                    keep(accounts[c], accounts[c].feed(group))
            for c in cids:
                waiting[c] = _Waiting()

        def decode_all() -> None:
            for where in {destination(accounts[c]) for c, w in waiting.items() if w.groups}:
                decode_waiting(where)

        def rows_waiting() -> tuple[int, int]:
            """(high-rate rows decoded and pending, the most rows the waiting messages of
            high-rate channels can add)."""
            decoded = sum(t.num_rows for role in _HIGH_RATE for t in pending[role])
            bound = sum(w.rows for w in waiting.values())
            return decoded, decoded + bound

        def emit(cut: int | None) -> dict[Role, pa.Table]:
            out: dict[Role, pa.Table] = {}
            for role in Role:
                table = _concat_sorted(role, pending[role])
                times = int64_values(table.column("log_time_ns"))
                late = int(np.count_nonzero(times < last_cut))
                if late:  # chunks far out of log-time order: say so, keep the rows
                    raw.problems.append(
                        f"{late} {role.value} row(s) arrived after the segment cut at"
                        f" {last_cut} ns (chunks out of log-time order); kept in the next"
                        " segment, where a part window may not reach them"
                    )
                if cut is None:
                    out[role], pending[role] = table, []
                    continue
                k = int(np.searchsorted(times, cut, side="left"))
                out[role] = table.slice(0, k)
                pending[role] = [table.slice(k)] if k < table.num_rows else []
            if resolver is not None:
                here = _split_mapped(mapped, cut)
                ahead = pending[Role.TRANSFORM]
                lo = None if last_cut == -(2**63) else last_cut
                semantic_lost.update(
                    resolver.resolve(
                        out,
                        here,
                        lo=lo,
                        cut=cut,
                        ahead_tf=pa.concat_tables(ahead) if ahead else None,
                    )
                )
            out[Role.FEATURE], lost = check_features(out)
            semantic_lost.update(lost)
            self.n_segments += 1
            return out

        last_cut = -(2**63)
        chunk = 0
        for chunk_start in walk(self.path, raw, self.threads):
            # Decode as we go, so that memory holds decoded columns, not chunk bytes: a
            # few chunks' worth of messages wait at most (the low-rate channels' copied out
            # of their chunks), decoded in one call a channel.
            chunk += 1
            for place, cid in enumerate([c for c in raw.pending if c in raw.channels]):
                pieces = raw.pending.pop(cid)
                acc = open_account(cid, pieces)
                if not acc.defers:
                    keep(acc, acc.feed(pieces))
                    continue
                w = waiting.setdefault(cid, _Waiting())
                w.add(acc, chunk, place, pieces)
                if w.full:
                    decode_waiting(destination(acc))
            if self.segment_rows is None:
                continue
            # The cut is decided as if every chunk were decoded as it comes: only once the
            # rows waiting could reach segment_rows are they decoded and counted.
            decoded, most = rows_waiting()
            if most < self.segment_rows:
                continue
            decode_waiting(Role.TCP_POSE)
            decode_waiting(Role.JOINT_STATE)
            decoded, _ = rows_waiting()
            if decoded < self.segment_rows:
                continue
            decode_waiting(Role.PART_EVENT)
            cut = _latest_start(pending[Role.PART_EVENT], last_cut, chunk_start)
            if cut is not None:
                decode_all()
                yield emit(cut)
                last_cut = cut
        decode_all()
        for cid, buf in raw.channels.items():
            account(cid, buf.pieces)
            buf.pieces = []
        final = emit(None)
        self.last_segment = True
        yield final
        del final
        if resolver is not None:
            raw.problems.extend(resolver.problems)
        self.report = _file_report(self.path, self.sha256, raw, accounts, semantic_lost)

    def read(self) -> IngestResult:
        """All segments as one set of tables (the whole log in memory)."""
        parts: dict[Role, list[pa.Table]] = {role: [] for role in Role}
        for segment in self.segments():
            for role, table in segment.items():
                parts[role].append(table)
        assert self.report is not None
        tables = {role: _concat_sorted(role, chunks) for role, chunks in parts.items()}
        return IngestResult(tables, self.report)


def _guess_total(raw: RawLog, seen: int) -> int:
    """A channel's messages in the whole file, from the ``seen`` ones in the part walked
    (a capacity hint for a file without a summary; a quarter more, for uneven chunks)."""
    share = raw.walked / raw.size if raw.size else 1.0
    return int(seen / max(share, 1e-3) * 1.25)


def _latest_start(events: list[pa.Table], after: int, not_after: int) -> int | None:
    """The log time of the latest part start in (after, not_after], if any."""
    best: int | None = None
    for table in events:
        if table.num_rows == 0:
            continue
        t = int64_values(table.column("log_time_ns"))
        is_start = pc.equal(table.column("event"), wk.EVENT_START).to_numpy(zero_copy_only=False)
        ok = is_start & (t > after) & (t <= not_after)
        if ok.any():
            candidate = int(t[ok].max())
            best = candidate if best is None else max(best, candidate)
    return best


def _file_report(
    path: Path,
    digest: str,
    raw: RawLog,
    accounts: dict[int, _Account],
    semantic_lost: Counter[tuple[str, str]],
) -> FileReport:
    topics: list[TopicStats] = []
    for cid, buf in raw.channels.items():
        acc = accounts.get(cid) or _Account.for_channel(raw, buf.channel)
        chunk_lost = {why: k for (c, why), k in raw.lost_in_chunks.items() if c == cid and k}
        acc.reasons.update(chunk_lost)
        n_chunk_lost = sum(chunk_lost.values())
        topics.append(
            TopicStats(
                topic=acc.channel.topic,
                schema_name=acc.schema_name,
                message_encoding=acc.channel.message_encoding,
                role=acc.role,
                messages_read=acc.read + n_chunk_lost,
                messages_decoded=acc.read - acc.lost - acc.ignored,
                messages_ignored=acc.ignored,
                messages_lost=acc.lost + n_chunk_lost,
                reasons=tuple(sorted(acc.reasons.items(), key=lambda kv: -kv[1])),
                messages_slow_path=acc.slow,
            )
        )
    # Chunk losses on channels that were never defined anywhere readable.
    known = set(raw.channels)
    for (cid, why), k in raw.lost_in_chunks.items():
        if cid not in known:
            topics.append(TopicStats(f"<channel {cid}>", "", "", None, k, 0, 0, k, ((why, k),)))
    for cid, k in raw.orphans.items():
        if k:
            topics.append(
                TopicStats(
                    f"<channel {cid}>", "", "", None, k, 0, 0, k, (("channel never defined", k),)
                )
            )
    if semantic_lost:
        topics = [_move_to_lost(t, semantic_lost) for t in topics]
    return FileReport(
        source_file=str(path),
        source_sha256=digest,
        messages_read=sum(t.messages_read for t in topics),
        messages_decoded=sum(t.messages_decoded for t in topics),
        messages_ignored=sum(t.messages_ignored for t in topics),
        messages_lost=sum(t.messages_lost for t in topics),
        truncated=raw.truncated,
        damaged=raw.damaged,
        stopped_at_byte=raw.stopped_at_byte,
        reader="mmap",
        topics=tuple(topics),
        problems=tuple(raw.problems),
    )


def read_log(
    path: str | os.PathLike[str], mapping: LogMapping | None = None, *, cores: int | None = None
) -> IngestResult:
    """Ingest one MCAP file (or rosbag2 directory) into canonical tables plus its account;
    ``mapping`` maps a cell's own channels and frames (``ingest.mapping``); ``cores`` as
    :class:`LogReader`'s."""
    return LogReader(path, mapping=mapping, cores=cores).read()


def _split_mapped(mapped: list[pa.Table], cut: int | None) -> pa.Table:
    """The mapped feature rows before ``cut`` (all of them when None); the rest stay."""
    if not mapped:
        return MAPPED_FEATURES.empty_table()
    table = pa.concat_tables(mapped).sort_by("log_time_ns")
    mapped.clear()
    if cut is None:
        return table
    k = int(np.searchsorted(table.column("log_time_ns").to_numpy(), cut, side="left"))
    if k < table.num_rows:
        mapped.append(table.slice(k))
    return table.slice(0, k)


def _concat_sorted(role: Role, chunks: list[pa.Table]) -> pa.Table:
    schema = SCHEMAS[role]
    if not chunks:
        return empty_table(schema)
    table = pa.concat_tables(chunks) if len(chunks) > 1 else chunks[0]
    t = int64_values(table.column("log_time_ns"))
    if t.size < 2 or bool(np.all(t[1:] >= t[:-1])):
        return table  # already in log-time order: the usual case, nothing to move
    order = np.argsort(t, kind="stable")
    return table.take(numbers(order, pa.int64()))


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


def _bag_digest(files: list[Path], results: list[IngestResult] | None = None) -> str:
    """A bag's identity: its one file's sha256, or the sha256 of its files' digests."""
    digests = (
        [r.report.source_sha256 for r in results] if results else [sha256_of(f) for f in files]
    )
    if len(digests) == 1:
        return digests[0]
    return hashlib.sha256("".join(digests).encode()).hexdigest()


def _read_bag_dir(directory: Path, mapping: LogMapping | None = None) -> IngestResult:
    """A rosbag2 directory: its MCAP files read in order and accounted as one log."""
    results = [read_log(f, mapping) for f in bag_files(directory)]
    if len(results) == 1:
        only = results[0]
        return IngestResult(
            only.tables, dataclasses.replace(only.report, source_file=str(directory))
        )
    tables = {role: _concat_sorted(role, [r.tables[role] for r in results]) for role in Role}
    digest = _bag_digest([Path(r.report.source_file) for r in results], results)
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

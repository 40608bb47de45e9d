"""One log through the whole path: ingest → correct → Parquet store → rerun recording."""

from __future__ import annotations

import hashlib
import json
import logging
import os
import sys
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import asdict, dataclass, is_dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from ingest.child import ChildReader
from ingest.errors import IngestError
from ingest.reader import FileReport, LogReader, report_tables
from ingest.schema import Role
from ingest.spawn import CHILD_READER_BYTES
from replay.worker import RecordingWorker

from . import __version__
from .store import KIND_RUN, open_store, safe_name

if TYPE_CHECKING:  # correct and controllers are imported by process_log, when it runs:
    # `posetrail ingest` (ingest_only) needs neither the solvers nor the controllers.
    from correct import CorrectConfig, CorrectResult
    from ingest.mapping import LogMapping

    from .controllers import ProgramFiles

log = logging.getLogger(__name__)

DATASETS = ("parts", "features", "programs", "path")


# Settings that bound memory or speed but never change a result: not part of the hash,
# so tuning them does not make every log in a store look out of date.
_NOT_HASHED = frozenset({"path_chunk_elements"})


def config_hash(config: CorrectConfig) -> str:
    """A stable hash of everything that changes the results."""

    def plain(value: Any) -> Any:
        if is_dataclass(value) and not isinstance(value, type):
            return {k: plain(v) for k, v in asdict(value).items()}
        if isinstance(value, tuple | list):
            return [plain(v) for v in value]
        if hasattr(value, "value"):
            return value.value
        return value

    settings = {k: v for k, v in plain(config).items() if k not in _NOT_HASHED}
    text = json.dumps({"version": __version__, "config": settings}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


@dataclass(frozen=True)
class LogOutcome:
    source: Path
    report: FileReport
    result: CorrectResult
    recording: Path | None
    status_counts: dict[str, int]


def _status_counts(parts: pa.Table) -> dict[str, int]:
    from correct.schema import Status

    counts = {s.value: 0 for s in Status}
    for value in parts.column("status").to_pylist():
        counts[value] = counts.get(value, 0) + 1
    return counts


# High-rate rows (TCP poses, joint states) a segment may gather before it is corrected
# and written: about 30 minutes of a 250 Hz cell, ~60 MB of columns.
SEGMENT_ROWS = 500_000
# Executed samples per part kept for the recording (the full path stays in Parquet).
DISPLAY_POINTS_PER_PART = 300
_DISPLAY_COLUMNS = ("part_id", "part_seq", "log_time_ns", "x_mm", "y_mm", "z_mm", "deviation_mm")


def _shift_seq(table: pa.Table, offset: int) -> pa.Table:
    if offset == 0:
        return table
    i = table.schema.get_field_index("part_seq")
    shifted = pc.add(table.column(i), pa.scalar(offset, pa.int64()))
    return table.set_column(i, table.schema.field(i), shifted)


def _decimate(path: pa.Table, per_part: int) -> pa.Table:
    """At most ``per_part`` executed samples per part, first and last kept, evenly spaced."""
    table = path.select(list(_DISPLAY_COLUMNS))
    if table.num_rows == 0:
        return table
    seq = table.column("part_seq").to_numpy()
    order = np.lexsort((table.column("log_time_ns").to_numpy(), seq))
    seq = seq[order]
    first = np.r_[0, np.flatnonzero(np.diff(seq)) + 1]
    counts = np.diff(np.r_[first, seq.size])
    rank = np.arange(seq.size) - np.repeat(first, counts)
    n = np.repeat(counts, counts)
    step = np.maximum(1, np.ceil(n / per_part)).astype(np.int64)
    keep = (rank % step == 0) | (rank == n - 1)
    return table.take(pa.array(order[keep]))


def _concat(tables: list[pa.Table], schema: pa.Schema) -> pa.Table:
    return pa.concat_tables(tables) if tables else schema.empty_table()


_T = TypeVar("_T")
_S = TypeVar("_S")


def _in_child(source: Path, workers: int) -> bool:
    return workers > 1 and source.is_file() and source.stat().st_size >= CHILD_READER_BYTES


# The tables a run uses (the joint states are decoded and accounted for, not used).
_RUN_ROLES = frozenset(Role) - {Role.JOINT_STATE}


def _reader(
    source: Path,
    segment_rows: int | None,
    mapping: LogMapping | None,
    sha256: str | None,
    workers: int,
    roles: frozenset[Role] | None = None,
) -> LogReader | ChildReader:
    """The log's reader: in this process, or with a spare core and a big log, a child
    (the one :func:`start_reading` started for it, if it did) that hands over the tables
    of ``roles`` only (None: all)."""
    for i, (key, early) in enumerate(_early):
        if key == _early_key(source, segment_rows, mapping, roles) and sha256 == early.sha256:
            del _early[i]
            return early
    if _in_child(source, workers):
        return ChildReader(
            source,
            segment_rows=segment_rows,
            mapping=mapping,
            sha256=sha256,
            cores=workers,
            roles=roles,
        )
    return LogReader(
        source, segment_rows=segment_rows, mapping=mapping, sha256=sha256, cores=workers
    )


# Readers started before their log was hashed, with what they read: (the file, the
# segment rows, the mapping's id, the roles handed over), until process_log takes one.
_EarlyKey = tuple[Path, int | None, int, frozenset[Role] | None]
_early: list[tuple[_EarlyKey, ChildReader]] = []


def _early_key(
    source: Path,
    segment_rows: int | None,
    mapping: LogMapping | None,
    roles: frozenset[Role] | None,
) -> _EarlyKey:
    return source.resolve(), segment_rows, id(mapping), roles


def start_reading(
    source: Path,
    workers: int,
    *,
    segment_rows: int | None = SEGMENT_ROWS,
    mapping: LogMapping | None = None,
) -> str | None:
    """For a log that :func:`process_log` with these arguments would read in a child:
    start that child reading now, hash the log while it reads (0.28 s for the 8-hour
    shift, otherwise spent before the reading began), and give the digest; the call of
    :func:`process_log` with the same log, arguments and digest takes the reader, and
    :func:`drop_early_readers` stops one nobody took (the log was current). None where
    the log would be read in this process, or cannot be read (``process_log`` says why).
    """
    try:
        if not _in_child(source, workers):
            return None
        reader = ChildReader(
            source, segment_rows=segment_rows, mapping=mapping, cores=workers, roles=_RUN_ROLES
        )
    except (OSError, IngestError):
        return None
    _early.append((_early_key(source, segment_rows, mapping, _RUN_ROLES), reader))
    return reader.sha256


def drop_early_readers() -> None:
    """Stop the readers :func:`start_reading` started that no run took."""
    while _early:
        _early.pop()[1].close()


# The GIL switch interval while a log runs on two threads. Both threads run many short
# numpy / pyarrow calls between stretches of Python; at CPython's default (5 ms) a
# thread that gave the GIL up for a kernel waits up to that long to get it back, and
# the 8-hour shift then ran no faster on two threads than on one (best of 3: 5.9 s
# against 5.5 s); at 1 ms, 4.3 s.
_SWITCH_INTERVAL_S = 0.001


class _Lane:
    """Calls run one after the other in submission order: inline (``background``
    false: the call runs before ``submit`` returns and its exception propagates from
    there, exactly as a plain call), or on one background thread, so that the caller
    goes on (reading the next segment) meanwhile. numpy's and pyarrow's heavy kernels
    (matrix products, Parquet encoding and writes, fsync) release the GIL; the two
    threads then use two cores. The process's GIL switch interval is lowered to
    ``_SWITCH_INTERVAL_S`` while the thread runs, then restored."""

    def __init__(self, background: bool) -> None:
        self._pool = (
            ThreadPoolExecutor(max_workers=1, thread_name_prefix="posetrail-log")
            if background
            else None
        )
        self._switch = sys.getswitchinterval()
        if background:
            sys.setswitchinterval(min(self._switch, _SWITCH_INTERVAL_S))

    def submit(self, fn: Callable[..., _T], *args: Any) -> Future[_T]:
        if self._pool is not None:
            return self._pool.submit(fn, *args)
        done: Future[_T] = Future()
        done.set_result(fn(*args))
        return done

    def close(self, *, cancel: bool) -> None:
        """Wait for the calls submitted (all of them, or on ``cancel`` the one that
        is running): nothing writes into the transaction once it is left."""
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=cancel)
            sys.setswitchinterval(self._switch)


def _one_in_flight(
    segments: Iterable[_S], step: Callable[[int, _S], object], *, background: bool
) -> None:
    """``step(k, segment)`` for each segment in order. With ``background``, on a second
    thread (``_Lane``) while the next segment is read, one segment in flight so that
    memory stays bounded; the steps run one at a time, in order, as inline."""
    done: Future[object] | None = None
    lane = _Lane(background=background)
    try:
        for k, segment in enumerate(segments):
            if done is not None:
                done.result()
            done = lane.submit(step, k, segment)
            del segment
        if done is not None:
            done.result()
    finally:
        lane.close(cancel=True)


def process_log(
    source: Path,
    out_dir: Path | str,
    config: CorrectConfig,
    *,
    recording: bool = True,
    source_file: str | None = None,
    run_key: str | None = None,
    skip_if_current: bool = False,
    extra_programs: pa.Table | ProgramFiles | None = None,
    segment_rows: int | None = SEGMENT_ROWS,
    mapping: LogMapping | None = None,
    source_sha256: str | None = None,
    workers: int = 1,
) -> LogOutcome:
    """Ingest, correct and store one log as one commit; its recording goes with it.

    ``out_dir`` is a store location (a directory or ``s3://bucket/prefix``).
    ``source_file`` is the name recorded as provenance when ``source`` is a local copy
    (an object downloaded from S3); ``run_key`` is what a batch compares to skip a log
    (default: the configuration hash); ``skip_if_current`` drops this result if a
    concurrent run committed the same log and key meanwhile.

    The log is read in segments cut at part starts (``ingest.reader.LogReader``): each
    is corrected with the programs and calibrations logged so far and its executed path
    written at once, so memory holds one segment plus the per-part tables, whatever the
    log's length. ``segment_rows=None`` reads the log whole. ``mapping`` maps a cell's
    own channels, TF frames and nominal geometry (``[frames]``, ``[[channels]]``,
    ``[programs.*]`` of the configuration file). ``source_sha256`` is the digest of
    ``source`` when the caller has it (a batch hashes every log first): not read twice.
    ``workers`` is the cores the log may use: with two or more, a segment is corrected
    and written on a second thread while the next one is read (the store gets the
    same bytes); more than two give nothing more yet, the reading being one thread.
    """
    from correct import CorrectResult, correct_log
    from correct import schema as out
    from correct.schema import Provenance

    display_schema = pa.schema([out.PATH.field(c) for c in _DISPLAY_COLUMNS])
    reader = _reader(source, segment_rows, mapping, source_sha256, workers, _RUN_ROLES)
    try:
        sha = reader.sha256
        chash = config_hash(config)
        name = source_file if source_file is not None else str(source)
        provenance = Provenance(name, sha, __version__, chash)
        meta = {
            "posetrail_version": __version__,
            "config_hash": chash,
            "source_file": name,
            "source_sha256": sha,
        }
        store = open_store(out_dir)
        rrd: Path | None = None
        # With spare cores, segment k is corrected and written on a background thread
        # while this one reads segment k + 1. The segments are the same (cut by the
        # reader) and the transaction gets the same tables in the same order, from one
        # thread at a time, so the store holds the same bytes as with ``workers=1``.
        with store.transaction(
            sha,
            metadata=meta,
            kind=KIND_RUN,
            config_hash=chash,
            run_key=run_key,
            skip_if_current=skip_if_current,
        ) as tx:
            state: dict[Role, list[pa.Table]] = {Role.PROGRAM: [], Role.TRANSFORM: []}
            kept: dict[str, list[pa.Table]] = {"parts": [], "features": [], "programs": []}
            display: list[pa.Table] = []
            resolved: list[pa.Table] = []
            warnings: list[str] = []
            seq0 = [0]

            def correct_segment(tables: dict[Role, pa.Table]) -> pa.Table:
                """Correct one segment, keep its per-part tables; its executed path."""
                if extra_programs is not None:  # nominal programs from RAPID / KRL files
                    from .controllers import merge_programs  # with --program only

                    tables, got = merge_programs(tables, extra_programs, provenance)
                    resolved.append(got)
                result = correct_log(tables, provenance, config)
                del tables
                for dataset, pieces in kept.items():
                    pieces.append(_shift_seq(getattr(result, dataset), seq0[0]))
                path = _shift_seq(result.path, seq0[0])
                if recording:
                    display.append(_decimate(path, DISPLAY_POINTS_PER_PART))
                warnings.extend(result.warnings)
                seq0[0] += result.parts.num_rows
                return path

            def write_segment(k: int, path: pa.Table) -> None:
                tx.add_table("path", path, parts=kept["parts"][k], piece=k)

            def prepared() -> Iterator[tuple[dict[Role, pa.Table], bool]]:
                for segment in reader.segments():
                    tables = dict(segment)
                    for role, seen in state.items():  # programs and calibrations stay in force
                        seen.append(segment[role])
                        tables[role] = pa.concat_tables(seen)
                    del segment
                    yield tables, reader.last_segment
                    del tables  # before the next segment is read

            def combine() -> CorrectResult:
                return CorrectResult(
                    parts=_concat(kept["parts"], out.PARTS),
                    features=_concat(kept["features"], out.FEATURES),
                    programs=_concat(kept["programs"], out.PROGRAMS),
                    path=_concat(display, display_schema) if recording else out.PATH.empty_table(),
                    warnings=tuple(warnings),
                )

            stem = safe_name(Path(name.rstrip("/").rpartition("/")[2]).stem)
            rel = f"recordings/{stem}-{sha[:12]}.rrd"
            scratch = tx.scratch_path(rel) if recording else None

            def job(combined: CorrectResult) -> dict[str, Any]:
                return dict(
                    parts=combined.parts,
                    features=combined.features,
                    programs=combined.programs,
                    path_samples=combined.path,
                    lineage={
                        **meta,
                        "configuration": json.dumps(_config_dict(config), sort_keys=True),
                    },
                    recording_id=f"{sha[:16]}-{chash}",
                    max_path_points_per_part=DISPLAY_POINTS_PER_PART,
                )

            # With a spare core the recording is written by a child process that imports
            # rerun now (or since the run began: ``replay.spawn``), while this one reads,
            # and encodes the recording while this one writes the last Parquet files.
            recorder = None
            if recording and workers > 1:
                recorder = RecordingWorker.start(
                    warm_up={
                        "parts": out.PARTS,
                        "features": out.FEATURES,
                        "programs": out.PROGRAMS,
                        "path_samples": display_schema,
                    }
                )
            early: list[CorrectResult] = []  # the result the recorder got before the end

            def step(k: int, tables: dict[Role, pa.Table], last: bool) -> None:
                path = correct_segment(tables)
                if last and recorder is not None and scratch is not None:
                    # The last segment corrected: every table the recording shows is
                    # complete, so the recorder starts now, before this path is written.
                    early.append(combine())
                    recorder.send(scratch, **job(early[0]))
                write_segment(k, path)

            try:
                _one_in_flight(
                    prepared(),
                    lambda k, item: step(k, *item),
                    background=workers > 1,
                )
                report = reader.report
                assert report is not None
                combined = early[0] if early else combine()
                if recorder is not None and not early and scratch is not None:
                    recorder.send(scratch, **job(combined))
                for dataset in ("parts", "features", "programs"):
                    tx.add_table(dataset, getattr(combined, dataset), parts=combined.parts)
                files, topics = report_tables([report], __version__)
                tx.add_table("ingest", files)
                tx.add_table("ingest_topics", topics)
                if resolved:
                    from .controllers import ROBOT_PROGRAMS_DATASET

                    tx.add_table(ROBOT_PROGRAMS_DATASET, _unique_rows(resolved))
                if recording and scratch is not None:
                    if recorder is not None:
                        recorder.wait()
                    else:
                        # Here, not at the top: rerun takes ~0.5 s to import, a run without
                        # a recording need not pay it.
                        from replay import write_recording

                        write_recording(scratch, **job(combined))
                    tx.add_file(rel, scratch)
                    rrd = store.local_path(rel) if store.local else None
            finally:
                if recorder is not None:
                    recorder.close()
        return LogOutcome(source, report, combined, rrd, _status_counts(combined.parts))
    finally:
        if not isinstance(reader, LogReader):
            reader.close()  # a run that failed before reading: no child left behind


def _unique_rows(tables: list[pa.Table]) -> pa.Table:
    """The resolved file programs of every segment, each row once, in first-seen order."""
    table = pa.concat_tables(tables)
    seen: set[str] = set()
    keep = []
    for i, row in enumerate(table.to_pylist()):
        key = json.dumps(row, sort_keys=True, default=str)
        if key not in seen:
            seen.add(key)
            keep.append(i)
    return table.take(pa.array(keep, pa.int64()))


def _config_dict(config: CorrectConfig) -> Any:
    return json.loads(json.dumps(asdict(config), default=str))


def ingest_only(
    source: Path,
    out_dir: Path | str | os.PathLike[str],
    *,
    segment_rows: int | None = SEGMENT_ROWS,
    mapping: LogMapping | None = None,
    workers: int = 1,
) -> FileReport:
    """Write the canonical tables and the ingest account alone (``posetrail ingest``),
    as one commit of kind ``ingest``, segment by segment. With ``workers`` of two or
    more, segment k is written (Parquet encoding and fsync, which release the GIL) on a
    second thread while segment k + 1 is read; the store gets the same bytes."""
    reader = _reader(source, segment_rows, mapping, None, workers)
    meta = {
        "posetrail_version": __version__,
        "source_file": str(source),
        "source_sha256": reader.sha256,
    }
    with open_store(out_dir).transaction(reader.sha256, metadata=meta, kind="ingest") as tx:

        def write_segment(k: int, segment: dict[Role, pa.Table]) -> None:
            for role in Role:
                tx.add_table(f"canonical_{role.value}", segment[role], piece=k)

        _one_in_flight(reader.segments(), write_segment, background=workers > 1)
        report = reader.report
        assert report is not None
        files, topics = report_tables([report], __version__)
        tx.add_table("ingest", files)
        tx.add_table("ingest_topics", topics)
    return report

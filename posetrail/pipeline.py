"""One log through the whole path: ingest → correct → Parquet store → rerun recording."""

from __future__ import annotations

import hashlib
import json
import logging
import os
from dataclasses import asdict, dataclass, is_dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa

from correct import CorrectConfig, CorrectResult, correct_log
from correct.schema import Provenance, Status
from ingest.reader import FileReport, read_log, report_tables
from ingest.schema import Role
from replay import write_recording

from . import __version__
from .robotprog import ROBOT_PROGRAMS_DATASET, ProgramFiles, merge_programs
from .store import KIND_RUN, open_store, safe_name

log = logging.getLogger(__name__)

DATASETS = ("parts", "features", "programs", "path")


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

    text = json.dumps({"version": __version__, "config": plain(config)}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


@dataclass(frozen=True)
class LogOutcome:
    source: Path
    report: FileReport
    result: CorrectResult
    recording: Path | None
    status_counts: dict[str, int]


def _status_counts(parts: pa.Table) -> dict[str, int]:
    counts = {s.value: 0 for s in Status}
    for value in parts.column("status").to_pylist():
        counts[value] = counts.get(value, 0) + 1
    return counts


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
) -> LogOutcome:
    """Ingest, correct and store one log as one commit; its recording goes with it.

    ``out_dir`` is a store location (a directory or ``s3://bucket/prefix``).
    ``source_file`` is the name recorded as provenance when ``source`` is a local copy
    (an object downloaded from S3); ``run_key`` is what a batch compares to skip a log
    (default: the configuration hash); ``skip_if_current`` drops this result if a
    concurrent run committed the same log and key meanwhile.
    """
    ingested = read_log(source)
    report = ingested.report
    chash = config_hash(config)
    name = source_file if source_file is not None else str(source)
    provenance = Provenance(name, report.source_sha256, __version__, chash)
    tables = ingested.tables
    if extra_programs is not None:  # nominal programs from RAPID / KRL files (run --program)
        tables, extra_programs = merge_programs(tables, extra_programs, provenance)
    result = correct_log(tables, provenance, config)
    meta = {
        "posetrail_version": __version__,
        "config_hash": chash,
        "source_file": name,
        "source_sha256": report.source_sha256,
    }
    store = open_store(out_dir)
    rrd: Path | None = None
    with store.transaction(
        report.source_sha256,
        metadata=meta,
        kind=KIND_RUN,
        config_hash=chash,
        run_key=run_key,
        skip_if_current=skip_if_current,
    ) as tx:
        for dataset in DATASETS:
            tx.add_table(dataset, getattr(result, dataset), parts=result.parts)
        files, topics = report_tables([report], __version__)
        tx.add_table("ingest", files)
        tx.add_table("ingest_topics", topics)
        if extra_programs is not None:
            tx.add_table(ROBOT_PROGRAMS_DATASET, extra_programs)
        if recording:
            stem = safe_name(Path(name.rstrip("/").rpartition("/")[2]).stem)
            rel = f"recordings/{stem}-{report.source_sha256[:12]}.rrd"
            scratch = tx.scratch_path(rel)
            write_recording(
                scratch,
                parts=result.parts,
                features=result.features,
                programs=result.programs,
                path_samples=result.path,
                lineage={**meta, "configuration": json.dumps(_config_dict(config), sort_keys=True)},
                recording_id=f"{report.source_sha256[:16]}-{chash}",
            )
            tx.add_file(rel, scratch)
            rrd = store.local_path(rel) if store.local else None
    return LogOutcome(source, report, result, rrd, _status_counts(result.parts))


def _config_dict(config: CorrectConfig) -> Any:
    return json.loads(json.dumps(asdict(config), default=str))


def ingest_only(source: Path, out_dir: Path | str | os.PathLike[str]) -> FileReport:
    """Write the canonical tables and the ingest account alone (``posetrail ingest``),
    as one commit of kind ``ingest``."""
    ingested = read_log(source)
    report = ingested.report
    meta = {
        "posetrail_version": __version__,
        "source_file": str(source),
        "source_sha256": report.source_sha256,
    }
    with open_store(out_dir).transaction(report.source_sha256, metadata=meta, kind="ingest") as tx:
        for role in Role:
            tx.add_table(f"canonical_{role.value}", ingested.tables[role])
        files, topics = report_tables([report], __version__)
        tx.add_table("ingest", files)
        tx.add_table("ingest_topics", topics)
    return report

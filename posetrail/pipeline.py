"""One log through the whole path: ingest → correct → Parquet store → rerun recording."""

from __future__ import annotations

import hashlib
import json
import logging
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
from .store import safe_name, write_partition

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
    source: Path, out_dir: Path, config: CorrectConfig, *, recording: bool = True
) -> LogOutcome:
    """Ingest, correct and store one log; write its recording beside the store."""
    ingested = read_log(source)
    report = ingested.report
    chash = config_hash(config)
    provenance = Provenance(str(source), report.source_sha256, __version__, chash)
    result = correct_log(ingested.tables, provenance, config)
    meta = {
        "posetrail_version": __version__,
        "config_hash": chash,
        "source_file": str(source),
        "source_sha256": report.source_sha256,
    }
    for name in DATASETS:
        write_partition(out_dir, name, report.source_sha256, getattr(result, name), meta)
    files, topics = report_tables([report], __version__)
    write_partition(out_dir, "ingest", report.source_sha256, files, meta)
    write_partition(out_dir, "ingest_topics", report.source_sha256, topics, meta)
    rrd: Path | None = None
    if recording:
        rrd_dir = out_dir / "recordings"
        rrd_dir.mkdir(parents=True, exist_ok=True)
        rrd = rrd_dir / f"{safe_name(source.stem)}-{report.source_sha256[:12]}.rrd"
        write_recording(
            rrd,
            parts=result.parts,
            features=result.features,
            programs=result.programs,
            path_samples=result.path,
            lineage={**meta, "configuration": json.dumps(_config_dict(config), sort_keys=True)},
            recording_id=f"{report.source_sha256[:16]}-{chash}",
        )
    return LogOutcome(source, report, result, rrd, _status_counts(result.parts))


def _config_dict(config: CorrectConfig) -> Any:
    return json.loads(json.dumps(asdict(config), default=str))


def ingest_only(source: Path, out_dir: Path) -> FileReport:
    """Write the canonical tables and the ingest account alone (``posetrail ingest``)."""
    ingested = read_log(source)
    report = ingested.report
    meta = {
        "posetrail_version": __version__,
        "source_file": str(source),
        "source_sha256": report.source_sha256,
    }
    for role in Role:
        write_partition(
            out_dir, f"canonical_{role.value}", report.source_sha256, ingested.tables[role], meta
        )
    files, topics = report_tables([report], __version__)
    write_partition(out_dir, "ingest", report.source_sha256, files, meta)
    write_partition(out_dir, "ingest_topics", report.source_sha256, topics, meta)
    return report

"""One batch task: hash a log, skip it when the store holds it already, else process it.

Each task hashes its log and skips it when the store already holds a commit of that
sha256 with the same run key (configuration hash, plus any extra pipeline options),
unless ``force``. Otherwise it runs ``process_log``, which commits all of the log's
files at once (``posetrail.store``). The same task function runs on every engine.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Final

import pyarrow.compute as pc

from correct import CorrectConfig
from correct.schema import Status
from ingest.errors import IngestError, UnreadableLogError
from ingest.reader import sha256_of
from posetrail.errors import PosetrailError
from posetrail.pipeline import LogOutcome, config_hash, process_log
from posetrail.store import open_store

from .inputs import local_copy

PROCESSED: Final = "processed"
SKIPPED: Final = "skipped"
FAILED: Final = "failed"
ENGINES: Final = ("local", "dask")
_WORST = 8  # parts not ok kept per log summary


def run_key(config: CorrectConfig, options: Mapping[str, Any] | None = None) -> str:
    """What a committed log must match to be skipped: the configuration hash, and a
    digest of any extra keyword options given to ``process_log``."""
    chash = config_hash(config)
    if not options:
        return chash
    extra = json.dumps(dict(options), sort_keys=True, default=str)
    return f"{chash}-{hashlib.sha256(extra.encode()).hexdigest()[:8]}"


# ---------------------------------------------------------------------- tasks
@dataclass(frozen=True)
class Task:
    """One log to process; picklable, so it travels to spawn workers and dask."""

    source: str  # where to read it (absolute for remote engines)
    name: str  # how the rows name it (``source_file``)
    out: str
    config: CorrectConfig
    run_key: str
    recording: bool = True
    force: bool = False
    options: Mapping[str, Any] = field(default_factory=dict)
    sha256: str | None = None  # when the driver already hashed it
    # Cores this log may use (``process_log(workers=...)``): more than one when a batch
    # has fewer logs than jobs. Not in the run key: it never changes a result.
    workers: int = 1


@dataclass(frozen=True)
class LogSummary:
    """What a task reports back: small, picklable, enough for the summary."""

    source: str
    status: str  # processed | skipped | failed
    sha256: str = ""
    seconds: float = 0.0
    n_parts: int = 0
    status_counts: Mapping[str, int] = field(default_factory=dict)
    messages_read: int = 0
    messages_decoded: int = 0
    messages_ignored: int = 0
    messages_lost: int = 0
    truncated: bool = False
    damaged: bool = False
    stopped_at_byte: int | None = None
    lost: tuple[str, ...] = ()
    warnings: tuple[str, ...] = ()
    not_ok: tuple[tuple[str, str, str], ...] = ()
    recording: str | None = None
    error: str = ""


def _summarise(task: Task, outcome: LogOutcome, seconds: float) -> LogSummary:
    r = outcome.report
    parts = outcome.result.parts
    bad = parts.filter(pc.not_equal(parts.column("status"), Status.OK.value))
    rows = bad.slice(0, _WORST).select(["part_id", "status", "status_reason"]).to_pylist()
    lost = tuple(
        f"on {t.topic}: " + "; ".join(f"{n}× {w}" for w, n in t.reasons)
        for t in r.topics
        if t.messages_lost
    )
    return LogSummary(
        source=task.name,
        status=PROCESSED,
        sha256=r.source_sha256,
        seconds=seconds,
        n_parts=parts.num_rows,
        status_counts=dict(outcome.status_counts),
        messages_read=r.messages_read,
        messages_decoded=r.messages_decoded,
        messages_ignored=r.messages_ignored,
        messages_lost=r.messages_lost,
        truncated=r.truncated,
        damaged=r.damaged,
        stopped_at_byte=r.stopped_at_byte,
        lost=lost,
        warnings=tuple(f"reading: {p}" for p in r.problems) + tuple(outcome.result.warnings),
        not_ok=tuple((x["part_id"], x["status"], x["status_reason"]) for x in rows),
        recording=None if outcome.recording is None else str(outcome.recording),
    )


def process_one(task: Task) -> LogSummary:
    """Skip or process one log (top-level, so spawn workers and dask can import it)."""
    t0 = time.perf_counter()
    try:
        with local_copy(task.source) as local:
            sha = task.sha256 or sha256_of(local)
            store = open_store(task.out)
            if not task.force and store.is_current(sha, task.run_key, task.recording):
                return LogSummary(task.name, SKIPPED, sha, time.perf_counter() - t0)
            outcome = process_log(
                local,
                task.out,
                task.config,
                recording=task.recording,
                source_file=task.name,
                run_key=task.run_key,
                skip_if_current=not task.force,
                source_sha256=sha,
                workers=task.workers,
                **task.options,
            )
    except UnreadableLogError as exc:  # name the input as given, not a temporary copy
        error = f"{task.name}: {exc.reason}"
        return LogSummary(task.name, FAILED, seconds=time.perf_counter() - t0, error=error)
    except (IngestError, PosetrailError) as exc:
        return LogSummary(task.name, FAILED, seconds=time.perf_counter() - t0, error=str(exc))
    except FileNotFoundError as exc:
        return LogSummary(
            task.name, FAILED, seconds=time.perf_counter() - t0, error=f"{task.name}: {exc}"
        )
    except Exception as exc:  # one bad log must not stop a fleet run; it is reported
        return LogSummary(
            task.name,
            FAILED,
            seconds=time.perf_counter() - t0,
            error=f"{task.name}: {type(exc).__name__}: {exc}",
        )
    return _summarise(task, outcome, time.perf_counter() - t0)


OnDone = Callable[[LogSummary], None]

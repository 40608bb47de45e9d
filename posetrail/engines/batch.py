"""Batch reprocessing: many logs, in parallel, incremental, idempotent, interruptible.

``run_batch`` expands the inputs (files, directories, globs, ``s3://`` URIs), settles
the store (``Store.recover``: interrupted commits rolled forward, dead staging and
orphan files removed), then runs one task per log on an engine: ``local`` processes
(:mod:`.local`) or a Dask cluster (:mod:`.cluster`).
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, TextIO

from correct import CorrectConfig
from posetrail.config import default_jobs
from posetrail.errors import UsageError
from posetrail.pipeline import SEGMENT_ROWS, drop_early_readers, start_reading
from posetrail.progress import Progress
from posetrail.store import Recovery, open_store

from .cluster import run_dask
from .inputs import expand_inputs, is_uri
from .local import hash_local, run_local

# ---------------------------------------------------------------------- engines
from .tasks import (
    ENGINES,
    FAILED,
    SKIPPED,
    LogSummary,
    Task,
    run_key,
)


@dataclass(frozen=True)
class BatchOptions:
    out: str
    config: CorrectConfig = field(default_factory=CorrectConfig)
    recording: bool = True
    force: bool = False
    jobs: int | None = None  # default: the usable core count
    engine: str = "local"
    scheduler: str | None = None  # dask scheduler address; None starts a local cluster
    options: Mapping[str, Any] = field(default_factory=dict)  # more process_log keywords
    progress: bool = True


@dataclass
class BatchResult:
    logs: list[LogSummary]
    seconds: float
    jobs: int
    engine: str
    recovery: Recovery

    def count(self, status: str) -> int:
        return sum(1 for s in self.logs if s.status == status)

    @property
    def n_parts(self) -> int:
        return sum(s.n_parts for s in self.logs)

    @property
    def failed(self) -> list[LogSummary]:
        return [s for s in self.logs if s.status == FAILED]


def run_batch(
    inputs: Sequence[str | os.PathLike[str]],
    opts: BatchOptions,
    *,
    stderr: TextIO | None = None,
) -> BatchResult:
    """Process every log of ``inputs`` into the store ``opts.out``."""
    err = stderr if stderr is not None else sys.stderr
    if opts.engine not in ENGINES:
        raise UsageError(f"--engine must be one of {', '.join(ENGINES)}, got {opts.engine!r}")
    if opts.jobs is not None and opts.jobs < 1:
        raise UsageError(f"--jobs must be at least 1, got {opts.jobs}")
    if opts.scheduler is not None and opts.engine != "dask":
        raise UsageError("--scheduler needs --engine dask")
    sources = expand_inputs(inputs)
    remote = opts.engine == "dask"
    out = opts.out if is_uri(opts.out) or not remote else str(Path(opts.out).absolute())
    store = open_store(out)
    recovery = store.recover()
    if recovery:
        err.write(
            f"posetrail: store {opts.out}: rolled forward {recovery.journals} interrupted "
            f"commit(s), removed {recovery.staging} dead staging dir(s) and "
            f"{recovery.orphans} orphan file(s)\n"
        )
    key = run_key(opts.config, opts.options)
    tasks = [
        Task(
            source=s if is_uri(s) or not remote else str(Path(s).absolute()),
            name=s,
            out=out,
            config=opts.config,
            run_key=key,
            recording=opts.recording,
            force=opts.force,
            options=dict(opts.options),
        )
        for s in sources
    ]
    jobs = opts.jobs or default_jobs()
    progress = Progress(len(tasks), stream=err, enabled=opts.progress)
    t0 = time.perf_counter()
    done: dict[int, LogSummary] = {}
    todo: list[int] = []
    # Local inputs are hashed here, in threads (hashlib releases the GIL), so a rerun
    # that has nothing to do never starts a worker; the workers get the digest. A lone
    # big log on two cores or more is read by a child: that child starts reading first,
    # while the log is hashed, and is stopped if the log turns out to be current.
    digests = _read_early(tasks, jobs, opts.engine) or hash_local(tasks, jobs)
    try:
        for i, task in enumerate(tasks):
            sha = digests.get(i)
            if sha is not None and not opts.force and store.is_current(sha, key, opts.recording):
                done[i] = LogSummary(task.name, SKIPPED, sha)
                progress.advance(skipped=True)
            else:
                tasks[i] = replace(task, sha256=sha)
                todo.append(i)
    except BaseException:
        drop_early_readers()
        raise

    def on_done(summary: LogSummary) -> None:
        progress.advance(
            parts=summary.n_parts,
            skipped=summary.status == SKIPPED,
            failed=summary.status == FAILED,
        )
        if summary.status == FAILED:
            progress.break_line()
            err.write(f"posetrail: error: {summary.error}\n")

    pending = [tasks[i] for i in todo]
    if opts.engine == "local" and 0 < len(pending) < jobs:
        # Fewer logs than jobs: each log gets the spare cores (its segments are then
        # read on one thread, corrected and written on another).
        share = jobs // len(pending)
        pending = [replace(t, workers=share) for t in pending]
    try:
        if not pending:
            ran: list[LogSummary] = []
        elif opts.engine == "dask":
            ran = run_dask(pending, opts.scheduler, jobs, on_done)
        else:
            ran = run_local(pending, jobs, on_done)
    finally:
        drop_early_readers()
        progress.close()
    done.update(zip(todo, ran, strict=True))
    logs = [done[i] for i in range(len(tasks))]
    return BatchResult(logs, time.perf_counter() - t0, jobs, opts.engine, recovery)


def _read_early(tasks: Sequence[Task], jobs: int, engine: str) -> dict[int, str]:
    """The digest of a lone local log whose reading child :func:`start_reading` started."""
    if engine != "local" or len(tasks) != 1 or is_uri(tasks[0].source) or jobs < 2:
        return {}
    options = tasks[0].options
    sha = start_reading(
        Path(tasks[0].source),
        jobs,
        segment_rows=options.get("segment_rows", SEGMENT_ROWS),
        mapping=options.get("mapping"),
    )
    return {0: sha} if sha is not None else {}

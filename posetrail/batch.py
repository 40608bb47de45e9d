"""Batch reprocessing: many logs, in parallel, incremental, idempotent, interruptible.

``run_batch`` expands the inputs (files, directories, globs, ``s3://`` URIs), settles
the store (``Store.recover``: interrupted commits rolled forward, dead staging and
orphan files removed), then runs one task per log on an engine:

- ``local``: a ``ProcessPoolExecutor`` with the ``spawn`` start method (``--jobs``
  processes; inline when one), so the worker never inherits pyarrow's threads;
- ``dask``: the same task function on a ``dask.distributed`` cluster (``--scheduler
  ADDRESS``, or a local cluster of ``--jobs`` workers). Workers need posetrail
  installed and must reach the inputs and the store under the same names: absolute
  paths on a shared file system, or object storage.

Each task hashes its log and skips it when the store already holds a commit of that
sha256 with the same run key (configuration hash, plus any extra pipeline options),
unless ``force``. Otherwise it runs ``process_log``, which commits all of the log's
files at once (``posetrail.store``). Inputs on object storage are downloaded to a
temporary file first (``ingest.read_log`` reads local files), hashed and read there;
the rows keep the ``s3://`` name as ``source_file``.
"""

from __future__ import annotations

import contextlib
import fnmatch
import glob
import hashlib
import json
import multiprocessing
import os
import re
import shutil
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import Future, ProcessPoolExecutor, ThreadPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Final, TextIO

import pyarrow.compute as pc
import pyarrow.fs as pafs

from correct import CorrectConfig
from correct.schema import Status
from ingest.errors import IngestError, UnreadableLogError
from ingest.reader import sha256_of

from .errors import PosetrailError, UsageError
from .pipeline import LogOutcome, config_hash, process_log
from .progress import Progress
from .store import Recovery, filesystem_from_uri, open_store
from .summary import accounting_line

__all__ = [
    "ENGINES",
    "BatchOptions",
    "BatchResult",
    "LogSummary",
    "Task",
    "default_jobs",
    "expand_inputs",
    "print_batch_summary",
    "process_one",
    "run_batch",
    "run_key",
]

PROCESSED: Final = "processed"
SKIPPED: Final = "skipped"
FAILED: Final = "failed"
ENGINES: Final = ("local", "dask")
_GLOB = re.compile(r"[*?\[]")
_DETAIL_LOGS = 20  # per-log lines in the summary before it only counts
_WORST = 8


def default_jobs() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def run_key(config: CorrectConfig, options: Mapping[str, Any] | None = None) -> str:
    """What a committed log must match to be skipped: the configuration hash, and a
    digest of any extra keyword options given to ``process_log``."""
    chash = config_hash(config)
    if not options:
        return chash
    extra = json.dumps(dict(options), sort_keys=True, default=str)
    return f"{chash}-{hashlib.sha256(extra.encode()).hexdigest()[:8]}"


# ---------------------------------------------------------------------- inputs
def _is_uri(text: str) -> bool:
    return "://" in text


def expand_inputs(specs: Sequence[str | os.PathLike[str]]) -> list[str]:
    """Files, directories (every ``*.mcap`` below) and globs → log locations, in order,
    without duplicates. A spec that names nothing raises ``UnreadableLogError``."""
    out: list[str] = []
    seen: set[str] = set()
    for spec in specs:
        for item in _expand_one(os.fspath(spec)):
            key = item if _is_uri(item) else str(Path(item).resolve())
            if key not in seen:
                seen.add(key)
                out.append(item)
    return out


def _mcaps_below(directory: Path) -> list[str]:
    return sorted(
        str(p)
        for p in directory.rglob("*.mcap")
        if p.is_file() and not any(s.startswith((".", "_")) for s in p.parts[-1:])
    )


def _expand_one(spec: str) -> list[str]:
    if _is_uri(spec):
        return _expand_remote(spec)
    if _GLOB.search(spec):
        files: list[str] = []
        # glob.glob: the pattern may be absolute, which Path.glob does not take
        for match in sorted(glob.glob(spec, recursive=True)):  # noqa: PTH207
            files.extend(_mcaps_below(Path(match)) if Path(match).is_dir() else [match])
        if not files:
            raise UnreadableLogError(spec, "no file matches")
        return files
    path = Path(spec)
    if path.is_dir():
        found = _mcaps_below(path)
        if not found:
            raise UnreadableLogError(spec, "no .mcap file in the directory")
        return found
    if not path.exists():
        raise UnreadableLogError(spec, "no such file")
    return [spec]


def _expand_remote(spec: str) -> list[str]:
    scheme = spec.split("://", 1)[0]
    try:
        fs, path = filesystem_from_uri(spec)
    except (OSError, ValueError) as exc:
        raise UnreadableLogError(spec, f"cannot open: {exc}") from exc

    def uris(infos: Sequence[pafs.FileInfo], keep: Callable[[str], bool]) -> list[str]:
        return sorted(f"{scheme}://{i.path}" for i in infos if i.is_file and keep(i.path))

    glob_at = _GLOB.search(path)
    if glob_at is not None:  # "*" also crosses "/" here, as object keys have no folders
        base = path[: glob_at.start()].rpartition("/")[0]
        sel = pafs.FileSelector(base, recursive=True, allow_not_found=True)
        found = uris(fs.get_file_info(sel), lambda p: fnmatch.fnmatchcase(p, path))
        if not found:
            raise UnreadableLogError(spec, "no object matches")
        return found
    info = fs.get_file_info(path)
    if info.type == pafs.FileType.File:
        return [spec]
    if info.type == pafs.FileType.Directory:
        sel = pafs.FileSelector(path, recursive=True)
        found = uris(fs.get_file_info(sel), lambda p: p.endswith(".mcap"))
        if not found:
            raise UnreadableLogError(spec, "no .mcap object under the prefix")
        return found
    raise UnreadableLogError(spec, "no such file")


@contextlib.contextmanager
def _local_copy(source: str) -> Iterator[Path]:
    """A local path to read ``source`` from; objects are downloaded to a temporary file."""
    if not _is_uri(source):
        yield Path(source)
        return
    fs, path = filesystem_from_uri(source)
    with tempfile.TemporaryDirectory(prefix="posetrail-in-") as tmp:
        local = Path(tmp) / (Path(path).name or "log.mcap")
        try:
            with fs.open_input_stream(path) as src, local.open("wb") as dst:
                shutil.copyfileobj(src, dst, 1 << 20)
        except FileNotFoundError as exc:
            raise UnreadableLogError(source, "no such file") from exc
        yield local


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
        with _local_copy(task.source) as local:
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


# ---------------------------------------------------------------------- engines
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


OnDone = Callable[[LogSummary], None]


def _run_local(tasks: Sequence[Task], jobs: int, on_done: OnDone) -> list[LogSummary]:
    results: list[LogSummary | None] = [None] * len(tasks)
    if jobs <= 1 or len(tasks) <= 1:
        for i, task in enumerate(tasks):
            results[i] = process_one(task)
            on_done(results[i])  # type: ignore[arg-type]
        return [r for r in results if r is not None]
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=min(jobs, len(tasks)), mp_context=ctx) as pool:
        futures: dict[Future[LogSummary], int] = {
            pool.submit(process_one, t): i for i, t in enumerate(tasks)
        }
        try:
            for fut in as_completed(futures):
                i = futures[fut]
                try:
                    summary = fut.result()
                except BrokenProcessPool as exc:  # a worker died (killed, out of memory)
                    summary = LogSummary(tasks[i].name, FAILED, error=f"{tasks[i].name}: {exc}")
                results[i] = summary
                on_done(summary)
        except BaseException:
            pool.shutdown(wait=False, cancel_futures=True)
            raise
    return [r for r in results if r is not None]


def _run_dask(
    tasks: Sequence[Task], scheduler: str | None, jobs: int, on_done: OnDone
) -> list[LogSummary]:
    try:
        from distributed import Client, LocalCluster
        from distributed import as_completed as dask_completed
    except ImportError as exc:
        raise UsageError(
            "--engine dask needs dask.distributed: pip install 'posetrail[dask]'"
        ) from exc
    results: list[LogSummary | None] = [None] * len(tasks)
    with contextlib.ExitStack() as stack:
        if scheduler is None:
            cluster = stack.enter_context(
                LocalCluster(
                    n_workers=jobs,
                    threads_per_worker=1,
                    processes=True,
                    host="127.0.0.1",
                    dashboard_address=None,
                )
            )
            address: Any = cluster
        else:
            address = scheduler
        try:
            client = stack.enter_context(Client(address, timeout=30))
        except (OSError, TimeoutError) as exc:
            raise PosetrailError(f"dask scheduler {scheduler}: cannot connect: {exc}") from exc
        futures = client.map(process_one, list(tasks), pure=False)
        index = {f.key: i for i, f in enumerate(futures)}
        for fut in dask_completed(futures):
            i = index[fut.key]
            try:
                summary: LogSummary = fut.result()
            except Exception as exc:  # the task itself reports errors; this is the cluster
                summary = LogSummary(
                    tasks[i].name, FAILED, error=f"{tasks[i].name}: dask: {type(exc).__name__}"
                )
            results[i] = summary
            on_done(summary)
    return [r for r in results if r is not None]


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
    out = opts.out if _is_uri(opts.out) or not remote else str(Path(opts.out).absolute())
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
            source=s if _is_uri(s) or not remote else str(Path(s).absolute()),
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
    # that has nothing to do never starts a worker; the workers get the digest.
    digests = _hash_local(tasks, jobs)
    for i, task in enumerate(tasks):
        sha = digests.get(i)
        if sha is not None and not opts.force and store.is_current(sha, key, opts.recording):
            done[i] = LogSummary(task.name, SKIPPED, sha)
            progress.advance(skipped=True)
        else:
            tasks[i] = replace(task, sha256=sha)
            todo.append(i)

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
    try:
        if not pending:
            ran: list[LogSummary] = []
        elif opts.engine == "dask":
            ran = _run_dask(pending, opts.scheduler, jobs, on_done)
        else:
            ran = _run_local(pending, jobs, on_done)
    finally:
        progress.close()
    done.update(zip(todo, ran, strict=True))
    logs = [done[i] for i in range(len(tasks))]
    return BatchResult(logs, time.perf_counter() - t0, jobs, opts.engine, recovery)


def _hash_local(tasks: Sequence[Task], jobs: int) -> dict[int, str]:
    local = [i for i, t in enumerate(tasks) if not _is_uri(t.source)]

    def digest(i: int) -> str | None:
        try:
            return sha256_of(Path(tasks[i].source))
        except OSError:
            return None  # the worker reports it

    with ThreadPoolExecutor(max_workers=max(1, min(jobs, len(local) or 1))) as pool:
        digests = list(pool.map(digest, local))
    return {i: d for i, d in zip(local, digests, strict=True) if d is not None}


# ---------------------------------------------------------------------- summary
def print_batch_summary(result: BatchResult, out: str, stream: TextIO | None = None) -> None:
    """The final summary on stdout: counts and rates, then the logs that were processed."""
    w = stream if stream is not None else sys.stdout
    n = len(result.logs)
    secs = max(result.seconds, 1e-9)
    done = result.count(PROCESSED)
    w.write(
        f"posetrail: {n} log(s), {result.n_parts} parts in {result.seconds:.2f} s: "
        f"{done} processed, {result.count(SKIPPED)} skipped (already in the store), "
        f"{result.count(FAILED)} failed; {n / secs:.2f} logs/s, {result.n_parts / secs:.1f} "
        f"parts/s ({result.engine}, {result.jobs} job(s))\n"
    )
    processed = [s for s in result.logs if s.status == PROCESSED]
    totals: dict[str, int] = {}
    for s in processed:
        for k, v in s.status_counts.items():
            totals[k] = totals.get(k, 0) + v
    for s in processed[:_DETAIL_LOGS]:
        w.write(accounting_line(Path(s.source).name, s.sha256, s) + "\n")
        for line in s.lost:
            w.write(f"    lost {line}\n")
        for note in s.warnings:
            w.write(f"    note: {note}\n")
    if len(processed) > _DETAIL_LOGS:
        w.write(f"  ... and {len(processed) - _DETAIL_LOGS} more log(s) (see ingest/)\n")
    if totals:
        counts = ", ".join(f"{v} {k}" for k, v in totals.items() if v) or "none"
        w.write(f"  parts: {counts}\n")
    rows = [row for s in processed for row in s.not_ok]
    if rows:
        w.write("  not ok:\n")
        for part_id, status, reason in rows[:_WORST]:
            w.write(f"    {part_id:<24} {status:<20} {reason}\n")
        n_bad = sum(v for k, v in totals.items() if k != Status.OK.value)
        if n_bad > _WORST:
            w.write(f"    ... and {n_bad - _WORST} more (see parts/)\n")
    for s in result.failed:
        w.write(f"  failed: {s.error}\n")
    w.write(f"outputs in {out}/:\n")
    for name in ("parts", "features", "programs", "path", "ingest"):
        w.write(f"  {name + '/':<12} {out.rstrip('/')}/{name}\n")
    recs = [s.recording for s in processed if s.recording]
    for rec in recs[:_DETAIL_LOGS]:
        w.write(f"  recording    {rec}   (view: rerun {rec})\n")
    if len(recs) > _DETAIL_LOGS:
        w.write(f"  ... and {len(recs) - _DETAIL_LOGS} more recording(s)\n")

"""The local engine: a ``ProcessPoolExecutor`` with the ``spawn`` start method.

``--jobs`` processes (inline when one), so that a worker never inherits pyarrow's
threads; a worker that dies fails its log, not the batch.
"""

from __future__ import annotations

import multiprocessing
from collections.abc import Sequence
from concurrent.futures import Future, ProcessPoolExecutor, ThreadPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

from ingest.reader import sha256_of

from .inputs import is_uri
from .tasks import (
    FAILED,
    LogSummary,
    OnDone,
    Task,
    process_one,
)


def run_local(tasks: Sequence[Task], jobs: int, on_done: OnDone) -> list[LogSummary]:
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


def hash_local(tasks: Sequence[Task], jobs: int) -> dict[int, str]:
    local = [i for i, t in enumerate(tasks) if not is_uri(t.source)]

    def digest(i: int) -> str | None:
        try:
            return sha256_of(Path(tasks[i].source))
        except OSError:
            return None  # the worker reports it

    with ThreadPoolExecutor(max_workers=max(1, min(jobs, len(local) or 1))) as pool:
        digests = list(pool.map(digest, local))
    return {i: d for i, d in zip(local, digests, strict=True) if d is not None}

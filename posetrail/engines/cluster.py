"""The Dask engine: the same task function on a ``dask.distributed`` cluster.

``--scheduler ADDRESS``, or a local cluster of ``--jobs`` workers. Workers need
posetrail installed and must reach the inputs and the store under the same names:
absolute paths on a shared file system, or object storage.
"""

from __future__ import annotations

import contextlib
from collections.abc import Sequence
from typing import Any

from posetrail.errors import PosetrailError, UsageError

from .tasks import (
    FAILED,
    LogSummary,
    OnDone,
    Task,
    process_one,
)


def run_dask(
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

"""Batch engines: many logs at once, on local processes or a Dask cluster.

- :mod:`.inputs` — files, directories, globs and ``s3://`` URIs expanded into logs;
- :mod:`.tasks` — one log's task (hash, skip when current, process, summarise);
- :mod:`.local` — the local process pool;
- :mod:`.cluster` — the Dask engine;
- :mod:`.batch` — :func:`run_batch`, the batch over an engine.
"""

from __future__ import annotations

from ..config import default_jobs
from .batch import BatchOptions, BatchResult, run_batch
from .inputs import expand_inputs
from .tasks import ENGINES, LogSummary, Task, process_one, run_key

__all__ = [
    "ENGINES",
    "BatchOptions",
    "BatchResult",
    "LogSummary",
    "Task",
    "default_jobs",
    "expand_inputs",
    "process_one",
    "run_batch",
    "run_key",
]

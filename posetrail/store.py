"""The Parquet store: one hive partition per input log, replaced atomically.

Layout: ``DIR/<dataset>/log=<key>/part-0.parquet`` where ``<key>`` is the first 16 hex
digits of the log's sha256, so reprocessing the same log replaces its rows instead of
adding more, and names never come from untrusted log text. Each file is written to a
temporary name in the store and renamed into place (rename is atomic on POSIX).
"""

from __future__ import annotations

import contextlib
import re
import shutil
import uuid
from collections.abc import Mapping
from pathlib import Path

import pyarrow as pa
import pyarrow.dataset as ds
import pyarrow.parquet as pq

LOG_KEY = "log"
_SAFE = re.compile(r"[^A-Za-z0-9._-]+")


def safe_name(text: str, *, max_len: int = 80) -> str:
    """A file-name-safe rendering of untrusted text (never empty, never dots only)."""
    cleaned = _SAFE.sub("_", text).strip("._")[:max_len]
    return cleaned or "unnamed"


def log_key(sha256: str) -> str:
    if not re.fullmatch(r"[0-9a-f]{64}", sha256):
        raise ValueError(f"not a sha256 hex digest: {sha256!r}")
    return sha256[:16]


def _with_metadata(table: pa.Table, metadata: Mapping[str, str]) -> pa.Table:
    merged = dict(table.schema.metadata or {})
    merged.update({k.encode(): v.encode() for k, v in metadata.items()})
    return table.replace_schema_metadata(merged)


def write_partition(
    root: Path, dataset: str, sha256: str, table: pa.Table, metadata: Mapping[str, str]
) -> Path:
    """Replace the log's partition of one dataset with ``table``, atomically."""
    part_dir = root / dataset / f"{LOG_KEY}={log_key(sha256)}"
    staging = root / ".staging" / uuid.uuid4().hex
    staging.mkdir(parents=True)
    try:
        tmp_file = staging / "part-0.parquet"
        pq.write_table(_with_metadata(table, metadata), tmp_file, compression="zstd")
        part_dir.parent.mkdir(parents=True, exist_ok=True)
        new_dir = staging / "dir"
        new_dir.mkdir()
        tmp_file.replace(new_dir / "part-0.parquet")
        old = None
        if part_dir.exists():
            old = staging / "old"
            part_dir.replace(old)
        new_dir.replace(part_dir)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    _cleanup_staging(root)
    return part_dir / "part-0.parquet"


def _cleanup_staging(root: Path) -> None:
    staging = root / ".staging"
    with contextlib.suppress(OSError):  # another writer may still be staging
        staging.rmdir()


def read_dataset(root: Path, dataset: str) -> pa.Table:
    """Read one dataset of the store back (with the ``log`` partition column)."""
    path = root / dataset
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such dataset in the store")
    return ds.dataset(path, format="parquet", partitioning="hive").to_table()

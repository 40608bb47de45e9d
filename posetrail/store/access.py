"""Opening a store and reading it back: the functions the rest of posetrail calls."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import pyarrow as pa
import pyarrow.fs as pafs

from .commit import Store
from .layout import (
    LOG_KEY,
    PART_FILE,
    log_key,
    safe_name,
)
from .remote import filesystem_from_uri


def open_store(location: str | os.PathLike[str] | Store) -> Store:
    """A store at a local directory or a filesystem URI (``s3://bucket/prefix``)."""
    if isinstance(location, Store):
        return location
    text = os.fspath(location)
    if "://" in text:
        fs, root = filesystem_from_uri(text)
        return Store(fs, root, text)
    return Store(pafs.LocalFileSystem(), str(Path(text).absolute()), text)


def read_dataset(root: str | os.PathLike[str] | Store, dataset: str) -> pa.Table:
    """Read one dataset of the store back, with its hive partition columns as strings.

    Only committed logs are read (the files their commit markers name); a store written
    by an older posetrail without markers is read from its directories.
    """
    return open_store(root).read_dataset(dataset)


def write_partition(
    root: Path, dataset: str, sha256: str, table: pa.Table, metadata: Mapping[str, str]
) -> Path:
    """Replace one log's partition of one dataset on its own (no date/fixture split).

    Kept for single-table writers; logs go through ``Store.transaction``, which commits
    all datasets of a log at once.
    """
    store = open_store(root)
    with store.transaction(sha256, metadata=metadata, kind=f"table-{safe_name(dataset)}") as tx:
        tx.add_table(dataset, table)
    return root / dataset / f"{LOG_KEY}={log_key(sha256)}" / PART_FILE


def committed_files(root: str | os.PathLike[str] | Store) -> Sequence[str]:
    """Every file the store's commits name, relative to the root (for tests and tools)."""
    return sorted({f for m in open_store(root).manifests() for f in m.all_files()})

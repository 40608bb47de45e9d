"""The store's layout: dataset paths, hive partition names and the names of its bookkeeping.

Layout under the store root ``DIR`` (a local directory or ``s3://bucket/prefix``)::

    DIR/parts/date=2025-12-06/fixture=FX-01/log=<key>/part-0.parquet   # also features,
    DIR/ingest/log=<key>/part-0.parquet                                # programs, path
    DIR/recordings/<name>-<sha12>.rrd
    DIR/_commits/<key>.json          # the commit marker of one log, written last
    DIR/_journal/<key>.<kind>.json   # a commit in flight (rolled forward on restart)
    DIR/_staging/<txid>/...          # files being written, not yet part of the store
    DIR/_lock                        # fcntl.flock: commits exclusive, reads shared

``<key>`` is the first 16 hex digits of the log's sha256. Datasets with a ``part_seq``
column are partitioned by the UTC date of the part's start and by its fixture; the
others by log alone. Partition values come from untrusted log text, so they are
sanitised (``partition_value``); the rows keep the original text.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import re
from collections.abc import Mapping
from typing import Final

import numpy as np
import pyarrow as pa

LOG_KEY: Final = "log"
DATE_KEY: Final = "date"
FIXTURE_KEY: Final = "fixture"
UNKNOWN: Final = "unknown"
PART_FILE: Final = "part-0.parquet"
COMMITS: Final = "_commits"
JOURNAL: Final = "_journal"
STAGING: Final = "_staging"
LOCK: Final = "_lock"
KIND_RUN: Final = "run"
MANIFEST_FORMAT: Final = 1
# On object storage there are no locks: staging older than this is presumed dead.
REMOTE_STAGING_STALE_S: Final = 3600.0
# Test hook: "apply:N" SIGKILLs the process after N moves of a commit (crash proof).


_SAFE = re.compile(r"[^A-Za-z0-9._-]+")


def safe_name(text: str, *, max_len: int = 80) -> str:
    """A file-name-safe rendering of untrusted text (never empty, never dots only)."""
    cleaned = _SAFE.sub("_", text).strip("._")[:max_len]
    return cleaned or "unnamed"


def partition_value(text: str | None) -> str:
    """A hive partition value for untrusted text: safe characters only, never a path.

    Text that had to be changed gets a short hash of the original, so distinct ids stay
    distinct partitions (``../../etc`` → ``etc_<8 hex>``); clean ids stay readable.
    """
    if text is None:
        return UNKNOWN
    cleaned = safe_name(text, max_len=64)
    if cleaned == text and text != UNKNOWN:
        return cleaned
    digest = hashlib.sha256(text.encode("utf-8", "surrogatepass")).hexdigest()[:8]
    return f"{cleaned}_{digest}"


def log_key(sha256: str) -> str:
    if not re.fullmatch(r"[0-9a-f]{64}", sha256):
        raise ValueError(f"not a sha256 hex digest: {sha256!r}")
    return sha256[:16]


def _utc_date(start_ns: int | None) -> str:
    if start_ns is None:
        return UNKNOWN
    try:
        return dt.datetime.fromtimestamp(start_ns // 1_000_000_000, tz=dt.UTC).date().isoformat()
    except (OverflowError, OSError, ValueError):
        return UNKNOWN


def with_metadata(table: pa.Table, metadata: Mapping[str, str]) -> pa.Table:
    merged = dict(table.schema.metadata or {})
    merged.update({k.encode(): v.encode() for k, v in metadata.items()})
    return table.replace_schema_metadata(merged)


def manifest_name(key: str, kind: str) -> str:
    return f"{key}.json" if kind == KIND_RUN else f"{key}.{safe_name(kind)}.json"


def split_partitions(
    dataset: str, table: pa.Table, key: str, parts: pa.Table | None, file: str = PART_FILE
) -> list[tuple[str, pa.Table]]:
    """(path relative to the root, rows) for each partition of one log's dataset."""
    if parts is None or "part_seq" not in table.column_names:
        return [(f"{dataset}/{LOG_KEY}={key}/{file}", table)]

    def rel(label: str) -> str:
        return f"{dataset}/{label}/{LOG_KEY}={key}/{file}"

    unknown = f"{DATE_KEY}={UNKNOWN}/{FIXTURE_KEY}={UNKNOWN}"
    if table.num_rows == 0:  # keeps the schema in the store even for an empty log
        return [(rel(unknown), table)]
    label_of: dict[int, str] = {}
    for seq, start, fixture in zip(
        parts.column("part_seq").to_pylist(),
        parts.column("start_ns").to_pylist(),
        parts.column("fixture_id").to_pylist(),
        strict=True,
    ):
        label_of[seq] = f"{DATE_KEY}={_utc_date(start)}/{FIXTURE_KEY}={partition_value(fixture)}"
    seqs = np.asarray(table.column("part_seq").to_numpy(zero_copy_only=False), dtype=np.int64)
    uniq, inverse = np.unique(seqs, return_inverse=True)
    labels = [label_of.get(int(s), unknown) for s in uniq]
    names = sorted(set(labels))
    if len(names) == 1:  # one fixture, one day: the table as it is
        return [(rel(names[0]), table)]
    # Each row's partition as a number; the rows of each partition, in table order, by
    # one stable sort and one take of the table (not a filter of it per partition).
    number = {name: i for i, name in enumerate(names)}
    codes = np.array([number[label] for label in labels], dtype=np.int64)[inverse]
    order = np.argsort(codes, kind="stable")
    bounds = np.searchsorted(codes[order], np.arange(len(names) + 1)).tolist()
    taken = table.take(pa.array(order))
    return [
        (rel(name), taken.slice(a, b - a))
        for name, a, b in zip(names, bounds[:-1], bounds[1:], strict=True)
    ]


# ---------------------------------------------------------------------- module API

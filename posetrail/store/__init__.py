"""The Parquet store: hive-partitioned datasets, one atomic commit per input log.

- :mod:`.layout` — where every dataset, partition and bookkeeping file lives, and the
  sanitised partition names of untrusted text;
- :mod:`.commit` — :class:`Store` and :class:`Transaction`, the crash-safe commit protocol;
- :mod:`.remote` — filesystems from URIs (``s3://``);
- :mod:`.access` — opening a store and reading its datasets back;
- :mod:`.lineage` — the ingest account of the store's logs.
"""

from __future__ import annotations

from .access import committed_files, open_store, read_dataset, write_partition
from .commit import FAULT_ENV, Manifest, Recovery, Store, Transaction
from .layout import KIND_RUN, LOG_KEY, log_key, partition_value, safe_name
from .lineage import INGEST_COUNTS, read_ingest
from .remote import filesystem_from_uri

__all__ = [
    "FAULT_ENV",
    "INGEST_COUNTS",
    "KIND_RUN",
    "LOG_KEY",
    "Manifest",
    "Recovery",
    "Store",
    "Transaction",
    "committed_files",
    "filesystem_from_uri",
    "log_key",
    "open_store",
    "partition_value",
    "read_dataset",
    "read_ingest",
    "safe_name",
    "write_partition",
]

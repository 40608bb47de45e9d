"""The ingest account of a store's logs, as ``audit`` and ``trace`` show it in lineage."""

from __future__ import annotations

import contextlib
from collections.abc import Sequence
from typing import Final

import pyarrow.compute as pc

from .commit import Store
from .layout import LOG_KEY

INGEST_COUNTS: Final = (
    "messages_read",
    "messages_decoded",
    "messages_ignored",
    "messages_lost",
    "truncated",
    "damaged",
)
"""The message account of one log: read = decoded + ignored + lost, and its flags."""


def read_ingest(
    store: Store, columns: Sequence[str], logs: Sequence[str] | None = None
) -> list[dict[str, object]]:
    """Rows of the store's ``ingest`` dataset, one per log: the log key and those of
    ``columns`` the dataset has, in that order; only the logs ``logs`` if given. A store
    without an ``ingest`` dataset has none."""
    with contextlib.suppress(FileNotFoundError):
        dataset = store.dataset("ingest")
        names = dataset.schema.names
        wanted = [c for c in dict.fromkeys([LOG_KEY, *columns]) if c in names]
        flt = None if logs is None else pc.field(LOG_KEY).isin(list(logs))
        rows: list[dict[str, object]] = dataset.to_table(columns=wanted, filter=flt).to_pylist()
        return rows
    return []

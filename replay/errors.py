"""Exceptions raised by the replay stage."""

from __future__ import annotations

from collections.abc import Iterable


class ReplayError(Exception):
    """A recording could not be written from the given tables."""


class MissingColumnsError(ReplayError):
    """An input table lacks columns the recording needs."""

    def __init__(self, table: str, missing: Iterable[str]) -> None:
        self.table = table
        self.missing = tuple(sorted(missing))
        super().__init__(f"{table} table lacks column(s): {', '.join(self.missing)}")

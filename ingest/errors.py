"""ingest's exception hierarchy: messages name the file, topic or field and what is wrong."""

from __future__ import annotations


class IngestError(Exception):
    """Base of every error ingest raises."""


class UnreadableLogError(IngestError):
    """An input could not be read at all (not MCAP, missing, empty)."""

    def __init__(self, source: str, reason: str) -> None:
        self.source = source
        self.reason = reason
        super().__init__(f"{source}: {reason}")

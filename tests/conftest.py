"""Suite-wide fixtures."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from ingest import spawn as reading_spawn
from replay import spawn as recording_spawn


@pytest.fixture(autouse=True)
def _no_spare_children_left() -> Iterator[None]:
    """A command run in-process that stopped before taking its prestarted child (a user
    error, a run without a recording) leaves the spare to the interpreter's exit. In the
    suite that exit is far away and the next test would find it: kill it here."""
    yield
    reading_spawn.discard()
    recording_spawn.discard()

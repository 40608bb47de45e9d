"""Fixtures for the replay tests: strict rerun, the small shift of replay_tables."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
import rerun as rr

from tests.replay.builders import Tables, build_tables


@pytest.fixture(autouse=True)
def strict_rerun() -> Iterator[None]:
    rr.set_strict_mode(True)
    yield
    rr.set_strict_mode(False)


@pytest.fixture
def tables() -> Tables:
    return build_tables()

"""A simulated shift through each encoding's real writer reads back as the same tables."""

from __future__ import annotations

from pathlib import Path

import pytest

from ingest.reader import read_log
from ingest.schema import Role
from ingest.writer import write_log
from posetrail.sim.shift import SimConfig, simulate_shift

from .conftest import assert_tables_close


@pytest.fixture(scope="module")
def shift():
    return simulate_shift(SimConfig(n_parts=12, seed=7))


@pytest.mark.parametrize("encoding", ["ros2", "json", "protobuf"])
def test_simulated_shift_round_trips(tmp_path: Path, shift, encoding: str) -> None:
    path = write_log(shift.tables, tmp_path / f"shift-{encoding}.mcap", encoding)
    result = read_log(path)
    r = result.report
    assert r.messages_lost == 0, r.topics
    assert r.messages_ignored == 0
    assert r.messages_read == r.messages_decoded > 0
    for role in Role:
        assert_tables_close(result.tables[role], shift.tables[role], atol=1e-9)

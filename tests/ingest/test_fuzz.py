"""Damaged logs never crash ingest: a report, or posetrail's own ingest error."""

from __future__ import annotations

import random
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ingest.errors import IngestError
from ingest.fuzzing import mutate
from ingest.reader import read_log
from ingest.writer import write_log

from .conftest import small_tables


@pytest.fixture(scope="module")
def originals(tmp_path_factory) -> dict[str, bytes]:
    root = tmp_path_factory.mktemp("fuzz")
    tables = small_tables(n_tcp=120)
    out = {}
    for enc in ("ros2", "json", "protobuf"):
        path = write_log(tables, root / f"{enc}.mcap", enc, chunk_size=2048)
        out[enc] = path.read_bytes()
    return out


@settings(
    max_examples=300,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)
@given(seed=st.integers(0, 2**32 - 1), enc=st.sampled_from(["ros2", "json", "protobuf"]))
def test_mutated_logs(originals, tmp_path: Path, seed: int, enc: str) -> None:
    data = mutate(originals[enc], random.Random(seed))
    path = tmp_path / f"m-{seed}.mcap"
    path.write_bytes(data)
    try:
        r = read_log(path).report
    except IngestError:
        return
    assert r.messages_read == r.messages_decoded + r.messages_ignored + r.messages_lost

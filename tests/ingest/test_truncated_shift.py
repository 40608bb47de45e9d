"""A recorder killed mid-write: what was written before the cut is recovered, and the
part whose end event never arrived is reported as incomplete."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow.compute as pc
import pytest

from correct import correct_log
from correct.schema import Provenance
from ingest.reader import read_log
from ingest.schema import Role
from ingest.writer import write_log
from posetrail.sim.shift import SimConfig, simulate_shift


@pytest.fixture(scope="module")
def full(tmp_path_factory):
    shift = simulate_shift(SimConfig(n_parts=10, seed=5))
    path = tmp_path_factory.mktemp("cut") / "full.mcap"
    write_log(shift.tables, path, "ros2", chunk_size=16_384)
    return path, read_log(path)


@pytest.mark.parametrize("fraction", np.linspace(0.12, 0.9, 9).round(3).tolist())
def test_cut_log(full, tmp_path: Path, fraction: float) -> None:
    path, whole = full
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * fraction)])
    got = read_log(cut)
    r = got.report
    assert r.truncated and r.stopped_at_byte is not None and r.stopped_at_byte <= len(data)
    assert r.messages_read == r.messages_decoded + r.messages_ignored + r.messages_lost
    # Every TCP pose recovered is one of the original ones, in order: a prefix in time.
    tcp, ref = got.tables[Role.TCP_POSE], whole.tables[Role.TCP_POSE]
    n = tcp.num_rows
    assert 0 < n <= ref.num_rows
    np.testing.assert_array_equal(
        tcp.column("log_time_ns").to_numpy(), ref.column("log_time_ns").to_numpy()[:n]
    )
    result = correct_log(got.tables, Provenance(str(cut), r.source_sha256, "test", "x"))
    parts = result.parts
    events = got.tables[Role.PART_EVENT]
    starts = pc.sum(pc.equal(events.column("event"), "start")).as_py()
    ends = pc.sum(pc.equal(events.column("event"), "end")).as_py()
    n_incomplete = pc.sum(pc.equal(parts.column("status"), "incomplete")).as_py() or 0
    assert parts.num_rows == starts
    assert n_incomplete == starts - ends
    if starts > ends:
        last = parts.sort_by("part_seq").column("status").to_pylist()[-1]
        assert last == "incomplete"


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_messages_of_the_chunk_being_written_are_recovered(tmp_path: Path, compression) -> None:
    """Killed mid-chunk: the complete messages the recorder had already put into the
    chunk it was writing (whole compressed blocks) still arrive."""
    shift = simulate_shift(SimConfig(n_parts=3, seed=2))
    path = write_log(
        shift.tables, tmp_path / "one.mcap", "ros2", compression=compression, chunk_size=4 << 20
    )  # one big chunk: a cut anywhere is inside it
    whole = read_log(path)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    got = read_log(cut)
    r = got.report
    assert r.truncated and any("recovered" in p for p in r.problems)
    tcp, ref = got.tables[Role.TCP_POSE], whole.tables[Role.TCP_POSE]
    assert 0 < tcp.num_rows < ref.num_rows
    np.testing.assert_array_equal(
        tcp.column("log_time_ns").to_numpy(),
        ref.column("log_time_ns").to_numpy()[: tcp.num_rows],
    )
    assert r.messages_read == r.messages_decoded + r.messages_ignored + r.messages_lost

"""The file summary's message counts: read when they parse, only ever a capacity hint."""

from __future__ import annotations

import struct
from pathlib import Path

import pytest
from mcap.reader import make_reader

from ingest import fastscan as fs
from ingest.reader import read_log
from ingest.schema import Role
from posetrail.config import load_settings
from posetrail.sim import SimConfig, simulate_shift
from posetrail.sim.cell import CellLog, write_cell_log


@pytest.fixture(scope="module")
def cell(tmp_path_factory: pytest.TempPathFactory) -> CellLog:
    shift = simulate_shift(SimConfig(n_parts=3, seed=11, relog_program=False))
    return write_cell_log(shift, tmp_path_factory.mktemp("cell"), "ros2")


def _counts(path: Path) -> dict[int, int]:
    mm, size = fs.open_map(path)
    return fs.channel_message_counts(mm, size)


def _tf_count(path: Path) -> tuple[int, int]:
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    (cid,) = [c.id for c in summary.channels.values() if c.topic == "/tf"]
    return cid, summary.statistics.channel_message_counts[cid]


def test_counts_are_the_summary_statistics(cell: CellLog) -> None:
    with cell.log_path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    assert _counts(cell.log_path) == dict(summary.statistics.channel_message_counts)
    assert _counts(cell.log_path)  # a real file's counts, not the empty fallback


def test_no_counts_from_a_cut_or_garbled_tail(cell: CellLog, tmp_path: Path) -> None:
    data = cell.log_path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:-100])
    assert _counts(cut) == {}
    garbled = bytearray(data)
    garbled[-8 - 29 + 9 + 8 : -8 - 29 + 9 + 16] = struct.pack("<Q", len(data) - 40)
    bad = tmp_path / "garbled.mcap"
    bad.write_bytes(bytes(garbled))
    assert _counts(bad) == {}
    noise = tmp_path / "noise.mcap"
    noise.write_bytes(data[:8] + b"\xff" * 64 + data[-8:])
    assert _counts(noise) == {}


@pytest.mark.parametrize("claimed", [0, 1, 7, 10**15])
def test_a_lying_count_changes_nothing_read(cell: CellLog, tmp_path: Path, claimed: int) -> None:
    """The TF stores reserve what the summary says; a wrong count only means growing
    (or reserving room never used): the same tables and account."""
    mapping = load_settings(cell.config_path).mapping
    want = read_log(cell.log_path, mapping)
    cid, n = _tf_count(cell.log_path)
    data = cell.log_path.read_bytes()
    entry = struct.pack("<HQ", cid, n)
    at = data.rfind(entry)
    assert at > len(data) // 2
    lying = tmp_path / "lying.mcap"
    lying.write_bytes(data[:at] + struct.pack("<HQ", cid, claimed) + data[at + len(entry) :])
    assert _counts(lying)[cid] == claimed
    got = read_log(lying, mapping)
    assert want.tables[Role.TCP_POSE].num_rows > 0
    for role in Role:
        assert got.tables[role].equals(want.tables[role]), role
    assert got.report.topics == want.report.topics


def test_without_a_summary_the_stores_guess_and_read_the_same(
    cell: CellLog, tmp_path: Path
) -> None:
    """A log cut just before its summary (a recorder killed after its last chunk) has
    no counts: the TF stores guess from the share of the file walked, and every table
    is what the whole file gives."""
    mapping = load_settings(cell.config_path).mapping
    want = read_log(cell.log_path, mapping)
    data = cell.log_path.read_bytes()
    (summary_start,) = struct.unpack_from("<Q", data, len(data) - 8 - 29 + 9)
    assert 0 < summary_start < len(data)
    cut = tmp_path / "no-summary.mcap"
    cut.write_bytes(data[:summary_start])
    assert _counts(cut) == {}
    got = read_log(cut, mapping)
    assert got.report.truncated
    assert want.tables[Role.TCP_POSE].num_rows > 0
    for role in Role:
        assert got.tables[role].equals(want.tables[role]), role

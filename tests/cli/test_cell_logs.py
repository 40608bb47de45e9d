"""A cell's own log, mapped through ``posetrail.toml``, gives the parts its native twin gives.

The simulator writes one shift twice: to posetrail's contract, and the way a real cell
logs it (a custom probe message in metres in ``base_link``, ``std_msgs/String`` part
events, the TCP only through a moving two-link ``/tf`` chain plus ``/tf_static``, the
nominal geometry in the mapping file, the programs as RAPID files). Both go through
``posetrail run``; the parts must agree to 1e-9.
"""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pyarrow.dataset as ds
import pytest

from ingest.writer import write_log
from posetrail.sim import SimConfig, simulate_shift
from posetrail.sim.cell import CellLog, write_cell_log

COLUMNS = ("A_deg", "C_deg", "B_deg", "px_mm", "py_mm", "pz_mm", "fit_rms_mm", "path_max_mm")


def _posetrail(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "posetrail", *args], capture_output=True, text=True, check=False
    )


def _parts(store: Path) -> dict[str, list[object]]:
    t = ds.dataset(store / "parts", format="parquet", partitioning="hive").to_table()
    return t.sort_by("part_seq").to_pydict()


def _run(log: Path, store: Path, *extra: str) -> dict[str, list[object]]:
    r = _posetrail("run", str(log), "--out", str(store), "--no-recording", "--no-progress", *extra)
    assert r.returncode == 0, r.stdout + r.stderr
    return _parts(store)


@pytest.fixture(scope="module")
def shift_logs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, CellLog]]:
    root = tmp_path_factory.mktemp("cell")
    shift = simulate_shift(SimConfig(n_parts=12, seed=3, relog_program=False))
    native = root / "native.mcap"
    write_log(shift.tables, native, "ros2")
    cells = {enc: write_cell_log(shift, root / enc, enc) for enc in ("ros2", "rosbag2", "json")}
    return native, cells


@pytest.fixture(scope="module")
def native_parts(
    shift_logs: tuple[Path, dict[str, CellLog]], tmp_path_factory: pytest.TempPathFactory
) -> dict[str, list[object]]:
    return _run(shift_logs[0], tmp_path_factory.mktemp("native") / "store")


@pytest.mark.slow
@pytest.mark.parametrize("encoding", ["ros2", "rosbag2", "json"])
def test_mapped_cell_log_matches_the_native_log(
    encoding: str,
    shift_logs: tuple[Path, dict[str, CellLog]],
    native_parts: dict[str, list[object]],
    tmp_path: Path,
) -> None:
    cell = shift_logs[1][encoding]
    got = _run(
        cell.log_path,
        tmp_path / "store",
        "--config",
        str(cell.config_path),
        "--program",
        *map(str, cell.program_paths),
    )
    assert got["part_id"] == native_parts["part_id"]
    assert got["status"] == native_parts["status"]
    assert got["calibration"] == native_parts["calibration"]
    for col in COLUMNS:
        a = np.array(native_parts[col], dtype=float)
        b = np.array(got[col], dtype=float)
        assert np.array_equal(np.isnan(a), np.isnan(b)), col
        assert np.nanmax(np.abs(a - b)) < 1e-9, (col, np.nanmax(np.abs(a - b)))
    # path_max_mm comes from the TF-derived TCP: every solved part has one
    assert sum(v is not None for v in got["path_max_mm"]) >= 8


def test_ros2_cell_log_is_not_read_without_its_mapping(
    shift_logs: tuple[Path, dict[str, CellLog]], tmp_path: Path
) -> None:
    r = _posetrail("ingest", str(shift_logs[1]["ros2"].log_path), "--out", str(tmp_path / "s"))
    assert r.returncode == 0, r.stderr
    assert " 0 decoded" not in r.stdout  # joint states still decode by schema name
    parts = ds.dataset(tmp_path / "s" / "canonical_part_event", format="parquet").to_table()
    assert parts.num_rows == 0


def _config_with(cell: CellLog, tmp_path: Path, old: str, new: str) -> Path:
    text = cell.config_path.read_text()
    assert old in text, old
    # beside the original: features_file paths are relative to the configuration file
    path = cell.config_path.with_name(f"edited-{tmp_path.name}.toml")
    path.write_text(text.replace(old, new, 1))
    return path


@pytest.mark.parametrize(
    ("old", "new", "message"),
    [
        ('unit = "m"', 'unti = "m"', "unknown key 'unti' (did you mean 'unit'?); valid keys"),
        ('unit = "m"\n', "", "missing key 'unit'"),
        ('frame = "base_link"\n', "", "missing key 'frame'"),
        ('point = "position"', 'point = "pos"', "'pos' is not a field of"),
        ('point = "position"', 'point = "sigma"', "has type float64, not an {x, y, z} value"),
        ('world = "base_link"', 'world = "base_link"\nfixtures = "x"', "unknown key 'fixtures'"),
    ],
)
def test_configuration_errors_are_usage_errors_before_anything_is_written(
    old: str, new: str, message: str, shift_logs: tuple[Path, dict[str, CellLog]], tmp_path: Path
) -> None:
    cell = shift_logs[1]["ros2"]
    config = _config_with(cell, tmp_path, old, new)
    store = tmp_path / "store"
    r = _posetrail("run", str(cell.log_path), "--out", str(store), "--config", str(config))
    assert r.returncode == 2, r.stdout + r.stderr
    assert message in r.stderr, r.stderr
    assert "Traceback" not in r.stderr
    assert not store.exists() or not any((store / "parts").glob("**/*.parquet"))


def test_a_measured_feature_without_a_definition_is_lost_with_the_reason(
    shift_logs: tuple[Path, dict[str, CellLog]], tmp_path: Path
) -> None:
    cell = shift_logs[1]["ros2"]
    config = _config_with(cell, tmp_path, "features.F1 = ", "features.F1_renamed = ")
    store = tmp_path / "store"
    r = _posetrail("ingest", str(cell.log_path), "--out", str(store), "--config", str(config))
    assert r.returncode == 0, r.stderr
    topics = ds.dataset(store / "ingest_topics", format="parquet", partitioning="hive").to_table()
    cols = topics.select(["topic", "reasons"]).to_pydict()
    rows = dict(zip(cols["topic"], cols["reasons"], strict=True))
    assert "feature 'F1' is not defined for program 'PRG-BRACKET-A'" in rows["/cell/probe/result"]
    tomllib.loads(config.read_text())  # still a valid file: only the definition moved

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
import pyarrow.compute as pc
import pyarrow.dataset as ds
import pytest

from ingest.reader import read_log
from ingest.schema import Role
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


def test_a_mapped_log_s_early_reading_child_is_the_one_the_run_takes(
    shift_logs: tuple[Path, dict[str, CellLog]],
    native_parts: dict[str, list[object]],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A cell log read by a child on two cores: the child started before the hash
    (``pipeline.start_reading``, with the mapping of ``--config``) is the run's reader,
    one child in all, and the parts are the native log's."""
    import posetrail.pipeline as pipeline
    from posetrail.cli import main

    readers: list[object] = []
    real = pipeline.ChildReader

    def spy(*args: object, **kwargs: object) -> object:
        readers.append(reader := real(*args, **kwargs))  # type: ignore[arg-type]
        return reader

    monkeypatch.setattr(pipeline, "CHILD_READER_BYTES", 0)
    monkeypatch.setattr(pipeline, "ChildReader", spy)
    cell = shift_logs[1]["ros2"]
    store = tmp_path / "store"
    args = ["run", str(cell.log_path), "--out", str(store), "--config", str(cell.config_path)]
    programs = ["--program", *map(str, cell.program_paths)]
    assert main([*args, *programs, "--jobs", "2", "--no-recording", "--no-progress"]) == 0
    assert len(readers) == 1 and not pipeline._early
    got = _parts(store)
    assert got["part_id"] == native_parts["part_id"]
    assert got["status"] == native_parts["status"]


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


@pytest.mark.slow
def test_segments_cut_through_the_tf_stream_change_nothing(
    shift_logs: tuple[Path, dict[str, CellLog]], tmp_path: Path
) -> None:
    """Read in many segments, the TF tree is carried across every cut: same parts, same
    executed path as one whole read."""
    from correct import CorrectConfig
    from posetrail.config import load_settings
    from posetrail.controllers import load_program_files
    from posetrail.pipeline import process_log

    cell = shift_logs[1]["ros2"]
    mapping = load_settings(cell.config_path).mapping
    programs = load_program_files(list(cell.program_paths))
    got = {}
    for rows in (None, 3_000):
        store = tmp_path / f"store-{rows}"
        outcome = process_log(
            cell.log_path,
            store,
            CorrectConfig(),
            recording=False,
            mapping=mapping,
            extra_programs=programs,
            segment_rows=rows,
        )
        got[rows] = (outcome, _parts(store))
    whole, cut = got[None], got[3_000]
    assert cut[0].report.messages_lost == whole[0].report.messages_lost == 0
    for col in COLUMNS:
        a = np.array(whole[1][col], dtype=float)
        b = np.array(cut[1][col], dtype=float)
        assert np.array_equal(np.isnan(a), np.isnan(b)), col
        assert np.nanmax(np.abs(a - b)) < 1e-9, col
    paths = [
        ds.dataset(tmp_path / f"store-{r}" / "path", format="parquet", partitioning="hive")
        .to_table()
        .num_rows
        for r in (None, 3_000)
    ]
    assert paths[0] == paths[1] > 0


def test_surface_definitions_reach_the_features_and_override_a_logged_nominal(
    tmp_path: Path,
) -> None:
    """A native log's FeatureMeasurement carries its own nominal; a definition in
    [programs] wins, brings its normal along, and the difference is noted."""
    from posetrail.config import load_settings

    shift = simulate_shift(SimConfig(n_parts=3, seed=5, relog_program=False))
    log = tmp_path / "native.mcap"
    write_log(shift.tables, log, "json")
    feats = shift.tables[Role.FEATURE]
    program = shift.tables[Role.PART_EVENT].column("program_id")[0].as_py()
    first = feats.filter(pc.equal(feats.column("part_id"), feats.column("part_id")[0]))
    fid = first.column("feature_id")[0].as_py()
    x, y, z = (first.column(f"nominal_{k}_mm")[0].as_py() for k in "xyz")
    config = tmp_path / "posetrail.toml"
    config.write_text(
        f'[programs."{program}"]\n'
        f"features.{fid} = {{ point = [{x + 0.5}, {y}, {z}], normal = [0.0, 0.0, 2.0] }}\n"
    )
    result = read_log(log, load_settings(config).mapping)
    got = result.tables[Role.FEATURE]
    mine = got.filter(pc.equal(got.column("feature_id"), fid))
    prog_parts = set(
        shift.tables[Role.PART_EVENT]
        .filter(pc.equal(shift.tables[Role.PART_EVENT].column("program_id"), program))
        .column("part_id")
        .to_pylist()
    )
    rows = [r for r in mine.to_pylist() if r["part_id"] in prog_parts]
    assert rows and all(r["nominal_x_mm"] == pytest.approx(x + 0.5, abs=1e-12) for r in rows)
    assert all((r["normal_x"], r["normal_y"], r["normal_z"]) == (0.0, 0.0, 1.0) for r in rows)
    others = got.filter(pc.not_equal(got.column("feature_id"), fid))
    assert others.column("normal_x").null_count == others.num_rows
    assert any("the definition wins" in p for p in result.report.problems)

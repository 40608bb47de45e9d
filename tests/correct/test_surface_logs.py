"""Touch-sensed parts in ROS 2 and JSON cell logs, mapped with ``normal = [...]``.

A simulated shift in which some parts are probed by the touch patterns
(:mod:`posetrail.sim.touch`: searches on the displaced faces, 1 µm noise along the
search, a pose offset in the pattern's parameters only and the executed path to match),
written as a real cell's log with its ``posetrail.toml`` (the normals in the part
definitions), through ``posetrail run --config``: every touch part has exactly its
pattern's ``dofs`` and is within 0.01° / 0.01 mm of the truth; the point-feature parts
beside them come out as they do without any touch part.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.dataset as ds
import pytest

from posetrail.sim import SimConfig, simulate_shift
from posetrail.sim.cell import write_cell_log
from posetrail.sim.touch import EXPECTED_DOFS, add_normals, touch_shift

# Part seq → pattern; seqs 1 and 4 are the simulator's awkward cases for 12 parts, used
# here too (touch_shift makes them ordinary touch parts).
PATTERNS = {0: "1d", 1: "2d", 2: "3d", 4: "2+1+1", 5: "3-2-1", 7: "3-2-1", 10: "2+1+1"}
VALUES = ("A_deg", "C_deg", "B_deg", "px_mm", "py_mm", "pz_mm")
SAME = (*VALUES, "status", "dofs", "method", "fit_rms_mm", "sigma_px_mm")


def _run(cell_dir: Path, encoding: str, shift: object, normals: dict | None) -> list[dict]:
    cell = write_cell_log(shift, cell_dir, encoding)  # type: ignore[arg-type]
    if normals is not None:
        add_normals(cell, normals)
    store = cell_dir / "store"
    r = subprocess.run(
        [sys.executable, "-m", "posetrail", "run", str(cell.log_path), "--out", str(store),
         "--no-recording", "--no-progress", "--config", str(cell.config_path),
         "--program", *map(str, cell.program_paths)],
        capture_output=True, text=True, check=False,
    )  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    parts = ds.dataset(store / "parts", format="parquet", partitioning="hive").to_table()
    return parts.sort_by("part_seq").to_pylist()


@pytest.fixture(scope="module")
def shifts() -> tuple[object, object]:
    plain = simulate_shift(SimConfig(n_parts=12, seed=3, relog_program=False))
    return plain, touch_shift(plain, PATTERNS, seed=1, sigma_mm=0.001)


@pytest.mark.slow
@pytest.mark.parametrize("encoding", ["ros2", "json"])
def test_touch_patterns_in_cell_logs(
    encoding: str, shifts: tuple[object, object], tmp_path: Path
) -> None:
    plain, touched = shifts
    got = _run(tmp_path / "touch", encoding, touched.shift, touched.normals)  # type: ignore[attr-defined]
    truth = touched.shift.truth.to_pylist()  # type: ignore[attr-defined]
    base = _run(tmp_path / "plain", encoding, plain, None)
    assert [p["part_id"] for p in got] == [t["part_id"] for t in truth]
    for seq, (part, true) in enumerate(zip(got, truth, strict=True)):
        if seq in PATTERNS:
            assert part["method"] == "surface"
            assert part["dofs"] == EXPECTED_DOFS[PATTERNS[seq]], part
            assert part["status"] == "ok", part["status_reason"]
            err = np.array([part[c] - true[c] for c in VALUES])
            assert np.abs(err[:3]).max() < 0.01, err
            assert np.abs(err[3:]).max() < 0.01, err
            for name in ("A", "C", "B"):
                if name not in part["dofs"].split(","):
                    assert part[f"{name}_deg"] == 0.0 and part[f"sigma_{name}_deg"] is None
            assert part["path_max_mm"] < 0.5  # the cell ran what the correction says
        else:
            # point-feature parts: as in the same log without touch parts
            for col in SAME:
                assert part[col] == base[seq][col], (seq, col)

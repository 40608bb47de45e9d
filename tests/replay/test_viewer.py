"""What a reviewer sees: recordings opened in rerun's headless viewer, the 3-D view shot.

A simulated shift goes through the real CLI (``posetrail simulate``, ``run``, ``trace``,
as subprocesses), the viewer opens the shift recording and a single-part trace, waits
until each has loaded (active, timelines and the blueprint's views known), and the 3-D
view is shot with the time cursor on a part. :func:`tests.replay.viewer.shows_a_part`
must hold for those pictures and must not hold for the same recording with the camera
turned away from the part, nor before the first part. The screenshots are kept under
pytest's ``tmp_path`` (``viewer-shots/``) for a human to look at.
"""

from __future__ import annotations

import copy
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.dataset as ds
import pytest

from tests.replay.viewer import Picture, Viewer, headless_viewer, measure, shows_a_part

pytestmark = pytest.mark.slow

POSETRAIL = Path(sys.executable).parent / "posetrail"
SHIFT_VIEWS = ("Part (mm)", "Fit residual (mm)", "Part status")
FOCUS = "/world/focus"


def _cli(*args: str, cwd: Path) -> str:
    done = subprocess.run(
        [str(POSETRAIL), *args], cwd=cwd, capture_output=True, text=True, timeout=120, check=False
    )
    assert done.returncode == 0, f"posetrail {' '.join(args)}:\n{done.stdout}\n{done.stderr}"
    return done.stdout


@pytest.fixture(scope="module")
def shift(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """A 6-part simulated shift through `simulate` and `run`; its recording and store."""
    work = tmp_path_factory.mktemp("shift")
    _cli("simulate", "--out", "shift.mcap", "--parts", "6", "--seed", "7", cwd=work)
    _cli("run", "shift.mcap", "--out", "store", "--no-progress", cwd=work)
    (rrd,) = sorted((work / "store" / "recordings").glob("*.rrd"))
    parts = ds.dataset(work / "store" / "parts", format="parquet").to_table(
        columns=["part_id", "part_seq", "status", "n_points"]
    )
    return {"work": work, "rrd": rrd, "parts": parts.to_pylist()}


@pytest.fixture(scope="module")
def shots(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("viewer-shots")


@pytest.fixture
def viewer(tmp_path: Path) -> Any:
    """A fresh viewer per test: the viewer keeps one active blueprint per application."""
    with headless_viewer(tmp_path) as v:
        yield v


def _view(state: Any, view_class: str) -> Any:
    (view,) = [v for v in state.views if v.view_class == view_class and v.visible]
    return view


def _shoot(viewer: Viewer, view_id: str, seq: int, png: Path) -> Picture:
    data = viewer.shoot(view_id, seq)
    png.write_bytes(data)
    picture = measure(data)
    with (png.parent / "measures.txt").open("a") as log:  # the numbers, beside the pictures
        log.write(f"{png.name}: {picture}\n")
    return picture


def test_viewer_binds_loopback_only(viewer: Viewer) -> None:
    assert viewer.listening_addresses() == {"127.0.0.1"}


def test_shift_recording_shows_the_current_part(
    viewer: Viewer, shift: dict[str, Any], shots: Path
) -> None:
    state = viewer.open_and_wait(shift["rrd"], timelines=("part", "time"), view_names=SHIFT_VIEWS)
    view = _view(state, "3D")
    assert view.origin == FOCUS and not view.reports
    solved = [p for p in shift["parts"] if p["status"] in ("ok", "out_of_tolerance")]
    assert len(solved) >= 3
    for part in solved[:3]:
        picture = _shoot(
            viewer, view.view_id, part["part_seq"], shots / f"shift-{part['part_seq']}.png"
        )
        assert shows_a_part(picture), f"part {part['part_id']}: {picture}"

    # The same measure on the same recording with the camera turned away: no part.
    bp = viewer.client.get_blueprint()
    eye_path = next(k for k in bp.blueprint if k.endswith("/EyeControls3D"))
    eye = bp.blueprint[eye_path]["EyeControls3D"]
    position, target = np.array(eye["position"]), np.array(eye["look_target"])
    away = copy.deepcopy(bp.blueprint)
    away[eye_path]["EyeControls3D"]["look_target"] = (2 * position - target).tolist()
    viewer.client.set_blueprint(away, store_id=state.active_recording)
    seq = solved[0]["part_seq"]
    turned = _shoot(viewer, view.view_id, seq, shots / f"shift-{seq}-away.png")
    assert not shows_a_part(turned), str(turned)
    viewer.client.set_blueprint(bp.blueprint, store_id=state.active_recording)
    # ... and before the first part: the empty grid.
    empty = _shoot(viewer, view.view_id, -1, shots / "shift-before-first.png")
    assert not shows_a_part(empty), str(empty)
    back = _shoot(viewer, view.view_id, seq, shots / f"shift-{seq}-again.png")
    assert shows_a_part(back), str(back)


def test_trace_recording_shows_the_part_with_its_tables(
    viewer: Viewer, shift: dict[str, Any], shots: Path
) -> None:
    part = max((p for p in shift["parts"] if p["status"] == "ok"), key=lambda p: p["n_points"])
    rrd = shift["work"] / "trace.rrd"
    _cli("trace", part["part_id"], "--store", "store", "--rrd", str(rrd), cwd=shift["work"])
    state = viewer.open_and_wait(
        rrd,
        timelines=("part",),
        view_names=("Offsets, gates, features", "Residual per feature (mm)"),
    )
    view = _view(state, "3D")
    assert view.origin == FOCUS and not view.reports
    assert part["part_id"] in view.name
    assert not [v for v in state.views if v.view_class == "TimeSeries"]  # one point each
    picture = _shoot(viewer, view.view_id, 0, shots / "trace.png")
    assert shows_a_part(picture), str(picture)
    (shots / "trace-viewer.png").write_bytes(viewer.client.take_screenshot())

"""A golden recording compared with ``rerun rrd compare``, and the native viewer's view.

Regenerate the golden file after an intended change of the recording layout with
``POSETRAIL_REGEN_GOLDEN=1 .venv/bin/python -m pytest tests/replay/test_golden.py``.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.compute as pc
import pytest

from replay import RecordingSummary, write_recording
from tests.replay.builders import build_tables

RERUN = Path(sys.executable).parent / "rerun"
GOLDEN = Path(__file__).parent / "golden" / "shift.rrd"
LINEAGE = {"posetrail_version": "0.1.0", "config_hash": "cfg0", "source_file": "shift.mcap"}


def _rerun_cli() -> Path:
    """The viewer binary itself: killing the Python wrapper would leave it running."""
    import rerun_cli

    return Path(rerun_cli.__file__).parent / "rerun"


def _write(path: Path) -> RecordingSummary:
    return write_recording(
        path,
        **build_tables().kwargs(),
        lineage=LINEAGE,
        recording_id="posetrail-golden",
        max_path_points_per_part=10,
    )


def test_recording_matches_golden(tmp_path: Path) -> None:
    if os.environ.get("POSETRAIL_REGEN_GOLDEN"):
        _write(GOLDEN)
    fresh = _write(tmp_path / "shift.rrd")
    assert GOLDEN.is_file(), f"missing {GOLDEN}; regenerate it (see the module docstring)"
    done = subprocess.run(
        # --unordered: chunking and order vary run to run; the data must not.
        [str(RERUN), "rrd", "compare", "--unordered", str(GOLDEN), str(fresh.path)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert GOLDEN.stat().st_size < 400_000
    # ... and the comparison does see a change (arrows drawn ×50 instead of ×100).
    changed = write_recording(
        tmp_path / "changed.rrd",
        **build_tables().kwargs(),
        lineage=LINEAGE,
        recording_id="posetrail-golden",
        max_path_points_per_part=10,
        residual_scale=50.0,
    )
    differs = subprocess.run(
        [str(RERUN), "rrd", "compare", "--unordered", str(GOLDEN), str(changed.path)],
        capture_output=True,
        timeout=60,
        check=False,
    )
    assert differs.returncode != 0


@pytest.mark.slow
def test_native_viewer_renders_a_part(tmp_path: Path) -> None:
    from PIL import Image

    viewer = _rerun_cli()
    if not viewer.is_file():
        pytest.skip(f"rerun viewer binary missing: {viewer}")
    t = build_tables()
    one = t.kwargs() | {"parts": t.parts.filter(pc.equal(t.parts.column("part_id"), "P-1"))}
    rrd = write_recording(tmp_path / "part.rrd", **one, lineage=LINEAGE).path  # as trace does
    shot = tmp_path / "shot.png"
    proc = subprocess.Popen(
        [
            str(viewer),
            "--bind",
            "127.0.0.1",
            "--port",
            "auto",
            str(rrd),
            "--headless",
            "--screenshot-to",
            str(shot),
            "--window-size",
            "1280x720",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    try:
        out, _ = proc.communicate(timeout=45)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, _ = proc.communicate()
    text = out.decode(errors="replace")
    if not shot.is_file() and ("vulkan" in text.lower() or "adapter" in text.lower()):
        pytest.skip(f"no software Vulkan (apt-get install mesa-vulkan-drivers): {text[-300:]}")
    assert shot.is_file(), text[-3000:]
    rgb = np.asarray(Image.open(shot).convert("RGB"), dtype=np.int16)
    height, width = rgb.shape[:2]
    assert width * 720 == height * 1280  # 1280x720 at the display scale (1x or 2x)
    # Not blank: the viewer's panels plus the scene give many distinct colours.
    assert len(np.unique(rgb.reshape(-1, 3), axis=0)) > 50
    assert rgb.std() > 10

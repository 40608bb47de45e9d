"""A golden recording compared with ``rerun rrd compare``.

What the viewer shows of a recording is checked in ``test_viewer.py``.

Regenerate the golden file after an intended change of the recording layout with
``POSETRAIL_REGEN_GOLDEN=1 .venv/bin/python -m pytest tests/replay/test_golden.py``.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from replay import RecordingSummary, write_recording
from tests.replay.builders import build_tables

RERUN = Path(sys.executable).parent / "rerun"
GOLDEN = Path(__file__).parent / "golden" / "shift.rrd"
LINEAGE = {"posetrail_version": "0.1.0", "config_hash": "cfg0", "source_file": "shift.mcap"}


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

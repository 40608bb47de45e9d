"""The README's pictures stay true: ``docs/screenshots.py`` (``make screenshots``) takes
them from the demo, and here it runs into a temporary directory and its pictures are
measured — the audit page is not blank and has its title and charts, each recording's
3-D view (the left part of the window, by the blueprint's column shares) shows the part
(:func:`tests.replay.viewer.shows_a_part`), not an empty grid nor the viewer's red
"Failed to load" screen. Without Chromium or a Vulkan driver the script refuses with the
``apt-get`` line and exit code 2.
"""

from __future__ import annotations

import importlib.util
import io
import os
import re
import subprocess
import sys
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest
from PIL import Image

from tests.replay.viewer import Picture, measure, shows_a_part
from tests.system import APT_CHROMIUM, APT_VULKAN, require_chromium, require_vulkan

REPO = Path(__file__).resolve().parent.parent
SCRIPT = REPO / "docs" / "screenshots.py"
PICTURES = ("audit.png", "shift.png", "trace.png")

# The 3-D view's share of the window's width: the blueprints' column shares (shift 4:2:2,
# trace 3:2), less the panels' borders.
VIEW_WIDTH = {"shift.png": 4 / 8, "trace.png": 3 / 5}


def _script() -> ModuleType:
    spec = importlib.util.spec_from_file_location("docs_screenshots", SCRIPT)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _rgb(path: Path) -> npt.NDArray[np.int16]:
    return np.asarray(Image.open(path).convert("RGB"), dtype=np.int16)


def _png(rgb: npt.NDArray[Any]) -> bytes:
    out = io.BytesIO()
    Image.fromarray(rgb.astype(np.uint8)).save(out, format="PNG")
    return out.getvalue()


def view_region(rgb: npt.NDArray[np.int16], name: str) -> npt.NDArray[np.int16]:
    """The 3-D view inside a recording's picture: the left column, below the view's title
    bar, above the time panel."""
    height, width = rgb.shape[:2]
    return rgb[40 : height - 50, 4 : int(width * VIEW_WIDTH[name]) - 12]


def three_d_view(path: Path) -> Picture:
    return measure(_png(view_region(_rgb(path), path.name)))


def dark_share(rgb: npt.NDArray[np.int16]) -> float:
    """Share of text-dark pixels (every channel < 110) on the white page."""
    return float((rgb < 110).all(axis=2).mean())


def near(rgb: npt.NDArray[np.int16], colour: int) -> int:
    target = np.array([(colour >> 16) & 255, (colour >> 8) & 255, colour & 255])
    return int((np.abs(rgb - target).sum(axis=2) < 60).sum())


def test_readme_shows_the_committed_pictures() -> None:
    readme = (REPO / "README.md").read_text(encoding="utf-8")
    assert "make screenshots" in readme
    for name in PICTURES:
        assert re.search(rf"!\[[^\]]+\]\(docs/{re.escape(name)}\)", readme), name
        png = REPO / "docs" / name
        assert png.is_file(), png
        assert png.stat().st_size < 400_000, (png, png.stat().st_size)


def test_refuses_without_chromium_or_vulkan(tmp_path: Path) -> None:
    empty = tmp_path / "empty-bin"
    empty.mkdir()
    env = {
        **os.environ,
        "PATH": str(empty),  # no chromium
        "VK_DRIVER_FILES": str(tmp_path / "no-driver.json"),  # no Vulkan driver
    }
    env.pop("VK_ICD_FILENAMES", None)
    done = subprocess.run(
        [sys.executable, str(SCRIPT), "--out", str(tmp_path / "out")],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert done.returncode == 2, done.stderr
    assert APT_CHROMIUM in done.stderr and APT_VULKAN in done.stderr, done.stderr
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_screenshots_show_the_demo(tmp_path: Path) -> None:
    require_chromium()  # skip with the apt-get line on a fresh machine; fail under CI=true
    require_vulkan()
    script = _script()
    out = tmp_path / "docs"
    done = subprocess.run(
        [sys.executable, str(SCRIPT), "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )
    assert done.returncode == 0, done.stderr[-4000:]
    for name in PICTURES:
        assert (out / name).stat().st_size < script.MAX_BYTES, name

    # The audit report: its window, a title, tables and the SPC charts in the picture.
    audit = _rgb(out / "audit.png")
    assert audit.shape == (script.AUDIT_SIZE[1], script.AUDIT_SIZE[0], 3)
    assert (audit < 235).any(axis=2).mean() > 0.05, "blank page"
    title = audit[16:56, 16:420]  # "posetrail post-shift audit", h1 at the 24 px margin
    beside = audit[16:56, 700:1260]  # the rest of the title line is empty
    assert dark_share(title) > 0.03, f"no title text: {dark_share(title):.2%}"
    assert dark_share(beside) < 0.002, f"text beside the title: {dark_share(beside):.2%}"
    assert near(audit, 0x1A73E8) > 1000, "no chart series (#1a73e8) in the picture"
    assert near(audit, 0xD93025) > 200, "no limit lines (#d93025) in the picture"

    # The recordings: the 3-D view shows the part, on the viewer's dark background.
    for name, size in (("shift.png", script.SHIFT_SIZE), ("trace.png", script.TRACE_SIZE)):
        rgb = _rgb(out / name)
        height, width = rgb.shape[:2]
        assert width == size[0] and 0.9 * size[1] <= height <= size[1], (name, rgb.shape)
        picture = three_d_view(out / name)
        assert shows_a_part(picture), f"{name}: {picture}"
        view = view_region(rgb, name)
        assert np.median(view) < 40 and picture.share < 0.2, f"{name}: not a 3-D view"


def test_the_view_measure_sees_an_empty_grid(tmp_path: Path) -> None:
    """The measure used above can fail: a recording's picture with the 3-D view blanked
    to its background (the part off screen) does not show a part."""
    rgb = np.full((803, 1680, 3), 13, dtype=np.uint8)
    rgb[::40, :] = 40  # grid lines, darker than scene pixels
    rgb[:, ::40] = 40
    rgb[:, 840:] = 200  # bright panels to the right of the view
    path = tmp_path / "shift.png"
    path.write_bytes(_png(rgb))
    assert not shows_a_part(three_d_view(path))

"""The README's pictures, taken from the demo: ``audit.png``, ``shift.png``, ``trace.png``.

    make screenshots                            # writes docs/*.png
    .venv/bin/python docs/screenshots.py --out DIR

Runs ``posetrail demo`` into a temporary directory, writes the post-shift report
(``posetrail audit STORE --html``) and the recording of one part (``posetrail trace``),
then shoots the report in headless Chromium and both recordings in rerun's headless
viewer, through the tests' harness (``tests/replay/viewer.py``: bound to 127.0.0.1,
waited until the recording has loaded, the viewer's process group killed at the end).

The part shown is the demo's most telling solved part: one with an outlier if there is
one, else the one with the most feature points. The viewer's side panels are collapsed so
the recording's own views fill the picture. Before a recording's picture is written its
3-D view is measured (:func:`tests.replay.viewer.shows_a_part`): a picture without the
part in view is an error, not a picture.

Exit codes: 0 the three pictures written; 1 a step failed (the message says which);
2 Chromium or a Vulkan driver is missing (the message gives the ``apt-get`` line).
"""

from __future__ import annotations

import argparse
import copy
import io
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:  # the harness lives with the tests
    sys.path.insert(0, str(REPO))

from tests.replay.viewer import Viewer, measure, shows_a_part, spawn_viewer  # noqa: E402
from tests.system import APT_CHROMIUM, APT_VULKAN, CHROMIUM_FLAGS, vulkan_drivers  # noqa: E402

POSETRAIL = Path(sys.executable).parent / "posetrail"
DOCS = Path(__file__).resolve().parent

AUDIT_SIZE = (1280, 1222)  # the title, both summary tables and the first row of charts
# Viewer windows in logical points (the headless viewer renders at scale 1). The shift's
# 3-D view gets half the width: a wide window keeps the features beside the part in it.
SHIFT_SIZE = (1680, 840)
TRACE_SIZE = (1440, 900)
MAX_BYTES = 400_000

SHIFT_VIEWS = ("Part (mm)", "Fit residual (mm)", "Part status")
TRACE_VIEWS = ("Offsets, gates, features", "Residual per feature (mm)")


class Failed(Exception):
    """A step went wrong; the message says which."""


def log(message: str) -> None:
    print(f"screenshots: {message}", file=sys.stderr, flush=True)


# --------------------------------------------------------------------------- system


def chromium_path() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


def missing_system_packages() -> list[str]:
    """What this machine lacks for the pictures, each with the line that installs it."""
    missing = []
    if chromium_path() is None:
        missing.append(
            "Chromium (for the audit report) not found: no chromium or chromium-browser "
            f"on PATH; install it with: {APT_CHROMIUM}"
        )
    if not vulkan_drivers():
        missing.append(
            "A Vulkan driver (for rerun's headless viewer) not found: no driver manifest; "
            f"install it with: {APT_VULKAN}"
        )
    return missing


# --------------------------------------------------------------------------- the demo


def posetrail(*args: str, cwd: Path) -> str:
    done = subprocess.run(
        [str(POSETRAIL), *args], cwd=cwd, capture_output=True, text=True, timeout=300, check=False
    )
    if done.returncode != 0:
        raise Failed(f"posetrail {' '.join(args)} exited {done.returncode}:\n{done.stderr}")
    return done.stdout


def pick_part(store: Path) -> dict[str, Any]:
    """The solved part to show: one with an outlier first, then most feature points,
    then the largest fit residual (its arrows are the easiest to see)."""
    from posetrail.store import read_dataset

    parts = read_dataset(store, "parts").to_pylist()
    features = read_dataset(store, "features").select(["part_id", "outlier"]).to_pylist()
    with_outlier = {f["part_id"] for f in features if f["outlier"]}
    solved = [p for p in parts if p["status"] in ("ok", "out_of_tolerance")]
    if not solved:
        raise Failed(f"the demo store {store} has no solved part")
    return max(
        solved,
        key=lambda p: (p["part_id"] in with_outlier, p["n_points"], p["fit_max_mm"] or 0.0),
    )


# --------------------------------------------------------------------------- pictures


def save_png(png: bytes, path: Path) -> int:
    """Write ``png`` as an optimised 256-colour PNG (UI pictures lose nothing visible)."""
    from PIL import Image

    image = Image.open(io.BytesIO(png)).convert("RGB")
    small = image.quantize(colors=256, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)
    small.save(path, optimize=True)
    size = path.stat().st_size
    if size > MAX_BYTES:
        raise Failed(f"{path} is {size} bytes, more than {MAX_BYTES}")
    return size


def shoot_audit(html: Path, png: Path, work: Path) -> None:
    chromium = chromium_path()
    assert chromium is not None
    raw = work / "audit-raw.png"
    done = subprocess.run(
        [
            chromium,
            *CHROMIUM_FLAGS,
            "--hide-scrollbars",
            f"--user-data-dir={work / 'chromium-profile'}",
            f"--screenshot={raw}",
            f"--window-size={AUDIT_SIZE[0]},{AUDIT_SIZE[1]}",
            html.as_uri(),
        ],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    if done.returncode != 0 or not raw.is_file():
        raise Failed(f"chromium exited {done.returncode}:\n{done.stderr[-2000:]}")
    log(f"{png.name}: {save_png(raw.read_bytes(), png) // 1000} kB")


def collapse_panels(viewer: Viewer, store_id: Any) -> None:
    """Collapse the viewer's own panels (sources, blueprint, selection, time) and hide its
    top bar: what is left is the recording's blueprint and the time cursor."""
    blueprint = copy.deepcopy(viewer.client.get_blueprint().blueprint)
    blueprint["/blueprint_panel"] = {"PanelBlueprint": {"state": "Collapsed"}}
    blueprint["/selection_panel"] = {"PanelBlueprint": {"state": "Collapsed"}}
    blueprint["/top_panel"] = {"PanelBlueprint": {"state": "Hidden"}}
    time_panel = blueprint.setdefault("/time_panel", {}).setdefault("TimePanelBlueprint", {})
    time_panel["state"] = "Collapsed"
    viewer.client.set_blueprint(blueprint, store_id=store_id)


def trim_top(png: bytes) -> bytes:
    """Cut the empty strip the hidden top bar leaves: the top rows of one colour inside
    the window's frame."""
    import numpy as np
    from PIL import Image

    image = Image.open(io.BytesIO(png)).convert("RGB")
    inner = np.asarray(image, dtype=np.int16)[:, 16:-16]  # clear of the round corners
    flat = (inner.max(axis=1) - inner.min(axis=1)).max(axis=1) <= 2
    top = int(np.argmin(flat)) if not flat.all() else 0
    out = io.BytesIO()
    image.crop((0, top, image.width, image.height)).save(out, format="PNG")
    return out.getvalue()


def shoot_recording(
    rrd: Path,
    png: Path,
    work: Path,
    *,
    timelines: Sequence[str],
    view_names: Sequence[str],
    part_seq: int,
    window_size: tuple[int, int],
) -> None:
    """The whole viewer window on ``rrd`` at ``part`` = ``part_seq``, once its 3-D view
    shows the part. A fresh viewer each time: it keeps one blueprint per application."""
    with spawn_viewer(work / f"viewer-{png.stem}", window_size=window_size) as viewer:
        state = viewer.open_and_wait(rrd, timelines=timelines, view_names=view_names)
        (view,) = [v for v in state.views if v.view_class == "3D" and v.visible]
        collapse_panels(viewer, state.active_recording)
        picture = measure(viewer.shoot(view.view_id, part_seq))
        if not shows_a_part(picture):
            raise Failed(
                f"{rrd.name}: the 3-D view '{view.name}' does not show the part: {picture}"
            )
        window = viewer.shoot(None, part_seq)
    log(f"{png.name}: 3-D view {picture}; {save_png(trim_top(window), png) // 1000} kB")


# --------------------------------------------------------------------------- main


def take(out: Path, work: Path) -> None:
    demo = work / "demo"
    log(f"posetrail demo --dir {demo}")
    posetrail("demo", "--dir", str(demo), cwd=work)
    store = demo / "store"
    (shift_rrd,) = sorted((store / "recordings").glob("*.rrd"))
    html = work / "audit.html"  # run in the demo's directory: the report names "store"
    posetrail("audit", "store", "--html", str(html), "--no-progress", cwd=demo)
    part = pick_part(store)
    trace_rrd = work / "trace.rrd"
    posetrail("trace", part["part_id"], "--store", str(store), "--rrd", str(trace_rrd), cwd=work)
    log(f"part {part['part_id']} (part_seq {part['part_seq']}, {part['n_points']} points)")

    out.mkdir(parents=True, exist_ok=True)
    shoot_audit(html, out / "audit.png", work)
    shoot_recording(
        shift_rrd,
        out / "shift.png",
        work,
        timelines=("part", "time"),
        view_names=SHIFT_VIEWS,
        part_seq=part["part_seq"],
        window_size=SHIFT_SIZE,
    )
    shoot_recording(
        trace_rrd,
        out / "trace.png",
        work,
        timelines=("part",),
        view_names=TRACE_VIEWS,
        part_seq=0,
        window_size=TRACE_SIZE,
    )


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=DOCS, help="default: docs/ (%(default)s)")
    args = parser.parse_args(argv)

    missing = missing_system_packages()
    if missing:
        for line in missing:
            log(line)
        return 2
    started = time.monotonic()
    try:
        with tempfile.TemporaryDirectory(prefix="posetrail-screenshots-") as tmp:
            take(args.out, Path(tmp))
    except (Failed, AssertionError, ConnectionError, subprocess.TimeoutExpired) as exc:
        log(f"failed: {exc}")
        return 1
    log(f"audit.png, shift.png, trace.png in {args.out} ({time.monotonic() - started:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

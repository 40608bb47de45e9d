"""rerun's headless viewer driven from a test: spawn, open, wait until loaded, screenshot.

The viewer is started through ``rerun.experimental.ViewerClient.spawn`` with a tiny
launcher that execs the wheel's ``rerun`` binary with ``--bind 127.0.0.1`` (``spawn``
has no bind option, and the viewer binds 0.0.0.0 by default). The launcher ``exec``s, so
the spawned pid is the viewer itself and the leader of its own process group;
:func:`spawn_viewer` kills that group at the end and checks nothing is left running.

:func:`headless_viewer` is the test's entry (it skips without a Vulkan driver, fails under
``CI=true``); :func:`spawn_viewer` is the core without pytest, which
``docs/screenshots.py`` uses to take the README's pictures.
"""

from __future__ import annotations

import contextlib
import io
import os
import signal
import socket
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import psutil
from rerun.experimental import ViewerClient, ViewerState

from tests.system import require_vulkan

VENV_BIN = Path(sys.executable).parent


def rerun_binary() -> Path:
    """The viewer binary inside the rerun-sdk wheel (not the Python wrapper script)."""
    import rerun_cli

    return Path(rerun_cli.__file__).parent / "rerun"


def _free_loopback_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class Viewer:
    client: ViewerClient
    pid: int
    port: int

    def listening_addresses(self) -> set[str]:
        """IP addresses the viewer process listens on (TCP)."""
        return {
            c.laddr.ip
            for c in psutil.Process(self.pid).net_connections(kind="tcp")
            if c.status == psutil.CONN_LISTEN
        }

    def open_and_wait(
        self,
        rrd: Path,
        *,
        timelines: Sequence[str],
        view_names: Sequence[str],
        timeout_s: float = 60.0,
    ) -> ViewerState:
        """Open ``rrd``; return the viewer's state once the recording is the active one,
        its ``timelines`` are known and the blueprint's views named ``view_names`` exist."""
        opened = self.client.open(str(rrd.resolve()))
        deadline = time.monotonic() + timeout_s
        while True:
            state = self.client.get_state()
            rec = next((r for r in state.recordings if r.store_id == state.active_recording), None)
            ready = (
                state.active_recording in opened.store_ids
                and rec is not None
                and {t.name for t in rec.timelines} >= set(timelines)
                and {v.name for v in state.views} >= set(view_names)
                and not state.loading
            )
            if ready:
                return state
            if time.monotonic() > deadline:
                logs = "\n".join(e.message for e in self.client.get_logs()[-20:])
                raise AssertionError(f"{rrd} did not load in {timeout_s} s: {state}\n{logs}")
            time.sleep(0.1)

    def shoot(self, view_id: str | None, part_seq: int) -> bytes:
        """PNG of one view (``None``: the whole window) with the time cursor paused on
        ``part`` = ``part_seq``."""
        self.client.set_time("part", sequence=part_seq, play_state="paused")
        # The view may still be catching up with the new time (or a new blueprint): shoot
        # until two pictures in a row agree.
        last = self._first_screenshot(view_id)
        for _ in range(20):
            time.sleep(0.1)
            png = self.client.take_screenshot(view_id)
            if png == last:
                return png
            last = png
        return last

    def _first_screenshot(self, view_id: str | None, timeout_s: float = 15.0) -> bytes:
        """get_state() lists a blueprint's views a few frames before the UI has them:
        until then a screenshot of one is refused as "not found"."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                return self.client.take_screenshot(view_id)
            except ConnectionError as exc:
                if "not found" not in str(exc).lower() or time.monotonic() > deadline:
                    raise
            time.sleep(0.1)


@contextlib.contextmanager
def headless_viewer(tmp_path: Path) -> Iterator[Viewer]:
    """A headless viewer on a free loopback port; skips (fails under CI=true) without a
    Vulkan driver. Its process group is killed on exit, and checked to be gone."""
    require_vulkan()
    with spawn_viewer(tmp_path) as viewer:
        yield viewer


@contextlib.contextmanager
def spawn_viewer(workdir: Path, *, window_size: tuple[int, int] | None = None) -> Iterator[Viewer]:
    """A headless viewer on a free loopback port, its launcher under ``workdir/bin``; the
    window ``window_size`` (width, height) logical points, else the viewer's 1920x1080.
    Its process group is killed on exit, and checked to be gone. Check for a Vulkan driver
    first (:func:`tests.system.vulkan_drivers`): without one the viewer panics."""
    binary = rerun_binary()
    assert binary.is_file(), f"rerun viewer binary missing: {binary}"
    bin_dir = workdir / "bin"
    bin_dir.mkdir(parents=True, exist_ok=True)
    launcher = bin_dir / "rerun"
    size = f" --window-size {window_size[0]}x{window_size[1]}" if window_size else ""
    launcher.write_text(f'#!/bin/sh\nexec "{binary}" --bind 127.0.0.1{size} "$@"\n')
    launcher.chmod(0o755)
    port = _free_loopback_port()
    old_path = os.environ.get("PATH", "")
    os.environ["PATH"] = os.pathsep.join([str(bin_dir), str(VENV_BIN), old_path])
    try:
        client = ViewerClient.spawn(
            headless=True,
            port=port,
            hide_welcome_screen=True,
            executable_path=str(launcher),
        )
    finally:
        os.environ["PATH"] = old_path
    pid = client._pid
    assert pid is not None
    try:
        assert os.getpgid(pid) == pid, "the viewer should lead its own process group"
        yield Viewer(client, pid, port)
    finally:
        with contextlib.suppress(Exception):
            client.quit(timeout=5.0)
        with contextlib.suppress(ProcessLookupError):
            os.killpg(pid, signal.SIGKILL)
        _assert_gone(pid)


def _assert_gone(pid: int) -> None:
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        try:
            proc = psutil.Process(pid)
            if proc.status() == psutil.STATUS_ZOMBIE:
                with contextlib.suppress(ChildProcessError):
                    os.waitpid(pid, 0)
                return
        except psutil.NoSuchProcess:
            return
        time.sleep(0.1)
    raise AssertionError(f"viewer process {pid} still running")


# --------------------------------------------------------------------------- pictures


@dataclass(frozen=True)
class Picture:
    """What a 3-D view shows, measured on its screenshot.

    ``scene`` pixels are what is neither the dark background nor the grey grid: coloured
    (max − min channel ≥ 40) or bright (max channel ≥ 130: the grey nominal path, label
    text). ``share`` is their fraction of the view; ``spread_x`` / ``spread_y`` the extent
    of the 2nd to 98th percentile of their columns / rows, as a fraction of the view's
    width / height (a few stray axis pixels in a corner do not make a spread).
    """

    width: int
    height: int
    share: float
    spread_x: float
    spread_y: float

    def __str__(self) -> str:
        return (
            f"{self.width}x{self.height} px, scene {self.share:.1%}, "
            f"spread {self.spread_x:.0%} x {self.spread_y:.0%}"
        )


def scene_mask(rgb: npt.NDArray[Any]) -> npt.NDArray[np.bool_]:
    rgb = rgb.astype(np.int16)
    chroma = rgb.max(axis=2) - rgb.min(axis=2)
    return np.asarray((chroma >= 40) | (rgb.max(axis=2) >= 130))


def measure(png: bytes) -> Picture:
    from PIL import Image

    rgb = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))
    height, width = rgb.shape[:2]
    mask = scene_mask(rgb)
    ys, xs = np.nonzero(mask)
    if xs.size < 20:
        return Picture(width, height, float(mask.mean()), 0.0, 0.0)
    x_lo, x_hi = np.percentile(xs, [2, 98])
    y_lo, y_hi = np.percentile(ys, [2, 98])
    return Picture(
        width,
        height,
        float(mask.mean()),
        float((x_hi - x_lo) / width),
        float((y_hi - y_lo) / height),
    )


# Measured on rerun 0.41.0 / llvmpipe, 1920x1080 viewer, 3-D view ~700x760 px: a part
# in view (thin paths, points, labels) is 1.2-1.5 % scene pixels spread over 58-82 % of
# the width, 42-47 % of the height; the camera turned away 0.0 % / 0 %; the empty grid
# before the first part (world axes only) 0.1 %, 13 % x 8 %. Thresholds sit in between.
MIN_SHARE = 0.005
MIN_SPREAD = 0.4


def shows_a_part(picture: Picture) -> bool:
    return (
        picture.share >= MIN_SHARE
        and picture.spread_x >= MIN_SPREAD
        and picture.spread_y >= MIN_SPREAD / 2
    )

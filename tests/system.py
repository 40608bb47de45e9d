"""Checks that need something from the operating system rather than from the venv.

A test that needs a system package calls one of these first::

    from tests.system import require_chromium, require_vulkan

    def test_report_renders(tmp_path):
        chromium = require_chromium()  # path of the browser
        ...

On a machine without the package the test is SKIPPED, and the reason names what is
missing and the exact line that installs it. Under ``CI=true`` (the environment variable
CI sets) the same message FAILS the test instead: CI must keep proving these checks, not
skip them quietly.

For another tool, :func:`require` takes the pieces directly::

    require("ffmpeg", shutil.which("ffmpeg") is not None, "apt-get install -y ffmpeg")
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import NoReturn

import pytest

__all__ = ["in_ci", "missing", "require", "require_chromium", "require_vulkan"]

APT_CHROMIUM = "apt-get install -y --no-install-recommends chromium"
APT_VULKAN = "apt-get install -y --no-install-recommends mesa-vulkan-drivers"

# Where the Vulkan loader looks for drivers (ICD manifests) on Linux.
_VULKAN_ICD_DIRS = (
    "/usr/share/vulkan/icd.d",
    "/usr/local/share/vulkan/icd.d",
    "/etc/vulkan/icd.d",
)


# Headless Chromium as root on a closed network: no sandbox, no GPU, none of the
# background connections that this machine refuses (env skill, "How to explore").
CHROMIUM_FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
)


def in_ci() -> bool:
    """True under ``CI=true`` (also ``1`` / ``yes``, any case)."""
    return os.environ.get("CI", "").strip().lower() in {"true", "1", "yes"}


def missing(what: str, why: str, install: str) -> NoReturn:
    """Skip the running test (fail it under ``CI=true``) for a missing system package."""
    message = f"{what} not available ({why}); install it with: {install}"
    if in_ci():
        pytest.fail(f"CI=true, refusing to skip: {message}", pytrace=False)
    pytest.skip(message)


def require(
    what: str,
    check: bool | Callable[[], bool],
    install: str,
    *,
    why: str = "not found",
) -> None:
    """Go on if ``check`` (a bool or a callable returning one) holds; else :func:`missing`.

    ``what`` names the tool as a reader knows it, ``install`` is the exact command line
    that installs it on Debian / Ubuntu, ``why`` says what was looked for.
    """
    ok = check() if callable(check) else check
    if not ok:
        missing(what, why, install)


def require_chromium() -> str:
    """Path of a Chromium (or Chromium-browser) executable on ``PATH``."""
    found = shutil.which("chromium") or shutil.which("chromium-browser")
    if found is None:
        missing("Chromium", "no chromium or chromium-browser on PATH", APT_CHROMIUM)
    return found


def vulkan_drivers() -> list[str]:
    """Vulkan driver manifests the loader would find (``VK_DRIVER_FILES`` /
    ``VK_ICD_FILENAMES`` first, as the loader does)."""
    override = os.environ.get("VK_DRIVER_FILES") or os.environ.get("VK_ICD_FILENAMES")
    if override:
        return [p for p in override.split(os.pathsep) if Path(p).is_file()]
    return sorted(str(p) for d in _VULKAN_ICD_DIRS for p in Path(d).glob("*.json"))


def require_vulkan() -> list[str]:
    """A Vulkan driver, e.g. Mesa's software rasterizer (lavapipe), for rerun's headless
    viewer, which panics without one. Returns the driver manifests found."""
    drivers = vulkan_drivers()
    if not drivers:
        missing(
            "A Vulkan driver (for rerun's headless viewer)",
            f"no driver manifest in {', '.join(_VULKAN_ICD_DIRS)}",
            APT_VULKAN,
        )
    return drivers

"""The CLI speaks to users: every command says what it does and shows an example."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from posetrail.cli import _COMMANDS


def _posetrail(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "posetrail", *args],
        capture_output=True,
        text=True,
        check=False,
        cwd=cwd,
    )


def test_top_level_help_is_help_not_a_docstring() -> None:
    r = _posetrail("--help")
    assert r.returncode == 0
    assert "``" not in r.stdout and "thin layer" not in r.stdout
    assert "posetrail demo" in r.stdout and "posetrail inspect" in r.stdout


@pytest.mark.parametrize("command", sorted(_COMMANDS))
def test_every_command_has_a_description_and_an_example(command: str) -> None:
    r = _posetrail(command, "--help")
    assert r.returncode == 0, r.stderr
    assert "example:" in r.stdout
    assert f"posetrail {command}" in r.stdout.split("example:")[1]


def test_a_run_that_wrote_nothing_lists_no_outputs(tmp_path: Path) -> None:
    bad = tmp_path / "broken.mcap"
    bad.write_bytes(b"this is not an MCAP file " * 4)
    r = _posetrail("run", str(bad), "--out", str(tmp_path / "store"), "--no-progress")
    assert r.returncode == 1
    assert "outputs in" not in r.stdout
    assert "no outputs written" in r.stdout


@pytest.mark.slow
def test_demo_ends_with_the_next_three_commands(tmp_path: Path) -> None:
    r = _posetrail("demo", "--dir", str(tmp_path / "demo"), "--parts", "6")
    assert r.returncode == 0, r.stderr
    tail = r.stdout.split("next:")[1]
    assert "rerun " in tail and "posetrail audit" in tail and "posetrail trace" in tail


@pytest.mark.slow
def test_simulate_cell_then_inspect_suggests_a_mapping(tmp_path: Path) -> None:
    log = tmp_path / "cell" / "cell.mcap"
    r = _posetrail("simulate", "--style", "cell", "--out", str(log), "--parts", "4")
    assert r.returncode == 0, r.stderr
    assert (log.parent / "posetrail.toml").is_file()
    r = _posetrail("inspect", str(log))
    assert r.returncode == 0, r.stderr
    assert "/cell/probe/result" in r.stdout and "tool0" in r.stdout
    r = _posetrail("inspect", str(log), "--suggest")
    assert r.returncode == 0, r.stderr
    suggested = tomllib.loads(r.stdout)
    assert suggested["frames"]["world"] == "base_link"
    assert any(c.get("topic") == "/cell/probe/result" for c in suggested["channels"])

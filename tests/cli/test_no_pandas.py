"""A command's process never imports pandas (pyarrow's probe for pandas objects would,
at 0.23 s a run), and pandas is importable again once the command is done."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from posetrail.cli import main

CHECK = """
import sys
from posetrail.cli import main
code = main({argv!r})
assert code == 0, code
assert "pandas" not in sys.modules, "a command imported pandas"
# nor the controller file parsers, without --program (10 ms of a 1-s run)
assert "posetrail.controllers" not in sys.modules, "a command imported the controllers"
import pyarrow as pa
assert type(pa.table({{"a": [1]}}).to_pandas()).__name__ == "DataFrame"  # importable again
"""


@pytest.fixture(scope="module")
def shift(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("nopandas") / "shift.mcap"
    assert main(["simulate", "--out", str(out), "--parts", "6"]) == 0
    return out


@pytest.mark.parametrize(
    "command",
    [
        ["run", "--jobs", "1"],  # the recording in this process
        ["run", "--jobs", "2"],  # the recording in the worker
        ["ingest"],
    ],
)
def test_a_command_never_imports_pandas(shift: Path, tmp_path: Path, command: list[str]) -> None:
    argv = [command[0], str(shift), "--out", str(tmp_path / "store"), *command[1:]]
    if command[0] == "run":
        argv.append("--no-progress")
    done = subprocess.run(
        [sys.executable, "-c", CHECK.format(argv=argv)],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert done.returncode == 0, done.stderr[-3000:]

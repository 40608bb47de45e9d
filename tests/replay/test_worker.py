"""The recording written by a child process (replay.worker): the same recording as in
process, its errors reported by the parent, nothing written when the job never came."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from replay import ReplayError, spawn, write_recording
from replay.worker import _LEN, RecordingWorker, _ipc
from tests.replay.builders import Tables
from tests.replay.test_recording import LINEAGE

RERUN = Path(sys.executable).parent / "rerun"


def test_worker_writes_the_same_recording(tmp_path: Path, tables: Tables) -> None:
    (tmp_path / "here").mkdir()
    (tmp_path / "there").mkdir()
    here = write_recording(tmp_path / "here/shift.rrd", **tables.kwargs(), lineage=LINEAGE)
    schemas = {name: table.schema for name, table in tables.kwargs().items()}
    worker = RecordingWorker.start(warm_up=schemas)  # a first, empty recording, discarded
    try:
        worker.send(tmp_path / "there/shift.rrd", **tables.kwargs(), lineage=LINEAGE)
        answer = worker.wait()
    finally:
        worker.close()
    there = tmp_path / "there/shift.rrd"
    assert answer == {"ok": True, "size_bytes": there.stat().st_size, "parts": here.parts}
    done = subprocess.run(
        [str(RERUN), "rrd", "compare", str(here.path), str(there)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    assert [p.name for p in (tmp_path / "there").iterdir()] == ["shift.rrd"]  # no temp file


def test_worker_error_reaches_the_parent(tmp_path: Path, tables: Tables) -> None:
    worker = RecordingWorker.start()
    try:
        bad = tables.kwargs() | {"parts": tables.parts.drop_columns(["fit_rms_mm"])}
        worker.send(tmp_path / "x.rrd", **bad, lineage=LINEAGE)
        with pytest.raises(ReplayError, match=r"recording worker failed.*lacks column.*fit_rms"):
            worker.wait()
    finally:
        worker.close()
    assert list(tmp_path.iterdir()) == []


def test_worker_without_a_whole_job_writes_nothing(tmp_path: Path, tables: Tables) -> None:
    """A parent that dies closes the child's stdin: before the job, or halfway through
    it. Either way the child ends cleanly and writes nothing."""
    worker = RecordingWorker.start()
    worker.close()  # a run that failed: the child is stopped
    alone = subprocess.run(
        [sys.executable, "-m", "replay.worker"],
        input=b"",
        capture_output=True,
        check=False,
        timeout=60,
    )
    assert (alone.returncode, alone.stdout) == (0, b"")
    header = json.dumps({"path": str(tmp_path / "cut.rrd"), "lineage": {}}).encode()
    parts = _ipc(tables.parts).to_pybytes()
    job = _LEN.pack(len(header)) + header + _LEN.pack(len(parts)) + parts[: len(parts) // 2]
    cut = subprocess.run(
        [sys.executable, "-m", "replay.worker"],
        input=job,
        capture_output=True,
        check=False,
        timeout=60,
    )
    assert (cut.returncode, cut.stdout) == (0, b""), cut.stderr
    assert list(tmp_path.iterdir()) == []


def _count_starts(monkeypatch: pytest.MonkeyPatch) -> list[subprocess.Popen[bytes]]:
    """The worker processes started from now on, in order."""
    started: list[subprocess.Popen[bytes]] = []
    real = spawn._start

    def counted() -> spawn.Spawned:
        got = real()
        started.append(got[0])
        return got

    monkeypatch.setattr(spawn, "_start", counted)
    return started


def test_a_spare_started_ahead_takes_the_job(
    tmp_path: Path, tables: Tables, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``spawn.prestart`` (the run's first step) starts the child that the worker then
    uses: one process in all, and the recording it writes is whole."""
    started = _count_starts(monkeypatch)
    spawn.prestart()
    spawn.prestart()  # one spare at most
    assert len(started) == 1
    worker = RecordingWorker.start()
    try:
        worker.send(tmp_path / "shift.rrd", **tables.kwargs(), lineage=LINEAGE)
        answer = worker.wait()
    finally:
        worker.close()
    assert len(started) == 1 and started[0].returncode == 0
    assert answer["ok"] and answer["size_bytes"] == (tmp_path / "shift.rrd").stat().st_size


def test_a_dead_spare_is_replaced_and_an_untaken_one_killed(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    started = _count_starts(monkeypatch)
    spawn.prestart()
    started[0].kill()
    started[0].wait()
    proc, errors = spawn.spawn()  # the dead spare is closed, a new child started
    assert proc is started[1] and proc.poll() is None
    spawn._close((proc, errors))
    spawn.prestart()
    spawn.discard()  # the interpreter's exit: the spare nobody took is killed
    assert started[2].returncode is not None and not spawn._spare

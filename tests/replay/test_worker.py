"""The recording written by a child process (replay.worker): the same recording as in
process, its errors reported by the parent, nothing written when the job never came."""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from pathlib import Path

import pyarrow as pa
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
    assert len(started) == 1 and started[0].returncode is not None  # answered, then reaped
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


def _silent_child() -> RecordingWorker:
    """A worker whose child reads nothing (a child still importing rerun, for as long
    as the test needs) and then dies."""
    proc = subprocess.Popen(
        [sys.executable, "-c", "import sys, time; time.sleep(60); sys.exit(3)"],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
    )
    return RecordingWorker(proc, tempfile.TemporaryFile())


def _more_than_a_pipe_holds(tables: Tables) -> dict[str, pa.Table]:
    job = tables.kwargs()
    job["path_samples"] = pa.concat_tables([job["path_samples"]] * 8)
    assert sum(_ipc(t).size for t in job.values()) > 1 << 17  # a pipe holds 64 KiB
    return job


def test_the_job_goes_down_the_pipe_while_the_parent_goes_on(
    tmp_path: Path, tables: Tables
) -> None:
    """``send`` returns while the child has not read the job (more than the pipe holds):
    the parent writes its own tables meanwhile; ``close`` frees the writing thread."""
    worker = _silent_child()
    worker.send(tmp_path / "x.rrd", **_more_than_a_pipe_holds(tables), lineage=LINEAGE)
    writer = worker._writer
    assert writer is not None and writer.is_alive()  # still writing: send returned
    worker.close()
    assert not writer.is_alive() and worker._proc.returncode is not None


def test_a_child_gone_before_it_took_the_job_is_an_error(tmp_path: Path, tables: Tables) -> None:
    worker = _silent_child()
    worker.send(tmp_path / "x.rrd", **_more_than_a_pipe_holds(tables), lineage=LINEAGE)
    worker._proc.kill()
    with pytest.raises(ReplayError, match=r"recording worker failed.*before it took the job"):
        worker.wait()
    worker.close()
    assert list(tmp_path.iterdir()) == []


def test_the_answer_is_taken_without_waiting_for_the_child_to_exit() -> None:
    """The recording is whole once the child answers; its interpreter's teardown after
    that (0.2 s with rerun loaded) is not waited for, and ``close`` ends it."""
    proc = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time; print('rerun says hello'); "
            'print(\'{"ok": true, "size_bytes": 7, "parts": 2}\', flush=True); time.sleep(60)',
        ],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
    )
    worker = RecordingWorker(proc, tempfile.TemporaryFile())  # noqa: SIM115 (closed by close)
    assert worker.wait() == {"ok": True, "size_bytes": 7, "parts": 2}
    assert proc.poll() is None  # still running: the answer was enough
    worker.close()
    assert proc.returncode is not None

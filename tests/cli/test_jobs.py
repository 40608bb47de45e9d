"""One log given several cores (``process_log(workers=...)``, ``posetrail run --jobs``):
its segments are read on one thread and corrected and written on another, and the
store holds the same bytes as a single-core run."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import pytest

import correct
import posetrail.engines.tasks as tasks
from correct import CorrectConfig
from ingest.reader import LogReader
from posetrail.cli import main
from posetrail.pipeline import process_log
from posetrail.store import open_store
from tests.store.test_store import snapshot, write_shift

SEGMENT_ROWS = 4_000


@pytest.fixture(scope="module")
def log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = write_shift(tmp_path_factory.mktemp("jobs") / "shift.mcap", parts=16, seed=5)
    reader = LogReader(path, segment_rows=SEGMENT_ROWS)
    assert sum(1 for _ in reader.segments()) >= 4  # several segments in flight
    return path


def _data(store: Path) -> dict[str, str]:
    """Every Parquet file's bytes (by hash) and every commit marker (its file lists in
    staging order) of a store; the recording compared apart."""
    return {k: v for k, v in snapshot(store).items() if not k.endswith(".rrd")}


@pytest.mark.parametrize(("recording", "child"), [(False, False), (True, False), (True, True)])
def test_workers_write_the_same_store(
    log: Path, tmp_path: Path, recording: bool, child: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``child``: with spare cores the log is read by a child process (``ingest.child``,
    for logs of at least ``CHILD_READER_BYTES``; here for any) and its recording written
    by another (``replay.worker``)."""
    import posetrail.pipeline as pipeline

    children: list[object] = []
    if child:
        monkeypatch.setattr(pipeline, "CHILD_READER_BYTES", 0)
        real = pipeline.ChildReader

        def spy(*args: Any, **kwargs: Any) -> Any:
            children.append(reader := real(*args, **kwargs))
            return reader

        monkeypatch.setattr(pipeline, "ChildReader", spy)
    snaps, outcomes = [], []
    switch = sys.getswitchinterval()
    for workers in (1, 2, 3):
        store = tmp_path / f"w{workers}"
        outcomes.append(
            process_log(
                log,
                store,
                CorrectConfig(),
                recording=recording,
                segment_rows=SEGMENT_ROWS,
                workers=workers,
            )
        )
        snaps.append(_data(store))
        assert sys.getswitchinterval() == switch  # lowered for the run only
    assert any(k.endswith(".parquet") and "part-3" in k for k in snaps[0])  # pieces
    assert snaps[1] == snaps[0]
    assert snaps[2] == snaps[0]
    assert len(children) == (2 if child else 0)  # workers 2 and 3 read in a child
    for outcome in outcomes[1:]:
        assert outcome.result.parts.equals(outcomes[0].result.parts)
        assert outcome.result.path.equals(outcomes[0].result.path)
        assert outcome.result.warnings == outcomes[0].result.warnings
        assert outcome.status_counts == outcomes[0].status_counts
        assert (outcome.recording is None) == (not recording)


def test_the_recording_starts_before_the_last_path_is_written(
    log: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """On two cores the recording child gets its job once the last segment is corrected,
    before that segment's path is written, and the store is the same as on one core."""
    from posetrail.store.commit import Transaction
    from replay.worker import RecordingWorker

    events: list[str] = []
    real_send, real_add = RecordingWorker.send, Transaction.add_table

    def send(self: RecordingWorker, *args: Any, **kwargs: Any) -> None:
        events.append("recording")
        real_send(self, *args, **kwargs)

    def add_table(self: Transaction, dataset: str, *args: Any, **kwargs: Any) -> None:
        events.append(dataset)
        real_add(self, dataset, *args, **kwargs)

    monkeypatch.setattr(RecordingWorker, "send", send)
    monkeypatch.setattr(Transaction, "add_table", add_table)
    process_log(log, tmp_path / "w2", CorrectConfig(), segment_rows=SEGMENT_ROWS, workers=2)
    paths = events.count("path")
    assert paths >= 4
    assert events[: paths + 1] == ["path"] * (paths - 1) + ["recording", "path"]
    events.clear()
    process_log(log, tmp_path / "w1", CorrectConfig(), segment_rows=SEGMENT_ROWS, workers=1)
    assert "recording" not in events  # one core: the recording is written in this process
    assert _data(tmp_path / "w2") == _data(tmp_path / "w1")


def test_a_failing_segment_fails_the_log_and_commits_nothing(
    log: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    real = correct.correct_log
    calls = []

    def flaky(*args: Any, **kwargs: Any) -> Any:
        calls.append(1)
        if len(calls) == 3:
            raise RuntimeError("segment 2 broke")
        return real(*args, **kwargs)

    monkeypatch.setattr(correct, "correct_log", flaky)
    switch = sys.getswitchinterval()
    store = tmp_path / "store"
    with pytest.raises(RuntimeError, match="segment 2 broke"):
        process_log(log, store, CorrectConfig(), segment_rows=SEGMENT_ROWS, workers=2)
    assert len(calls) == 3  # nothing corrected after the failure
    assert sys.getswitchinterval() == switch
    assert not list(store.glob("_commits/*"))
    assert not list(store.rglob("*.parquet"))
    monkeypatch.setattr(correct, "correct_log", real)
    process_log(log, store, CorrectConfig(), segment_rows=SEGMENT_ROWS, workers=2)
    assert open_store(store).manifest(LogReader(log).sha256) is not None


def _run_cli(log: Path, store: Path, jobs: int, *more: Path) -> None:
    args = ["run", str(log), *map(str, more), "--out", str(store), "--jobs", str(jobs)]
    assert main([*args, "--no-progress", "--no-recording"]) == 0


def test_run_gives_one_log_the_spare_cores(
    log: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    seen: list[int] = []
    real = tasks.process_log

    def spy(*args: Any, **kwargs: Any) -> Any:
        seen.append(kwargs["workers"])
        return real(*args, segment_rows=SEGMENT_ROWS, **kwargs)

    monkeypatch.setattr(tasks, "process_log", spy)
    _run_cli(log, tmp_path / "j1", 1)
    _run_cli(log, tmp_path / "j2", 2)
    _run_cli(log, tmp_path / "j4", 4)
    assert seen == [1, 2, 4]
    assert _data(tmp_path / "j2") == _data(tmp_path / "j1")
    assert _data(tmp_path / "j4") == _data(tmp_path / "j1")
    # A rerun with other jobs finds the log current: workers is not in the run key.
    _run_cli(log, tmp_path / "j1", 2)
    assert seen == [1, 2, 4]


def test_run_with_fewer_logs_than_jobs_shares_the_cores(tmp_path: Path) -> None:
    other = write_shift(tmp_path / "logs" / "b.mcap", parts=3, seed=6)
    first = write_shift(tmp_path / "logs" / "a.mcap", parts=3, seed=7)
    _run_cli(first, tmp_path / "j1", 1, other)
    _run_cli(first, tmp_path / "j4", 4, other)  # two spawn workers, two cores each
    assert _data(tmp_path / "j4") == _data(tmp_path / "j1")


def test_ingest_writes_each_segment_beside_the_next_read(log: Path, tmp_path: Path) -> None:
    """``posetrail ingest --jobs 2``: segment k written while k + 1 is read, same bytes."""
    import duckdb
    import pyarrow.parquet as pq

    from posetrail.pipeline import ingest_only

    for workers in (1, 2):
        ingest_only(log, tmp_path / f"i{workers}", segment_rows=SEGMENT_ROWS, workers=workers)
    one, two = _data(tmp_path / "i1"), _data(tmp_path / "i2")
    assert any("canonical_tcp_pose" in k and "part-3" in k for k in one)  # pieces
    assert two == one
    # Times are delta-encoded, and read back exactly by pyarrow and DuckDB alike.
    tcp = sorted((tmp_path / "i1" / "canonical_tcp_pose").rglob("*.parquet"))
    meta = pq.ParquetFile(tcp[0]).metadata.row_group(0)
    names = [meta.column(i).path_in_schema for i in range(meta.num_columns)]
    stamp = meta.column(names.index("log_time_ns"))
    assert "DELTA_BINARY_PACKED" in stamp.encodings
    table = pq.read_table(tcp)
    ducked = duckdb.sql(
        f"SELECT log_time_ns FROM read_parquet({[str(p) for p in tcp]}) ORDER BY log_time_ns"
    ).fetchnumpy()["log_time_ns"]
    assert (ducked == sorted(table.column("log_time_ns").to_pylist())).all()


def test_ingest_refuses_no_cores(
    log: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["ingest", str(log), "--out", str(tmp_path / "s"), "--jobs", "0"]) == 2
    assert "--jobs must be at least 1, got 0" in capsys.readouterr().err
    assert not (tmp_path / "s").exists()


def test_run_starts_its_recording_child_first(
    log: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``posetrail run`` of one log on two cores starts the recording child before the
    log's task begins (before the stages are imported), and that child writes the
    recording: one child in all; none without a recording or a second core."""
    from replay import spawn

    events: list[str] = []
    real_start, real_process = spawn._start, tasks.process_log

    def counted() -> spawn.Spawned:
        events.append("child")
        return real_start()

    def process(*args: Any, **kwargs: Any) -> Any:
        events.append("log")
        return real_process(*args, **kwargs)

    monkeypatch.setattr(spawn, "_start", counted)
    monkeypatch.setattr(tasks, "process_log", process)
    args = ["run", str(log), "--out", str(tmp_path / "s"), "--jobs", "2", "--no-progress"]
    assert main(args) == 0
    assert events == ["child", "log"]
    assert len(list((tmp_path / "s" / "recordings").glob("*.rrd"))) == 1
    assert main([*args, "--force", "--no-recording"]) == 0  # no recording: no child
    one = ["run", str(log), "--out", str(tmp_path / "t"), "--jobs", "1", "--no-progress"]
    assert main(one) == 0
    assert events == ["child", "log", "log", "log"] and not spawn._spare


def test_a_big_log_s_reading_child_starts_first(
    log: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A log of ``CHILD_READER_BYTES`` or more on two cores: ``posetrail run`` and
    ``posetrail ingest`` start its reading child before the log's task begins, and the
    reader takes that child (one in all); a smaller log starts none."""
    import posetrail.pipeline as pipeline
    from ingest import spawn

    events: list[str] = []
    real_start, real_reader = spawn._start, pipeline._reader

    def counted() -> spawn.Spawned:
        events.append("child")
        return real_start()

    def reader(*args: Any, **kwargs: Any) -> Any:
        events.append("log")
        return real_reader(*args, **kwargs)

    monkeypatch.setattr(spawn, "_start", counted)
    monkeypatch.setattr(pipeline, "_reader", reader)
    monkeypatch.setattr(pipeline, "CHILD_READER_BYTES", 0)
    monkeypatch.setattr(spawn, "CHILD_READER_BYTES", 0)
    run = ["run", str(log), "--jobs", "2", "--no-progress", "--no-recording"]
    assert main([*run, "--out", str(tmp_path / "r")]) == 0
    assert events == ["child", "log"]
    assert main(["ingest", str(log), "--jobs", "2", "--out", str(tmp_path / "i")]) == 0
    assert events == ["child", "log"] * 2 and not spawn._spare
    monkeypatch.setattr(spawn, "CHILD_READER_BYTES", log.stat().st_size + 1)
    monkeypatch.setattr(pipeline, "CHILD_READER_BYTES", log.stat().st_size + 1)
    assert main([*run, "--out", str(tmp_path / "s")]) == 0
    assert events == ["child", "log"] * 2 + ["log"]  # read in this process


def test_a_lone_big_log_is_read_while_it_is_hashed(
    log: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``posetrail run`` of one log read by a child on two cores hands the child its
    job before the log is hashed (``pipeline.start_reading``): the run takes that child
    and writes the same store as on one core; a rerun of a current log stops it and
    processes nothing."""
    import posetrail.engines.batch as batch
    import posetrail.pipeline as pipeline

    events: list[str] = []
    real_reader, real_hash, real_process = pipeline.ChildReader, batch.hash_local, tasks.process_log
    readers: list[Any] = []

    def reader(*args: Any, **kwargs: Any) -> Any:
        events.append("child reads")
        readers.append(real_reader(*args, **kwargs))
        return readers[-1]

    def hashed(*args: Any, **kwargs: Any) -> Any:
        events.append("hash")
        return real_hash(*args, **kwargs)

    def process(*args: Any, **kwargs: Any) -> Any:
        events.append("log")
        return real_process(*args, **kwargs)

    monkeypatch.setattr(pipeline, "CHILD_READER_BYTES", 0)
    monkeypatch.setattr(pipeline, "ChildReader", reader)
    monkeypatch.setattr(batch, "hash_local", hashed)
    monkeypatch.setattr(tasks, "process_log", process)
    run = ["run", str(log), "--no-progress", "--no-recording"]
    assert main([*run, "--jobs", "2", "--out", str(tmp_path / "two")]) == 0
    assert events == ["child reads", "log"]  # the digest came with the child
    assert readers[0].report is not None  # the run's reader was that child
    assert main([*run, "--jobs", "1", "--out", str(tmp_path / "one")]) == 0
    assert events == ["child reads", "log", "hash", "log"]
    assert _data(tmp_path / "two") == _data(tmp_path / "one")
    assert main([*run, "--jobs", "2", "--out", str(tmp_path / "two")]) == 0  # current
    assert events == ["child reads", "log", "hash", "log", "child reads"]
    assert readers[1]._proc is None and not pipeline._early  # stopped, not left behind


def test_the_program_ends_at_once_and_leaves_nothing_behind(log: Path, tmp_path: Path) -> None:
    """``posetrail run`` as the program ends without the interpreter's teardown
    (``cli._exit_now``): its summary is whole on stdout, its exit code the run's, its
    recording whole, and no child process outlives it; a current log (its prestarted
    recording child not taken) and a bad log alike."""
    import subprocess

    from tests.engines.test_batch import _wait_group_gone

    store = tmp_path / "s"

    def program(*args: str | Path) -> subprocess.CompletedProcess[str]:
        cmd = [sys.executable, "-m", "posetrail", "run", *map(str, args), "--no-progress"]
        proc = subprocess.Popen(
            [*cmd, "--out", str(store), "--jobs", "2"],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            start_new_session=True,  # its own process group: its children are in it
        )
        out, err = proc.communicate(timeout=300)
        _wait_group_gone(proc.pid)
        return subprocess.CompletedProcess(cmd, proc.returncode, out, err)

    done = program(log)
    assert done.returncode == 0, done.stderr
    assert "1 processed, 0 skipped" in done.stdout and done.stdout.endswith("\n")
    assert "path/" in done.stdout  # the last lines: where the outputs are
    rrd = next((store / "recordings").glob("*.rrd"))
    rerun = Path(sys.executable).parent / "rerun"
    stats = subprocess.run([str(rerun), "rrd", "stats", str(rrd)], capture_output=True, check=False)
    assert stats.returncode == 0, stats.stderr
    again = program(log)
    assert again.returncode == 0 and "0 processed, 1 skipped" in again.stdout
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not mcap at all")
    bad = program(junk)
    assert bad.returncode == 1 and "junk.mcap: not an MCAP file" in bad.stderr

"""``posetrail run`` over many logs: parallel, incremental, interruptible, concurrent,
queryable with DuckDB and Polars, on a Dask cluster and on S3-compatible storage."""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pyarrow as pa
import pytest

from posetrail.cli import main
from posetrail.engines import expand_inputs
from posetrail.store import filesystem_from_uri, read_dataset
from tests.store.test_store import DATASETS, snapshot, write_shift

README = Path(__file__).resolve().parents[2] / "README.md"


def run(*args: str | Path) -> int:
    return main(["run", *map(str, args), "--no-progress"])


@pytest.fixture(scope="module")
def fleet(tmp_path_factory) -> Path:
    """Four small shifts in two cells (sub-directories), over two days."""
    root = tmp_path_factory.mktemp("fleet")
    for i in range(4):
        write_shift(root / f"cell-{i % 2}" / f"shift-{i}.mcap", seed=10 + i, day=i // 2)
    (root / "cell-0" / "notes.txt").write_text("not a log")
    return root


@pytest.fixture(scope="module")
def reference(fleet, tmp_path_factory) -> Path:
    store = tmp_path_factory.mktemp("ref") / "store"
    assert run(fleet, "--out", store, "--jobs", "1", "--no-recording") == 0
    return store


def _wait_group_gone(pgid: int, timeout: float = 30.0) -> None:
    """Until no process of the group is left (a zombie of ours excepted)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            return
        except PermissionError:
            return
        time.sleep(0.01)
    raise AssertionError(f"process group {pgid} still alive after {timeout} s")


def _popen(*args: str | Path) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "posetrail", "run", *map(str, args), "--no-progress"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,  # its own process group: the workers die with it
    )


# ---------------------------------------------------------------------- inputs
def test_inputs_files_directories_globs(fleet) -> None:
    all_logs = [str(p) for p in sorted(fleet.rglob("*.mcap"))]
    assert expand_inputs([fleet]) == all_logs
    assert expand_inputs([str(fleet / "cell-*" / "*.mcap")]) == all_logs
    shift_1 = str(fleet / "cell-1" / "shift-1.mcap")
    assert expand_inputs([str(fleet / "**" / "shift-1.mcap"), shift_1]) == [shift_1]
    assert expand_inputs([all_logs[0], fleet / "cell-0"]) == all_logs[:2]


def test_missing_inputs_and_bad_logs_exit_1(fleet, tmp_path: Path, capsys) -> None:
    assert run(tmp_path / "nothing-*.mcap", "--out", tmp_path / "s") == 1
    assert "no file matches" in capsys.readouterr().err
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not mcap at all")
    good = next(fleet.rglob("*.mcap"))
    assert run(junk, good, "--out", tmp_path / "s", "--jobs", "2", "--no-recording") == 1
    captured = capsys.readouterr()
    assert "junk.mcap: not an MCAP file" in captured.err
    assert "1 processed, 0 skipped (already in the store), 1 failed" in captured.out
    assert read_dataset(tmp_path / "s", "ingest").num_rows == 1
    assert run(fleet, "--out", tmp_path / "s", "--jobs", "0") == 2
    assert run(fleet, "--out", tmp_path / "s", "--scheduler", "tcp://x:1") == 2


# ---------------------------------------------------------------------- parallel, skip
def test_parallel_run_equals_serial_and_rerun_skips(fleet, reference, tmp_path: Path) -> None:
    store = tmp_path / "store"
    proc = subprocess.run(
        [sys.executable, "-m", "posetrail", "run", str(fleet), "--out", str(store), "-j", "2",
         "--no-recording"],
        capture_output=True, text=True, check=False,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert re.search(r"4/4 logs .* parts/s", proc.stderr)  # the progress bar
    assert "4 processed, 0 skipped" in proc.stdout and "(local, 2 job(s))" in proc.stdout
    assert snapshot(store) == snapshot(reference)
    before = {p: p.stat().st_mtime_ns for p in store.rglob("*.parquet")}
    proc = subprocess.run(
        [sys.executable, "-m", "posetrail", "run", str(fleet), "--out", str(store), "-j", "2",
         "--no-recording"],
        capture_output=True, text=True, check=False,
    )  # fmt: skip
    assert proc.returncode == 0
    assert "0 processed, 4 skipped" in proc.stdout  # nothing decoded: hashed and skipped
    assert {p: p.stat().st_mtime_ns for p in store.rglob("*.parquet")} == before


def test_recording_requested_later_is_not_skipped(fleet, tmp_path: Path) -> None:
    log = next(fleet.rglob("*.mcap"))
    store = tmp_path / "store"
    assert run(log, "--out", store, "--no-recording") == 0
    assert run(log, "--out", store) == 0
    assert len(list((store / "recordings").glob("*.rrd"))) == 1
    assert run(log, "--out", store) == 0  # now current: skipped, recording kept
    assert len(list((store / "recordings").glob("*.rrd"))) == 1


# ---------------------------------------------------------------------- crash, concurrency
@pytest.mark.slow
def test_sigkill_mid_run_then_rerun_gives_the_uninterrupted_store(
    fleet, reference, tmp_path: Path
) -> None:
    store = tmp_path / "store"
    proc = _popen(fleet, "--out", store, "--jobs", "2", "--no-recording")
    deadline = time.monotonic() + 60
    while not list((store / "_commits").glob("*.json")) and time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.005)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL
    _wait_group_gone(proc.pid)  # the workers die asynchronously: their locks go with them
    committed = len(list((store / "_commits").glob("*.json")))
    assert 1 <= committed < 4, "the kill came too late to interrupt anything"
    assert run(fleet, "--out", store, "--jobs", "2", "--no-recording") == 0
    assert snapshot(store) == snapshot(reference)


def test_two_runs_at_once_on_one_store(fleet, reference, tmp_path: Path) -> None:
    store = tmp_path / "store"
    a = _popen(fleet, "--out", store, "--jobs", "1", "--no-recording")
    b = _popen(fleet, "--out", store, "--jobs", "1", "--no-recording", "--force")
    for p in (a, b):
        _out, err = p.communicate(timeout=120)
        assert p.returncode == 0, err
    assert snapshot(store) == snapshot(reference)


# ---------------------------------------------------------------------- queries
def _recipes(lang: str) -> list[str]:
    text = README.read_text(encoding="utf-8")
    section = text.split("## Batch reprocessing", 1)[1]
    return re.findall(rf"```{lang}\n(.*?)```", section, flags=re.S)


def test_readme_duckdb_recipes_run(reference) -> None:
    import duckdb

    recipes = _recipes("sql")
    assert len(recipes) >= 2
    con = duckdb.connect()
    results = [con.sql(sql.replace("DIR", str(reference))).fetchall() for sql in recipes]
    parts = read_dataset(reference, "parts")
    by_hour, trend = results[0], results[1]
    n_oot = sum(1 for s in parts.column("status").to_pylist() if s == "out_of_tolerance")
    assert sum(r[-2] for r in by_hour) == n_oot  # out-of-tolerance count column
    assert sum(r[-1] for r in by_hour) == parts.num_rows  # parts count column
    fixtures = set(parts.column("fixture_id").to_pylist())
    assert {r[0] for r in trend} == fixtures
    assert all(len(r) >= 4 for r in trend)


def test_readme_polars_recipes_run(reference) -> None:
    pytest.importorskip("polars")
    for code in _recipes("python"):
        scope: dict[str, object] = {}
        exec(code.replace('"DIR', f'"{reference}'), scope)  # the README's code, verbatim
        for value in scope.values():
            if type(value).__name__ == "DataFrame":
                assert value.height > 0  # type: ignore[attr-defined]


# ---------------------------------------------------------------------- dask
def test_dask_engine_gives_the_local_store(fleet, reference, tmp_path: Path) -> None:
    distributed = pytest.importorskip("distributed")
    store = tmp_path / "store"
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=False, host="127.0.0.1", protocol="tcp",
        dashboard_address=None,
    ) as cluster:  # fmt: skip
        rc = run(fleet, "--out", store, "--engine", "dask", "--scheduler",
                 cluster.scheduler_address, "--no-recording")  # fmt: skip
        assert rc == 0
    assert snapshot(store) == snapshot(reference)


# ---------------------------------------------------------------------- S3
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def s3(monkeypatch) -> str:
    server_mod = pytest.importorskip("moto.server")
    boto3 = pytest.importorskip("boto3")
    port = _free_port()
    server = server_mod.ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    endpoint = f"http://127.0.0.1:{port}"
    for key, value in {
        "AWS_ACCESS_KEY_ID": "testing",
        "AWS_SECRET_ACCESS_KEY": "testing",
        "AWS_DEFAULT_REGION": "us-east-1",
        "AWS_REGION": "us-east-1",
        "AWS_ENDPOINT_URL": endpoint,
    }.items():
        monkeypatch.setenv(key, value)
    boto3.client("s3", endpoint_url=endpoint).create_bucket(Bucket="plant")
    yield "plant"
    server.stop()


def _without_names(table: pa.Table) -> pa.Table:
    keep = [c for c in table.column_names if c != "source_file"]
    keys = [c for c in ("log", "part_seq", "topic", "log_time_ns", "feature_id", "index")
            if c in keep]  # fmt: skip
    return table.select(keep).sort_by([(c, "ascending") for c in keys])


def test_s3_inputs_and_store(fleet, reference, s3) -> None:
    import pyarrow.fs as pafs

    fs, _ = filesystem_from_uri(f"s3://{s3}")
    logs = sorted(fleet.rglob("*.mcap"))[:2]
    for p in logs:
        pafs.copy_files(str(p), f"{s3}/in/{p.parent.name}/{p.name}", destination_filesystem=fs)
    store = f"s3://{s3}/store"
    assert run(f"s3://{s3}/in/*/*.mcap", "--out", store, "--jobs", "1") == 0
    local = Path(str(reference) + "-subset")
    assert run(*logs, "--out", local, "--jobs", "1", "--no-recording") == 0
    for name in DATASETS:
        remote_table = read_dataset(store, name)
        assert _without_names(remote_table).equals(_without_names(read_dataset(local, name)))
    names = set(read_dataset(store, "parts").column("source_file").to_pylist())
    assert names == {f"s3://{s3}/in/{p.parent.name}/{p.name}" for p in logs}
    listing = [i.path for i in fs.get_file_info(pafs.FileSelector(f"{s3}/store", recursive=True))]
    assert any(p.endswith(".rrd") for p in listing)
    assert not any("/_staging/" in p or "/_journal/" in p for p in listing)
    assert run(f"s3://{s3}/in/", "--out", store, "--jobs", "1") == 0  # all skipped
    assert len(read_dataset(store, "ingest")) == 2

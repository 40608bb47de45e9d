"""The Parquet store: layout, sanitising, per-log atomic commits, recovery, metadata."""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.dataset as ds
import pyarrow.parquet as pq
import pytest

from ingest.schema import Role
from ingest.writer import write_log
from posetrail.cli import main
from posetrail.sim.shift import SimConfig, simulate_shift
from posetrail.store import (
    FAULT_ENV,
    open_store,
    partition_value,
    read_dataset,
)

DATASETS = ("parts", "features", "programs", "path", "ingest", "ingest_topics")


# ---------------------------------------------------------------------- helpers
def write_shift(path: Path, *, parts: int = 5, seed: int = 0, day: int = 0) -> Path:
    """A small simulated shift; ``day`` moves it to another UTC date."""
    start = SimConfig().start_ns + day * 86_400 * 1_000_000_000
    shift = simulate_shift(SimConfig(n_parts=parts, seed=seed, start_ns=start))
    path.parent.mkdir(parents=True, exist_ok=True)
    return write_log(shift.tables, path, "ros2")


def snapshot(store: Path) -> dict[str, str]:
    """Everything a reader can see: each data file's bytes (by hash) and each commit
    marker without its time and transaction id. Locks and nothing else may differ."""
    out: dict[str, str] = {}
    for f in sorted(store.rglob("*")):
        rel = f.relative_to(store).as_posix()
        if f.is_dir() or rel == "_lock":
            continue
        if rel.startswith("_commits/"):
            data = json.loads(f.read_text())
            data.pop("committed_at")
            data.pop("txid")
            out[rel] = json.dumps(data, sort_keys=True)
        else:
            out[rel] = hashlib.sha256(f.read_bytes()).hexdigest()
    return out


def run(*args: str | Path) -> int:
    return main(["run", *map(str, args), "--no-progress"])


def run_subprocess(*args: str | Path, env: dict[str, str] | None = None) -> int:
    proc = subprocess.run(
        [sys.executable, "-m", "posetrail", "run", *map(str, args), "--no-progress"],
        capture_output=True,
        text=True,
        env={**os.environ, **(env or {})},
        check=False,
    )
    return proc.returncode


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> list[Path]:
    root = tmp_path_factory.mktemp("logs")
    return [
        write_shift(root / "a.mcap", seed=1),
        write_shift(root / "b.mcap", seed=2, day=1),
    ]


@pytest.fixture(scope="module")
def reference(logs, tmp_path_factory) -> Path:
    store = tmp_path_factory.mktemp("reference") / "store"
    assert run(*logs, "--out", store, "--jobs", "1", "--no-recording") == 0
    return store


# ---------------------------------------------------------------------- layout
def test_layout_is_hive_by_date_fixture_and_log(reference) -> None:
    files = sorted(p.relative_to(reference).as_posix() for p in reference.rglob("*.parquet"))
    parts = [f for f in files if f.startswith("parts/")]
    assert parts, files
    for f in parts:
        _name, date, fixture, log, leaf = f.split("/")
        assert date.startswith("date=20") and fixture.startswith("fixture=FX-")
        assert log.startswith("log=") and len(log) == 4 + 16 and leaf == "part-0.parquet"
    assert {f.split("/")[1] for f in parts} == {"date=2025-12-06", "date=2025-12-07"}
    assert all(f.count("/") == 2 for f in files if f.startswith("ingest/"))
    assert sorted(p.name for p in (reference / "_commits").iterdir()) == sorted(
        f.split("/")[1][4:] + ".json" for f in files if f.startswith("ingest/")
    )
    assert not (reference / "_staging").exists() and not (reference / "_journal").exists()


def test_contract_reader_and_read_dataset_agree(reference) -> None:
    for name in DATASETS:
        direct = ds.dataset(reference / name, format="parquet", partitioning="hive").to_table()
        mine = read_dataset(reference, name)
        assert direct.num_rows == mine.num_rows > 0
        assert "log" in mine.column_names
    parts = read_dataset(reference, "parts")
    # the partition values agree with the rows they hold
    for row in parts.select(["fixture", "fixture_id", "date", "start_ns"]).to_pylist():
        assert row["fixture"] == row["fixture_id"]
        assert row["date"] in ("2025-12-06", "2025-12-07")


def test_units_and_provenance_survive(reference, logs) -> None:
    for dataset in (ds.dataset(reference / "parts", format="parquet", partitioning="hive"),):
        schema = dataset.schema
        assert schema.field("A_deg").metadata == {b"unit": b"deg"}
        assert schema.field("px_mm").metadata == {b"unit": b"mm"}
        assert schema.field("start_ns").metadata == {b"unit": b"ns"}
    assert read_dataset(reference, "path").schema.field("deviation_mm").metadata == {b"unit": b"mm"}
    f = next((reference / "parts").rglob("*.parquet"))
    meta = pq.read_schema(f).metadata
    assert meta[b"posetrail_version"] == b"0.1.0"
    assert len(meta[b"config_hash"]) == 16
    assert meta[b"source_file"].decode() in {str(p) for p in logs}
    assert len(meta[b"source_sha256"]) == 64


# ---------------------------------------------------------------------- sanitising
NASTY_FIXTURES = ["../../etc", "/etc/passwd", "ctl\x00\n\x1b[31mred", "FX=01/../..", ""]
NASTY_PARTS = ["../../../tmp/escape", "/abs/part", "..", "a\\b\tc", "%2e%2e%2f"]


def _nasty_shift(path: Path) -> tuple[Path, list[str], list[str]]:
    shift = simulate_shift(SimConfig(n_parts=10, seed=3, n_fixtures=2))
    tables = dict(shift.tables)
    events = tables[Role.PART_EVENT]
    old_fx = sorted(set(events.column("fixture_id").to_pylist()))
    old_parts = list(dict.fromkeys(events.column("part_id").to_pylist()))
    fx_map = {old: NASTY_FIXTURES[i] for i, old in enumerate(old_fx)}
    part_map = {old: NASTY_PARTS[i % len(NASTY_PARTS)] + f"#{i}" for i, old in enumerate(old_parts)}

    def remap(table: pa.Table, column: str, mapping: dict[str, str]) -> pa.Table:
        values = [mapping.get(v, v) for v in table.column(column).to_pylist()]
        i = table.schema.get_field_index(column)
        return table.set_column(i, table.schema.field(i), pa.array(values, pa.string()))

    events = remap(events, "fixture_id", fx_map)
    tables[Role.PART_EVENT] = remap(events, "part_id", part_map)
    tables[Role.FEATURE] = remap(tables[Role.FEATURE], "part_id", part_map)
    tables[Role.TRANSFORM] = remap(tables[Role.TRANSFORM], "child_frame", fx_map)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_log(tables, path, "json")  # json carries NUL and control characters intact
    return path, sorted(fx_map.values()), sorted(part_map.values())


def test_partition_values_are_safe_and_distinct() -> None:
    values = [partition_value(t) for t in [*NASTY_FIXTURES, *NASTY_PARTS, "FX-01", "unknown"]]
    assert len(set(values)) == len(values)
    for v in values:
        assert v and "/" not in v and "\\" not in v and "=" not in v and "%" not in v
        assert v not in (".", "..") and not v.startswith(".") and v.isprintable()
    assert partition_value("FX-01") == "FX-01"
    assert partition_value(None) == "unknown"


def test_hostile_ids_stay_inside_the_store_and_keep_their_text(tmp_path: Path) -> None:
    work = tmp_path / "work"
    log_path, fixtures, part_ids = _nasty_shift(work / "logs" / "nasty.mcap")
    before = set(tmp_path.rglob("*"))
    store = work / "deep" / "store"
    assert run(log_path, "--out", store, "--jobs", "1") == 0
    created = set(tmp_path.rglob("*")) - before
    assert created
    for p in created:
        assert store in p.parents or p == store or p in store.parents, p
    parts = read_dataset(store, "parts")
    assert parts.num_rows == 10
    assert sorted(set(parts.column("fixture_id").to_pylist())) == fixtures
    assert sorted(parts.column("part_id").to_pylist()) == part_ids
    direct = ds.dataset(store / "parts", format="parquet", partitioning="hive").to_table()
    assert sorted(direct.column("part_id").to_pylist()) == part_ids
    feats = read_dataset(store, "features")
    assert set(feats.column("part_id").to_pylist()) <= set(part_ids)
    assert feats.num_rows == parts.column("n_points").to_numpy().sum()
    for f in store.rglob("*"):
        assert f.name.isprintable() and ".." not in f.relative_to(store).parts


# ---------------------------------------------------------------------- commits
def test_reprocessing_replaces_rows_never_duplicates(logs, reference, tmp_path: Path) -> None:
    store = tmp_path / "store"
    for extra in ([], ["--force"], ["--force", "--jobs", "2"]):
        assert run(*logs, "--out", store, "--no-recording", *extra) == 0
        assert snapshot(store) == snapshot(reference)
    cfg = tmp_path / "tight.toml"
    cfg.write_text("[tolerances]\nmax_translation_mm = 0.5\n")
    assert run(*logs, "--out", store, "--no-recording", "--config", cfg) == 0
    parts = read_dataset(store, "parts")
    assert parts.num_rows == read_dataset(reference, "parts").num_rows
    (chash,) = set(parts.column("config_hash").to_pylist())
    assert chash != read_dataset(reference, "parts").column("config_hash")[0].as_py()
    assert pc.sum(pc.equal(parts.column("status"), "out_of_tolerance")).as_py() > 0
    manifests = open_store(store).manifests()
    assert len(manifests) == 2 and {m.config_hash for m in manifests} == {chash}


def test_crash_inside_a_commit_is_rolled_forward(logs, reference, tmp_path: Path) -> None:
    store = tmp_path / "store"
    # The first commit dies after 3 of its file moves: some of the log's partitions are
    # in place, the commit marker is not.
    rc = run_subprocess(*logs, "--out", store, "--jobs", "1", "--no-recording",
                        env={FAULT_ENV: "apply:3"})  # fmt: skip
    assert rc == -signal.SIGKILL
    assert list((store / "_journal").glob("*.json"))
    assert not list((store / "_commits").glob("*.json"))
    assert run(*logs, "--out", store, "--no-recording") == 0
    assert snapshot(store) == snapshot(reference)


def test_crash_while_replacing_keeps_a_readable_store(logs, reference, tmp_path: Path) -> None:
    store = tmp_path / "store"
    assert run(*logs, "--out", store, "--no-recording") == 0
    rc = run_subprocess(*logs, "--out", store, "--jobs", "1", "--no-recording", "--force",
                        env={FAULT_ENV: "apply:2"})  # fmt: skip
    assert rc == -signal.SIGKILL
    # a reader settles the interrupted commit first and sees each row once
    assert read_dataset(store, "parts").num_rows == read_dataset(reference, "parts").num_rows
    assert run(*logs, "--out", store, "--no-recording") == 0
    assert snapshot(store) == snapshot(reference)


def test_recover_removes_dead_staging_and_orphans_but_not_live_work(logs, tmp_path: Path) -> None:
    store = tmp_path / "store"
    assert run(logs[0], "--out", store, "--no-recording") == 0
    dead = store / "_staging" / "dead"
    (dead / "parts").mkdir(parents=True)
    (dead / "parts" / "x.parquet").write_bytes(b"junk")
    live = store / "_staging" / "live"
    live.mkdir()
    owner = (store / "_staging" / "live.lock").open("wb")
    fcntl.flock(owner.fileno(), fcntl.LOCK_EX)
    some = next((store / "parts").rglob("*.parquet"))
    orphan = some.parent.parent / "log=0123456789abcdef" / "part-0.parquet"
    orphan.parent.mkdir()
    orphan.write_bytes(some.read_bytes())
    n = read_dataset(store, "parts").num_rows
    assert n == 5  # readers trust commits only
    done = open_store(store).recover()
    assert (done.staging, done.orphans) == (1, 1)
    assert not dead.exists() and live.exists() and not orphan.exists()
    owner.close()
    assert open_store(store).recover().staging == 1
    assert not (store / "_staging").exists()

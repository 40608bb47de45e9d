"""The CLI through its real entry point: outputs, exit codes, messages."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.dataset as ds
import pyarrow.parquet as pq
import pytest

from posetrail.cli import _COMMANDS, main

ENCODINGS = ("ros2", "json", "protobuf")


def _dataset(root: Path, name: str) -> pa.Table:
    return ds.dataset(root / name, format="parquet", partitioning="hive").to_table()


@pytest.fixture(scope="module")
def shifts(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("shifts")
    out = {}
    for enc in ENCODINGS:
        path = root / f"shift-{enc}.mcap"
        assert main(["simulate", "--out", str(path), "--encoding", enc, "--parts", "24"]) == 0
        out[enc] = path
    return out


@pytest.fixture(scope="module")
def stores(shifts, tmp_path_factory) -> dict[str, Path]:
    out = {}
    for enc, path in shifts.items():
        store = tmp_path_factory.mktemp(f"store-{enc}")
        assert main(["run", str(path), "--out", str(store)]) == 0
        out[enc] = store
    return out


def _sorted_parts(store: Path) -> pa.Table:
    parts = _dataset(store, "parts")
    return parts.sort_by("part_seq")


def test_same_shift_in_three_encodings_gives_the_same_parts(stores) -> None:
    ref = _sorted_parts(stores["ros2"])
    assert ref.num_rows == 24
    numeric = [
        f.name
        for f in ref.schema
        if pa.types.is_floating(f.type) and f.name not in ("path_rms_mm", "path_max_mm")
    ]
    for enc in ("json", "protobuf"):
        other = _sorted_parts(stores[enc])
        assert other.column("part_id").to_pylist() == ref.column("part_id").to_pylist()
        assert other.column("status").to_pylist() == ref.column("status").to_pylist()
        for name in [*numeric, "path_rms_mm", "path_max_mm"]:
            a = ref.column(name).to_numpy(zero_copy_only=False).astype(float)
            b = other.column(name).to_numpy(zero_copy_only=False).astype(float)
            np.testing.assert_allclose(b, a, rtol=0, atol=1e-9, err_msg=f"{enc} {name}")


def test_parts_match_the_truth_within_the_noise(shifts, stores) -> None:
    truth = pq.read_table(shifts["ros2"].with_suffix(".truth.parquet"))
    parts = _sorted_parts(stores["ros2"])
    t = {r["part_id"]: r for r in truth.to_pylist()}
    solved = 0
    for row in parts.to_pylist():
        case = t[row["part_id"]]["case"]
        if case == "one_point":
            assert row["status"] == "insufficient_points"
            continue
        if case == "degenerate_pair":
            assert row["status"] == "degenerate", row
            assert row["A_deg"] is None or np.isnan(row["A_deg"])
            continue
        truth_row = t[row["part_id"]]
        for key, tol in (("A_deg", 0.05), ("C_deg", 0.05), ("px_mm", 0.05), ("py_mm", 0.05)):
            assert abs(row[key] - truth_row[key]) < tol, (row["part_id"], key, case)
        if case == "uncorrected_path":
            assert row["status"] == "out_of_tolerance"
            assert "path_max_mm" in row["status_reason"]
        solved += 1
    assert solved >= 20


def test_outlier_is_flagged_in_features(shifts, stores) -> None:
    truth = pq.read_table(shifts["ros2"].with_suffix(".truth.parquet"))
    row = truth.filter(pc.equal(truth.column("case"), "outlier")).to_pylist()[0]
    feats = _dataset(stores["ros2"], "features")
    mine = feats.filter(pc.equal(feats.column("part_id"), row["part_id"]))
    flagged = mine.filter(mine.column("outlier")).column("feature_id").to_pylist()
    assert flagged == [row["outlier_feature_id"]]


def test_ingest_account_balances(stores) -> None:
    for store in stores.values():
        ing = _dataset(store, "ingest").to_pylist()
        assert len(ing) == 1
        r = ing[0]
        assert r["messages_read"] == (
            r["messages_decoded"] + r["messages_ignored"] + r["messages_lost"]
        )
        assert r["messages_lost"] == 0 and not r["truncated"] and not r["damaged"]


def test_rerun_is_idempotent(shifts, tmp_path: Path) -> None:
    store = tmp_path / "store"
    for _ in range(2):
        assert main(["run", str(shifts["json"]), "--out", str(store), "--no-recording"]) == 0
    assert _dataset(store, "parts").num_rows == 24
    assert len(list((store / "parts").iterdir())) == 1
    assert not (store / ".staging").exists()


def test_provenance_columns(stores, shifts) -> None:
    parts = _dataset(stores["ros2"], "parts")
    assert set(parts.column("source_file").to_pylist()) == {str(shifts["ros2"])}
    (sha,) = set(parts.column("source_sha256").to_pylist())
    assert len(sha) == 64
    assert set(parts.column("posetrail_version").to_pylist()) == {"0.1.0"}


def test_recording_written(stores) -> None:
    rrds = list((stores["ros2"] / "recordings").glob("*.rrd"))
    assert len(rrds) == 1 and rrds[0].stat().st_size > 0


def test_exit_codes_and_messages(tmp_path: Path, capsys) -> None:
    assert main(["run", str(tmp_path / "nope.mcap"), "--out", str(tmp_path / "o")]) == 1
    assert "nope.mcap: no such file" in capsys.readouterr().err
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"definitely not mcap")
    assert main(["run", str(junk), "--out", str(tmp_path / "o")]) == 1
    assert "junk.mcap: not an MCAP file" in capsys.readouterr().err
    assert main(["run", "--out", str(tmp_path / "o")]) == 2
    assert main(["frobnicate"]) == 2
    assert main(["simulate", "--out", str(tmp_path / "x.mcap"), "--parts", "0"]) == 2
    assert "--parts must be at least 1" in capsys.readouterr().err


@pytest.mark.parametrize("command", sorted(_COMMANDS))
def test_every_command_has_help(command: str) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "posetrail", command, "--help"],
        capture_output=True,
        text=True,
        check=False,
    )
    assert proc.returncode == 0
    assert "usage: posetrail" in proc.stdout


def test_ingest_command_writes_tables(shifts, tmp_path: Path, capsys) -> None:
    out = tmp_path / "ing"
    assert main(["ingest", str(shifts["protobuf"]), "--out", str(out)]) == 0
    assert "0 lost" in capsys.readouterr().out
    assert _dataset(out, "canonical_tcp_pose").num_rows > 1000
    assert _dataset(out, "ingest").num_rows == 1


def test_demo_says_where_outputs_went(tmp_path: Path, capsys) -> None:
    assert main(["demo", "--dir", str(tmp_path / "demo"), "--parts", "10"]) == 0
    text = capsys.readouterr().out
    assert str(tmp_path / "demo" / "store") in text
    assert ".rrd" in text
    assert _dataset(tmp_path / "demo" / "store", "parts").num_rows == 10

"""Properties of the simulated shift: schemas, determinism, geometry, timing, cases."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

from ingest.schema import SCHEMAS, Role
from posetrail.sim.shift import (
    TRUTH,
    Shift,
    SimConfig,
    SimConfigError,
    simulate_shift,
    write_truth,
)

CASES = {"normal", "one_point", "degenerate_pair", "outlier", "uncorrected_path"}


@pytest.fixture(scope="module")
def shift() -> Shift:
    return simulate_shift(SimConfig(n_parts=40, seed=7))


# ------------------------------------------------------------------------------ helpers


def rot_from_angles(a_deg: float, c_deg: float, b_deg: float) -> np.ndarray:
    a, c, b = np.deg2rad([a_deg, c_deg, b_deg])
    rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    ry = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
    rz = np.array([[np.cos(c), -np.sin(c), 0], [np.sin(c), np.cos(c), 0], [0, 0, 1]])
    return rz @ rx @ ry


def rot_from_quat(w: float, x: float, y: float, z: float) -> np.ndarray:
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def truth_rows(shift: Shift) -> list[dict[str, object]]:
    return list(shift.truth.to_pylist())


def part_features(shift: Shift, part_id: str) -> pa.Table:
    fe = shift.tables[Role.FEATURE]
    return fe.filter(pc.equal(fe["part_id"], part_id))


def xyz(table: pa.Table, prefix: str) -> np.ndarray:
    return np.stack([table[f"{prefix}{a}_mm"].to_numpy() for a in "xyz"], axis=1)


def fixture_T_W_O(shift: Shift, fixture_id: str) -> tuple[np.ndarray, np.ndarray]:
    tf = shift.tables[Role.TRANSFORM]
    row = tf.filter(pc.equal(tf["child_frame"], fixture_id)).to_pylist()
    assert len(row) == 1
    r = row[0]
    assert r["parent_frame"] == "base"
    return rot_from_quat(r["qw"], r["qx"], r["qy"], r["qz"]), np.array(
        [r["x_mm"], r["y_mm"], r["z_mm"]]
    )


def program_waypoints(shift: Shift, program_id: str, log_time_ns: int) -> np.ndarray:
    pr = shift.tables[Role.PROGRAM]
    sel = pr.filter(
        pc.and_(pc.equal(pr["program_id"], program_id), pc.equal(pr["log_time_ns"], log_time_ns))
    )
    assert sel.num_rows >= 8
    assert sel["index"].to_pylist() == list(range(sel.num_rows))
    return xyz(sel, "")


def part_tcp(shift: Shift, row: dict[str, object]) -> pa.Table:
    tcp = shift.tables[Role.TCP_POSE]
    t = tcp["log_time_ns"]
    return tcp.filter(
        pc.and_(
            pc.greater_equal(t, row["start_log_time_ns"]),
            pc.less_equal(t, row["end_log_time_ns"]),
        )
    )


def dist_to_polyline(p: np.ndarray, verts: np.ndarray) -> np.ndarray:
    a, b = verts[:-1], verts[1:]
    ab = b - a
    rel = p[:, None, :] - a[None, :, :]
    u = np.clip(np.einsum("nsk,sk->ns", rel, ab) / np.einsum("sk,sk->s", ab, ab), 0.0, 1.0)
    closest = a[None] + u[..., None] * ab[None]
    return np.min(np.linalg.norm(p[:, None, :] - closest, axis=2), axis=1)


def corrected_path(shift: Shift, row: dict[str, object], corrected: bool) -> np.ndarray:
    x_m = program_waypoints(shift, str(row["program_id"]), int(row["program_log_time_ns"]))
    r_wo, t_wo = fixture_T_W_O(shift, str(row["fixture_id"]))
    if corrected:
        r_om = rot_from_angles(row["A_deg"], row["C_deg"], row["B_deg"])
        t_om = np.array([row["px_mm"], row["py_mm"], row["pz_mm"]])
        x_m = x_m @ r_om.T + t_om
    return x_m @ r_wo.T + t_wo


# -------------------------------------------------------------------------------- tests


def test_schemas_are_exactly_canonical(shift: Shift) -> None:
    assert set(shift.tables) == set(Role)
    for role, table in shift.tables.items():
        assert table.schema.equals(SCHEMAS[role], check_metadata=True), role
        assert table.num_rows > 0, role
    assert shift.truth.schema.equals(TRUTH, check_metadata=True)
    assert shift.truth.num_rows == 40


def test_deterministic_for_a_seed(shift: Shift) -> None:
    again = simulate_shift(SimConfig(n_parts=40, seed=7))
    for role in Role:
        assert again.tables[role].equals(shift.tables[role]), role
    assert again.truth.equals(shift.truth)
    other = simulate_shift(SimConfig(n_parts=40, seed=8))
    assert not other.tables[Role.FEATURE].equals(shift.tables[Role.FEATURE])


def test_tables_sorted_and_stamps_slightly_before_log_time(shift: Shift) -> None:
    for role, table in shift.tables.items():
        log_t = table["log_time_ns"].to_numpy()
        assert np.all(np.diff(log_t) >= 0), role
        lag = log_t - table["stamp_ns"].to_numpy()
        assert lag.min() >= 100_000 and lag.max() <= 2_000_000, role


def test_all_cases_present(shift: Shift) -> None:
    truth = shift.truth
    assert set(truth["case"].to_pylist()) == CASES
    counts = pc.value_counts(truth["case"]).to_pylist()
    assert {c["values"]: c["counts"] for c in counts if c["values"] != "normal"} == {
        "one_point": 1,
        "degenerate_pair": 1,
        "outlier": 1,
        "uncorrected_path": 1,
    }
    small = simulate_shift(SimConfig(n_parts=7))
    assert set(small.truth["case"].to_pylist()) == {"normal"}


def test_truth_consistent(shift: Shift) -> None:
    for row in truth_rows(shift):
        r = rot_from_angles(row["A_deg"], row["C_deg"], row["B_deg"])
        q = rot_from_quat(row["qw"], row["qx"], row["qy"], row["qz"])
        np.testing.assert_allclose(q, r, atol=1e-12)
        assert row["qw"] >= 0
        assert abs(row["A_deg"]) <= 1.5 and abs(row["C_deg"]) <= 1.5
        assert max(abs(row[k]) for k in ("px_mm", "py_mm", "pz_mm")) <= 2.0
        if row["n_points"] <= 2:
            assert row["B_deg"] == 0.0
        else:
            assert abs(row["B_deg"]) <= 0.5
        feats = part_features(shift, str(row["part_id"]))
        assert feats.num_rows == row["n_points"]
        assert set(feats["sigma_mm"].to_pylist()) == {row["sigma_mm"]}
        assert row["ran_corrected"] == (
            row["case"] in ("normal", "outlier")  # the cell fell back to the nominal program
        )


def test_measured_is_rotated_nominal_plus_offset(shift: Shift) -> None:
    for row in truth_rows(shift):
        feats = part_features(shift, str(row["part_id"]))
        r = rot_from_angles(row["A_deg"], row["C_deg"], row["B_deg"])
        t = np.array([row["px_mm"], row["py_mm"], row["pz_mm"]])
        resid = xyz(feats, "measured_") - (xyz(feats, "nominal_") @ r.T + t)
        norm = np.linalg.norm(resid, axis=1)
        sigma = float(row["sigma_mm"])
        if row["case"] == "outlier":
            ids = feats["feature_id"].to_pylist()
            k = ids.index(row["outlier_feature_id"])
            assert 1.4 < norm[k] < 1.6
            norm = np.delete(norm, k)
        else:
            assert row["outlier_feature_id"] is None
        assert np.all(norm < 6 * sigma), (row["part_id"], norm)


def test_point_geometry_of_pairs(shift: Shift) -> None:
    for row in truth_rows(shift):
        if row["n_points"] != 2:
            continue
        nom = xyz(part_features(shift, str(row["part_id"])), "nominal_")
        d = nom[1] - nom[0]
        assert d[2] == 0.0  # both on the same plane: no sign ambiguity in the closed form
        if row["case"] == "degenerate_pair":
            assert d[1] == 0.0 and d[0] != 0.0
        else:
            assert abs(d[1]) > 100.0


def test_tcp_follows_corrected_program(shift: Shift) -> None:
    checked = 0
    for row in truth_rows(shift):
        tcp = part_tcp(shift, row)
        assert tcp.num_rows > 250
        p_w = xyz(tcp, "")
        d = dist_to_polyline(p_w, corrected_path(shift, row, bool(row["ran_corrected"])))
        assert d.max() < 0.15, (row["part_id"], d.max())  # 0.02 mm per axis tracking noise
        assert 0.01 < float(np.sqrt(np.mean(d**2))) < 0.05
        # Orientation: T_W_O · T_O_M · (tool pointing down), within tracking noise.
        r_wo, _ = fixture_T_W_O(shift, str(row["fixture_id"]))
        r_om = rot_from_angles(row["A_deg"], row["C_deg"], row["B_deg"])
        r_expect = r_wo @ (r_om if row["ran_corrected"] else np.eye(3)) @ np.diag([1, -1, -1])
        for k in (0, tcp.num_rows // 2, tcp.num_rows - 1):
            q = [tcp[c][k].as_py() for c in ("qw", "qx", "qy", "qz")]
            assert q[0] >= 0
            cos_angle = (np.trace(rot_from_quat(*q).T @ r_expect) - 1) / 2
            assert np.arccos(min(cos_angle, 1.0)) < 5e-4
        checked += 1
    assert checked == 40


def test_uncorrected_part_deviates_by_the_offset(shift: Shift) -> None:
    (row,) = [r for r in truth_rows(shift) if r["case"] == "uncorrected_path"]
    assert row["ran_corrected"] is False
    p_w = xyz(part_tcp(shift, row), "")
    corrected = corrected_path(shift, row, corrected=True)
    uncorrected = corrected_path(shift, row, corrected=False)
    dev = dist_to_polyline(p_w, corrected)
    expected = np.linalg.norm(corrected - uncorrected, axis=1)
    assert np.median(dev) > 0.3 * np.median(expected)
    assert dev.max() < 1.5 * expected.max() + 0.1
    assert np.median(dev) > 0.2  # far beyond tracking noise


def test_rates_and_windows(shift: Shift) -> None:
    tcp = shift.tables[Role.TCP_POSE]
    js = shift.tables[Role.JOINT_STATE]
    js_msgs = js.filter(pc.equal(js["joint"], "joint_1"))
    assert js.num_rows == 6 * js_msgs.num_rows
    names = js["joint"].to_pylist()[:12]
    assert names == [f"joint_{i}" for i in range(1, 7)] * 2
    for row in truth_rows(shift):
        start, end = row["start_log_time_ns"], row["end_log_time_ns"]
        for table, period in ((tcp, 4_000_000), (js_msgs, 10_000_000)):
            t = table["log_time_ns"]
            sel = table.filter(pc.and_(pc.greater_equal(t, start), pc.less_equal(t, end)))
            stamps = sel["stamp_ns"].to_numpy()
            assert np.all(np.diff(stamps) == period)
            assert abs(np.mean(np.diff(sel["log_time_ns"].to_numpy())) - period) < 50_000
    # Every robot sample belongs to some part's window.
    windows = shift.truth.select(["start_log_time_ns", "end_log_time_ns"]).to_pylist()
    in_window = sum(
        int(
            pc.sum(
                pc.and_(
                    pc.greater_equal(tcp["log_time_ns"], w["start_log_time_ns"]),
                    pc.less_equal(tcp["log_time_ns"], w["end_log_time_ns"]),
                )
            ).as_py()
        )
        for w in windows
    )
    assert in_window == tcp.num_rows


def test_joint_states_smooth_and_filled(shift: Shift) -> None:
    js = shift.tables[Role.JOINT_STATE]
    assert js["velocity"].null_count == 0 and js["effort"].null_count == 0
    for j in range(1, 7):
        q = js.filter(pc.equal(js["joint"], f"joint_{j}"))["position"].to_numpy()
        assert np.all(np.abs(q) < np.pi)
    q1 = js.filter(pc.equal(js["joint"], "joint_1"))
    t = q1["stamp_ns"].to_numpy()
    same_part = np.diff(t) == 10_000_000
    dq = np.diff(q1["position"].to_numpy())[same_part] / 0.01
    assert np.max(np.abs(dq)) < 1.0  # rad/s: a slow cutting motion
    vel = q1["velocity"].to_numpy()
    np.testing.assert_allclose(dq, 0.5 * (vel[1:] + vel[:-1])[same_part], atol=0.05)


def test_programs_and_relog(shift: Shift) -> None:
    pr = shift.tables[Role.PROGRAM]
    msgs = pr.group_by(["program_id", "log_time_ns"]).aggregate([("index", "count")]).to_pylist()
    assert len(msgs) == 3  # two programs at the start, one re-log
    for m in msgs:
        assert 8 <= m["index_count"] <= 30
    motions = set(pr["motion"].to_pylist())
    assert motions == {"ptp", "lin", "circ"}
    quat = np.stack([pr[k].to_numpy() for k in ("qw", "qx", "qy", "qz")], axis=1)
    np.testing.assert_allclose(np.linalg.norm(quat, axis=1), 1.0)
    by_id: dict[str, list[int]] = {}
    for m in msgs:
        by_id.setdefault(m["program_id"], []).append(m["log_time_ns"])
    (relogged,) = [pid for pid, times in by_id.items() if len(times) == 2]
    first, second = sorted(by_id[relogged])
    a = program_waypoints(shift, relogged, first)
    b = program_waypoints(shift, relogged, second)
    assert np.count_nonzero(np.any(a != b, axis=1)) == 1
    # Each part used the latest version not after its start.
    users = [r for r in truth_rows(shift) if r["program_id"] == relogged]
    for r in users:
        expect = second if second <= r["start_log_time_ns"] else first
        assert r["program_log_time_ns"] == expect
    assert {r["program_log_time_ns"] for r in users} == {first, second}


def test_transforms_and_metre_roundtrip(shift: Shift) -> None:
    tf = shift.tables[Role.TRANSFORM]
    assert tf["child_frame"].to_pylist() == ["FX-01", "FX-02", "workpiece"]
    assert set(tf["parent_frame"].to_pylist()) == {"base"}
    assert set(tf["topic"].to_pylist()) == {"/tf_static"}
    for role in (Role.TRANSFORM, Role.TCP_POSE):
        for col in ("x_mm", "y_mm", "z_mm"):
            x = shift.tables[role][col].to_numpy()
            assert np.array_equal((x / 1000.0) * 1000.0, x), (role, col)
    ev = shift.tables[Role.PART_EVENT]
    assert ev["event"].to_pylist()[:2] == ["start", "end"]
    assert set(ev["fixture_id"].to_pylist()) == {"FX-01", "FX-02"}


def test_write_truth_atomic(shift: Shift, tmp_path: Path) -> None:
    out = write_truth(shift.truth, tmp_path / "sub" / "truth.parquet")
    assert pq.read_table(out).equals(shift.truth)
    assert [p.name for p in out.parent.iterdir()] == ["truth.parquet"]


def test_config_validation() -> None:
    with pytest.raises(SimConfigError, match=r"n_fixtures = 9"):
        SimConfig(n_fixtures=9)
    with pytest.raises(SimConfigError, match=r"latency_ms"):
        SimConfig(latency_ms=(0.0, 50.0))


def test_empty_shift() -> None:
    empty = simulate_shift(SimConfig(n_parts=0))
    assert empty.truth.num_rows == 0
    for role in (Role.PART_EVENT, Role.FEATURE, Role.TCP_POSE, Role.JOINT_STATE):
        assert empty.tables[role].num_rows == 0
        assert empty.tables[role].schema.equals(SCHEMAS[role], check_metadata=True)

"""correct_log end to end on small hand-built canonical tables."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest

from correct import CorrectConfig, Tolerances, correct_log
from correct import schema as out
from correct.errors import ConfigError, TableSchemaError
from correct.geometry import matrix_from_angles, matrix_to_quat, quat_to_matrix
from ingest.schema import Role
from tests.correct.correct_builders import (
    PROVENANCE,
    events,
    features,
    program,
    table,
    tcp,
    transform,
)

R_SMALL = matrix_from_angles(np.deg2rad(0.2), np.deg2rad(-0.3))
T_SMALL = np.array([0.11, 0.23, 0.35])
NOM4 = np.array([[0, 0, 0], [300, 0, 0], [0, 200, 0], [300, 200, 25.0]])
NOM2 = np.array([[-100, -150, 0], [150, 120, 0.0]])


def _meas(nom: np.ndarray, r: np.ndarray = R_SMALL, t: np.ndarray = T_SMALL) -> np.ndarray:
    return nom @ r.T + t


def _by_id(tab: pa.Table) -> dict[str, dict[str, object]]:
    return {row["part_id"]: row for row in tab.to_pylist()}


def test_schemas_exact_and_empty_input() -> None:
    res = correct_log({}, PROVENANCE)
    for name, tab in (
        ("parts", res.parts),
        ("features", res.features),
        ("programs", res.programs),
        ("path", res.path),
    ):
        assert tab.schema.equals(out.SCHEMAS[name], check_metadata=True), name
        assert tab.num_rows == 0
    assert res.warnings == ()


def test_statuses_and_precedence() -> None:
    big = np.array([6.0, 0.0, 0.0])  # beyond the 5 mm translation gate
    x_line = np.array([[0, 0, 0], [250, 0, 0.0]])
    ev = events(
        (10, "OK", "start"),
        (20, "OK", "end"),
        (30, "FAR", "start"),
        (40, "FAR", "end"),
        (50, "DEG", "start"),
        (60, "DEG", "end"),
        (70, "ONE", "start"),
        (80, "ONE", "end"),
        (85, "GHOST", "end"),
        (90, "OPEN", "start"),
    )
    feats = table(
        Role.FEATURE,
        features("OK", 11, NOM2, _meas(NOM2))
        + features("FAR", 31, NOM4, _meas(NOM4, t=big))
        + features("DEG", 51, x_line, _meas(x_line))
        + features("ONE", 71, NOM2[:1], _meas(NOM2[:1]))
        + features("OPEN", 91, NOM4, _meas(NOM4)),
    )
    res = correct_log({Role.PART_EVENT: ev, Role.FEATURE: feats}, PROVENANCE)
    parts = _by_id(res.parts)
    assert list(parts) == ["OK", "FAR", "DEG", "ONE", "OPEN"]
    assert res.parts.column("part_seq").to_pylist() == [0, 1, 2, 3, 4]
    assert [parts[p]["status"] for p in parts] == [
        "ok",
        "out_of_tolerance",
        "degenerate",
        "insufficient_points",
        "incomplete",
    ]
    ok = parts["OK"]
    assert ok["method"] == "two_point" and ok["n_points"] == 2
    assert ok["A_deg"] == pytest.approx(0.2, abs=1e-9)
    assert ok["C_deg"] == pytest.approx(-0.3, abs=1e-9)
    assert ok["B_deg"] == 0.0
    assert [ok["px_mm"], ok["py_mm"], ok["pz_mm"]] == pytest.approx(T_SMALL.tolist(), abs=1e-9)
    q = matrix_to_quat(R_SMALL)
    assert [ok["qw"], ok["qx"], ok["qy"], ok["qz"]] == pytest.approx(q.tolist(), abs=1e-12)
    assert ok["sigma_A_deg"] is not None and ok["sigma_B_deg"] is None
    assert "translation_mm 6" in str(parts["FAR"]["status_reason"])
    assert "> 5" in str(parts["FAR"]["status_reason"])
    assert parts["FAR"]["method"] == "lsq6"
    assert "A undetermined" in str(parts["DEG"]["status_reason"])
    assert parts["DEG"]["px_mm"] is None and parts["DEG"]["method"] == "two_point"
    assert parts["ONE"]["method"] == "none"
    assert "1 feature point(s), need at least 2" in str(parts["ONE"]["status_reason"])
    # incomplete: solved all the same, end_ns null
    assert parts["OPEN"]["end_ns"] is None and parts["OPEN"]["method"] == "lsq6"
    assert parts["OPEN"]["A_deg"] == pytest.approx(0.2, abs=1e-9)
    assert "no end event" in str(parts["OPEN"]["status_reason"])
    assert any("GHOST" in w for w in res.warnings)
    assert "GHOST" not in parts
    # no NaN offsets presented with an ok status
    for row in res.parts.to_pylist():
        if row["status"] in ("ok", "out_of_tolerance"):
            assert all(row[c] is not None for c in ("A_deg", "C_deg", "px_mm", "qw"))
    feat = res.features
    assert feat.num_rows == 2 + 4 + 2 + 1 + 4
    deg_rows = feat.filter(pa.compute.equal(feat["part_id"], "DEG"))
    assert deg_rows["residual_mm"].null_count == 2


def test_fit_and_gate_reasons() -> None:
    noisy = _meas(NOM4)
    noisy[3] += [0.0, 0.0, 0.08]  # 4 points: one 0.08 mm off, under the outlier floor
    ev = events((10, "P", "start"), (20, "P", "end"))
    feats = table(Role.FEATURE, features("P", 11, NOM4, noisy, sigma_mm=0.01))
    tol = Tolerances(max_fit_rms_mm=0.01, max_fit_max_mm=0.02)
    cfg = CorrectConfig(tolerances=tol, outlier_k_sigma=20.0)
    res = correct_log({Role.PART_EVENT: ev, Role.FEATURE: feats}, PROVENANCE, cfg)
    row = res.parts.to_pylist()[0]
    assert row["status"] == "out_of_tolerance"
    assert "fit_rms_mm" in row["status_reason"] and "> 0.01" in row["status_reason"]
    assert "fit_max_mm" in row["status_reason"] and "> 0.02" in row["status_reason"]
    assert row["n_outliers"] == 0


def test_outlier_in_pipeline() -> None:
    rng = np.random.default_rng(40)
    nom = rng.uniform(-200, 200, size=(6, 3))
    meas = _meas(nom)
    meas[4] += [0.0, 2.0, 0.0]
    ev = events((10, "P", "start"), (20, "P", "end"))
    feats = table(Role.FEATURE, features("P", 11, nom, meas, sigma_mm=0.001))
    res = correct_log({Role.PART_EVENT: ev, Role.FEATURE: feats}, PROVENANCE)
    row = res.parts.to_pylist()[0]
    assert row["status"] == "ok" and row["n_outliers"] == 1 and row["n_points"] == 6
    assert res.features.column("outlier").to_pylist() == [False] * 4 + [True, False]
    assert res.features.column("residual_mm").to_pylist()[4] == pytest.approx(2.0, abs=1e-6)


def test_program_selection_latest_not_after_start() -> None:
    ev = events((100, "P1", "start"), (200, "P1", "end"), (300, "P2", "start"), (400, "P2", "end"))
    ev2 = events((500, "P3", "start"), (600, "P3", "end"), program="MISSING")
    progs = table(
        Role.PROGRAM,
        program("PRG", 10, [[0, 0, 0], [1, 0, 0]])
        + program("PRG", 90, [[0, 0, 0], [2, 0, 0], [2, 2, 0]])
        + program("PRG", 100, [[0, 0, 0], [3, 0, 0]])  # same log time as the start: allowed
        + program("PRG", 250, [[0, 0, 0], [4, 0, 0]])
        + program("OTHER", 99, [[9, 9, 9]]),
    )
    feats = table(
        Role.FEATURE,
        features("P1", 110, NOM2, _meas(NOM2))
        + features("P2", 310, NOM2, _meas(NOM2))
        + features("P3", 510, NOM2, _meas(NOM2)),
    )
    res = correct_log(
        {
            Role.PART_EVENT: pa.concat_tables([ev, ev2]),
            Role.FEATURE: feats,
            Role.PROGRAM: progs,
        },
        PROVENANCE,
    )
    parts = _by_id(res.parts)
    assert parts["P1"]["program_log_time_ns"] == 100
    assert parts["P2"]["program_log_time_ns"] == 250
    assert parts["P3"]["program_log_time_ns"] is None
    assert "no program 'MISSING'" in str(parts["P3"]["status_reason"])
    assert parts["P3"]["status"] == "ok"
    rows = res.programs.to_pylist()
    assert [r["part_id"] for r in rows] == ["P1", "P1", "P2", "P2"]
    assert [r["index"] for r in rows] == [0, 1, 0, 1]
    assert rows[1]["nominal_x_mm"] == pytest.approx(3.0)
    assert rows[3]["nominal_x_mm"] == pytest.approx(4.0)


def test_calibration_selection() -> None:
    ev = pa.concat_tables(
        [
            events((100, "A", "start"), (200, "A", "end"), fixture="F1"),
            events((300, "B", "start"), (400, "B", "end"), fixture="F2"),
            events((500, "C", "start"), (600, "C", "end"), fixture="F3"),
            events((50, "D", "start"), (60, "D", "end"), fixture="F1"),
        ]
    )
    tfs = table(
        Role.TRANSFORM,
        [
            transform(10, "F1", [1, 0, 0]),
            transform(90, "F1", [2, 0, 0]),
            transform(150, "F1", [3, 0, 0]),  # after A's start
            transform(70, "F1", [99, 0, 0], parent="world"),  # not from base: ignored
            transform(0, "workpiece", [5, 0, 0]),
            transform(1000, "F3", [7, 0, 0]),  # only later than C's start: the earliest
        ],
    )
    tabs = {Role.PART_EVENT: ev, Role.TRANSFORM: tfs}
    parts = _by_id(correct_log(tabs, PROVENANCE).parts)
    assert (parts["A"]["calibration"], parts["A"]["T_W_O_x_mm"]) == ("fixture", 2.0)
    assert (parts["B"]["calibration"], parts["B"]["T_W_O_x_mm"]) == ("workpiece", 5.0)
    assert (parts["C"]["calibration"], parts["C"]["T_W_O_x_mm"]) == ("fixture", 7.0)
    assert (parts["D"]["calibration"], parts["D"]["T_W_O_x_mm"]) == ("fixture", 1.0)
    no_tf = _by_id(correct_log({Role.PART_EVENT: ev}, PROVENANCE).parts)
    assert no_tf["A"]["calibration"] == "identity"
    assert [no_tf["A"][f"T_W_O_q{c}"] for c in "wxyz"] == [1.0, 0.0, 0.0, 0.0]


def test_corrected_waypoint_pose() -> None:
    """T_W_O · T_O_M · X for positions and orientations, checked with matrices."""
    q_wo = np.array([0.9, 0.1, -0.2, 0.3])
    q_wo /= np.linalg.norm(q_wo)
    r_wo, t_wo = quat_to_matrix(q_wo), np.array([800.0, -200.0, 50.0])
    q_x = np.array([0.0, 1.0, 0.0, 0.0])  # tool pointing down
    wps = np.array([[10.0, 20.0, 5.0], [200.0, 20.0, 5.0], [200.0, 150.0, 5.0]])
    ev = events((10, "P", "start"), (20, "P", "end"))
    tabs = {
        Role.PART_EVENT: ev,
        Role.FEATURE: table(Role.FEATURE, features("P", 11, NOM4, _meas(NOM4))),
        Role.PROGRAM: table(Role.PROGRAM, program("PRG", 1, wps, q_x)),
        Role.TRANSFORM: table(Role.TRANSFORM, [transform(1, "F1", t_wo, q_wo)]),
    }
    res = correct_log(tabs, PROVENANCE)
    rows = res.programs.to_pylist()
    assert len(rows) == 3
    for row, x in zip(rows, wps, strict=True):
        expected = r_wo @ (R_SMALL @ x + T_SMALL) + t_wo
        assert [row["x_mm"], row["y_mm"], row["z_mm"]] == pytest.approx(expected.tolist(), abs=1e-9)
        nominal = r_wo @ x + t_wo
        got = [row["nominal_x_mm"], row["nominal_y_mm"], row["nominal_z_mm"]]
        assert got == pytest.approx(nominal.tolist(), abs=1e-9)
        r_expected = r_wo @ R_SMALL @ quat_to_matrix(q_x)
        q_got = np.array([row["qw"], row["qx"], row["qy"], row["qz"]])
        assert q_got[0] >= 0.0
        np.testing.assert_allclose(quat_to_matrix(q_got), r_expected, atol=1e-12)


def test_path_deviation_of_offset_line() -> None:
    """Executed path 0.2 mm beside the corrected straight line; a corner and an end."""
    ev = events((100, "P", "start"), (200, "P", "end"))
    t_corr = np.array([0.0, 0.1, 0.0])
    wps = np.array([[0.0, 0.0, 0.0], [100.0, 0.0, 0.0], [100.0, 100.0, 0.0]])
    xs = np.linspace(0.0, 90.0, 10)
    executed = np.column_stack([xs, np.full(10, 0.3), np.zeros(10)])
    beyond = np.array([[100.0, 100.5, 0.0]])  # 0.5 mm past the last corrected waypoint
    outside = np.array([[50.0, 50.0, 50.0]])  # logged after the end event: not this part
    samples = np.vstack([executed, beyond, outside])
    times = [*range(110, 120), 150, 250]
    tabs = {
        Role.PART_EVENT: ev,
        Role.FEATURE: table(Role.FEATURE, features("P", 101, NOM4, NOM4 + t_corr)),
        Role.PROGRAM: table(Role.PROGRAM, program("PRG", 1, wps)),
        Role.TCP_POSE: tcp(times, samples),
    }
    res = correct_log(tabs, PROVENANCE)
    path = res.path.to_pylist()
    assert len(path) == 11
    dev = np.array([p["deviation_mm"] for p in path])
    np.testing.assert_allclose(dev[:10], 0.2, atol=1e-9)
    assert dev[10] == pytest.approx(np.hypot(0.0, 0.4), abs=1e-9)
    assert [p["segment"] for p in path] == [0] * 10 + [1]
    row = res.parts.to_pylist()[0]
    assert row["n_path_samples"] == 11
    assert row["path_max_mm"] == pytest.approx(0.4, abs=1e-9)
    expected_rms = np.sqrt((10 * 0.2**2 + 0.4**2) / 11)
    assert row["path_rms_mm"] == pytest.approx(expected_rms, abs=1e-9)
    assert row["status"] == "ok"
    strict = CorrectConfig(tolerances=Tolerances(max_path_max_mm=0.3))
    row = correct_log(tabs, PROVENANCE, strict).parts.to_pylist()[0]
    assert row["status"] == "out_of_tolerance"
    assert row["status_reason"] == "path_max_mm 0.4 > 0.3"


def test_path_null_without_corrected_program() -> None:
    ev = events((100, "P", "start"), (200, "P", "end"))
    tabs = {
        Role.PART_EVENT: ev,
        Role.FEATURE: table(Role.FEATURE, features("P", 101, NOM2[:1], NOM2[:1])),
        Role.PROGRAM: table(Role.PROGRAM, program("PRG", 1, [[0, 0, 0], [1, 0, 0]])),
        Role.TCP_POSE: tcp([150, 160], [[0, 0, 0], [1, 0, 0]]),
    }
    res = correct_log(tabs, PROVENANCE)
    assert res.programs.num_rows == 0  # no solution: no corrected program
    assert res.path.column("deviation_mm").null_count == 2
    assert res.path.column("segment").null_count == 2
    row = res.parts.to_pylist()[0]
    assert row["n_path_samples"] == 2 and row["path_max_mm"] is None


def test_incomplete_window_and_rerun_association() -> None:
    """A re-run part id gets only its own window's points; an open part ends at the
    next start event, the last open part at the log's last log time."""
    r2 = matrix_from_angles(np.deg2rad(-0.4), np.deg2rad(0.6))
    ev = events(
        (100, "P", "start"),
        (200, "P", "end"),
        (300, "P", "start"),  # re-run, never ended
        (400, "Q", "start"),
        (500, "Q", "end"),
        (600, "P", "start"),  # second re-run, never ended
    )
    feats = table(
        Role.FEATURE,
        features("P", 110, NOM2, _meas(NOM2))
        + features("P", 310, NOM2, _meas(NOM2, r=r2))
        + features("P", 450, NOM2, _meas(NOM2))  # inside Q's window, not P's: dropped
        + features("P", 610, NOM2[:1], _meas(NOM2[:1])),
    )
    samples = tcp([150, 350, 399, 420, 650, 900], np.zeros((6, 3)))
    late = table(Role.TRANSFORM, [transform(900, "other", [0, 0, 0])])
    res = correct_log(
        {Role.PART_EVENT: ev, Role.FEATURE: feats, Role.TCP_POSE: samples, Role.TRANSFORM: late},
        PROVENANCE,
    )
    rows = res.parts.to_pylist()
    assert [(r["part_id"], r["status"]) for r in rows] == [
        ("P", "ok"),
        ("P", "incomplete"),
        ("Q", "insufficient_points"),
        ("P", "incomplete"),
    ]
    assert rows[0]["A_deg"] == pytest.approx(0.2, abs=1e-9)
    assert rows[1]["A_deg"] == pytest.approx(-0.4, abs=1e-9)
    assert [r["n_points"] for r in rows] == [2, 2, 0, 1]
    assert [r["n_path_samples"] for r in rows] == [1, 2, 1, 2]
    assert any("outside every part window" in w for w in res.warnings)


def test_forced_methods() -> None:
    ev = events((10, "P", "start"), (20, "P", "end"))
    nom = np.vstack([NOM2, NOM4])
    feats = table(Role.FEATURE, features("P", 11, nom, _meas(nom)))
    tabs = {Role.PART_EVENT: ev, Role.FEATURE: feats}
    res = correct_log(tabs, PROVENANCE, CorrectConfig(method="two_point"))
    # the first two points are fitted, the others checked against the solution
    assert res.features.column("residual_mm").null_count == 0
    assert max(res.features.column("residual_mm").to_pylist()) < 1e-9
    row = res.parts.to_pylist()[0]
    assert row["method"] == "two_point" and row["status"] == "ok"
    assert row["A_deg"] == pytest.approx(0.2, abs=1e-9)
    row = correct_log(tabs, PROVENANCE, CorrectConfig(method="lsq5")).parts.to_pylist()[0]
    assert row["method"] == "lsq5" and row["C_deg"] == pytest.approx(-0.3, abs=1e-9)
    feats2 = table(Role.FEATURE, features("P", 11, NOM2, _meas(NOM2)))
    tabs2 = {Role.PART_EVENT: ev, Role.FEATURE: feats2}
    row = correct_log(tabs2, PROVENANCE, CorrectConfig(method="lsq6")).parts.to_pylist()[0]
    assert row["status"] == "insufficient_points" and "need at least 3" in row["status_reason"]


def test_collinear_fallback() -> None:
    line = np.linspace(0.0, 1.0, 3)[:, None] * np.array([60.0, 300.0, 0.0])
    ev = events((10, "P", "start"), (20, "P", "end"))
    tabs = {
        Role.PART_EVENT: ev,
        Role.FEATURE: table(Role.FEATURE, features("P", 11, line, _meas(line))),
    }
    row = correct_log(tabs, PROVENANCE).parts.to_pylist()[0]
    assert row["status"] == "degenerate" and "collinear" in row["status_reason"]
    cfg = CorrectConfig(collinear_fallback=True)
    row = correct_log(tabs, PROVENANCE, cfg).parts.to_pylist()[0]
    assert row["status"] == "ok" and row["method"] == "lsq5"
    assert row["A_deg"] == pytest.approx(0.2, abs=1e-9)


def test_bad_inputs() -> None:
    ev = events((10, "P", "start")).drop_columns(["fixture_id"])
    with pytest.raises(
        TableSchemaError, match=r"part_event table: missing columns \['fixture_id'\]"
    ):
        correct_log({Role.PART_EVENT: ev}, PROVENANCE)
    with pytest.raises(ConfigError, match="method='best'"):
        CorrectConfig(method="best")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="max_path_max_mm"):
        Tolerances(max_path_max_mm=0.0)


def test_unknown_event_value_warned() -> None:
    ev = events((10, "P", "start"), (15, "P", "pause"), (20, "P", "end"))
    res = correct_log({Role.PART_EVENT: ev}, PROVENANCE)
    assert res.parts.column("status").to_pylist() == ["insufficient_points"]
    assert any("'pause'" in w for w in res.warnings)


def test_start_start_end_pairs_the_second_start() -> None:
    ev = events((10, "P", "start"), (20, "P", "start"), (30, "P", "end"))
    rows = correct_log({Role.PART_EVENT: ev}, PROVENANCE).parts.to_pylist()
    assert [(r["start_ns"], r["end_ns"], r["status"]) for r in rows] == [
        (10, None, "incomplete"),
        (20, 30, "insufficient_points"),
    ]

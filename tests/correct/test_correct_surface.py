"""Mixed point / surface least squares: the touch patterns, identifiability, locks, outliers."""

from __future__ import annotations

import zlib

import numpy as np
import pyarrow as pa
import pytest

from correct import CorrectConfig, MethodOverride, correct_log
from correct.geometry import apply, matrix_from_angles
from correct.solvers import lsq6
from correct.solvers.surface import dofs_text, lsq_surface, robust_surface
from ingest.schema import Role
from posetrail.sim.touch import (
    EXPECTED_DOFS,
    PATTERNS,
    pattern_features,
    touch_contacts,
    touch_offsets,
)
from tests.correct.correct_builders import PROVENANCE, events, features, table

PLATE = (400.0, 300.0, 20.0)
SIGMA = 0.001


def _pattern_batch(pattern: str, n: int, seed: int, sigma: float = SIGMA) -> tuple[np.ndarray, ...]:
    rng = np.random.default_rng(seed)
    feats = pattern_features(pattern, *PLATE)
    nom = np.array([p for _, p, _ in feats])
    nrm = np.array([v for _, _, v in feats])
    truth = touch_offsets(pattern, n, rng)
    rot = matrix_from_angles(truth[:, 0], truth[:, 1], truth[:, 2])
    meas = touch_contacts(nom, nrm, rot, truth[:, 3:], sigma, rng)
    shape = meas.shape
    return (
        np.broadcast_to(nom, shape).copy(),
        meas,
        np.full(shape[:2], sigma),
        np.broadcast_to(nrm, shape).copy(),
        truth,
    )


def _errors(fit: object, truth: np.ndarray) -> np.ndarray:
    est = np.column_stack([fit.angles, fit.translation])  # type: ignore[attr-defined]
    return est - truth


@pytest.mark.parametrize("pattern", PATTERNS)
def test_each_pattern_solves_exactly_its_parameters_within_the_done_bounds(pattern: str) -> None:
    nom, meas, sig, nrm, truth = _pattern_batch(pattern, 400, seed=zlib.crc32(pattern.encode()))
    fit = lsq_surface(nom, meas, sig, nrm)
    assert not fit.degenerate.any(), fit.reason[:1]
    assert set(dofs_text(fit.solved)) == {EXPECTED_DOFS[pattern]}
    err = _errors(fit, truth)
    assert np.rad2deg(np.abs(err[:, :3])).max() < 0.01
    assert np.abs(err[:, 3:]).max() < 0.01
    held = ~fit.solved[0]
    assert np.all(np.column_stack([fit.angles, fit.translation])[:, held] == 0.0)
    assert np.all(np.isnan(fit.sigma[:, held]))
    assert np.all(np.isfinite(fit.sigma[:, ~held]))
    # The surface residuals are signed distances, tiny at 1 µm noise.
    assert np.abs(fit.residual_mm).max() < 10 * SIGMA


def test_noise_free_patterns_are_exact() -> None:
    for pattern in PATTERNS:
        nom, meas, sig, nrm, truth = _pattern_batch(pattern, 50, seed=2, sigma=0.0)
        fit = lsq_surface(nom, meas, sig, nrm)
        np.testing.assert_allclose(_errors(fit, truth), 0.0, atol=1e-11)


def test_residual_is_signed_along_the_normal_out_of_the_material() -> None:
    nom = np.array([[[0.0, 150.0, 10.0], [200.0, 0.0, 10.0], [200.0, 150.0, 20.0]]])
    nrm = np.array([[[-1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]]])
    # Four searches: the fourth, on the top again, sits 0.01 mm proud of the first.
    nom4 = np.concatenate([nom, [[[100.0, 100.0, 20.0]]]], axis=1)
    nrm4 = np.concatenate([nrm, [[[0.0, 0.0, 1.0]]]], axis=1)
    meas4 = nom4.copy()
    meas4[0, 2, 2] -= 0.01
    meas4[0, 3, 2] += 0.01
    fit = lsq_surface(nom4, meas4, np.full((1, 4), 0.01), nrm4)
    assert dofs_text(fit.solved) == ["A,px,py,pz"]  # two top points along (x, y)
    # Two top searches and A, pz free: both fit exactly; change to three top searches.
    nom5 = np.concatenate([nom4, [[[300.0, 250.0, 20.0]]]], axis=1)
    nrm5 = np.concatenate([nrm4, [[[0.0, 0.0, 1.0]]]], axis=1)
    meas5 = nom5.copy()
    meas5[0, 4, 2] += 0.03  # 0.03 mm out of the material
    fit = lsq_surface(nom5, meas5, np.full((1, 5), 0.01), nrm5, lock=("A", "C", "B"))
    assert dofs_text(fit.solved) == ["px,py,pz"]
    r = fit.residual_mm[0]
    np.testing.assert_allclose(r[2:], [-0.01, -0.01, 0.02], atol=1e-12)
    # fitted is the foot of the measured point on the fitted face
    np.testing.assert_allclose(fit.fitted[0, 4], [300.0, 250.0, 20.01], atol=1e-12)


def test_oblique_single_search_solves_the_translation_closest_to_its_normal() -> None:
    n = np.array([0.6, -0.8, 0.0])
    nom = np.array([[[10.0, 20.0, 5.0]]])
    meas = nom + 0.05 * n
    fit = lsq_surface(nom, meas, np.full((1, 1), 0.001), n[None, None])
    assert dofs_text(fit.solved) == ["py"]
    np.testing.assert_allclose(fit.translation[0], [0.0, -0.0625, 0.0], atol=1e-12)
    assert fit.residual_mm[0, 0] == pytest.approx(0.0, abs=1e-12)


def test_two_top_searches_along_x_give_the_tilt_about_y() -> None:
    nom = np.array([[[50.0, 100.0, 20.0], [350.0, 100.0, 20.0]]])
    nrm = np.array([[[0.0, 0.0, 1.0]] * 2])
    meas = nom.copy()
    meas[0, :, 2] += [0.001, 0.031]  # noise-level y doesn't enter: B and pz only
    meas[0, 1, 1] += 0.002
    fit = lsq_surface(nom, meas, np.full((1, 2), 0.001), nrm)
    assert dofs_text(fit.solved) == ["B,pz"]
    assert fit.angles[0, 2] == pytest.approx(-0.03 / 300.0, rel=1e-6)


def test_mixed_point_and_surface_features() -> None:
    rng = np.random.default_rng(5)
    r = matrix_from_angles(np.deg2rad(0.3), np.deg2rad(-0.4), np.deg2rad(0.2))
    t = np.array([0.4, -0.7, 1.1])
    # One point feature fixes the translation; one search on the x = 0 face, 150 mm
    # from it along y, adds the rotation about z.
    point = np.array([200.0, 150.0, 20.0])
    feats = [(np.array([0.0, 0.0, 10.0]), np.array([-1.0, 0.0, 0.0]))]
    rz = matrix_from_angles(0.0, np.deg2rad(-0.4))
    meas_s = touch_contacts(
        [f[0] for f in feats], [f[1] for f in feats], rz[None], t[None], 0.0, rng
    )
    nom = np.array([[point, feats[0][0]]])
    meas = np.concatenate([apply(rz, t, point[None, None])[:, :1], meas_s], axis=1)
    nrm = np.array([[[np.nan] * 3, feats[0][1]]])
    fit = lsq_surface(nom, meas, np.full((1, 2), 0.001), nrm)
    assert dofs_text(fit.solved) == ["C,px,py,pz"]
    np.testing.assert_allclose(fit.angles[0], [0.0, np.deg2rad(-0.4), 0.0], atol=1e-12)
    np.testing.assert_allclose(fit.translation[0], t, atol=1e-10)
    # Three points and a search: all six, started from the point fit.
    pts = np.array([[20.0, 20.0, 20.0], [380.0, 30.0, 20.0], [200.0, 280.0, 20.0]])
    search = (np.array([0.0, 150.0, 10.0]), np.array([-1.0, 0.0, 0.0]))
    meas_p = apply(r, t, pts[None])
    meas_s = touch_contacts([search[0]], [search[1]], r[None], t[None], 0.0, rng)
    nom = np.concatenate([pts, search[0][None]])[None]
    meas = np.concatenate([meas_p, meas_s], axis=1)
    nrm = np.concatenate([np.full((3, 3), np.nan), search[1][None]])[None]
    fit = lsq_surface(nom, meas, np.full((1, 4), 0.001), nrm)
    assert dofs_text(fit.solved) == ["A,C,B,px,py,pz"]
    np.testing.assert_allclose(fit.rotation[0], r, atol=1e-12)
    assert fit.fit_max_mm[0] < 1e-9


def test_points_only_through_the_surface_solver_is_lsq6() -> None:
    rng = np.random.default_rng(8)
    nom = rng.uniform(-200, 200, size=(300, 5, 3))
    r = matrix_from_angles(*np.deg2rad(rng.uniform(-1.5, 1.5, size=(3, 300))))
    meas = apply(r, rng.uniform(-2, 2, (300, 3)), nom) + rng.normal(size=nom.shape) * 0.005
    sig = np.full((300, 5), 0.005)
    a, b = lsq_surface(nom, meas, sig), lsq6(nom, meas, sig)
    assert set(dofs_text(a.solved)) == {"A,C,B,px,py,pz"} == set(dofs_text(b.solved))
    np.testing.assert_allclose(a.rotation, b.rotation, atol=1e-12)
    np.testing.assert_allclose(a.translation, b.translation, atol=1e-9)
    np.testing.assert_allclose(a.sigma, b.sigma, rtol=1e-6)
    # The same measure, in Euler angles rather than the rotation vector of lsq6.
    # (estimated by power iteration: a lower bound within some 20 %)
    np.testing.assert_allclose(a.condition, b.condition, rtol=0.25)


def test_locks_remove_their_parameters() -> None:
    nom, meas, sig, nrm, _ = _pattern_batch("3-2-1", 5, seed=9)
    assert set(dofs_text(lsq_surface(nom, meas, sig, nrm, lock=("B",)).solved)) == {"A,C,px,py,pz"}
    fit = lsq_surface(nom, meas, sig, nrm, lock=("A", "C", "B"))
    assert set(dofs_text(fit.solved)) == {"px,py,pz"}
    nom, meas, sig, nrm, _ = _pattern_batch("1d", 3, seed=9)
    # Without px, the one search on x = 0 measures the rotation about z (its lever is y).
    assert set(dofs_text(lsq_surface(nom, meas, sig, nrm, lock=("px",)).solved)) == {"C"}
    fit = lsq_surface(nom, meas, sig, nrm, lock=("px", "A", "C", "B"))
    assert fit.degenerate.all()
    assert "determine none of the free parameters (py, pz)" in fit.reason[0]
    assert np.isnan(fit.translation).all()
    assert dofs_text(fit.solved) == [None, None, None]


def test_more_patterns_in_one_batch_each_get_their_own_dofs() -> None:
    nom_a, meas_a, sig_a, nrm_a, _ = _pattern_batch("2+1+1", 3, seed=11)
    nom_b, meas_b, sig_b, nrm_b, _ = _pattern_batch("3d", 3, seed=12)
    pad = np.full((3, 1, 3), np.nan)
    # 3d padded to four features with a masked one
    nom_b = np.concatenate([nom_b, nom_b[:, :1]], axis=1)
    meas_b = np.concatenate([meas_b, meas_b[:, :1]], axis=1)
    sig_b = np.concatenate([sig_b, sig_b[:, :1]], axis=1)
    nrm_b = np.concatenate([nrm_b, pad], axis=1)
    mask = np.ones((6, 4), dtype=bool)
    mask[3:, 3] = False
    fit = lsq_surface(
        np.concatenate([nom_a, nom_b]),
        np.concatenate([meas_a, meas_b]),
        np.concatenate([sig_a, sig_b]),
        np.concatenate([nrm_a, nrm_b]),
        mask=mask,
    )
    assert dofs_text(fit.solved) == ["C,px,py,pz"] * 3 + ["px,py,pz"] * 3


def test_outliers_need_redundancy() -> None:
    # 3-2-1: no redundancy, a gross error is absorbed, never blamed, and the fit says so.
    nom, meas, sig, nrm, _ = _pattern_batch("3-2-1", 4, seed=13)
    meas[:, 5] += 0.5 * nrm[:, 5]
    fit = robust_surface(nom, meas, sig, nrm, floor_mm=0.005)
    assert not fit.outlier.any()
    assert all("no outlier test: 6 equation(s) for 6 solved parameter(s)" in n for n in fit.notes)
    # Two extra top searches: a top search off by 0.2 mm is found and left out.
    feats = pattern_features("3-2-1", *PLATE)
    extra = [np.array([120.0, 200.0, 20.0]), np.array([300.0, 150.0, 20.0])]
    nom1 = np.array([p for _, p, _ in feats] + extra)
    nrm1 = np.array([v for _, _, v in feats] + [np.array([0.0, 0.0, 1.0])] * 2)
    rng = np.random.default_rng(14)
    truth = touch_offsets("3-2-1", 20, rng)
    rot = matrix_from_angles(truth[:, 0], truth[:, 1], truth[:, 2])
    meas1 = touch_contacts(nom1, nrm1, rot, truth[:, 3:], SIGMA, rng)
    bad = rng.integers(0, 3, 20)
    meas1[np.arange(20), bad, 2] += 0.2
    shape = meas1.shape
    fit = robust_surface(
        np.broadcast_to(nom1, shape),
        meas1,
        np.full(shape[:2], SIGMA),
        np.broadcast_to(nrm1, shape),
        floor_mm=0.005,
    )
    assert np.array_equal(np.argwhere(fit.outlier)[:, 1], bad)
    assert fit.outlier.sum() == 20
    assert all(n == "" for n in fit.notes)
    err = _errors(fit, truth)
    assert np.abs(err[:, 3:]).max() < 0.01
    assert set(dofs_text(fit.solved)) == {"A,C,B,px,py,pz"}


# ------------------------------------------------------------------- through correct_log


def _surface_rows(
    part_id: str, t0: int, nom: np.ndarray, meas: np.ndarray, nrm: np.ndarray
) -> list[dict[str, object]]:
    rows = features(part_id, t0, nom, meas, sigma_mm=SIGMA)
    for row, n in zip(rows, nrm, strict=True):
        if np.all(np.isfinite(n)):
            row.update(normal_x=float(n[0]), normal_y=float(n[1]), normal_z=float(n[2]))
    return rows


def _log(patterns: list[str], with_points: bool) -> tuple[dict[Role, pa.Table], list[np.ndarray]]:
    items, rows, truths = [], [], []
    t = 10
    for i, pattern in enumerate(patterns):
        nom, meas, _, nrm, truth = _pattern_batch(pattern, 1, seed=40 + i)
        pid = f"T{i}"
        items += [(t, pid, "start"), (t + 50, pid, "end")]
        rows += _surface_rows(pid, t + 1, nom[0], meas[0], nrm[0])
        truths.append(truth[0])
        t += 100
    if with_points:
        rng = np.random.default_rng(3)
        for j in range(3):
            nom = rng.uniform(0, 300, size=(2 + 2 * j, 3))
            r = matrix_from_angles(np.deg2rad(0.2), np.deg2rad(-0.3), np.deg2rad(0.1 * (j > 0)))
            meas = nom @ r.T + [0.1, 0.2, 0.3] + rng.normal(size=nom.shape) * 0.002
            pid = f"P{j}"
            items += [(t, pid, "start"), (t + 50, pid, "end")]
            rows += features(pid, t + 1, nom, meas, sigma_mm=0.002)
            t += 100
    return {Role.PART_EVENT: events(*items), Role.FEATURE: table(Role.FEATURE, rows)}, truths


def test_correct_log_picks_the_surface_solver_and_reports_dofs_and_kinds() -> None:
    tables, truths = _log(list(PATTERNS), with_points=True)
    res = correct_log(tables, PROVENANCE)
    parts = {r["part_id"]: r for r in res.parts.to_pylist()}
    for i, pattern in enumerate(PATTERNS):
        row = parts[f"T{i}"]
        assert row["method"] == "surface"
        assert row["dofs"] == EXPECTED_DOFS[pattern]
        assert row["status"] == "ok", row["status_reason"]
        assert "no outlier test" in row["status_reason"]  # none of these has redundancy
        got = np.array([row[c] for c in ("A_deg", "C_deg", "B_deg", "px_mm", "py_mm", "pz_mm")])
        truth = truths[i].copy()
        truth[:3] = np.rad2deg(truth[:3])
        assert np.abs(got - truth).max() < 0.01
        held = [n for n in ("A", "C", "B") if n not in row["dofs"].split(",")]
        for name in held:
            assert row[f"{name}_deg"] == 0.0 and row[f"sigma_{name}_deg"] is None
    assert parts["P0"]["dofs"] == "A,C,px,py,pz" and parts["P0"]["method"] == "two_point"
    assert parts["P1"]["dofs"] == "A,C,B,px,py,pz" and parts["P1"]["method"] == "lsq6"
    feats = res.features.to_pylist()
    kinds = {r["part_id"][0]: set() for r in feats}
    for r in feats:
        kinds[r["part_id"][0]].add(r["kind"])
        assert (r["normal_x"] is None) == (r["kind"] == "point")
    assert kinds == {"T": {"surface"}, "P": {"point"}}
    assert any(r["residual_mm"] < 0 for r in feats if r["kind"] == "surface")


def test_points_only_parts_are_unchanged_bit_for_bit() -> None:
    tables, _ = _log(list(PATTERNS), with_points=True)
    only, _ = _log([], with_points=True)
    a = correct_log(tables, PROVENANCE).parts.to_pylist()
    b = correct_log(only, PROVENANCE).parts.to_pylist()
    a = [r for r in a if r["part_id"].startswith("P")]
    skip = {"part_seq", "start_ns", "end_ns"}
    assert len(a) == len(b) == 3
    for ra, rb in zip(a, b, strict=True):
        assert {k: v for k, v in ra.items() if k not in skip} == {
            k: v for k, v in rb.items() if k not in skip
        }


def test_methods_and_locks_on_surface_parts() -> None:
    tables, _ = _log(["3-2-1"], with_points=True)
    cfg = CorrectConfig(programs={"PRG": MethodOverride(method="z_rotation")})
    parts = {r["part_id"]: r for r in correct_log(tables, PROVENANCE, cfg).parts.to_pylist()}
    assert parts["T0"]["dofs"] == "C,px,py,pz"
    assert parts["P1"]["dofs"] == "C,px,py,pz"
    cfg = CorrectConfig(lock=("pz",))
    parts = {r["part_id"]: r for r in correct_log(tables, PROVENANCE, cfg).parts.to_pylist()}
    assert parts["T0"]["dofs"] == "A,C,B,px,py"
    assert parts["P1"]["dofs"] == "A,C,B,px,py"
    cfg = CorrectConfig(method="two_point")
    parts = {r["part_id"]: r for r in correct_log(tables, PROVENANCE, cfg).parts.to_pylist()}
    assert parts["T0"]["dofs"] == "A,C,px,py,pz"
    assert parts["P2"]["dofs"] == "A,C,px,py,pz"


def test_a_surface_part_that_determines_nothing_is_degenerate() -> None:
    tables, _ = _log(["1d"], with_points=False)
    cfg = CorrectConfig(method="translation", lock=("px",))
    row = correct_log(tables, PROVENANCE, cfg).parts.to_pylist()[0]
    assert row["status"] == "degenerate"
    assert "determine none of the free parameters" in row["status_reason"]
    assert row["dofs"] is None and row["px_mm"] is None and row["qw"] is None


def test_a_fit_still_moving_after_the_last_iteration_is_not_reported() -> None:
    """Gauss-Newton cut short (here: one iteration from a rotated 3-2-1 part) has no
    solution to give: degenerate with the reason, never its last iterate as a result."""
    nom, meas, sig, nrm, _truth = _pattern_batch("3-2-1", 20, seed=9)
    short = lsq_surface(nom, meas, sig, nrm, iterations=1)
    assert short.degenerate.all()
    assert all("no convergence" in r for r in short.reason)
    full = lsq_surface(nom, meas, sig, nrm)
    assert not full.degenerate.any()


def test_the_all_free_fast_path_agrees_with_the_general_path() -> None:
    # 3-2-1 parts (the fast path), large offsets, and parts whose six searches fix only
    # some parameters (re-solved by the general path) in one chunk; `dofs` forces the
    # general path on the same parts.
    nom, meas, sig, nrm, _ = _pattern_batch("3-2-1", 600, seed=21)
    big = touch_offsets("3-2-1", 100, np.random.default_rng(22), max_tilt_deg=8.0,
                        max_offset_mm=20.0)  # fmt: skip
    rot = matrix_from_angles(big[:, 0], big[:, 1], big[:, 2])
    meas[:100] = touch_contacts(nom[0], nrm[0], rot, big[:, 3:], SIGMA, np.random.default_rng(23))
    nrm[100:150] = [0.0, 0.0, 1.0]  # all on the top face: A, B, pz only
    fast = lsq_surface(nom, meas, sig, nrm)
    assert set(dofs_text(fast.solved[100:150])) == {"A,B,pz"}
    full = np.flatnonzero(fast.solved.all(axis=1))
    assert full.size == 550 and not fast.degenerate.any()
    general = lsq_surface(nom[full], meas[full], sig[full], nrm[full],
                          dofs=np.ones((full.size, 6), dtype=bool))  # fmt: skip
    assert not general.degenerate.any()
    np.testing.assert_allclose(fast.angles[full], general.angles, rtol=0, atol=1e-12)
    np.testing.assert_allclose(fast.translation[full], general.translation, rtol=0, atol=1e-9)
    np.testing.assert_allclose(fast.residual_mm[full], general.residual_mm, rtol=0, atol=1e-9)
    np.testing.assert_allclose(fast.sigma[full], general.sigma, rtol=1e-5)
    np.testing.assert_allclose(fast.condition[full], general.condition, rtol=1e-4)
    np.testing.assert_allclose(fast.quat_wxyz[full], general.quat_wxyz, rtol=0, atol=1e-12)

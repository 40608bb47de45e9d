"""The compiled surface-point path (correct.solvers.surface_jit) against the plane code and
the general path, on touch-pattern data from posetrail.sim.touch."""

from __future__ import annotations

import numpy as np
import pytest

import correct.solvers.surface as surface
from correct.errors import InputShapeError
from correct.geometry import matrix_from_angles
from correct.solvers.fit import PoseFit
from correct.solvers.surface import lsq_surface
from posetrail.sim.touch import pattern_features, touch_contacts, touch_offsets

PLATE = (400.0, 300.0, 20.0)
OFFSETS = ("A", "C", "B", "px", "py", "pz")


def _touch(
    n: int, seed: int, *, tilt_deg: float = 1.5, offset_mm: float = 2.0, extra: int = 0
) -> tuple[np.ndarray, ...]:
    """A 3-2-1 shift (5 µm probe noise); ``extra`` more touches of the first face."""
    rng = np.random.default_rng(seed)
    feats = pattern_features("3-2-1", *PLATE)
    nom = np.array([p for _, p, _ in feats])
    nrm = np.array([v for _, _, v in feats])
    more = np.array([[40.0 + 60.0 * (i + 1), 150.0, 20.0] for i in range(extra)]).reshape(-1, 3)
    nom = np.concatenate([nom, more])
    nrm = np.concatenate([nrm, np.repeat(nrm[:1], extra, axis=0)])
    truth = touch_offsets("3-2-1", n, rng, max_tilt_deg=tilt_deg, max_offset_mm=offset_mm)
    rot = matrix_from_angles(truth[:, 0], truth[:, 1], truth[:, 2])
    meas = touch_contacts(nom, nrm, rot, truth[:, 3:], 0.005, rng)
    shape = meas.shape
    return (
        np.broadcast_to(nom, shape).copy(),
        meas,
        np.full(shape[:2], 0.005),
        np.broadcast_to(nrm, shape).copy(),
    )


def _fit(monkeypatch: pytest.MonkeyPatch, path: str, *args: np.ndarray, **kw: object) -> PoseFit:
    """``lsq_surface`` by one path: ``compiled`` (the kernels whatever the size),
    ``planes`` (the numpy fast path) or ``general`` (every part by the general path)."""
    with monkeypatch.context() as m:
        m.setattr(surface, "KERNEL_AFTER", 0 if path == "compiled" else 10**12)
        m.setattr(surface, "KERNEL_COLD_AFTER", 0 if path == "compiled" else 10**12)
        if path == "general":
            m.setattr(surface, "_FREE_EVALS", 10**9)  # the fast paths never apply
        if path == "compiled":

            def no_planes(*_: object, **__: object) -> None:
                raise AssertionError("the plane fast path ran where the kernels should")

            m.setattr(surface, "_free_fit", no_planes)
        return lsq_surface(*args, **kw)


def _same(a: PoseFit, b: PoseFit, offsets: float, rel: float, rel_condition: float = 0.0) -> None:
    """The same flags and texts; offsets, residuals within ``offsets`` (mm), sigmas
    within ``rel``, condition numbers within ``rel_condition`` (default ``rel``)."""
    assert a.n_parts == b.n_parts
    np.testing.assert_array_equal(a.degenerate, b.degenerate)
    assert a.reason == b.reason
    assert a.notes == b.notes
    np.testing.assert_array_equal(a.solved, b.solved)
    np.testing.assert_array_equal(a.outlier, b.outlier)
    assert a.locked == b.locked
    for name in ("angles", "rotation", "quat_wxyz"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=0, atol=1e-14,
                                   err_msg=name)  # fmt: skip
    np.testing.assert_allclose(a.translation, b.translation, rtol=0, atol=offsets)
    for name in ("fitted", "residual", "residual_mm", "fit_rms_mm", "fit_max_mm"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=0, atol=offsets,
                                   err_msg=name)  # fmt: skip
    np.testing.assert_allclose(a.sigma, b.sigma, rtol=rel, atol=0)
    np.testing.assert_allclose(a.condition, b.condition, rtol=rel_condition or rel, atol=0)
    # χ² of redundant touches: residuals of a few µm, each within ~1e-13 mm
    np.testing.assert_allclose(a.chi2_reduced, b.chi2_reduced, rtol=max(rel, 1e-8), atol=0)


@pytest.mark.parametrize(("tilt", "offset"), [(1.5, 2.0), (5.0, 10.0), (20.0, 50.0), (0.0, 0.02)])
def test_compiled_path_gives_the_plane_paths_numbers(
    monkeypatch: pytest.MonkeyPatch, tilt: float, offset: float
) -> None:
    args = _touch(3000, seed=int(tilt * 10 + offset), tilt_deg=tilt, offset_mm=offset)
    compiled = _fit(monkeypatch, "compiled", *args)
    assert not compiled.degenerate.any()
    _same(compiled, _fit(monkeypatch, "planes", *args), offsets=1e-12, rel=1e-12)


def test_compiled_path_agrees_with_the_general_path(monkeypatch: pytest.MonkeyPatch) -> None:
    # The general path iterates to convergence; the fast paths take the sigmas and the
    # condition number from the normal matrix one small step before the solution.
    for tilt, offset in ((1.5, 2.0), (20.0, 50.0)):
        args = _touch(2000, seed=3, tilt_deg=tilt, offset_mm=offset)
        general = _fit(monkeypatch, "general", *args)
        assert {",".join(OFFSETS)} == {
            ",".join(p for p, f in zip(OFFSETS, row, strict=True) if f) for row in general.solved
        }
        _same(_fit(monkeypatch, "compiled", *args), general, 1e-12, rel=2e-6, rel_condition=5e-6)


def test_masks_unknown_sigmas_and_redundant_touches(monkeypatch: pytest.MonkeyPatch) -> None:
    nom, meas, sig, nrm = _touch(2000, seed=11, extra=2)
    mask = np.ones(sig.shape, dtype=bool)
    mask[::3, 6] = False
    mask[::5, 7] = False
    sig[::4, 2] = 0.0  # unknown: equal weights for those parts, NaN sigmas and chi²
    compiled = _fit(monkeypatch, "compiled", nom, meas, sig, nrm, mask=mask)
    assert np.isnan(compiled.sigma[::4]).all() and np.isnan(compiled.chi2_reduced[::4]).all()
    redundant = mask.sum(axis=1) > 6
    redundant[::4] = False
    assert np.isfinite(compiled.chi2_reduced[redundant]).all() and redundant.sum() > 1000
    assert (np.abs(compiled.residual_mm[~mask]) > 0).all()  # masked touches: residuals too
    _same(compiled, _fit(monkeypatch, "planes", nom, meas, sig, nrm, mask=mask), 1e-12, 1e-12)
    general = _fit(monkeypatch, "general", nom, meas, sig, nrm, mask=mask)
    _same(compiled, general, 1e-12, rel=2e-6, rel_condition=5e-6)


def test_parts_it_cannot_vouch_for_go_to_the_general_path(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # Every third part touches six points of the top face only (normals along z): A, B
    # and pz are determined, the others held; and a part with coincident touches.
    nom, meas, sig, nrm = _touch(1500, seed=5)
    nrm[::3] = [0.0, 0.0, 1.0]
    meas[7] = meas[7, :1]
    nom[7] = nom[7, :1]
    compiled = _fit(monkeypatch, "compiled", nom, meas, sig, nrm)
    assert compiled.solved[::3, [0, 2, 5]].all() and not compiled.solved[::3, [1, 3, 4]].any()
    assert compiled.degenerate[7] and not compiled.degenerate[1:7].any()
    _same(compiled, _fit(monkeypatch, "planes", nom, meas, sig, nrm), 1e-12, 1e-12)


def test_ill_conditioned_parts_and_bad_normals(monkeypatch: pytest.MonkeyPatch) -> None:
    args = _touch(2000, seed=9, tilt_deg=5.0, offset_mm=10.0)
    limit = float(np.quantile(_fit(monkeypatch, "planes", *args).condition, 0.5))
    compiled = _fit(monkeypatch, "compiled", *args, max_condition=limit)
    assert 0 < compiled.degenerate.sum() < compiled.n_parts
    assert np.isnan(compiled.translation[compiled.degenerate]).all()
    assert all(r.startswith("ill-conditioned") for r, d in
               zip(compiled.reason, compiled.degenerate, strict=True) if d)  # fmt: skip
    _same(compiled, _fit(monkeypatch, "planes", *args, max_condition=limit), 1e-12, 1e-12)
    nom, meas, sig, nrm = args
    nrm[10, 3] = 0.0
    with pytest.raises(InputShapeError, match="zero normal"):
        _fit(monkeypatch, "compiled", nom, meas, sig, nrm)


def test_small_calls_do_not_load_the_kernels(monkeypatch: pytest.MonkeyPatch) -> None:
    def no_kernels() -> None:
        raise AssertionError("kernels loaded for a small call")

    monkeypatch.setattr(surface, "_kernels", no_kernels)
    args = _touch(surface.KERNEL_AFTER // 100, seed=1)
    assert not lsq_surface(*args).degenerate.any()


def test_a_fresh_process_loads_numba_only_for_calls_that_repay_it(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """numba's load (~0.55 s a process) is repaid from KERNEL_COLD_AFTER parts a call;
    once numba is in the process, from KERNEL_AFTER."""
    import sys

    monkeypatch.delitem(sys.modules, "numba", raising=False)
    assert not surface._use_kernels(surface.KERNEL_COLD_AFTER - 1)
    assert surface._use_kernels(surface.KERNEL_COLD_AFTER)
    monkeypatch.setitem(sys.modules, "numba", object())
    assert not surface._use_kernels(surface.KERNEL_AFTER - 1)
    assert surface._use_kernels(surface.KERNEL_AFTER)
    assert surface.KERNEL_AFTER < surface.KERNEL_COLD_AFTER


def test_the_kernels_constants_are_the_plane_codes() -> None:
    import inspect

    from correct.solvers import surface_jit, surface_linalg

    rtol = inspect.signature(surface_linalg.factor).parameters["rtol"].default
    assert rtol == surface_jit._RTOL
    assert list(surface_jit._TO_ORDER) == surface._TO_ORDER

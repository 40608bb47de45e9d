"""First-order sigmas of the surface solver against Monte Carlo: coverage and Cramér–Rao.

Each pattern: TRIALS parts with the same searches and true offset, probe noise σ along
each search. The estimator's sample variance of every solved parameter must be within
5 % of ``(Jᵀ W J)⁻¹``'s diagonal (the Cramér–Rao bound for Gaussian noise: the fit is
efficient), and ``|error| <= sigma`` must hold for 68.3 ± 3 % of the trials. With
20,000 trials the variance ratio has a standard error of 1 % and the coverage of 0.33 %.
"""

from __future__ import annotations

import zlib

import numpy as np
import pytest

from correct.geometry import matrix_from_angles
from correct.solvers.surface import lsq_surface
from posetrail.sim.touch import PATTERNS, pattern_features, touch_contacts

TRIALS = 20_000
SIGMA = 0.005
PLATE = (400.0, 300.0, 20.0)
TRUTH = np.array([np.deg2rad(0.7), np.deg2rad(-1.1), np.deg2rad(0.4), 0.8, -1.3, 0.6])


def _mixed() -> tuple[np.ndarray, np.ndarray]:
    pts = [np.array([30.0, 30.0, 20.0]), np.array([370.0, 40.0, 20.0])]
    searches = pattern_features("2+1+1", *PLATE)
    nom = np.array(pts + [p for _, p, _ in searches])
    nrm = np.array([[np.nan] * 3] * 2 + [n for _, _, n in searches])
    return nom, nrm


@pytest.mark.parametrize("pattern", [*PATTERNS, "mixed"])
def test_sigmas_cover_68_percent_and_sit_at_the_cramer_rao_bound(pattern: str) -> None:
    rng = np.random.default_rng(zlib.crc32(pattern.encode()))
    if pattern == "mixed":
        nom, nrm = _mixed()
    else:
        feats = pattern_features(pattern, *PLATE)
        nom = np.array([p for _, p, _ in feats])
        nrm = np.array([n for _, _, n in feats])
    surf = np.all(np.isfinite(nrm), axis=1)
    truth = TRUTH.copy()
    # Only what the pattern measures is displaced (the fixture holds the rest).
    probe = lsq_surface(nom[None], nom[None], np.full((1, len(nom)), SIGMA), nrm[None])
    solved = probe.solved[0]
    truth[~solved] = 0.0
    rot = matrix_from_angles(truth[0], truth[1], truth[2])
    rots = np.broadcast_to(rot, (TRIALS, 3, 3))
    ts = np.broadcast_to(truth[3:], (TRIALS, 3))
    meas = np.empty((TRIALS, len(nom), 3))
    if surf.any():
        meas[:, surf] = touch_contacts(nom[surf], nrm[surf], rots, ts, SIGMA, rng)
    if (~surf).any():
        pts = nom[~surf] @ rot.T + truth[3:]
        meas[:, ~surf] = pts + rng.normal(0.0, SIGMA, (TRIALS, int((~surf).sum()), 3))
    shape = meas.shape
    fit = lsq_surface(
        np.broadcast_to(nom, shape), meas, np.full(shape[:2], SIGMA), np.broadcast_to(nrm, shape)
    )
    assert not fit.degenerate.any()
    assert np.all(fit.solved == solved)
    est = np.column_stack([fit.angles, fit.translation])[:, solved]
    err = est - truth[solved]
    sig = fit.sigma[:, solved]
    coverage = np.mean(np.abs(err) <= sig, axis=0)
    assert np.all(np.abs(coverage - 0.683) <= 0.03), coverage
    crb = np.mean(sig**2, axis=0)
    ratio = np.var(est, axis=0, ddof=1) / crb
    assert np.all(np.abs(ratio - 1.0) <= 0.05), ratio
    # unbiased at this noise: the mean error is within 4 standard errors
    assert np.all(np.abs(err.mean(axis=0)) <= 4.0 * np.sqrt(crb / TRIALS))

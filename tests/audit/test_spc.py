"""posetrail.audit.spc against hand-computed examples, a planted drift and a stable series."""

from __future__ import annotations

import math

import numpy as np
import pytest

from posetrail.audit.spc import (
    SpcError,
    capability,
    ewma,
    imr_limits,
    moving_range,
    western_electric,
)


def test_imr_limits_hand_computed() -> None:
    x = [10.0, 12.0, 11.0, 13.0, 12.0]
    # MR = 2, 1, 2, 1 -> MR̄ = 1.5; X̄ = 58 / 5 = 11.6
    np.testing.assert_allclose(moving_range(x), [2, 1, 2, 1])
    lim = imr_limits(x)
    assert lim.n == 5
    assert lim.center == pytest.approx(11.6)
    assert lim.mr_bar == pytest.approx(1.5)
    assert lim.ucl == pytest.approx(11.6 + 2.66 * 1.5)  # 15.59
    assert lim.lcl == pytest.approx(11.6 - 2.66 * 1.5)  # 7.61
    assert lim.mr_ucl == pytest.approx(3.267 * 1.5)  # 4.9005
    assert lim.sigma == pytest.approx(1.5 / 1.128)


def test_rule_1_beyond_three_sigma() -> None:
    hits = western_electric([0.0, 3.5, 0.0, -3.01, 2.99], 0.0, 1.0)
    assert hits.rule1.tolist() == [False, True, False, True, False]


def test_rule_2_two_of_three_beyond_two_sigma_same_side() -> None:
    hits = western_electric([2.5, 0.0, 2.5, 0.0, 0.0], 0.0, 1.0)
    assert hits.rule2.tolist() == [False, False, True, False, False]
    # one above and one below is no pattern
    assert not western_electric([2.5, -2.5, 0.0], 0.0, 1.0).rule2.any()


def test_rule_3_four_of_five_beyond_one_sigma() -> None:
    hits = western_electric([1.5, 1.5, 0.0, 1.5, 1.5, 0.0], 0.0, 1.0)
    assert hits.rule3.tolist() == [False, False, False, False, True, False]
    assert not western_electric([1.5, 1.5, 0.0, 0.0, 1.5, 1.5], 0.0, 1.0).rule3.any()


def test_rule_4_eight_in_a_row_on_one_side() -> None:
    eight = western_electric([0.5] * 8, 0.0, 1.0)
    assert np.flatnonzero(eight.rule4).tolist() == [7]
    assert not western_electric([0.5] * 7 + [-0.5], 0.0, 1.0).rule4.any()
    assert eight.counts() == (0, 0, 0, 1)


def test_ewma_hand_computed() -> None:
    e = ewma([1.0, 1.0, 1.0], 0.0, 1.0, lam=0.5, L=3.0)
    np.testing.assert_allclose(e.z, [0.5, 0.75, 0.875])
    # L σ sqrt(λ/(2-λ) (1-(1-λ)^{2i})): i=1 -> 3·sqrt(1/3·3/4) = 1.5
    np.testing.assert_allclose(e.ucl[:2], [1.5, 3.0 * math.sqrt(1 / 3 * (1 - 1 / 16))])
    np.testing.assert_allclose(e.lcl, -e.ucl)
    assert not e.flags.any()


def test_ewma_matches_the_recursion_on_a_long_series() -> None:
    x = np.random.default_rng(3).normal(size=20_000)
    for lam in (0.05, 0.2, 0.9):
        z, prev = np.empty_like(x), 0.25
        for i, v in enumerate(x):
            prev = lam * v + (1 - lam) * prev
            z[i] = prev
        np.testing.assert_allclose(ewma(x, 0.25, 1.0, lam=lam).z, z, rtol=0, atol=1e-12)


def test_capability_hand_computed() -> None:
    cap = capability([9.0, 11.0, 9.0, 11.0], lsl=0.0, usl=20.0)
    assert cap.mean == pytest.approx(10.0)
    assert cap.sigma_within == pytest.approx(2.0 / 1.128)
    assert cap.cpk == pytest.approx(10.0 / (3 * 2.0 / 1.128))  # 1.88
    assert cap.ppk == pytest.approx(10.0 / (3 * math.sqrt(4 / 3)))  # 2.887
    one_sided = capability([0.01, 0.02, 0.01, 0.02], lsl=None, usl=0.05)
    assert one_sided.cpk == pytest.approx((0.05 - 0.015) / (3 * 0.01 / 1.128))


def _alarms(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    lim = imr_limits(x)
    return western_electric(x, lim.center, lim.sigma).any, ewma(x, lim.center, lim.sigma).flags


def test_stable_series_raises_no_alarm() -> None:
    x = np.random.default_rng(11).normal(5.0, 0.3, 80)
    rules, drift = _alarms(x)
    assert not rules.any()
    assert not drift.any()


def test_planted_slow_drift_is_caught_by_rule_2_or_ewma() -> None:
    # 50 stable parts, then px creeps 0.04 σ per part: no single point leaves 3 σ early.
    noise = np.random.default_rng(11).normal(0.0, 1.0, 100)
    rules, drift = _alarms(noise)
    assert not (rules.any() or drift.any())  # the noise alone stays quiet ...
    x = noise.copy()
    x[50:] += 0.04 * np.arange(50)
    lim = imr_limits(x)
    hits = western_electric(x, lim.center, lim.sigma)
    e = ewma(x, lim.center, lim.sigma)
    caught = np.flatnonzero(hits.rule2 | e.flags)
    assert caught.size, "the drift went unnoticed"  # ... the drift does not
    # Limits from the whole shift: the drift lifts X̄, so the early parts may read low,
    # but every *upward* alarm comes after the drift started.
    up = np.flatnonzero((e.z > e.ucl) | (hits.rule2 & (x > lim.center)))
    assert up.size and up.min() >= 50
    assert not hits.rule1[:90].any()  # no single point gives it away early


def test_bad_input_is_refused() -> None:
    with pytest.raises(SpcError, match="need at least 2 values, got 1"):
        imr_limits([1.0])
    with pytest.raises(SpcError, match="non-finite"):
        imr_limits([1.0, math.nan])
    with pytest.raises(SpcError, match=r"1-D series, got shape \(2, 2\)"):
        moving_range([[1.0, 2.0], [3.0, 4.0]])
    with pytest.raises(SpcError, match="at least one spec limit"):
        capability([1.0, 2.0], lsl=None, usl=None)
    # a constant series: no sigma, no zone alarms, infinite capability
    assert not western_electric([1.0, 1.0, 1.0], 1.0, 0.0).rule1.any()
    assert capability([1.0, 1.0, 1.0], lsl=0.0, usl=2.0).cpk == math.inf

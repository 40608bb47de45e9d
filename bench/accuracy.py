"""Correction accuracy beside the paper's Table 1, and 1-σ coverage of the sigmas.

The paper's case (Zhao & Xiao 2015, section 4): A = 2.45°, C = 3.77°,
P_off = (0.11, 0.23, 0.35) mm. Each trial draws a new well-conditioned point pair on a
500 × 300 × 50 mm workpiece (|Δy| ≥ 150 mm, as the simulator's two-point parts) plus
two more points, adds Gaussian probe noise σ to every measured coordinate, and solves
with each method; two_point and lsq5 see the same pair and the same noise. Reported:
the 95th percentile of |error| per parameter over the trials, and the 1-σ coverage —
the fraction of (trial, parameter) with |error| <= the reported first-order sigma
(68.3 % if the sigmas are right).

Run: .venv/bin/python bench/accuracy.py [--trials N]   (writes bench/RESULTS.md)
"""

from __future__ import annotations

import argparse
import re
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._machine import RESULTS, machine, record
from correct.geometry import matrix_from_angles
from correct.solvers import PoseFit, lsq5, lsq6, two_point
from correct.solvers.surface import dofs_text, lsq_surface
from posetrail.sim.touch import (
    EXPECTED_DOFS,
    PATTERNS,
    pattern_features,
    touch_contacts,
    touch_offsets,
)

SECTION = "Correction accuracy and solver speed (bench/accuracy.py, bench/solve.py)"
A_DEG, C_DEG = 2.45, 3.77
P_OFF = np.array([0.11, 0.23, 0.35])
SIGMAS_UM = (0.1, 1.0, 5.0, 20.0)
# The paper's Table 1: largest |calculated - ideal| over its 6 data sets.
PAPER_ROW = {"C": 0.02, "A": 0.06, "px": 0.0031, "py": 0.01, "pz": 0.001}


def record_part(key: str, body: str) -> None:
    """Replace (or add) the ``key`` part of this section, keeping the other parts."""
    text = RESULTS.read_text() if RESULTS.exists() else "# Benchmark results\n"
    head = f"## {SECTION}"
    m = re.search(rf"^{re.escape(head)}\n(.*?)(?=^## |\Z)", text, re.S | re.M)
    current = m.group(1) if m else ""
    start, end = f"<!-- {key} -->", f"<!-- /{key} -->"
    block = f"{start}\n{body.strip()}\n{end}"
    pattern = re.compile(rf"{re.escape(start)}.*?{re.escape(end)}", re.S)
    if pattern.search(current):
        current = pattern.sub(lambda _m: block, current)
    else:
        current = current.strip() + "\n\n" + block
    record(SECTION, current.strip())


def _geometry(rng: np.random.Generator, n: int, height: float) -> np.ndarray:
    """``(n, 4, 3)``: a well-conditioned pair first, then two more points."""
    out = np.empty((n, 4, 3))
    filled = 0
    while filled < n:
        cand = rng.uniform([-250, -150, 0], [250, 150, height], size=(4 * n, 4, 3))
        keep = np.abs(cand[:, 1, 1] - cand[:, 0, 1]) >= 150.0
        take = cand[keep][: n - filled]
        out[filled : filled + take.shape[0]] = take
        filled += take.shape[0]
    return out


Method = Callable[[np.ndarray, np.ndarray, np.ndarray], PoseFit]
METHODS: list[tuple[str, int, Method]] = [
    ("two_point", 2, two_point),
    ("lsq5", 2, lsq5),
    ("lsq5", 4, lsq5),
    ("lsq6", 4, lsq6),
]
PARAM_COLS = {"A": 0, "C": 1, "B": 2, "px": 3, "py": 4, "pz": 5}


def _not_worse(
    e5: np.ndarray, e2: np.ndarray, rng: np.random.Generator
) -> tuple[bool, float, float]:
    """Paired bootstrap: is p95(e5) - p95(e2) <= 2 standard errors, per parameter?

    Returns the verdict and the smallest and largest relative p95 difference.
    """
    n = e5.shape[0]
    diff = np.percentile(e5, 95, axis=0) - np.percentile(e2, 95, axis=0)
    boot = np.empty((200, e5.shape[1]))
    for b in range(boot.shape[0]):
        i = rng.integers(0, n, n)
        boot[b] = np.percentile(e5[i], 95, axis=0) - np.percentile(e2[i], 95, axis=0)
    se = boot.std(axis=0, ddof=1)
    rel = diff / np.percentile(e2, 95, axis=0)
    return bool(np.all(diff <= 2.0 * se)), float(rel.min()), float(rel.max())


def run(trials: int, seed: int, height: float, label: str) -> tuple[list[str], bool]:
    rng = np.random.default_rng(seed)
    rotation = matrix_from_angles(np.deg2rad(A_DEG), np.deg2rad(C_DEG))
    truth = np.array([np.deg2rad(A_DEG), np.deg2rad(C_DEG), 0.0, *P_OFF])
    lines: list[str] = []
    all_ok = True
    for sigma_um in SIGMAS_UM:
        sigma = sigma_um * 1e-3
        nominal = _geometry(rng, trials, height)
        measured = nominal @ rotation.T + P_OFF + rng.normal(size=nominal.shape) * sigma
        sig = np.full(nominal.shape[:2], sigma)
        errs: dict[str, np.ndarray] = {}
        for name, k, solve in METHODS:
            fit = solve(nominal[:, :k], measured[:, :k], sig[:, :k])
            ok = fit.ok
            est = np.column_stack([fit.angles, fit.translation])[ok]
            err = np.abs(est - truth)
            sig_hat = fit.sigma[ok]
            has = np.isfinite(sig_hat)
            coverage = np.sum((err <= sig_hat) & has, axis=0) / np.maximum(has.sum(axis=0), 1)
            cov_free = coverage[has.any(axis=0)]
            q = np.percentile(err, 95, axis=0)
            errs[f"{name}/{k}"] = err
            cells = [
                f"{np.rad2deg(q[PARAM_COLS[p]]):.2e}" if p in "ACB" else f"{q[PARAM_COLS[p]]:.2e}"
                for p in ("A", "C", "B", "px", "py", "pz")
            ]
            if name != "lsq6":
                cells[2] = "0 (model)"
            lines.append(
                f"| {label} | {sigma_um:g} µm | {name} | {k} | {' | '.join(cells)} | "
                f"{100 * cov_free.mean():.1f} % ({100 * cov_free.min():.1f}–"
                f"{100 * cov_free.max():.1f}) | {int((~ok).sum())} |"
            )
        # lsq5 on the same two points must be at least as accurate as two_point (both
        # fits succeed on every trial here, so the rows align).
        cols = [0, 1, 3, 4, 5]
        ok5, rel_lo, rel_hi = _not_worse(errs["lsq5/2"][:, cols], errs["two_point/2"][:, cols], rng)
        all_ok &= ok5
        lines.append(
            f"| {label} | {sigma_um:g} µm | lsq5 vs two_point | 2 | p95 difference "
            f"≤ 2 SE: {'yes' if ok5 else 'NO'} | relative p95 change {100 * rel_lo:+.1f} % "
            f"… {100 * rel_hi:+.1f} % | | | | | | |"
        )
    return lines, all_ok


TOUCH_SIGMAS_UM = (1.0, 5.0, 20.0)
TOUCH_HEADER = (
    "| pattern | probe σ | dofs | max \\|Δangle\\| ° | max \\|Δt\\| mm | p95 \\|Δt\\| mm "
    "| 1-σ coverage | Cramér–Rao ratio | degenerate | ok |\n"
    "|---|---|---|---|---|---|---|---|---|---|"
)
TOUCH_PLATE = (400.0, 300.0, 20.0)


def run_touch(trials: int, seed: int) -> tuple[list[str], bool]:
    """The touch patterns (posetrail.sim.touch) through lsq_surface: dofs, accuracy,
    1-σ coverage and the Monte Carlo variance over (Jᵀ W J)⁻¹ (the Cramér–Rao ratio),
    each trial a new offset in the pattern's parameters (±1.5°, ±2 mm)."""
    rng = np.random.default_rng(seed)
    lines: list[str] = []
    ok = True
    for pattern in PATTERNS:
        feats = pattern_features(pattern, *TOUCH_PLATE)
        nom = np.array([p for _, p, _ in feats])
        nrm = np.array([n for _, _, n in feats])
        for sigma_um in TOUCH_SIGMAS_UM:
            sigma = sigma_um * 1e-3
            truth = touch_offsets(pattern, trials, rng)
            rot = matrix_from_angles(truth[:, 0], truth[:, 1], truth[:, 2])
            meas = touch_contacts(nom, nrm, rot, truth[:, 3:], sigma, rng)
            shape = meas.shape
            fit = lsq_surface(np.broadcast_to(nom, shape), meas, np.full(shape[:2], sigma),
                              np.broadcast_to(nrm, shape))  # fmt: skip
            dofs = set(dofs_text(fit.solved))
            solved = fit.solved[0]
            err = np.column_stack([fit.angles, fit.translation]) - truth
            e = err[:, solved]
            sig = fit.sigma[:, solved]
            coverage = np.mean(np.abs(e) <= sig, axis=0)
            # Variance of the error over the mean predicted variance (the offsets differ
            # per trial, the information barely: within a per cent).
            crb = np.var(e, axis=0, ddof=1) / np.mean(sig**2, axis=0)
            names = EXPECTED_DOFS[pattern].split(",")
            ang = [i for i, n in enumerate(names) if n in ("A", "C", "B")]
            lin = [i for i, n in enumerate(names) if n not in ("A", "C", "B")]
            max_deg = float(np.rad2deg(np.abs(e[:, ang]).max())) if ang else 0.0
            max_mm = float(np.abs(e[:, lin]).max())
            p95_mm = float(np.percentile(np.abs(e[:, lin]), 95))
            row_ok = dofs == {EXPECTED_DOFS[pattern]} and not fit.degenerate.any()
            row_ok &= bool(np.all(np.abs(coverage - 0.683) <= 0.03))
            row_ok &= bool(np.all(np.abs(crb - 1.0) <= 0.05))
            if sigma_um == 1.0:
                row_ok &= max_deg < 0.01 and max_mm < 0.01
            ok &= row_ok
            lines.append(
                f"| {pattern} | {sigma_um:g} µm | {', '.join(sorted(d or '–' for d in dofs))} | "
                f"{max_deg:.2e} | {max_mm:.2e} | {p95_mm:.2e} | "
                f"{100 * coverage.min():.1f}–{100 * coverage.max():.1f} % | "
                f"{crb.min():.3f}–{crb.max():.3f} | {int(fit.degenerate.sum())} | "
                f"{'yes' if row_ok else 'NO'} |"
            )
    return lines, ok


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=2000)
    parser.add_argument("--seed", type=int, default=4)
    parser.add_argument("--no-write", action="store_true", help="print only")
    args = parser.parse_args()
    t0 = time.perf_counter()
    header = [
        "| part | probe σ | method | points | p95 \\|ΔA\\| ° | p95 \\|ΔC\\| ° | p95 \\|ΔB\\| ° "
        "| p95 \\|ΔPx\\| mm | p95 \\|ΔPy\\| mm | p95 \\|ΔPz\\| mm | 1-σ coverage | degenerate |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
        "| paper | Table 1: max of 6 sets, 0.1 µm CMM | two_point | 2 | "
        f"{PAPER_ROW['A']} | {PAPER_ROW['C']} | – | {PAPER_ROW['px']} | {PAPER_ROW['py']} "
        f"| {PAPER_ROW['pz']} | – | – |",
    ]
    flat, ok_flat = run(args.trials, args.seed, 50.0, "flat (z 0–50)")
    tall, ok_tall = run(args.trials, args.seed + 1, 250.0, "tall (z 0–250)")
    table = "\n".join(header + flat + tall)
    touch, ok_touch = run_touch(args.trials * 10, args.seed + 2)
    ok = ok_flat and ok_tall and ok_touch
    elapsed = time.perf_counter() - t0
    verdict = (
        "lsq5 (the paper's model by least squares over all six equations of the same two "
        "points) is at least as accurate as two_point in every parameter on every row: "
        "its p95 is never above two_point's by more than two paired-bootstrap standard "
        "errors (the change column is lsq5's p95 relative to two_point's, over A, C, Px, Py, "
        "Pz). On the flat part the two are statistically the same: the sixth equation — "
        "the xy length of the measured difference — says little about A when the pair has "
        "little height. On the tall part it sharpens A (and Py) by a few per cent."
        if ok
        else "**lsq5 is NOT at least as accurate as two_point on every row.**"
    )
    body = rf"""### Accuracy (bench/accuracy.py)

Machine: {machine()}. {args.trials} trials per probe σ, seed {args.seed}, {elapsed:.1f} s.

Paper's case A = {A_DEG}°, C = {C_DEG}°, P_off = {tuple(P_OFF.tolist())} mm. Every trial
draws a new pair on a 500 × 300 mm part, 50 mm ("flat") or 250 mm ("tall") high,
with |Δy| ≥ 150 mm, and two more points; noise
σ on every measured coordinate. two_point and lsq5/2 see the same pair and noise.
Coverage: share of (trial, parameter) with |error| ≤ the reported 1-σ (ideal 68.3 %),
mean over the parameters (range). two_point's sigmas are propagated through its own
closed form; the least-squares methods' are (Jᵀ W J)⁻¹.

{table}

{verdict} The paper's Table 1 differences are 10²–10⁴ times larger than what its stated
0.1 µm CMM noise gives any of these methods; they are consistent with rounded inputs or
outputs rather than with probe noise (an inference: the paper does not give its data).

#### Touch patterns (lsq_surface)

{args.trials * 10} trials per row, seed {args.seed + 2}: the patterns of
`posetrail.sim.touch` on a 400 × 300 × 20 mm plate, each trial a new offset in the
pattern's parameters only (±1.5°, ±2 mm; the fixture holds the rest), the contact of a
search against the face normal on the displaced face, noise σ along the search.
Coverage: share of trials with |error| ≤ the reported 1-σ, range over the solved
parameters (ideal 68.3 %, bound 68 ± 3 %). Cramér–Rao: Monte Carlo variance of each
solved parameter over the mean (Jᵀ W J)⁻¹ diagonal, range (bound 1 ± 0.05). "ok":
exactly the expected dofs, no degenerate part, both bounds met, and at 1 µm every
error within 0.01° / 0.01 mm.

{TOUCH_HEADER}
{chr(10).join(touch)}"""
    print(body)
    if not args.no_write:
        record_part("accuracy", body)
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())

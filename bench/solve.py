"""Solver and path-deviation throughput on a 100,000-part shift.

Synthetic shift shaped like the simulator's: a 500 × 300 × 50 mm workpiece, pose
offsets within ±1.5° and ±2 mm, 5 µm probe noise; two-point parts for two_point and
lsq5/2, five-point parts for the least-squares methods. The reference is SciPy's
``Rotation.align_vectors`` (the same weighted Kabsch problem) called once per part in a
Python loop, in the same run. Path deviation: point to polyline for TCP samples of
16-waypoint programs (the simulator's), 1,600 samples per part. Each figure is the best
of ``--repeat`` runs (the machine is shared).

Run: .venv/bin/python bench/solve.py   (writes bench/RESULTS.md)
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._machine import best_of, machine
from bench.accuracy import record_part
from correct import path_deviation
from correct.geometry import matrix_from_angles
from correct.solvers import lsq5, lsq6, lsq6_robust, lsq_constrained, surface, two_point
from correct.solvers.surface import lsq_surface, robust_surface
from posetrail.sim.touch import pattern_features, touch_contacts, touch_offsets

TARGETS = {
    "lsq6": 500_000.0,
    "two_point": 1_000_000.0,
    "path": 5_000_000.0,
    "ratio": 50.0,
    "surface": 300_000.0,
}


def _touch(
    rng: np.random.Generator, n: int, pattern: str, points: int = 0
) -> tuple[np.ndarray, ...]:
    """A touch-pattern shift (posetrail.sim.touch), 5 µm along each search; ``points``
    point features of the top face first (mixed parts)."""
    feats = pattern_features(pattern, 400.0, 300.0, 20.0)
    nom = np.array([p for _, p, _ in feats])
    nrm = np.array([v for _, _, v in feats])
    truth = touch_offsets(pattern, n, rng)
    rot = matrix_from_angles(truth[:, 0], truth[:, 1], truth[:, 2])
    meas = touch_contacts(nom, nrm, rot, truth[:, 3:], 0.005, rng)
    if points:
        pts = rng.uniform([20, 20, 20], [380, 280, 20], size=(points, 3))
        p_o = np.einsum("nij,kj->nki", rot, pts) + truth[:, None, 3:]
        p_o += rng.normal(size=p_o.shape) * 0.005
        nom = np.concatenate([pts, nom])
        nrm = np.concatenate([np.full((points, 3), np.nan), nrm])
        meas = np.concatenate([p_o, meas], axis=1)
    shape = meas.shape
    return (
        np.broadcast_to(nom, shape).copy(),
        meas,
        np.full(shape[:2], 0.005),
        np.broadcast_to(nrm, shape).copy(),
    )


def _shift(rng: np.random.Generator, n: int, k: int) -> tuple[np.ndarray, ...]:
    nominal = rng.uniform([-250, -150, 0], [250, 150, 50], size=(n, k, 3))
    if k == 2:
        nominal[:, 0, 1], nominal[:, 1, 1] = -120.0, 120.0  # a good pair
    angles = np.deg2rad(rng.uniform(-1.5, 1.5, size=(3, n)))
    r = matrix_from_angles(angles[0], angles[1], angles[2] if k > 2 else 0.0)
    t = rng.uniform(-2.0, 2.0, size=(n, 3))
    sigma = np.full((n, k), 0.005)
    measured = np.einsum("nij,nkj->nki", r, nominal) + t[:, None, :]
    measured += rng.normal(size=measured.shape) * 0.005
    return nominal, measured, sigma


def _scipy_loop(nominal: np.ndarray, measured: np.ndarray, sigma: np.ndarray) -> None:
    from scipy.spatial.transform import Rotation

    w = 1.0 / sigma**2
    for i in range(nominal.shape[0]):
        cn = np.average(nominal[i], axis=0, weights=w[i])
        cm = np.average(measured[i], axis=0, weights=w[i])
        rot, _ = Rotation.align_vectors(measured[i] - cm, nominal[i] - cn, weights=w[i])
        _ = cm - rot.apply(cn)


def _path_case(rng: np.random.Generator, n_parts: int) -> tuple[np.ndarray, ...]:
    n_wp, per = 16, 1600
    wp_count = np.full(n_parts, n_wp, dtype=np.int64)
    wp_offset = np.arange(n_parts, dtype=np.int64) * n_wp
    steps = rng.uniform(-60.0, 60.0, size=(n_parts, n_wp, 3))
    vertices = (np.cumsum(steps, axis=1) + np.array([900.0, 0.0, 400.0])).reshape(-1, 3)
    part = np.repeat(np.arange(n_parts, dtype=np.int64), per)
    seg = rng.integers(0, n_wp - 1, size=part.size)
    frac = rng.uniform(0.0, 1.0, size=part.size)
    a = vertices[wp_offset[part] + seg]
    b = vertices[wp_offset[part] + seg + 1]
    samples = a + (b - a) * frac[:, None] + rng.normal(size=(part.size, 3)) * 0.02
    return samples, part, vertices, wp_count


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--parts", type=int, default=100_000)
    parser.add_argument("--scipy-parts", type=int, default=5_000)
    parser.add_argument("--path-parts", type=int, default=1_250)
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--no-write", action="store_true", help="print only")
    args = parser.parse_args()
    load_start = os.getloadavg()[0]
    rng = np.random.default_rng(args.seed)
    n = args.parts
    two = _shift(rng, n, 2)
    five = _shift(rng, n, 5)
    tenth = tuple(x[: n // 10] for x in five)
    six = _shift(rng, n // 10, 6)
    six[1][np.arange(n // 10), rng.integers(0, 6, n // 10)] += [0.0, 0.0, 1.0]  # outliers
    t321 = _touch(rng, n, "3-2-1")
    t211 = _touch(rng, n, "2+1+1")
    t1d = _touch(rng, n, "1d")
    mixed = _touch(rng, n // 10, "3-2-1", points=3)
    t321_tenth = tuple(x[: n // 10] for x in t321)

    # The compiled surface kernels are loaded first, as in any process that has numba
    # loaded (or makes a call of KERNEL_COLD_AFTER parts): their load is timed apart, on
    # a first call of 64 parts.
    small = tuple(x[:64] for x in _touch(np.random.default_rng(0), 64, "3-2-1"))
    saved = surface.KERNEL_AFTER, surface.KERNEL_COLD_AFTER
    surface.KERNEL_AFTER = surface.KERNEL_COLD_AFTER = 0
    t_load = time.perf_counter()
    lsq_surface(*small)  # numba's import, its set-up and the cached kernels: once
    load_s = time.perf_counter() - t_load
    surface.KERNEL_AFTER, surface.KERNEL_COLD_AFTER = saved
    print(f"numba and the surface kernels loaded in {load_s:.2f} s", flush=True)

    def planes(fn: Callable[[], object]) -> Callable[[], object]:
        def run() -> object:
            saved = surface.KERNEL_AFTER
            surface.KERNEL_AFTER = 10**12
            try:
                return fn()
            finally:
                surface.KERNEL_AFTER = saved

        return run

    cases: list[tuple[str, str, int, Callable[[], object]]] = [
        ("two_point", "2", n, lambda: two_point(*two)),
        ("lsq5", "2", n, lambda: lsq5(*two)),
        ("lsq6", "5", n, lambda: lsq6(*five)),
        ("lsq5", "5", n, lambda: lsq5(*five)),
        ("z_rotation", "5", n, lambda: lsq_constrained(*five, lock=("A", "B"))),
        ("translation", "5", n, lambda: lsq_constrained(*five, lock=("A", "C", "B"))),
        ("lsq6 + lock pz", "5", n // 10, lambda: lsq_constrained(*tenth, lock=("pz",))),
        ("lsq6_robust (1 outlier)", "6", n // 10, lambda: lsq6_robust(*six)),
        ("surface 3-2-1", "6 s", n, lambda: lsq_surface(*t321)),
        ("surface 3-2-1, plane code", "6 s", n, planes(lambda: lsq_surface(*t321))),
        ("surface 2+1+1", "4 s", n, lambda: lsq_surface(*t211)),
        ("surface 1d", "1 s", n, lambda: lsq_surface(*t1d)),
        ("surface mixed 3 points + 3-2-1", "3 p + 6 s", n // 10, lambda: lsq_surface(*mixed)),
        (
            "robust_surface 3-2-1 (no redundancy)",
            "6 s",
            n // 10,
            lambda: robust_surface(*t321_tenth),
        ),
    ]
    rates: dict[str, float] = {}
    rows = []
    for name, k, count, fn in cases:
        rate = count / best_of(fn, args.repeat)
        rates.setdefault(name, rate)
        rows.append(f"| {name} | {k} | {count:,} | {rate:,.0f} |")
        print(rows[-1], flush=True)

    m = args.scipy_parts
    sub = tuple(x[:m] for x in five)
    scipy_rate = m / best_of(lambda: _scipy_loop(*sub), max(1, args.repeat // 2))
    rows.append(
        f"| scipy `Rotation.align_vectors`, per-part loop | 5 | {m:,} | {scipy_rate:,.0f} |"
    )
    print(rows[-1], flush=True)

    samples, part, vertices, wp_count = _path_case(rng, args.path_parts)
    n_samples = samples.shape[0]
    path_rate = n_samples / best_of(
        lambda: path_deviation(samples, part, vertices, wp_count), max(1, args.repeat // 2)
    )
    ratio = rates["lsq6"] / scipy_rate
    checks = [
        ("lsq6 parts/s", rates["lsq6"], TARGETS["lsq6"]),
        ("lsq6 / per-part SciPy loop", ratio, TARGETS["ratio"]),
        ("two_point parts/s", rates["two_point"], TARGETS["two_point"]),
        ("path deviation TCP samples/s", path_rate, TARGETS["path"]),
        ("surface 3-2-1 parts/s", rates["surface 3-2-1"], TARGETS["surface"]),
    ]
    target_rows = [
        f"| {label} | {value:,.0f} | ≥ {target:,.0f} | {'met' if value >= target else 'MISSED'} |"
        for label, value, target in checks
    ]
    load = f"{load_start:.1f} at the start, {os.getloadavg()[0]:.1f} at the end"
    body = f"""### Solver speed (bench/solve.py)

Machine: {machine()} ({platform.machine()}); best of {args.repeat} runs, seed {args.seed};
1-minute load average {load} (the machine is shared).
A {n:,}-part synthetic shift (500 × 300 × 50 mm part, ±1.5°, ±2 mm, 5 µm noise); each
solver call returns offsets, quaternions, first-order sigmas, condition numbers,
residuals and fit statistics for every part.

| method | points | parts | parts/s |
|---|---|---|---|
{chr(10).join(rows)}

Path deviation (point to polyline, 16-waypoint programs, {n_samples:,} TCP samples):
{path_rate:,.0f} samples/s.

| target | measured | target | |
|---|---|---|---|
{chr(10).join(target_rows)}

Before this rework (commit b0baa2e, LAPACK SVD/eigh per part, np.stack-built
matrices, same machine, measured once): lsq6 ≈ 47,000 parts/s, two_point ≈ 171,000
parts/s, path deviation ≈ 2.0 M samples/s. Before the path and Newton rework below
(commit b808315, same machine and session, best of 3 runs): lsq6 569,000 parts/s,
two_point 1,136,000 parts/s, path deviation 4.0 M samples/s.

What bounds these: every solver is vectorised numpy over the batch — per part there is
no Python, no LAPACK call (Horn's quaternion by Newton on the characteristic quartic
and an adjugate column, closed-form 3×3 / 2×2 inverses and eigenvalues) — so the cost is
some hundreds of array passes, run over 8,192-part chunks that stay in cache (1.5–1.9×
over one pass of 100k parts here); each chunk's results are copied into the full-size
arrays while still in cache. Newton stops per part at the rounding floor (a handful of
parts per chunk used to alternate between two neighbouring doubles and hold the whole
chunk for all 60 iterations; now 3–4). Residuals of every point (the (n, k, 3) arrays)
are a large share of the lsq6 time. Path deviation (`correct.path_deviation`) is exact
brute force over the 15 segments of each program, without an argmin over a short axis:
one batched matmul per part gives the squared distances to every vertex and segment
midpoint and the position along every segment; three array passes turn them into an
upper bound per segment that is exact where the sample projects inside it, the vertices
fold into the segments they end, and one integer min-reduction over the floats' bits
(segment number in the low mantissa bits) yields minimum and nearest segment at once;
the distance to that segment is then recomputed directly. About ten passes over the
sample × segment grid remain, memory-bandwidth bound (the matmul's output writes are
the largest share); pruning by the TCP's monotone progress would not help this
benchmark, whose samples fall on random segments.
Timings vary by ±30 % between runs on this shared 2-core machine.

The mixed point / surface solver (`correct.solvers.surface.lsq_surface`; "s" surface
points, "p" point features), per 4,096-part chunk (its (6, 6, n) planes, 1.2 MB, stay
in L2). With every parameter free (3-2-1, mixed: no locks, no dofs, six equations or
more) a fast path (`_free_fit`): the statistics; the normal equations at the identity
(one contraction into an augmented (7, 6, n) system) factored in the identification's
order — translations, then C, A, B — so that the factor's pivots are the rotations'
Schur complements and, with the greedy pivots of the 3×3 translation block, decide that
all six are determined (no separate Schur rounds); that factor also gives the first
step. Gauss-Newton in the body frame until the steps are small (3-2-1 from the
identity: 2.1 mm, 0.16 mm, 1e-4 mm), the evaluation after a step below 0.3 (relative)
turned to the parameters and factored there; the last step is then certified and
refined by a chord step (the gradient at the new iterate, the last factor: a third of
an evaluation) instead of a fourth evaluation, and that factor serves the sigmas. Parts
it cannot vouch for — not all six determined, singular, the chord step above 1e-6
(relative), or the last step above 1e-6 against the solution's scale (rad, mm over the
contacts' RMS radius: the sigmas' normal matrix is that step away) — are solved again
by the general path (none on these shifts; ±5°, ±10 mm none; ±20°, ±50 mm a quarter).
Then the condition number (4-step power iterations on the centred, scaled block and its
inverse) and the assembly (the quaternion from the angles' sines and cosines by
half-angle identities; cosines as √(1 − sin²) below 1 rad).
Results against the previous code (4fa9b87), 200k parts of 3-2-1, 2+1+1, 1d and 40k of
mixed parts (1, 3, 4 points + 3-2-1, unknown sigmas, masks), ±5°/±10 mm, ±20°/±50 mm,
±0.01°/0.01 mm and 20 µm shifts, 2d, 3d, a lock: identical statuses, reasons, dofs and
robust_surface verdicts (mixed parts, 2 % with a 0.5 mm outlier);
six-surface parts that determine only some parameters, interleaved with 3-2-1 parts:
the same reasons; offsets ≤ 6e-13 mm / 2e-15 rad,
residuals ≤ 5e-13 mm, quaternions ≤ 1e-15; sigmas ≤ 8e-7 relative and condition numbers
≤ 3e-6 (the extreme ±20°/±50 mm shift; ±1.5°/±2 mm 3-2-1: 4e-7 and 1e-6), because they
come from the normal matrix one step of ~1e-4 mm before the solution; parameter-held
patterns (2+1+1, 1d, locks) within 3e-15. The touch rows of bench/accuracy.py are
unchanged digit for digit. Old against new in one process, CPU time, best of 11–15
interleaved (32,768 parts, load 2.1–2.7), four runs: 3-2-1 +20 to +28 % (e.g.
156,150 → 200,210 parts/s with lsq6 at 542,761; 173,696 → 207,627 with lsq6 515,780);
2+1+1 and 1d −7 to +25 % (their path is the general one, only its statistics and
gathers leaner: noise), mixed −3 to +1 % (its lsq6 start is close already; the fast
path saves little there). Where 3-2-1's time goes now (line profile):
statistics 10 %, the identity's system, factor and identification 14 %, the two
Gauss-Newton evaluations with their solves 29 %, the chord step 7 %, the final
sines and the quaternion 3 %, sigmas and condition number 25 %, residuals and fit
statistics 8 %: every pass over (k, n) or (6, 6, n) planes, none dominant, 204–206k
parts/s. Hence, in calls of at least 50,000 parts (`surface.KERNEL_AFTER`), chunks
of surface points only (six or more a part, every parameter free) go through
compiled per-part kernels (`correct.solvers.surface_jit`, numba, cached on disk:
~0.5 s to load in a process, ~11 s to compile on a fresh machine): the same first
step and identification, Gauss-Newton steps, chord step, sigmas, condition numbers
and residuals, one part at a time with its arrays contiguous (the numpy planes'
layout read part by part was 1.4–1.8× slower: cache conflicts), the stopping
decisions per chunk exactly the plane code's. Against the plane code on 39 shifts
(200k parts each of 3-2-1, 2+1+1, 1d at every range above, locks, unknown sigmas,
masks, failing and partly determined parts, zero normals, robust_surface): identical
statuses, reasons, dofs and verdicts; offsets ≤ 4.3e-14 mm / 3.9e-16 rad, residuals
≤ 1.3e-13 mm, sigmas and condition numbers ≤ 6e-15 relative. Same process, best of
5, 100k parts, load 3.0: 3-2-1 266,506 → 618,749 parts/s (lsq6 795,168). Where the
kernels' call goes: first step 19 %, the two step kernels 33 %, the final one 28 %,
residuals 6 % of the fit; the gather of each chunk into the whole result about 20 %
of the call. Smaller calls, mixed parts and held parameters run the plane code, and so
does a call under `KERNEL_COLD_AFTER` (200,000) parts in a process without numba
loaded: there numba's load ({load_s:.2f} s in this run, a first call of 64 parts
before the rows above; the row "plane code" is the rate without the kernels) is not
repaid (a fresh process's 50,000 3-2-1 parts: 0.68–0.70 s compiled, 0.24–0.29 s on
the planes; 200,000: 0.89–0.97 s against 0.84–1.05 s).
Tried and not kept: chunks of 2,048–8,192 (within the ±10 % noise); a chord
step with the previous Jacobian's moments (cheaper, but biased by the residuals:
mixed offsets moved 1e-9 mm)."""
    print(body)
    if not args.no_write:
        record_part("speed", body)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

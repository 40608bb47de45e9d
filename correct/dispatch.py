"""Which solver fits which parts, and the batched solve of every group of like parts.

The method in force (``CorrectConfig.method``, per program in
``CorrectConfig.programs``, per fixture in ``CorrectConfig.fixtures``; a fixture's
settings win over its program's, which win over the run's): ``auto`` uses the paper's
closed-form :func:`~correct.solvers.two_point` for 2 points and weighted 6-DOF least
squares for 3 or more (with leave-one-out outlier rejection from
``outlier_min_points`` points on). ``two_point`` uses the first two points by log time
(the others get residuals against that solution but do not enter the fit
statistics); ``lsq5`` (the paper's model by least squares), ``lsq6``, ``z_rotation``
(rotation about z and translation) and ``translation`` use all points, with outlier
rejection like ``auto``. ``lock`` holds further parameters of
``(A, C, B, px, py, pz)`` at 0 (not with ``two_point``; ``auto`` with locks is a
locked least-squares fit for every part). Too few points for the method (2 for
``two_point``/``auto``/``lsq5``, 3 for ``lsq6``, 1 for ``translation``; with locks,
what the free parameters need) are ``insufficient_points`` with method ``none``. A fit
whose scaled normal matrix has a condition number above ``max_condition`` is
``degenerate`` ("ill-conditioned").

A part with any surface point (a feature with a normal, shared/CONTRACT.md "Surface
points") is fitted by :func:`~correct.solvers.surface.lsq_surface` whatever the method,
which solves the parameters its features determine; the method's locks (``B`` for
``two_point`` and ``lsq5``, the paper's model; ``A, B`` for ``z_rotation``; the
rotations for ``translation``) and ``lock`` are held at 0 on top of that. One feature
is enough. With outlier rejection (``reject_outliers``) such parts go through
:func:`~correct.solvers.surface.robust_surface`, which tests only features that can be
left out and predicted by the others and notes a part where none can. Parts without
surface points are solved exactly as before.

Parts with the same settings, the same number of points and the same kind (with or
without surface points) are solved together, in one batched call per group.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
import pyarrow as pa

from correct.config import _METHOD_LOCKS, CorrectConfig, _check_method
from correct.geometry import apply
from correct.schema import Method
from correct.solvers import PoseFit, free_params, lsq5, lsq6, lsq_constrained, robust, two_point
from correct.solvers.surface import lsq_surface, robust_surface
from correct.tables import F64, I64, Bool, _codes


@dataclass(frozen=True)
class _Setup:
    """The method settings in force for a group of parts."""

    method: str
    lock: tuple[str, ...]
    outlier_k_sigma: float

    @property
    def free(self) -> tuple[bool, ...]:
        return free_params((*_METHOD_LOCKS.get(self.method, ()), *self.lock))

    @property
    def surface_locks(self) -> tuple[str, ...]:
        """What a part with surface points holds at 0 beyond what its features leave open."""
        model = ("B",) if self.method in ("two_point", "lsq5") else ()
        return tuple(dict.fromkeys((*model, *_METHOD_LOCKS.get(self.method, ()), *self.lock)))

    @property
    def need(self) -> int:
        """Fewest points the method needs."""
        if self.method in ("two_point", "lsq5") or (self.method == "auto" and not self.lock):
            return 2
        n_rot = sum(self.free[:3])
        return 1 if n_rot == 0 else (2 if n_rot <= 2 else 3)


def _setups(
    cfg: CorrectConfig, program_id: pa.Array, fixture_id: pa.Array
) -> tuple[list[_Setup], I64]:
    """The distinct settings in force and, per part, the index of its own."""
    n = len(program_id)
    base = _Setup(cfg.method, cfg.lock, cfg.outlier_k_sigma)
    if not cfg.programs and not cfg.fixtures:
        return [base], np.zeros(n, dtype=np.int64)
    p_code, f_code = _codes(program_id), _codes(fixture_id)
    pair = p_code[0] * (int(f_code[0].max(initial=0)) + 1) + f_code[0]
    uniq, first, inverse = np.unique(pair, return_index=True, return_inverse=True)
    programs, fixtures = program_id.to_pylist(), fixture_id.to_pylist()
    setups: list[_Setup] = []
    index: dict[_Setup, int] = {}
    of_pair = np.zeros(uniq.size, dtype=np.int64)
    for u, row in enumerate(first.tolist()):
        setup = base
        for override in (cfg.programs.get(programs[row]), cfg.fixtures.get(fixtures[row])):
            if override is None:
                continue
            setup = _Setup(
                override.method if override.method is not None else setup.method,
                override.lock if override.lock is not None else setup.lock,
                override.outlier_k_sigma
                if override.outlier_k_sigma is not None
                else setup.outlier_k_sigma,
            )
        _check_method(f"part settings (program {programs[row]!r}, fixture {fixtures[row]!r}): ",
                      setup.method, setup.lock)  # fmt: skip
        of_pair[u] = index.setdefault(setup, len(setups))
        if of_pair[u] == len(setups):
            setups.append(setup)
    return setups, of_pair[inverse.reshape(-1)]


@dataclass
class _Solution:
    """Per-part and per-feature solver outputs, filled group by group."""

    n_parts: int
    n_feat: int
    method: npt.NDArray[np.object_] = field(init=False)
    has_solution: Bool = field(init=False)
    degenerate: Bool = field(init=False)
    insufficient: Bool = field(init=False)
    reason: npt.NDArray[np.object_] = field(init=False)
    rotation: F64 = field(init=False)
    translation: F64 = field(init=False)
    angles: F64 = field(init=False)
    quat: F64 = field(init=False)
    sigma: F64 = field(init=False)
    fit_rms: F64 = field(init=False)
    fit_max: F64 = field(init=False)
    n_outliers: I64 = field(init=False)
    fitted: F64 = field(init=False)
    residual_mm: F64 = field(init=False)
    outlier: Bool = field(init=False)
    condition: F64 = field(init=False)
    chi2: F64 = field(init=False)
    locked: npt.NDArray[np.object_] = field(init=False)
    need: I64 = field(init=False)
    solved: Bool = field(init=False)
    note: npt.NDArray[np.object_] = field(init=False)

    def __post_init__(self) -> None:
        p, f = self.n_parts, self.n_feat
        self.method = np.full(p, Method.NONE.value, dtype=object)
        self.has_solution = np.zeros(p, dtype=bool)
        self.degenerate = np.zeros(p, dtype=bool)
        self.insufficient = np.zeros(p, dtype=bool)
        self.reason = np.full(p, "", dtype=object)
        self.rotation = np.full((p, 3, 3), np.nan)
        self.translation = np.full((p, 3), np.nan)
        self.angles = np.full((p, 3), np.nan)
        self.quat = np.full((p, 4), np.nan)
        self.sigma = np.full((p, 6), np.nan)
        self.fit_rms = np.full(p, np.nan)
        self.fit_max = np.full(p, np.nan)
        self.n_outliers = np.zeros(p, dtype=np.int64)
        self.fitted = np.full((f, 3), np.nan)
        self.residual_mm = np.full(f, np.nan)
        self.outlier = np.zeros(f, dtype=bool)
        self.condition = np.full(p, np.nan)
        self.chi2 = np.full(p, np.nan)
        self.locked = np.full(p, "", dtype=object)
        self.need = np.zeros(p, dtype=np.int64)
        self.solved = np.zeros((p, 6), dtype=bool)
        self.note = np.full(p, "", dtype=object)

    def store(
        self, parts: I64, rows: I64, fit: PoseFit, nom: F64, meas: F64, used_cols: int | None
    ) -> None:
        """Record ``fit`` for ``parts`` whose feature rows are ``rows`` (n, k)."""
        ok = fit.ok
        self.method[parts] = fit.method.value
        self.has_solution[parts] = ok
        self.degenerate[parts] = fit.degenerate
        self.reason[parts] = np.array(fit.reason, dtype=object)
        self.rotation[parts] = fit.rotation
        self.translation[parts] = fit.translation
        self.angles[parts] = fit.angles
        self.quat[parts] = fit.quat_wxyz
        self.sigma[parts] = fit.sigma
        self.fit_rms[parts] = fit.fit_rms_mm
        self.fit_max[parts] = fit.fit_max_mm
        self.condition[parts] = fit.condition
        self.chi2[parts] = fit.chi2_reduced
        self.locked[parts] = ",".join(fit.locked)
        self.solved[parts] = fit.solved
        self.note[parts] = np.array(fit.notes, dtype=object)
        if used_cols is None:
            fitted, resid, outlier = fit.fitted, fit.residual_mm, fit.outlier
        else:
            # The solver saw the first ``used_cols`` points; the rest get residuals too.
            fitted = apply(fit.rotation, fit.translation, nom)
            resid = np.linalg.norm(meas - fitted, axis=-1)
            outlier = np.zeros(rows.shape, dtype=bool)
        self.n_outliers[parts] = outlier.sum(axis=1)
        self.fitted[rows] = fitted
        self.residual_mm[rows] = resid
        self.outlier[rows] = outlier


def _solver_for(config: CorrectConfig, setup: _Setup, k: int) -> Callable[..., PoseFit]:
    """``solve(nom, meas, sig) -> PoseFit`` for ``k`` points under ``setup``."""
    mc = config.max_condition
    msa = config.max_small_angle_deg
    method, lock = setup.method, setup.lock

    def base(nom: F64, meas: F64, sig: F64, mask: Bool | None = None) -> PoseFit:
        if method == "lsq5":
            return lsq5(nom, meas, sig, mask=mask, lock=lock, max_small_angle_deg=msa,
                        max_condition=mc)  # fmt: skip
        locks = (*_METHOD_LOCKS.get(method, ()), *lock)
        if locks:
            return lsq_constrained(nom, meas, sig, lock=locks, mask=mask, max_condition=mc)
        return lsq6(nom, meas, sig, mask=mask, max_condition=mc)

    if config.reject_outliers and k >= config.outlier_min_points:

        def solve(nom: F64, meas: F64, sig: F64) -> PoseFit:
            return robust(
                base,
                nom,
                meas,
                sig,
                k_sigma=setup.outlier_k_sigma,
                floor_mm=config.outlier_floor_mm,
                min_points=config.outlier_min_points,
            )

        return solve
    return base


def _solve(
    config: CorrectConfig,
    setups: list[_Setup],
    setup_of_part: I64,
    counts: I64,
    offsets: I64,
    nominal: F64,
    measured: F64,
    sigma: F64,
    n_feat: int,
    normal: F64 | None = None,
) -> _Solution:
    """``normal``: ``(n_feat, 3)`` unit normals of surface points, NaN for points."""
    sol = _Solution(counts.size, n_feat)
    needs = np.array([st.need for st in setups], dtype=np.int64)
    sol.need[:] = needs[setup_of_part]
    if normal is None:
        normal = np.full((n_feat, 3), np.nan)
    is_surface = np.all(np.isfinite(normal), axis=1)
    owner = np.repeat(np.arange(counts.size), counts)
    has_surface = np.bincount(owner[is_surface], minlength=counts.size) > 0
    sol.need[has_surface] = 1
    sol.insufficient[:] = counts < sol.need
    group = (setup_of_part * (int(counts.max(initial=0)) + 1) + counts) * 2 + has_surface
    for g in np.unique(group[~sol.insufficient]).tolist():
        parts = np.flatnonzero((group == g) & ~sol.insufficient)
        setup = setups[int(setup_of_part[parts[0]])]
        k = int(counts[parts[0]])
        rows = offsets[parts][:, None] + np.arange(k)[None, :]
        nom, meas, sig = nominal[rows], measured[rows], sigma[rows]
        used_cols: int | None = None
        fit: PoseFit
        if g % 2:
            locks = setup.surface_locks
            if config.reject_outliers:
                fit = robust_surface(nom, meas, sig, normal[rows], lock=locks,
                                     k_sigma=setup.outlier_k_sigma,
                                     floor_mm=config.outlier_floor_mm,
                                     max_condition=config.max_condition)  # fmt: skip
            else:
                fit = lsq_surface(nom, meas, sig, normal[rows], lock=locks,
                                  max_condition=config.max_condition)  # fmt: skip
            sol.store(parts, rows, fit, nom, meas, None)
            continue
        if setup.method == "two_point" or (setup.method == "auto" and not setup.lock and k == 2):
            fit = two_point(
                nom[:, :2],
                meas[:, :2],
                sig[:, :2],
                max_small_angle_deg=config.max_small_angle_deg,
                max_condition=config.max_condition,
            )
            used_cols = 2 if k > 2 else None
        else:
            fit = _solver_for(config, setup, k)(nom, meas, sig)
        sol.store(parts, rows, fit, nom, meas, used_cols)
        if setup.method == "auto" and config.collinear_fallback and fit.method is Method.LSQ6:
            redo = np.flatnonzero(
                fit.degenerate & np.char.startswith(np.asarray(fit.reason, dtype=str), "collinear")
            )
            if redo.size:
                fit5 = lsq5(
                    nom[redo],
                    meas[redo],
                    sig[redo],
                    lock=setup.lock,
                    max_small_angle_deg=config.max_small_angle_deg,
                    max_condition=config.max_condition,
                )
                sol.store(parts[redo], rows[redo], fit5, nom[redo], meas[redo], None)
    return sol

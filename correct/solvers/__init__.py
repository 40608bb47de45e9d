"""Pose-offset solvers: pure functions over batched point sets.

Every solver takes ``nominal`` (feature points in workpiece coordinates, ``p_M``) and
``measured`` (the same points measured in the ideal frame ``{O}``, ``p_O``), both of
shape ``(n_parts, k, 3)`` in mm, and returns a frozen :class:`PoseFit` describing
``p_O = R · p_M + t`` for each part (shared/CONTRACT.md).

The family, as a metrology best fit offers it, one module per kind:

- :func:`two_point` — the paper's closed form (Zhao & Xiao 2015), the reference
  (:mod:`~correct.solvers.closed_form`).
- :func:`lsq5` — the paper's model ``Rz(C) · Rx(A)`` by least squares over every
  equation (3) of two or more points (Gauss-Newton from the closed form).
- :func:`lsq6` — weighted 6-DOF least squares (Horn's quaternion, closed form).
- :func:`lsq_constrained` — any parameters of ``(A, C, B, px, py, pz)`` locked at 0:
  rotation about z only (``lock=("A", "B")``), translation only
  (``lock=("A", "C", "B")``), per-axis locks. (These three:
  :mod:`~correct.solvers.lsq`.)
- :func:`robust` / :func:`lsq6_robust` — leave-one-out outlier rejection around any
  of them (:mod:`~correct.solvers.outliers`).

What they share — the result, degenerate parts and the condition number — is in
:mod:`~correct.solvers.fit`; parameter sigmas in :mod:`~correct.solvers.uncertainty`.
The modules layer one way: ``fit`` ← ``uncertainty`` ← ``closed_form`` ← ``lsq`` ←
``outliers``.
"""

from __future__ import annotations

from correct.solvers.closed_form import two_point
from correct.solvers.fit import _CHUNK as _CHUNK
from correct.solvers.fit import DEFAULT_MAX_CONDITION, PARAMS, PoseFit, free_params
from correct.solvers.fit import SIGMA_ORDER as SIGMA_ORDER
from correct.solvers.fit import Solver as Solver
from correct.solvers.lsq import lsq5, lsq6, lsq_constrained
from correct.solvers.outliers import lsq6_robust, robust

# Also reachable here as before the split, though not in __all__: SIGMA_ORDER, the
# Solver signature that robust() takes, and _CHUNK, by which the tests size batches.

__all__ = [
    "DEFAULT_MAX_CONDITION",
    "PARAMS",
    "PoseFit",
    "free_params",
    "lsq5",
    "lsq6",
    "lsq6_robust",
    "lsq_constrained",
    "robust",
    "two_point",
]

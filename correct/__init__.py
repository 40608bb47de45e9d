"""Canonical tables → pose offsets, residuals, corrected programs (numpy only)."""

from __future__ import annotations

from correct.errors import ConfigError, CorrectError, InputShapeError, TableSchemaError
from correct.path import PathDeviation, path_deviation
from correct.pipeline import CorrectConfig, CorrectResult, MethodOverride, Tolerances, correct_log
from correct.schema import Method, Provenance, Status
from correct.solvers import (
    PoseFit,
    lsq5,
    lsq6,
    lsq6_robust,
    lsq_constrained,
    robust,
    two_point,
)
from correct.solvers.surface import lsq_surface, robust_surface

__all__ = [
    "ConfigError",
    "CorrectConfig",
    "CorrectError",
    "CorrectResult",
    "InputShapeError",
    "Method",
    "MethodOverride",
    "PathDeviation",
    "PoseFit",
    "Provenance",
    "Status",
    "TableSchemaError",
    "Tolerances",
    "correct_log",
    "lsq5",
    "lsq6",
    "lsq6_robust",
    "lsq_constrained",
    "lsq_surface",
    "path_deviation",
    "robust",
    "robust_surface",
    "two_point",
]

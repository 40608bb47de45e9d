"""Canonical tables → pose offsets, residuals, corrected programs (numpy only)."""

from __future__ import annotations

from correct.errors import ConfigError, CorrectError, InputShapeError, TableSchemaError
from correct.pipeline import CorrectConfig, CorrectResult, Tolerances, correct_log
from correct.schema import Method, Provenance, Status
from correct.solvers import PoseFit, lsq5, lsq6, lsq6_robust, two_point

__all__ = [
    "ConfigError",
    "CorrectConfig",
    "CorrectError",
    "CorrectResult",
    "InputShapeError",
    "Method",
    "PoseFit",
    "Provenance",
    "Status",
    "TableSchemaError",
    "Tolerances",
    "correct_log",
    "lsq5",
    "lsq6",
    "lsq6_robust",
    "two_point",
]

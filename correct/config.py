"""The options of :func:`correct.pipeline.correct_log` and their validation.

The method settings of a run (:class:`CorrectConfig`), per program and per fixture
(:class:`MethodOverride`), and the tolerance gates (:class:`Tolerances`); a value out
of range raises :class:`~correct.errors.ConfigError` when the object is built. What
the methods do and how the settings combine: :mod:`correct.dispatch`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from correct.errors import ConfigError
from correct.path import DEFAULT_CHUNK_ELEMENTS
from correct.solvers import PARAMS

__all__ = ["CorrectConfig", "MethodName", "MethodOverride", "Tolerances"]

MethodName = Literal["auto", "two_point", "lsq5", "lsq6", "z_rotation", "translation"]
_METHODS: tuple[str, ...] = ("auto", "two_point", "lsq5", "lsq6", "z_rotation", "translation")
# Locks implied by a method name (the rest come from ``lock``).
_METHOD_LOCKS: dict[str, tuple[str, ...]] = {
    "lsq5": ("B",),
    "z_rotation": ("A", "B"),
    "translation": ("A", "C", "B"),
}


@dataclass(frozen=True)
class Tolerances:
    """Gates a part with a determined pose must pass to be ``ok``.

    Defaults: corrections up to 5 mm (laser seam guidance systems typically cap the
    correction there), 2° of rotation, a fit of 0.05 mm RMS / 0.1 mm worst point and an
    executed path within 0.5 mm of the corrected one.
    """

    max_translation_mm: float = 5.0
    max_rotation_deg: float = 2.0
    max_fit_rms_mm: float = 0.05
    max_fit_max_mm: float = 0.1
    max_path_max_mm: float = 0.5

    def __post_init__(self) -> None:
        for name in (
            "max_translation_mm",
            "max_rotation_deg",
            "max_fit_rms_mm",
            "max_fit_max_mm",
            "max_path_max_mm",
        ):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and value > 0.0):
                raise ConfigError(f"tolerances.{name}", value, "must be a number > 0")


def _check_method(option: str, method: str, lock: tuple[str, ...]) -> None:
    if method not in _METHODS:
        raise ConfigError(option + "method", method, f"must be one of {', '.join(_METHODS)}")
    if not isinstance(lock, tuple) or any(name not in PARAMS for name in lock):
        raise ConfigError(option + "lock", lock, f"must be a list of names among {PARAMS}")
    if lock and method == "two_point":
        raise ConfigError(
            option + "lock", lock, "two_point is the paper's closed form; it takes no locks"
        )
    if set(PARAMS) <= set(lock) | set(_METHOD_LOCKS.get(method, ())):
        raise ConfigError(option + "lock", lock, "leaves no parameter to fit")


@dataclass(frozen=True)
class MethodOverride:
    """Method settings of one program or fixture; ``None`` keeps the inherited value."""

    method: MethodName | None = None
    lock: tuple[str, ...] | None = None
    outlier_k_sigma: float | None = None

    def __post_init__(self) -> None:
        if self.method is not None or self.lock is not None:
            _check_method("", self.method or "lsq6", self.lock or ())
        if self.outlier_k_sigma is not None and not self.outlier_k_sigma > 0.0:
            raise ConfigError("outlier_k_sigma", self.outlier_k_sigma, "must be > 0")


@dataclass(frozen=True)
class CorrectConfig:
    """Options of :func:`correct_log`.

    Attributes:
        method: ``auto``, ``two_point``, ``lsq5``, ``lsq6``, ``z_rotation`` or
            ``translation`` (see :mod:`correct.dispatch`).
        lock: parameters among ``A, C, B, px, py, pz`` held at 0 (per-axis locks).
        programs, fixtures: :class:`MethodOverride` by ``program_id`` / ``fixture_id``.
        tolerances: the gates of ``out_of_tolerance``.
        reject_outliers: leave-one-out outlier rejection for the least-squares methods
            with at least ``outlier_min_points`` points.
        outlier_k_sigma, outlier_floor_mm: a point is an outlier when its left-out
            residual exceeds ``outlier_k_sigma · max(sigma_mm, outlier_floor_mm)``.
        outlier_min_points: fewest inliers a part must keep to test for an outlier.
        max_small_angle_deg: the paper's small-angle range for choosing the root of A.
        max_condition: a fit whose scaled normal matrix has a larger condition number
            is ``degenerate`` (ill-conditioned); 1 is a well spread cloud.
        collinear_fallback: ``auto`` only: refit parts whose 3+ points are collinear with
            the paper's 5-DOF model (``lsq5``) instead of reporting them degenerate.
        path_chunk_elements: bound on sample × segment distance evaluations held in
            memory at once.
    """

    method: MethodName = "auto"
    lock: tuple[str, ...] = ()
    programs: dict[str, MethodOverride] = field(default_factory=dict)
    fixtures: dict[str, MethodOverride] = field(default_factory=dict)
    tolerances: Tolerances = field(default_factory=Tolerances)
    reject_outliers: bool = True
    outlier_k_sigma: float = 5.0
    outlier_floor_mm: float = 0.01
    outlier_min_points: int = 4
    max_small_angle_deg: float = 10.0
    max_condition: float = 1e6
    collinear_fallback: bool = False
    path_chunk_elements: int = DEFAULT_CHUNK_ELEMENTS

    def __post_init__(self) -> None:
        _check_method("", self.method, self.lock)
        for option, table in (("programs", self.programs), ("fixtures", self.fixtures)):
            if not isinstance(table, dict) or not all(
                isinstance(k, str) and isinstance(v, MethodOverride) for k, v in table.items()
            ):
                raise ConfigError(option, table, "must map ids to MethodOverride")
        if not self.outlier_k_sigma > 0.0:
            raise ConfigError("outlier_k_sigma", self.outlier_k_sigma, "must be > 0")
        if not self.outlier_floor_mm >= 0.0:
            raise ConfigError("outlier_floor_mm", self.outlier_floor_mm, "must be >= 0")
        if self.outlier_min_points < 4:
            raise ConfigError("outlier_min_points", self.outlier_min_points, "must be >= 4")
        if not 0.0 < self.max_small_angle_deg < 90.0:
            raise ConfigError("max_small_angle_deg", self.max_small_angle_deg, "must be in (0, 90)")
        if not self.max_condition >= 1.0:
            raise ConfigError("max_condition", self.max_condition, "must be >= 1")
        if self.path_chunk_elements < 1:
            raise ConfigError("path_chunk_elements", self.path_chunk_elements, "must be >= 1")

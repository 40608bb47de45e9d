"""Output tables of the correct stage (the Parquet datasets of shared/CONTRACT.md).

Every table ends with the provenance columns. Angles leave the code in degrees
(``*_deg``), lengths in millimetres (``*_mm``), times in nanoseconds (``*_ns``);
quaternions are scalar-first with ``qw >= 0``.
"""

from __future__ import annotations

from enum import StrEnum
from typing import NamedTuple

import pyarrow as pa


class Status(StrEnum):
    """Closed set of per-part outcomes."""

    OK = "ok"
    OUT_OF_TOLERANCE = "out_of_tolerance"
    DEGENERATE = "degenerate"
    INSUFFICIENT_POINTS = "insufficient_points"
    INCOMPLETE = "incomplete"


class Method(StrEnum):
    TWO_POINT = "two_point"
    LSQ5 = "lsq5"
    LSQ6 = "lsq6"
    Z_ROTATION = "z_rotation"  # rotation about z and translation
    TRANSLATION = "translation"  # translation only
    # Mixed point / surface least squares: the parameters the features determine.
    SURFACE = "surface"
    NONE = "none"


class FeatureKind(StrEnum):
    """``features/kind``: how many equations a feature gives (shared/CONTRACT.md)."""

    POINT = "point"
    SURFACE = "surface"


class Provenance(NamedTuple):
    source_file: str
    source_sha256: str
    posetrail_version: str
    config_hash: str


def _f(name: str, unit: str | None = None, *, nullable: bool = True) -> pa.Field:
    meta = {"unit": unit} if unit else None
    return pa.field(name, pa.float64(), nullable=nullable, metadata=meta)


def _s(name: str, *, nullable: bool = False) -> pa.Field:
    return pa.field(name, pa.string(), nullable=nullable)


PROVENANCE_FIELDS = [
    _s("source_file"),
    _s("source_sha256"),
    _s("posetrail_version"),
    _s("config_hash"),
]

PARTS = pa.schema(
    [
        _s("part_id"),
        pa.field("part_seq", pa.int64(), nullable=False),  # order of start events in the log
        _s("job_id"),
        _s("program_id"),
        _s("fixture_id"),
        _s("status"),
        # "" when ok; otherwise names the gate or the geometry. Notes that do not change
        # the status follow the findings (e.g. "no outlier test: ..." without redundancy).
        _s("status_reason"),
        _s("method"),
        pa.field("n_points", pa.int64(), nullable=False),
        pa.field("n_outliers", pa.int64(), nullable=False),
        pa.field("start_ns", pa.int64(), nullable=True, metadata={"unit": "ns"}),
        pa.field("end_ns", pa.int64(), nullable=True, metadata={"unit": "ns"}),
        _f("A_deg", "deg"),
        _f("C_deg", "deg"),
        _f("B_deg", "deg"),
        _f("px_mm", "mm"),
        _f("py_mm", "mm"),
        _f("pz_mm", "mm"),
        _f("qw"),
        _f("qx"),
        _f("qy"),
        _f("qz"),
        _f("sigma_A_deg", "deg"),
        _f("sigma_C_deg", "deg"),
        _f("sigma_B_deg", "deg"),
        _f("sigma_px_mm", "mm"),
        _f("sigma_py_mm", "mm"),
        _f("sigma_pz_mm", "mm"),
        _f("fit_rms_mm", "mm"),
        _f("fit_max_mm", "mm"),
        # Parameters held at 0 by the method ("B" for the paper's model), comma-separated.
        _s("dof_locked", nullable=True),
        # The solved parameters among A, C, B, px, py, pz, in that order, joined by ","
        # (shared/CONTRACT.md, "Surface points"); the others are held at 0 with null
        # sigmas. Null when the part has no solution.
        _s("dofs", nullable=True),
        # Condition number of the fit's scaled normal matrix (1 = well spread points).
        _f("condition_number"),
        # Σ (residual / sigma_mm)² / degrees of freedom; ≈ 1 when the sigmas are right.
        _f("chi2_reduced"),
        _f("path_rms_mm", "mm"),
        _f("path_max_mm", "mm"),
        pa.field("n_path_samples", pa.int64(), nullable=False),
        _s("calibration"),  # "fixture", "workpiece" or "identity": where T_W_O came from
        # The fixture calibration T_W_O used for this part (pose of {O} in {W}).
        _f("T_W_O_x_mm", "mm", nullable=False),
        _f("T_W_O_y_mm", "mm", nullable=False),
        _f("T_W_O_z_mm", "mm", nullable=False),
        _f("T_W_O_qw", nullable=False),
        _f("T_W_O_qx", nullable=False),
        _f("T_W_O_qy", nullable=False),
        _f("T_W_O_qz", nullable=False),
        pa.field("program_log_time_ns", pa.int64(), nullable=True, metadata={"unit": "ns"}),
        *PROVENANCE_FIELDS,
    ]
)

FEATURES = pa.schema(
    [
        _s("part_id"),
        pa.field("part_seq", pa.int64(), nullable=False),  # joins to parts.part_seq
        _s("feature_id"),
        pa.field("log_time_ns", pa.int64(), nullable=False, metadata={"unit": "ns"}),
        _f("nominal_x_mm", "mm", nullable=False),
        _f("nominal_y_mm", "mm", nullable=False),
        _f("nominal_z_mm", "mm", nullable=False),
        _f("measured_x_mm", "mm", nullable=False),
        _f("measured_y_mm", "mm", nullable=False),
        _f("measured_z_mm", "mm", nullable=False),
        _f("sigma_mm", "mm", nullable=False),
        _f("fitted_x_mm", "mm"),  # R · nominal + t, in {O}
        _f("fitted_y_mm", "mm"),
        _f("fitted_z_mm", "mm"),
        # Point: |measured - fitted|. Surface point: the signed distance of the measured
        # point from the fitted face along R·n (positive out of the material), and
        # fitted_* is its foot on that face. Null when the part has no solution.
        _f("residual_mm", "mm"),
        pa.field("outlier", pa.bool_(), nullable=False),
        _s("kind", nullable=True),  # "point" or "surface" (null in tables from before it)
        # A surface point's unit normal in the workpiece frame; null for a point.
        _f("normal_x"),
        _f("normal_y"),
        _f("normal_z"),
        *PROVENANCE_FIELDS,
    ]
)

PROGRAMS = pa.schema(
    [
        _s("part_id"),
        pa.field("part_seq", pa.int64(), nullable=False),  # joins to parts.part_seq
        _s("program_id"),
        pa.field("index", pa.uint32(), nullable=False),
        _f("x_mm", "mm", nullable=False),  # corrected waypoint in {W}
        _f("y_mm", "mm", nullable=False),
        _f("z_mm", "mm", nullable=False),
        _f("qw", nullable=False),
        _f("qx", nullable=False),
        _f("qy", nullable=False),
        _f("qz", nullable=False),
        _f("nominal_x_mm", "mm", nullable=False),  # nominal waypoint in {W} (T_W_O · X)
        _f("nominal_y_mm", "mm", nullable=False),
        _f("nominal_z_mm", "mm", nullable=False),
        _s("motion"),
        _f("speed_mm_s", "mm/s", nullable=False),
        _f("laser_power_w", "W", nullable=False),
        *PROVENANCE_FIELDS,
    ]
)

# Executed TCP samples inside each part's window, with their distance to the
# corrected path (point to polyline through the corrected waypoints, in {W}).
PATH = pa.schema(
    [
        _s("part_id"),
        pa.field("part_seq", pa.int64(), nullable=False),  # joins to parts.part_seq
        pa.field("log_time_ns", pa.int64(), nullable=False, metadata={"unit": "ns"}),
        _f("x_mm", "mm", nullable=False),
        _f("y_mm", "mm", nullable=False),
        _f("z_mm", "mm", nullable=False),
        _f("deviation_mm", "mm"),  # null when the part has no corrected path
        pa.field("segment", pa.int32(), nullable=True),  # nearest segment of the polyline
        *PROVENANCE_FIELDS,
    ]
)

SCHEMAS: dict[str, pa.Schema] = {
    "parts": PARTS,
    "features": FEATURES,
    "programs": PROGRAMS,
    "path": PATH,
}

"""The columns :func:`replay.write_recording` reads, and how it reads them.

Kept apart from :mod:`replay.recording` so that a caller can select just these columns
from a store (``posetrail trace``) or read a float column the same way (``posetrail
audit``) without importing rerun.
"""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType
from typing import Final

import numpy as np
import numpy.typing as npt
import pyarrow as pa
import pyarrow.compute as pc

__all__ = [
    "OPTIONAL_COLUMNS",
    "PART_EXTRA_INFO",
    "PART_INFO",
    "REQUIRED_COLUMNS",
    "f64_column",
]

_T_W_O_COLUMNS: Final = (
    "T_W_O_x_mm",
    "T_W_O_y_mm",
    "T_W_O_z_mm",
    "T_W_O_qw",
    "T_W_O_qx",
    "T_W_O_qy",
    "T_W_O_qz",
)
# Parts columns shown as text in each part's AnyValues.
PART_INFO: Final = (
    "job_id",
    "program_id",
    "fixture_id",
    "status",
    "status_reason",
    "method",
    "calibration",
)
_PARTS_REQUIRED: Final = (
    "part_id",
    "part_seq",
    *PART_INFO,
    "start_ns",
    "A_deg",
    "B_deg",
    "C_deg",
    "px_mm",
    "py_mm",
    "pz_mm",
    "qw",
    "qx",
    "qy",
    "qz",
    "fit_rms_mm",
    "fit_max_mm",
    "path_rms_mm",
    "path_max_mm",
    *_T_W_O_COLUMNS,
)
_FEATURES_REQUIRED: Final = (
    "part_id",
    "part_seq",
    "feature_id",
    "nominal_x_mm",
    "nominal_y_mm",
    "nominal_z_mm",
    "measured_x_mm",
    "measured_y_mm",
    "measured_z_mm",
    "fitted_x_mm",
    "fitted_y_mm",
    "fitted_z_mm",
    "residual_mm",
    "outlier",
    # Surface points (shared/CONTRACT.md): optional, tables from before them lack these.
    "kind",
    "normal_x",
    "normal_y",
    "normal_z",
)
_PROGRAMS_REQUIRED: Final = (
    "part_id",
    "part_seq",
    "index",
    "x_mm",
    "y_mm",
    "z_mm",
    "nominal_x_mm",
    "nominal_y_mm",
    "nominal_z_mm",
)
_PATH_REQUIRED: Final = (
    "part_id",
    "part_seq",
    "log_time_ns",
    "x_mm",
    "y_mm",
    "z_mm",
    "deviation_mm",
)
# Optional parts columns shown in each part's AnyValues when present (e.g. from a store).
PART_EXTRA_INFO: Final = (
    "dofs",
    "dof_locked",
    "log",
    "source_file",
    "source_sha256",
    "source_part_seq",
)

REQUIRED_COLUMNS: Final[Mapping[str, tuple[str, ...]]] = MappingProxyType(
    {
        "parts": _PARTS_REQUIRED,
        "features": _FEATURES_REQUIRED,
        "programs": _PROGRAMS_REQUIRED,
        "path": _PATH_REQUIRED,
    }
)
"""The columns :func:`write_recording` reads from each table (read only these)."""

OPTIONAL_COLUMNS: Final[Mapping[str, frozenset[str]]] = MappingProxyType(
    {"features": frozenset({"kind", "normal_x", "normal_y", "normal_z"})}
)
"""Of :data:`REQUIRED_COLUMNS`, those a table may lack (it was written before them): a
missing ``kind`` / ``normal_*`` is null, i.e. every feature a point."""


def f64_column(table: pa.Table, name: str) -> npt.NDArray[np.float64]:
    """Column ``name`` as float64, nulls as NaN."""
    col = pc.fill_null(pc.cast(table.column(name), pa.float64()), np.nan)
    return np.asarray(col.to_numpy(), dtype=np.float64)

"""CSV programs: one row per corrected waypoint, for controllers and tools without a language.

The columns (:data:`CSV_COLUMNS`) carry the pose in {W} both as a quaternion and as
KUKA ``A, B, C`` angles, the motion, speed and laser power, and the nominal position.
"""

from __future__ import annotations

import csv
import io
from collections.abc import Mapping, Sequence
from typing import Any, Final

from .krl import kuka_abc_from_quat
from .model import (
    ANGLE_DECIMALS,
    POS_DECIMALS,
    QUAT_DECIMALS,
    VALUE_DECIMALS,
    Waypoint,
    comment_lines,
)

__all__ = ["CSV_COLUMNS", "FORMAT_CSV", "write_csv"]

FORMAT_CSV: Final = "csv"

CSV_COLUMNS: Final = (
    "index",
    "motion",
    "x_mm",
    "y_mm",
    "z_mm",
    "qw",
    "qx",
    "qy",
    "qz",
    "kuka_a_deg",
    "kuka_b_deg",
    "kuka_c_deg",
    "speed_mm_s",
    "laser_power_w",
    "nominal_x_mm",
    "nominal_y_mm",
    "nominal_z_mm",
    "part_id",
    "part_seq",
    "program_id",
)


def write_csv(
    waypoints: Sequence[Waypoint], rows: Sequence[Mapping[str, Any]], header: Sequence[str]
) -> str:
    """A CSV program: ``#`` comment lines of ``header``, then one row per waypoint."""
    buf = io.StringIO()
    for line in comment_lines(header, "#"):
        buf.write(line + "\n")
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(CSV_COLUMNS)
    for wp, row in zip(waypoints, rows, strict=True):
        a, b, c = kuka_abc_from_quat(wp.quat_wxyz)

        def num(v: float, d: int) -> str:
            text = f"{v:.{d}f}"
            return text.lstrip("-") if float(text) == 0.0 else text

        writer.writerow(
            [
                row["index"],
                wp.motion,
                *(num(v, POS_DECIMALS) for v in (wp.x_mm, wp.y_mm, wp.z_mm)),
                *(num(v, QUAT_DECIMALS) for v in wp.quat_wxyz),
                *(num(float(v), ANGLE_DECIMALS) for v in (a, b, c)),
                num(wp.speed_mm_s, VALUE_DECIMALS),
                num(wp.laser_power_w, VALUE_DECIMALS),
                *(num(float(row[f"nominal_{k}_mm"]), POS_DECIMALS) for k in "xyz"),
                row["part_id"],
                row["part_seq"],
                row["program_id"],
            ]
        )
    return buf.getvalue()

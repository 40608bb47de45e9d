"""Small valid output tables of the correct stage, built directly from the schemas."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import pyarrow as pa

from correct import schema

NASTY_ID = "../../etc/x y"
PROV = {
    "source_file": "shift.mcap",
    "source_sha256": "ab" * 32,
    "posetrail_version": "0.1.0",
    "config_hash": "cfg0",
}
# T_W_O of fixture F1: 90° about z, then 1000 mm along x, 500 mm up.
C45 = math.cos(math.pi / 4)


@dataclass(frozen=True)
class Tables:
    parts: pa.Table
    features: pa.Table
    programs: pa.Table
    path: pa.Table

    def kwargs(self) -> dict[str, Any]:
        return {
            "parts": self.parts,
            "features": self.features,
            "programs": self.programs,
            "path_samples": self.path,
        }


def part_row(part_id: str, seq: int, **over: Any) -> dict[str, Any]:
    row: dict[str, Any] = {
        "part_id": part_id,
        "part_seq": seq,
        "job_id": "J1",
        "program_id": "PRG",
        "fixture_id": "F1",
        "status": "ok",
        "status_reason": "",
        "method": "lsq6",
        "n_points": 4,
        "n_outliers": 1,
        "start_ns": 1_700_000_000_000_000_000 + seq * 60_000_000_000,
        "end_ns": 1_700_000_000_000_000_000 + seq * 60_000_000_000 + 30_000_000_000,
        "A_deg": 0.01,
        "C_deg": -0.02,
        "B_deg": 0.0,
        "px_mm": 1.0,
        "py_mm": 2.0,
        "pz_mm": 0.0,
        "qw": 1.0,
        "qx": 0.0,
        "qy": 0.0,
        "qz": 0.0,
        "sigma_A_deg": 0.001,
        "sigma_C_deg": 0.001,
        "sigma_B_deg": 0.001,
        "sigma_px_mm": 0.01,
        "sigma_py_mm": 0.01,
        "sigma_pz_mm": 0.01,
        "fit_rms_mm": 0.02 + seq / 100,
        "fit_max_mm": 0.05 + seq / 100,
        "path_rms_mm": 0.1,
        "path_max_mm": 0.3,
        "n_path_samples": 0,
        "calibration": "fixture",
        "T_W_O_x_mm": 1000.0,
        "T_W_O_y_mm": 0.0,
        "T_W_O_z_mm": 500.0,
        "T_W_O_qw": C45,
        "T_W_O_qx": 0.0,
        "T_W_O_qy": 0.0,
        "T_W_O_qz": C45,
        "program_log_time_ns": 1_600_000_000_000_000_000,
        **PROV,
    }
    row.update(over)
    return row


def feature_rows(part_id: str, *, solved: bool = True) -> list[dict[str, Any]]:
    rows = []
    for k, (x, y) in enumerate([(0, 0), (100, 0), (100, 50), (0, 50)]):
        fit = (x + 1.0, y + 2.0, 0.0)
        meas = (fit[0] + 0.01, fit[1], 0.5 if k == 3 else 0.0)  # feature 3 is an outlier
        rows.append(
            {
                "part_id": part_id,
                "feature_id": f"hole {k}",
                "log_time_ns": 1,
                "nominal_x_mm": float(x),
                "nominal_y_mm": float(y),
                "nominal_z_mm": 0.0,
                "measured_x_mm": meas[0],
                "measured_y_mm": meas[1],
                "measured_z_mm": meas[2],
                "sigma_mm": 0.005,
                "fitted_x_mm": fit[0] if solved else None,
                "fitted_y_mm": fit[1] if solved else None,
                "fitted_z_mm": fit[2] if solved else None,
                "residual_mm": float(np.hypot(0.01, meas[2])) if solved else None,
                "outlier": k == 3,
                **PROV,
            }
        )
    return rows


def program_rows(part_id: str, n: int = 3) -> list[dict[str, Any]]:
    return [
        {
            "part_id": part_id,
            "program_id": "PRG",
            "index": i,
            "x_mm": 1000.0 + 10 * i + 0.5,
            "y_mm": 1.0,
            "z_mm": 500.0,
            "qw": 1.0,
            "qx": 0.0,
            "qy": 0.0,
            "qz": 0.0,
            "nominal_x_mm": 1000.0 + 10 * i,
            "nominal_y_mm": 0.0,
            "nominal_z_mm": 500.0,
            "motion": "lin",
            "speed_mm_s": 20.0,
            "laser_power_w": 800.0,
            **PROV,
        }
        for i in reversed(range(n))  # out of order on purpose: replay sorts by index
    ]


def path_rows(part_id: str, t0_ns: int, n: int, *, deviation: bool = True) -> list[dict[str, Any]]:
    return [
        {
            "part_id": part_id,
            "log_time_ns": t0_ns + i * 4_000_000,
            "x_mm": 1000.0 + 20.0 * i / max(n - 1, 1),
            "y_mm": 1.0,
            "z_mm": 500.0,
            "deviation_mm": 0.01 * i if deviation else None,
            "segment": 0,
            **PROV,
        }
        for i in range(n)
    ]


def build_tables(n_path: int = 50) -> Tables:
    t1 = part_row("P-1", 0)
    t2 = part_row(
        NASTY_ID,
        1,
        fixture_id="F/2 [a]",
        status="out_of_tolerance",
        status_reason="fit_max_mm 0.8 > 0.5",
    )
    unsolved = ["A_deg", "B_deg", "C_deg", "px_mm", "py_mm", "pz_mm", "qw", "qx", "qy", "qz"]
    unsolved += ["fit_rms_mm", "fit_max_mm", "path_rms_mm", "path_max_mm", "start_ns", "end_ns"]
    unsolved += [f"sigma_{k}" for k in ("A_deg", "B_deg", "C_deg", "px_mm", "py_mm", "pz_mm")]
    degenerate = dict.fromkeys(unsolved)
    t3 = part_row(
        "P-3", 2, status="degenerate", status_reason="collinear points", method="none", **degenerate
    )
    parts = pa.Table.from_pylist([t2, t3, t1], schema=schema.PARTS)  # not in part_seq order
    features = pa.Table.from_pylist(
        [
            *feature_rows("P-1"),
            *feature_rows(NASTY_ID),
            *feature_rows("P-3", solved=False),
            *feature_rows("ghost")[:1],
        ],
        schema=schema.FEATURES,
    )
    programs = pa.Table.from_pylist(
        [*program_rows("P-1"), *program_rows(NASTY_ID)], schema=schema.PROGRAMS
    )
    path = pa.Table.from_pylist(
        [
            *path_rows("P-1", t1["start_ns"], n_path),
            *path_rows(NASTY_ID, t2["start_ns"], n_path),
            *path_rows("P-3", 1_800_000_000_000_000_000, 10, deviation=False),
        ],
        schema=schema.PATH,
    )
    return Tables(parts, features, programs, path)

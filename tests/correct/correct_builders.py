"""Builders of small canonical input tables for the correct-stage tests."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt
import pyarrow as pa

from correct.schema import Provenance
from ingest.schema import SCHEMAS, Role

PROVENANCE = Provenance(
    source_file="test.mcap",
    source_sha256="0" * 64,
    posetrail_version="0.0.test",
    config_hash="cfg",
)


def table(role: Role, rows: Sequence[dict[str, object]]) -> pa.Table:
    """A canonical table from row dicts; ``stamp_ns`` and ``topic`` default."""
    schema = SCHEMAS[role]
    filled = []
    for row in rows:
        r = dict(row)
        r.setdefault("stamp_ns", r["log_time_ns"])
        r.setdefault("topic", f"/{role.value}")
        filled.append(r)
    return pa.Table.from_pylist(filled, schema=schema)


def events(*items: tuple[int, str, str], program: str = "PRG", fixture: str = "F1") -> pa.Table:
    """Part events ``(log_time_ns, part_id, "start" | "end")``."""
    return table(
        Role.PART_EVENT,
        [
            {
                "log_time_ns": t,
                "part_id": pid,
                "job_id": "J1",
                "program_id": program,
                "fixture_id": fixture,
                "event": ev,
            }
            for t, pid, ev in items
        ],
    )


def features(
    part_id: str,
    t0: int,
    nominal: npt.ArrayLike,
    measured: npt.ArrayLike,
    sigma_mm: float = 0.001,
) -> list[dict[str, object]]:
    nom = np.asarray(nominal, dtype=float)
    meas = np.asarray(measured, dtype=float)
    return [
        {
            "log_time_ns": t0 + i,
            "part_id": part_id,
            "feature_id": f"F{i}",
            "nominal_x_mm": float(nom[i, 0]),
            "nominal_y_mm": float(nom[i, 1]),
            "nominal_z_mm": float(nom[i, 2]),
            "measured_x_mm": float(meas[i, 0]),
            "measured_y_mm": float(meas[i, 1]),
            "measured_z_mm": float(meas[i, 2]),
            "sigma_mm": sigma_mm,
            "sensor_id": "probe",
        }
        for i in range(nom.shape[0])
    ]


def program(
    program_id: str,
    log_time_ns: int,
    positions: npt.ArrayLike,
    quat_wxyz: Sequence[float] = (1, 0, 0, 0),
) -> list[dict[str, object]]:
    pos = np.asarray(positions, dtype=float)
    return [
        {
            "log_time_ns": log_time_ns,
            "program_id": program_id,
            "index": i,
            "x_mm": float(p[0]),
            "y_mm": float(p[1]),
            "z_mm": float(p[2]),
            "qw": float(quat_wxyz[0]),
            "qx": float(quat_wxyz[1]),
            "qy": float(quat_wxyz[2]),
            "qz": float(quat_wxyz[3]),
            "motion": "lin",
            "speed_mm_s": 100.0,
            "laser_power_w": 500.0,
        }
        for i, p in enumerate(pos)
    ]


def transform(
    log_time_ns: int,
    child: str,
    xyz: Sequence[float],
    quat_wxyz: Sequence[float] = (1, 0, 0, 0),
    parent: str = "base",
) -> dict[str, object]:
    return {
        "log_time_ns": log_time_ns,
        "parent_frame": parent,
        "child_frame": child,
        "x_mm": float(xyz[0]),
        "y_mm": float(xyz[1]),
        "z_mm": float(xyz[2]),
        "qw": float(quat_wxyz[0]),
        "qx": float(quat_wxyz[1]),
        "qy": float(quat_wxyz[2]),
        "qz": float(quat_wxyz[3]),
    }


def tcp(times: Sequence[int], xyz: npt.ArrayLike) -> pa.Table:
    pts = np.asarray(xyz, dtype=float)
    return table(
        Role.TCP_POSE,
        [
            {
                "log_time_ns": int(t),
                "frame_id": "base",
                "x_mm": float(p[0]),
                "y_mm": float(p[1]),
                "z_mm": float(p[2]),
                "qw": 1.0,
                "qx": 0.0,
                "qy": 0.0,
                "qz": 0.0,
            }
            for t, p in zip(times, pts, strict=True)
        ],
    )

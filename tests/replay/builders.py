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


def feature_rows(part_id: str, seq: int, *, solved: bool = True) -> list[dict[str, Any]]:
    rows = []
    for k, (x, y) in enumerate([(0, 0), (100, 0), (100, 50), (0, 50)]):
        fit = (x + 1.0, y + 2.0, 0.0)
        meas = (fit[0] + 0.01, fit[1], 0.5 if k == 3 else 0.0)  # feature 3 is an outlier
        rows.append(
            {
                "part_id": part_id,
                "part_seq": seq,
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


def program_rows(part_id: str, seq: int, n: int = 3) -> list[dict[str, Any]]:
    return [
        {
            "part_id": part_id,
            "part_seq": seq,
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


def path_rows(
    part_id: str, seq: int, t0_ns: int, n: int, *, deviation: bool = True
) -> list[dict[str, Any]]:
    return [
        {
            "part_id": part_id,
            "part_seq": seq,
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
            *feature_rows("P-1", 0),
            *feature_rows(NASTY_ID, 1),
            *feature_rows("P-3", 2, solved=False),
            *feature_rows("ghost", 99)[:1],
        ],
        schema=schema.FEATURES,
    )
    programs = pa.Table.from_pylist(
        [*program_rows("P-1", 0), *program_rows(NASTY_ID, 1)], schema=schema.PROGRAMS
    )
    path = pa.Table.from_pylist(
        [
            *path_rows("P-1", 0, t1["start_ns"], n_path),
            *path_rows(NASTY_ID, 1, t2["start_ns"], n_path),
            *path_rows("P-3", 2, 1_800_000_000_000_000_000, 10, deviation=False),
        ],
        schema=schema.PATH,
    )
    return Tables(parts, features, programs, path)


# --------------------------------------------------------------------------- stores


def sha_of(name: str) -> str:
    import hashlib

    return hashlib.sha256(name.encode()).hexdigest()


def write_store(root: Any, logs: list[tuple[str, Tables]]) -> None:
    """Commit each ``(sha256, tables)`` as one log through the store's real writer."""
    from posetrail.store import open_store

    store = open_store(root)
    for sha, t in logs:
        meta = {**PROV, "source_sha256": sha, "source_file": f"{sha[:8]}.mcap"}
        with store.transaction(sha, metadata=meta, config_hash="cfg0") as tx:
            for name, table in (
                ("parts", t.parts),
                ("features", t.features),
                ("programs", t.programs),
                ("path", t.path),
            ):
                stamped = table.set_column(
                    table.schema.get_field_index("source_sha256"),
                    "source_sha256",
                    pa.array([sha] * table.num_rows, pa.string()),
                )
                tx.add_table(name, stamped, parts=t.parts)
            ingest = pa.table(
                {
                    "source_file": [meta["source_file"]],
                    "source_sha256": [sha],
                    "messages_read": [10],
                    "messages_decoded": [10],
                    "messages_ignored": [0],
                    "messages_lost": [0],
                    "truncated": [False],
                    "damaged": [False],
                    "stopped_at_byte": pa.array([None], pa.int64()),
                }
            )
            tx.add_table("ingest", ingest)


def _columns_table(sch: pa.Schema, n: int, cols: dict[str, Any]) -> pa.Table:
    """A table of ``sch`` with ``n`` rows: given columns, defaults for the rest."""
    arrays = []
    for f in sch:
        if f.name in cols:
            arrays.append(pa.array(cols[f.name], type=f.type))
        elif pa.types.is_string(f.type):
            arrays.append(pa.array([PROV.get(f.name, "")] * n, type=f.type))
        elif pa.types.is_floating(f.type):
            arrays.append(pa.array(np.zeros(n), type=f.type))
        elif pa.types.is_boolean(f.type):
            arrays.append(pa.array(np.zeros(n, dtype=bool), type=f.type))
        else:
            arrays.append(pa.array(np.zeros(n, dtype=np.int64)).cast(f.type))
    return pa.Table.from_arrays(arrays, schema=sch)


T0_NS = 1_765_000_000_000_000_000


def synthetic_log(
    n_parts: int,
    *,
    prefix: str = "SN",
    fixtures: tuple[str, ...] = ("F1", "F2"),
    seed: int = 0,
    t0_ns: int = T0_NS,
    path_per_part: int = 5,
    px_drift_per_part: dict[str, float] | None = None,
) -> Tables:
    """A shift of ``n_parts`` solved parts, vectorised (100k parts in well under 1 s).

    Offsets are N(0, 0.5) mm / N(0, 0.2)°; ``px_drift_per_part[fixture]`` adds a slow
    linear drift to px (mm per part of that fixture) for the SPC tests.
    """
    rng = np.random.default_rng(seed)
    seq = np.arange(n_parts, dtype=np.int64)
    ids = [f"{prefix}-{i:07d}" for i in range(n_parts)]
    fixture = np.array(fixtures, dtype=object)[seq % len(fixtures)]
    px = rng.normal(0.0, 0.5, n_parts)
    for fx, rate in (px_drift_per_part or {}).items():
        sel = fixture == fx
        px[sel] += rate * np.arange(int(sel.sum()))
    start = t0_ns + seq * 20_000_000_000
    parts = _columns_table(
        schema.PARTS,
        n_parts,
        {
            "part_id": ids,
            "part_seq": seq,
            "job_id": ["J1"] * n_parts,
            "program_id": ["PRG"] * n_parts,
            "fixture_id": fixture.tolist(),
            "status": ["ok"] * n_parts,
            "method": ["lsq6"] * n_parts,
            "calibration": ["fixture"] * n_parts,
            "n_points": np.full(n_parts, 3),
            "start_ns": start,
            "end_ns": start + 10_000_000_000,
            "A_deg": rng.normal(0.0, 0.2, n_parts),
            "C_deg": rng.normal(0.0, 0.2, n_parts),
            "px_mm": px,
            "py_mm": rng.normal(0.0, 0.5, n_parts),
            "pz_mm": rng.normal(0.0, 0.5, n_parts),
            "qw": np.ones(n_parts),
            "fit_rms_mm": np.abs(rng.normal(0.01, 0.002, n_parts)),
            "fit_max_mm": np.abs(rng.normal(0.02, 0.002, n_parts)),
            "path_rms_mm": np.full(n_parts, 0.02),
            "path_max_mm": np.full(n_parts, 0.05),
            "T_W_O_x_mm": np.full(n_parts, 800.0),
            "T_W_O_z_mm": np.full(n_parts, 150.0),
            "T_W_O_qw": np.ones(n_parts),
        },
    )
    k = 3
    f_part = np.repeat(seq, k)
    nominal = np.tile(
        np.array([[0.0, 0.0, 0.0], [100.0, 0.0, 0.0], [0.0, 50.0, 0.0]]), (n_parts, 1)
    )
    features = _columns_table(
        schema.FEATURES,
        n_parts * k,
        {
            "part_id": np.array(ids, dtype=object)[f_part].tolist(),
            "part_seq": f_part,
            "feature_id": [f"hole {j}" for j in range(k)] * n_parts,
            "nominal_x_mm": nominal[:, 0],
            "nominal_y_mm": nominal[:, 1],
            "measured_x_mm": nominal[:, 0] + px[f_part],
            "measured_y_mm": nominal[:, 1],
            "fitted_x_mm": nominal[:, 0] + px[f_part],
            "fitted_y_mm": nominal[:, 1],
            "residual_mm": np.full(n_parts * k, 0.01),
        },
    )
    w = 3
    p_part = np.repeat(seq, w)
    programs = _columns_table(
        schema.PROGRAMS,
        n_parts * w,
        {
            "part_id": np.array(ids, dtype=object)[p_part].tolist(),
            "part_seq": p_part,
            "program_id": ["PRG"] * (n_parts * w),
            "index": np.tile(np.arange(w), n_parts),
            "x_mm": 800.0 + 10.0 * np.tile(np.arange(w), n_parts) + px[p_part],
            "z_mm": np.full(n_parts * w, 150.0),
            "qw": np.ones(n_parts * w),
            "nominal_x_mm": 800.0 + 10.0 * np.tile(np.arange(w), n_parts),
            "nominal_z_mm": np.full(n_parts * w, 150.0),
            "motion": ["lin"] * (n_parts * w),
        },
    )
    m = path_per_part
    s_part = np.repeat(seq, m)
    frac = np.tile(np.linspace(0.0, 1.0, m), n_parts)
    path = _columns_table(
        schema.PATH,
        n_parts * m,
        {
            "part_id": np.array(ids, dtype=object)[s_part].tolist(),
            "part_seq": s_part,
            "log_time_ns": start[s_part] + (frac * 9e9).astype(np.int64),
            "x_mm": 800.0 + 20.0 * frac + px[s_part],
            "z_mm": np.full(n_parts * m, 150.0),
            "deviation_mm": np.full(n_parts * m, 0.02),
            "segment": np.zeros(n_parts * m, dtype=np.int32),
        },
    )
    return Tables(parts, features, programs, path)

"""Touch sensing for the simulator: surface searches, their patterns, and cells that use them.

shared/CONTRACT.md, "Surface points"; shared/notes/cell-logs.md, "Touch sensing". A
search moves along one direction (here: against the face's nominal normal, through the
feature's nominal point, in ``{O}``) until it touches the face of the *displaced* part;
the result is the contact point, with the probe's noise along the search direction.
Only the contact's distance from the face says where the part is.

The patterns (:data:`PATTERNS`) on a ``length × width × height`` plate whose workpiece
frame is at a bottom corner: faces ``x = 0`` (normal ``-x``), ``y = 0`` (``-y``) and the
top ``z = height`` (``+z``), and the parameters each determines (:data:`EXPECTED_DOFS`):

- ``1d``: one search on the ``x = 0`` face → ``px``;
- ``2d``: ``x = 0`` and ``y = 0`` → ``px, py``;
- ``3d``: three orthogonal faces → ``px, py, pz``;
- ``2+1+1``: two searches on ``y = 0`` a known distance apart, one on ``x = 0``, one on
  the top → ``C, px, py, pz``;
- ``3-2-1``: three on the top, two on ``y = 0``, one on ``x = 0`` → all six.

:func:`touch_shift` turns some parts of a simulated :class:`~posetrail.sim.shift.Shift`
into touch-sensed parts (new features, a pose offset in the pattern's parameters only,
the TCP path moved to match); :func:`add_normals` writes the normals into the mapping
that :func:`~posetrail.sim.cell.write_cell_log` wrote for such a shift.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Final

import numpy as np
import numpy.typing as npt
import pyarrow as pa
import pyarrow.compute as pc

from correct.geometry import matrix_from_angles, matrix_to_quat, quat_multiply, quat_to_matrix
from ingest.schema import SCHEMAS, Role

from .cell import CellLog
from .shift import _WORKPIECES, Shift

__all__ = [
    "EXPECTED_DOFS",
    "PATTERNS",
    "PATTERN_TAGS",
    "TouchShift",
    "add_normals",
    "pattern_features",
    "touch_contacts",
    "touch_offsets",
    "touch_shift",
]

F64 = npt.NDArray[np.float64]

PATTERNS: Final = ("1d", "2d", "3d", "2+1+1", "3-2-1")
EXPECTED_DOFS: Final = {
    "1d": "px",
    "2d": "px,py",
    "3d": "px,py,pz",
    "2+1+1": "C,px,py,pz",
    "3-2-1": "A,C,B,px,py,pz",
}
# Feature-id prefixes (plain TOML keys).
PATTERN_TAGS: Final = {"1d": "T1D", "2d": "T2D", "3d": "T3D", "2+1+1": "T211", "3-2-1": "T321"}
_PARAM_INDEX: Final = {"A": 0, "C": 1, "B": 2, "px": 3, "py": 4, "pz": 5}


def pattern_features(
    pattern: str, length: float, width: float, height: float
) -> list[tuple[str, F64, F64]]:
    """``(feature_id, point, normal)`` of a pattern's searches, workpiece frame, mm."""

    def end(y: float, z: float) -> tuple[F64, F64]:
        return np.array([0.0, y, z]), np.array([-1.0, 0.0, 0.0])

    def side(x: float, z: float) -> tuple[F64, F64]:
        return np.array([x, 0.0, z]), np.array([0.0, -1.0, 0.0])

    def top(x: float, y: float) -> tuple[F64, F64]:
        return np.array([x, y, height]), np.array([0.0, 0.0, 1.0])

    lx, wy, mid = length, width, 0.5 * height
    searches = {
        "1d": [end(0.5 * wy, mid)],
        "2d": [end(0.5 * wy, mid), side(0.5 * lx, mid)],
        "3d": [end(0.5 * wy, mid), side(0.5 * lx, mid), top(0.5 * lx, 0.5 * wy)],
        "2+1+1": [
            side(0.15 * lx, mid),
            side(0.85 * lx, mid),
            end(0.5 * wy, mid),
            top(0.5 * lx, 0.5 * wy),
        ],
        "3-2-1": [
            top(0.1 * lx, 0.1 * wy),
            top(0.9 * lx, 0.2 * wy),
            top(0.5 * lx, 0.9 * wy),
            side(0.15 * lx, mid),
            side(0.85 * lx, mid),
            end(0.5 * wy, mid),
        ],
    }
    if pattern not in searches:
        raise ValueError(f"unknown touch pattern {pattern!r}; expected one of {PATTERNS}")
    tag = PATTERN_TAGS[pattern]
    return [(f"{tag}_{j + 1}", p, n) for j, (p, n) in enumerate(searches[pattern])]


def touch_contacts(
    nominal: npt.ArrayLike,
    normal: npt.ArrayLike,
    rotation: npt.ArrayLike,
    translation: npt.ArrayLike,
    sigma_mm: float,
    rng: np.random.Generator,
) -> F64:
    """``(n, k, 3)`` measured contacts in ``{O}`` of searches along ``-normal`` through
    ``nominal`` (``(k, 3)`` each) on parts displaced by ``(rotation (n, 3, 3),
    translation (n, 3))``, with Gaussian noise ``sigma_mm`` along the search."""
    p = np.asarray(nominal, dtype=np.float64)
    nrm = np.asarray(normal, dtype=np.float64)
    rot = np.asarray(rotation, dtype=np.float64)
    t = np.asarray(translation, dtype=np.float64)
    rn = np.einsum("nij,kj->nki", rot, nrm)  # the displaced face normals, {O}
    moved = np.einsum("nij,kj->nki", rot, p) + t[:, None, :]
    # The search line x = p + s n meets the face (x - moved) · rn = 0.
    s = np.sum((moved - p[None]) * rn, axis=-1) / np.sum(nrm[None] * rn, axis=-1)
    s = s + rng.normal(0.0, sigma_mm, s.shape)
    out: F64 = p[None] + s[..., None] * nrm[None]
    return out


def touch_offsets(
    pattern: str,
    n: int,
    rng: np.random.Generator,
    *,
    max_tilt_deg: float = 1.5,
    max_offset_mm: float = 2.0,
) -> F64:
    """``(n, 6)`` true ``(A, C, B, px, py, pz)`` (rad, mm): uniform in the pattern's
    parameters, 0 in the others (the fixture holds what the searches do not measure)."""
    out = np.zeros((n, 6))
    for name in EXPECTED_DOFS[pattern].split(","):
        i = _PARAM_INDEX[name]
        limit = np.deg2rad(max_tilt_deg) if i < 3 else max_offset_mm
        out[:, i] = rng.uniform(-limit, limit, n)
    return out


@dataclass(frozen=True)
class TouchShift:
    """A shift with touch-sensed parts, and the normals its mapping must carry."""

    shift: Shift
    patterns: dict[str, str]  # part_id → pattern
    normals: dict[str, dict[str, tuple[float, float, float]]]  # program → feature → n


def _col(table: pa.Table, name: str) -> F64:
    return np.asarray(table.column(name).to_numpy(), dtype=np.float64)


def touch_shift(
    shift: Shift,
    patterns: Mapping[int, str],
    workpieces: Mapping[str, tuple[float, float, float]] | None = None,
    *,
    sigma_mm: float = 0.001,
    seed: int = 0,
) -> TouchShift:
    """Replace the features of the parts ``patterns`` names (by ``part_seq``) by searches.

    ``workpieces`` gives each program's plate ``(length, width, height)`` (default the
    simulator's own plates). Each such part
    gets a new pose offset in its pattern's parameters only (:func:`touch_offsets`), its
    searches (:func:`touch_contacts`, at the times of the part's first probe), and its
    executed TCP path moved rigidly to the one the new offset gives (the cell ran the
    corrected program). The truth table follows (``case`` = ``touch_<pattern>``).
    """
    rng = np.random.default_rng([seed, 12])
    if workpieces is None:
        workpieces = {w.program_id: (w.length, w.width, w.height) for w in _WORKPIECES}
    truth = shift.truth
    feats = shift.tables[Role.FEATURE]
    tcp = shift.tables[Role.TCP_POSE]
    tf = shift.tables[Role.TRANSFORM]
    fixture_pose = {
        str(r["child_frame"]): (
            quat_to_matrix(np.array([r["qw"], r["qx"], r["qy"], r["qz"]])),
            np.array([r["x_mm"], r["y_mm"], r["z_mm"]]),
        )
        for r in tf.to_pylist()
    }
    truth_rows = truth.to_pylist()
    keep = np.ones(feats.num_rows, dtype=bool)
    feat_pid = np.asarray(feats.column("part_id").to_pylist(), dtype=object)
    feat_time = np.asarray(feats.column("log_time_ns").to_numpy(), dtype=np.int64)
    new_rows: list[dict[str, object]] = []
    tcp_time = np.asarray(tcp.column("log_time_ns").to_numpy(), dtype=np.int64)
    tcp_p = np.stack([_col(tcp, f"{c}_mm") for c in "xyz"], axis=-1)
    tcp_q = np.stack([_col(tcp, c) for c in ("qw", "qx", "qy", "qz")], axis=-1)
    by_part: dict[str, str] = {}
    normals: dict[str, dict[str, tuple[float, float, float]]] = {}
    for seq, pattern in sorted(patterns.items()):
        row = truth_rows[seq]
        pid, program = str(row["part_id"]), str(row["program_id"])
        by_part[pid] = pattern
        searches = pattern_features(pattern, *workpieces[program])
        nominal = np.array([p for _, p, _ in searches])
        normal = np.array([n for _, _, n in searches])
        new = touch_offsets(pattern, 1, rng)[0]
        rot_new = matrix_from_angles(new[0], new[1], new[2])
        measured = touch_contacts(nominal, normal, rot_new[None], new[None, 3:], sigma_mm, rng)[0]
        mine = feat_pid == pid
        t0 = int(feat_time[mine].min())
        keep &= ~mine
        for j, (fid, p, n) in enumerate(searches):
            t_log = t0 + j * 50_000_000
            new_rows.append(
                {
                    "log_time_ns": t_log,
                    "stamp_ns": t_log - 200_000,
                    "part_id": pid,
                    "feature_id": fid,
                    **{f"nominal_{c}_mm": float(p[i]) for i, c in enumerate("xyz")},
                    **{f"measured_{c}_mm": float(measured[j, i]) for i, c in enumerate("xyz")},
                    "sigma_mm": sigma_mm,
                    "normal_x": None,  # the log carries no normal: the mapping does
                    "normal_y": None,
                    "normal_z": None,
                    "sensor_id": "touch",
                    "topic": "/cell/probe/features",
                }
            )
            normals.setdefault(program, {})[fid] = (float(n[0]), float(n[1]), float(n[2]))
        # The executed path: p_W' = T_W_O · T_new · T_old⁻¹ · T_W_O⁻¹ · p_W, with T_old the
        # offset the cell ran (identity for a part that ran the uncorrected program).
        r_wo, t_wo = fixture_pose[str(row["fixture_id"])]
        r_old, t_old = np.eye(3), np.zeros(3)
        if row["ran_corrected"]:
            r_old = quat_to_matrix(np.array([row["qw"], row["qx"], row["qy"], row["qz"]]))
            t_old = np.array([row["px_mm"], row["py_mm"], row["pz_mm"]])
        r_delta = r_wo @ rot_new @ r_old.T @ r_wo.T
        window = (tcp_time >= int(row["start_log_time_ns"])) & (
            tcp_time <= int(row["end_log_time_ns"])
        )
        p_o = (tcp_p[window] - t_wo) @ r_wo  # {O}
        p_m = (p_o - t_old) @ r_old  # workpiece frame
        tcp_p[window] = (p_m @ rot_new.T + new[3:]) @ r_wo.T + t_wo
        q_delta = matrix_to_quat(r_delta)
        q = quat_multiply(np.broadcast_to(q_delta, tcp_q[window].shape), tcp_q[window])
        tcp_q[window] = np.where(q[:, :1] < 0.0, -q, q)
        q_new = matrix_to_quat(rot_new)
        row.update(
            case=f"touch_{pattern}",
            n_points=len(searches),
            A_deg=float(np.rad2deg(new[0])),
            C_deg=float(np.rad2deg(new[1])),
            B_deg=float(np.rad2deg(new[2])),
            px_mm=float(new[3]),
            py_mm=float(new[4]),
            pz_mm=float(new[5]),
            qw=float(q_new[0]),
            qx=float(q_new[1]),
            qy=float(q_new[2]),
            qz=float(q_new[3]),
            sigma_mm=sigma_mm,
            outlier_feature_id=None,
            ran_corrected=True,
        )
    schema = SCHEMAS[Role.FEATURE]
    added = pa.Table.from_pylist(new_rows, schema=schema)
    features = pa.concat_tables([feats.filter(pa.array(keep)), added])
    features = features.take(pc.sort_indices(features, sort_keys=[("log_time_ns", "ascending")]))
    tcp_new = tcp
    for i, c in enumerate("xyz"):
        tcp_new = tcp_new.set_column(
            tcp_new.schema.get_field_index(f"{c}_mm"), f"{c}_mm", pa.array(tcp_p[:, i])
        )
    for i, c in enumerate(("qw", "qx", "qy", "qz")):
        tcp_new = tcp_new.set_column(tcp_new.schema.get_field_index(c), c, pa.array(tcp_q[:, i]))
    tables = dict(shift.tables)
    tables[Role.FEATURE] = features
    tables[Role.TCP_POSE] = tcp_new.cast(SCHEMAS[Role.TCP_POSE])
    new_truth = pa.Table.from_pylist(truth_rows, schema=truth.schema)
    return TouchShift(Shift(tables=tables, truth=new_truth), by_part, normals)


def _floats(v: tuple[float, float, float]) -> str:
    return "[" + ", ".join(repr(float(x)) for x in v) + "]"


def add_normals(
    cell: CellLog, normals: Mapping[str, Mapping[str, tuple[float, float, float]]]
) -> None:
    """Give the surface points their normals in ``cell``'s mapping and features CSVs.

    :func:`~posetrail.sim.cell.write_cell_log` writes ``features.F = { point = [...] }``
    (and CSVs ``feature_id,x_mm,y_mm,z_mm``); the surface points of a touch shift need
    ``normal = [...]`` (and ``nx,ny,nz``) too. Rewrites the files in place.
    """
    text = cell.config_path.read_text()
    for feats in normals.values():
        for fid, n in feats.items():
            text = re.sub(
                rf"^(features\.{re.escape(fid)} = \{{ point = \[[^\]]*\])( \}})$",
                rf"\1, normal = {_floats(n)}\2",
                text,
                flags=re.M,
            )
    cell.config_path.write_text(text)
    all_normals = {fid: n for feats in normals.values() for fid, n in feats.items()}
    for path in cell.features_paths:
        lines = path.read_text().splitlines()
        out = [lines[0] + ",nx,ny,nz"]
        for line in lines[1:]:
            fid = line.split(",", 1)[0]
            found = all_normals.get(fid)
            out.append(line + ("," + ",".join(repr(x) for x in found) if found else ",,,"))
        path.write_text("\n".join(out) + "\n")

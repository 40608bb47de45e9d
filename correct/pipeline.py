"""Canonical tables of one log → the parts, features, programs and path tables.

The stages in order: part events → parts and their windows (:mod:`correct.parts`),
features → parts, the solve (:mod:`correct.dispatch`), calibration, program
selection and correction, path deviation, gates and status, the output tables.

Association rules (shared/CONTRACT.md, refined where the contract is silent; the
parts' own rule is in :mod:`correct.parts`, the methods' in :mod:`correct.dispatch`):

- **Features** belong to the part whose window, for the same ``part_id``, contains
  their ``log_time_ns``; a re-run of a part id therefore gets only its own points.
  Feature rows outside every window of their part are dropped and counted in
  ``warnings``.
- **Program.** The latest program message (``program_id``, ``log_time_ns``) with the
  part's ``program_id`` and ``log_time_ns`` not after the part's start. Without one the
  part's ``status_reason`` says "no program", it has no ``programs`` rows and null path
  statistics (its status is otherwise unaffected).
- **Calibration** ``T_W_O``: of the transforms with parent frame ``base``, the latest at
  or before the part's start (else the earliest) whose child frame is the part's
  ``fixture_id``; else the same for child frame ``workpiece``; else identity.
- **Corrected program.** Waypoint ``X`` (workpiece coordinates) → ``T_W_O · T_O_M · X``
  in ``{W}`` with ``T_O_M = (R, t)``; ``nominal_*`` is ``T_W_O · X``. A part without a
  solution (degenerate or too few points) gets no ``programs`` rows.
- **Path.** TCP samples with ``log_time_ns`` in the part's window; ``deviation_mm`` is
  the distance to the polyline through the corrected waypoint positions (``circ``
  moves are approximated by their chord), null when the part has no corrected
  program. Every sample in the window gets a row.
- **Status** precedence: incomplete > insufficient_points > degenerate >
  out_of_tolerance > ok; ``status_reason`` lists every finding in that order,
  separated by ``"; "``, then the solver's notes (which change no status: a part of
  surface points without the redundancy to test for outliers says so).
- **Surface points** (a feature with ``normal_x/y/z``): ``features/kind`` is
  ``surface``, ``residual_mm`` the signed distance from the fitted face;
  ``parts/dofs`` names the parameters solved for every method
  (:mod:`correct.dispatch`).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import pyarrow as pa
import pyarrow.compute as pc

from correct import schema as out
from correct.config import CorrectConfig, MethodOverride, Tolerances
from correct.dispatch import _setups, _solve
from correct.geometry import apply, matrix_to_quat, quat_multiply, quat_normalize, quat_to_matrix
from correct.parts import _find_parts
from correct.path import _deviation_grouped
from correct.schema import FeatureKind, Provenance, Status
from correct.solvers.surface import dofs_text
from correct.tables import (
    I64,
    Bool,
    _asof,
    _canonical,
    _codes,
    _f,
    _f64_col,
    _i,
    _i64_col,
    _planes,
    _quat,
    _reason_column,
    _segments_of,
    _string,
    _table,
    _take,
    _xyz,
)
from ingest.schema import Role

__all__ = ["CorrectConfig", "CorrectResult", "MethodOverride", "Tolerances", "correct_log"]

BASE_FRAME = "base"
WORKPIECE_FRAME = "workpiece"
CALIBRATION_FIXTURE = "fixture"
CALIBRATION_WORKPIECE = "workpiece"
CALIBRATION_IDENTITY = "identity"


@dataclass(frozen=True)
class CorrectResult:
    """The four output tables (``correct.schema``) and findings about the input."""

    parts: pa.Table
    features: pa.Table
    programs: pa.Table
    path: pa.Table
    warnings: tuple[str, ...] = ()


def _window_rows(lo: I64, hi: I64, start: I64, total: int) -> I64:
    """Rows ``lo[j]`` to ``hi[j] - 1`` of every window ``j``, window after window (the
    window's first at ``start[j]``): a running sum of steps, 1 within a window."""
    rows = np.ones(total, dtype=np.int64)
    kept = hi > lo
    if total:
        first, last = lo[kept], hi[kept] - 1
        rows[start[kept]] = first - np.concatenate([[0], last[:-1]])
        np.cumsum(rows, out=rows)
    return rows


def correct_log(
    tables: Mapping[Role, pa.Table],
    provenance: Provenance,
    config: CorrectConfig | None = None,
) -> CorrectResult:
    """Solve, gate and correct every part of one log.

    Args:
        tables: canonical tables by role (``ingest.schema``); a missing role is an
            empty table. Extra columns are ignored.
        provenance: written into every output row.
        config: options; defaults to :class:`CorrectConfig()`.

    Returns:
        :class:`CorrectResult` whose tables match ``correct.schema`` exactly.

    Raises:
        TableSchemaError: a table lacks a canonical column or cannot be cast to it.
    """
    cfg = config if config is not None else CorrectConfig()
    tol = cfg.tolerances
    t = {role: _canonical(role, tables.get(role)) for role in Role}
    warnings: list[str] = []
    last_log_ns = max(
        (int(pc.max(tb.column("log_time_ns")).as_py()) for tb in t.values() if tb.num_rows),
        default=0,
    )

    events = t[Role.PART_EVENT]
    parts = _find_parts(events, last_log_ns, warnings)
    n_parts = parts.start_ns.size
    part_id = _take(events.column("part_id"), parts.start_row)
    program_id = _take(events.column("program_id"), parts.start_row)
    fixture_id = _take(events.column("fixture_id"), parts.start_row)

    # ---- features → parts (same part_id, log time inside the window)
    feats = t[Role.FEATURE]
    f_time = _i(feats, "log_time_ns")
    f_pid, p_pid = _codes(feats.column("part_id"), part_id)
    window = _asof(p_pid, parts.start_ns, f_pid, f_time, earliest_fallback=False)
    inside = window >= 0
    inside[inside] = f_time[inside] <= parts.window_end_ns[window[inside]]
    if np.any(~inside):
        warnings.append(f"{int((~inside).sum())} feature row(s) outside every part window ignored")
    f_rows = np.flatnonzero(inside)
    f_rows = f_rows[np.lexsort((f_rows, f_time[f_rows], window[f_rows]))]
    f_part = window[f_rows]
    counts = np.bincount(f_part, minlength=n_parts).astype(np.int64)
    offsets = (np.cumsum(counts) - counts).astype(np.int64)
    nominal = _xyz(feats, "nominal_")[f_rows]
    measured = _xyz(feats, "measured_")[f_rows]
    sigma = _f(feats, "sigma_mm")[f_rows]
    normal = np.stack([_f(feats, f"normal_{c}") for c in "xyz"], axis=-1).reshape(-1, 3)[f_rows]
    is_surface = np.all(np.isfinite(normal), axis=1)
    normal[~is_surface] = np.nan  # a partly null normal is no normal: a point feature
    setups, setup_of_part = _setups(cfg, program_id, fixture_id)
    sol = _solve(
        cfg, setups, setup_of_part, counts, offsets, nominal, measured, sigma, f_rows.size, normal
    )

    # ---- calibration T_W_O
    tf = t[Role.TRANSFORM]
    base = np.asarray(
        pc.equal(_string(tf.column("parent_frame")), BASE_FRAME).to_numpy(zero_copy_only=False),
        dtype=bool,
    )
    tf = tf.filter(pa.array(base))
    tf_time = _i(tf, "log_time_ns")
    tf_child, p_fix, wp = _codes(
        tf.column("child_frame"), fixture_id, pa.array([WORKPIECE_FRAME], pa.string())
    )
    i_fix = _asof(tf_child, tf_time, p_fix, parts.start_ns, earliest_fallback=True)
    i_wp = _asof(tf_child, tf_time, np.repeat(wp, n_parts), parts.start_ns, earliest_fallback=True)
    tf_row = np.where(i_fix >= 0, i_fix, i_wp)
    calibration = np.where(
        i_fix >= 0,
        CALIBRATION_FIXTURE,
        np.where(i_wp >= 0, CALIBRATION_WORKPIECE, CALIBRATION_IDENTITY),
    ).astype(object)
    t_wo = np.zeros((n_parts, 3))
    q_wo = np.tile([1.0, 0.0, 0.0, 0.0], (n_parts, 1))
    has_tf = tf_row >= 0
    if np.any(has_tf):
        t_wo[has_tf] = _xyz(tf)[tf_row[has_tf]]
        q_wo[has_tf] = quat_normalize(_quat(tf)[tf_row[has_tf]])
    bad_q = ~np.all(np.isfinite(q_wo), axis=1)
    if np.any(bad_q):
        q_wo[bad_q] = [1.0, 0.0, 0.0, 0.0]
        warnings.append(
            f"{int(bad_q.sum())} part(s) had a zero calibration quaternion; identity used"
        )
    r_wo = quat_to_matrix(q_wo)

    # ---- program selection
    prog = t[Role.PROGRAM]
    pr_time = _i(prog, "log_time_ns")
    pr_index = _i(prog, "index")
    pr_code, p_prog = _codes(prog.column("program_id"), program_id)
    pr_order = np.lexsort((np.arange(pr_time.size), pr_index, pr_time, pr_code))
    oc, ot = pr_code[pr_order], pr_time[pr_order]
    new_msg = np.ones(pr_order.size, dtype=bool)
    new_msg[1:] = (oc[1:] != oc[:-1]) | (ot[1:] != ot[:-1])
    msg_first = np.flatnonzero(new_msg).astype(np.int64)
    msg_len = np.diff(np.append(msg_first, pr_order.size)).astype(np.int64)
    msg = _asof(oc[msg_first], ot[msg_first], p_prog, parts.start_ns, earliest_fallback=False)
    has_prog = msg >= 0
    program_log_time = np.zeros(n_parts, dtype=np.int64)
    program_log_time[has_prog] = ot[msg_first[msg[has_prog]]]

    # ---- corrected programs: parts with a solution and a program
    corrected = np.flatnonzero(sol.has_solution & has_prog)
    wp_count = np.zeros(n_parts, dtype=np.int64)
    wp_count[corrected] = msg_len[msg[corrected]]
    wp_part, wp_within = _segments_of(wp_count[corrected])
    wp_part = corrected[wp_part]
    wp_rows = pr_order[msg_first[msg[wp_part]] + wp_within]
    x_m = _xyz(prog)[wp_rows]
    q_x = quat_normalize(_quat(prog))[wp_rows]  # row by row: once a program row
    p_o = apply(sol.rotation[wp_part], sol.translation[wp_part], x_m[:, None, :])[:, 0]
    p_w = apply(r_wo[wp_part], t_wo[wp_part], p_o[:, None, :])[:, 0]
    nominal_w = apply(r_wo[wp_part], t_wo[wp_part], x_m[:, None, :])[:, 0]
    q_wm = quat_multiply(q_wo, matrix_to_quat(sol.rotation))  # once a part
    q_w = quat_normalize(quat_multiply(q_wm[wp_part], q_x))

    # ---- path: TCP samples inside each part's window
    tcp = t[Role.TCP_POSE]
    tcp_time = _i(tcp, "log_time_ns")
    # Samples come in log order: sorted by time already, then no sort and no reorder.
    in_order = bool(np.all(tcp_time[1:] >= tcp_time[:-1]))
    tcp_order = None if in_order else np.lexsort((np.arange(tcp_time.size), tcp_time))
    sorted_time = tcp_time if tcp_order is None else tcp_time[tcp_order]
    lo = np.searchsorted(sorted_time, parts.start_ns, side="left")
    hi = np.searchsorted(sorted_time, parts.window_end_ns, side="right")
    n_samples = (hi - lo).astype(np.int64)
    s_part = np.repeat(np.arange(n_parts, dtype=np.int64), n_samples)
    s_start = np.cumsum(n_samples) - n_samples
    s_rows = _window_rows(lo, hi, s_start, s_part.size)
    if tcp_order is not None:
        s_rows = tcp_order[s_rows]
    s_xyz = _planes(tcp, s_rows)  # (3, n): grouped by part, as path deviation takes them
    deviation, segment = _deviation_grouped(
        s_xyz, n_samples, p_w, wp_count, cfg.path_chunk_elements
    )
    has_dev = np.isfinite(deviation)
    all_dev = bool(np.all(has_dev))
    dev_part = s_part if all_dev else s_part[has_dev]
    dev_value = deviation if all_dev else deviation[has_dev]
    dev_n = np.bincount(dev_part, minlength=n_parts)
    dev_sq = np.bincount(dev_part, weights=dev_value**2, minlength=n_parts)
    # The samples are grouped by part: each part's maximum over its own run.
    dev_max = np.full(n_parts, -np.inf)
    runs = np.flatnonzero(n_samples > 0)
    if runs.size:
        dev_max[runs] = np.maximum.reduceat(
            deviation if all_dev else np.where(has_dev, deviation, -np.inf), s_start[runs]
        )
    with np.errstate(invalid="ignore", divide="ignore"):
        path_rms = np.where(dev_n > 0, np.sqrt(dev_sq / np.maximum(dev_n, 1)), np.nan)
    path_max = np.where(dev_n > 0, dev_max, np.nan)

    # ---- gates and status
    solved = sol.has_solution
    t_norm = np.linalg.norm(sol.translation, axis=1)
    rot_deg = np.rad2deg(
        2.0 * np.arctan2(np.linalg.norm(sol.quat[:, 1:], axis=1), np.abs(sol.quat[:, 0]))
    )
    gate_specs = [
        ("translation_mm", t_norm, tol.max_translation_mm),
        ("rotation_deg", rot_deg, tol.max_rotation_deg),
        ("fit_rms_mm", sol.fit_rms, tol.max_fit_rms_mm),
        ("fit_max_mm", sol.fit_max, tol.max_fit_max_mm),
        ("path_max_mm", path_max, tol.max_path_max_mm),
    ]
    findings: list[tuple[Bool, npt.NDArray[np.str_]]] = []
    incomplete = ~parts.complete
    findings.append((incomplete, np.full(int(incomplete.sum()), "no end event (incomplete)")))
    ins = sol.insufficient
    method_names = np.array([st.method for st in setups], dtype=object)[setup_of_part[ins]]
    findings.append(
        (
            ins,
            np.char.add(
                np.char.add(
                    np.char.mod("%d feature point(s), need at least ", counts[ins]),
                    np.char.mod("%d for method ", sol.need[ins]),
                ),
                method_names.astype(str),
            ),
        )
    )
    findings.append((sol.degenerate, sol.reason[sol.degenerate].astype(str)))
    out_of_tol = np.zeros(n_parts, dtype=bool)
    for name, value, limit in gate_specs:
        fail = solved & np.isfinite(value) & (value > limit)
        out_of_tol |= fail
        findings.append(
            (fail, np.char.add(np.char.mod(f"{name} %.4g", value[fail]), f" > {limit:g}"))
        )
    missing_ids = np.asarray(program_id.filter(pa.array(~has_prog)).to_pylist(), dtype=str)
    findings.append(
        (
            ~has_prog,
            np.char.add(
                np.char.add("no program '", missing_ids), "' logged at or before the part's start"
            ),
        )
    )
    noted = sol.note != ""
    findings.append((noted, sol.note[noted].astype(str)))
    status = np.full(n_parts, Status.OK.value, dtype=object)
    for flag, st in (
        (out_of_tol, Status.OUT_OF_TOLERANCE),
        (sol.degenerate, Status.DEGENERATE),
        (ins, Status.INSUFFICIENT_POINTS),
        (incomplete, Status.INCOMPLETE),
    ):
        status[flag] = st.value
    reason = _reason_column(findings, n_parts)

    # ---- tables
    sig_deg = np.rad2deg(sol.sigma[:, :3])
    ang_deg = np.rad2deg(sol.angles)
    parts_cols: dict[str, pa.Array] = {
        "part_id": part_id,
        "part_seq": _i64_col(np.arange(n_parts)),
        "job_id": _take(events.column("job_id"), parts.start_row),
        "program_id": program_id,
        "fixture_id": fixture_id,
        "status": pa.array(status, type=pa.string()),
        "status_reason": reason,
        "method": pa.array(sol.method, type=pa.string()),
        "n_points": _i64_col(counts),
        "n_outliers": _i64_col(sol.n_outliers),
        "start_ns": _i64_col(parts.start_ns),
        "end_ns": _i64_col(parts.end_ns, parts.complete),
        "A_deg": _f64_col(ang_deg[:, 0]),
        "C_deg": _f64_col(ang_deg[:, 1]),
        "B_deg": _f64_col(ang_deg[:, 2]),
        "px_mm": _f64_col(sol.translation[:, 0]),
        "py_mm": _f64_col(sol.translation[:, 1]),
        "pz_mm": _f64_col(sol.translation[:, 2]),
        "qw": _f64_col(sol.quat[:, 0]),
        "qx": _f64_col(sol.quat[:, 1]),
        "qy": _f64_col(sol.quat[:, 2]),
        "qz": _f64_col(sol.quat[:, 3]),
        "sigma_A_deg": _f64_col(sig_deg[:, 0]),
        "sigma_C_deg": _f64_col(sig_deg[:, 1]),
        "sigma_B_deg": _f64_col(sig_deg[:, 2]),
        "sigma_px_mm": _f64_col(sol.sigma[:, 3]),
        "sigma_py_mm": _f64_col(sol.sigma[:, 4]),
        "sigma_pz_mm": _f64_col(sol.sigma[:, 5]),
        "fit_rms_mm": _f64_col(sol.fit_rms),
        "fit_max_mm": _f64_col(sol.fit_max),
        "dof_locked": pa.array(sol.locked, type=pa.string()),
        "dofs": pa.array(dofs_text(sol.solved & sol.has_solution[:, None]), type=pa.string()),
        "condition_number": _f64_col(sol.condition),
        "chi2_reduced": _f64_col(sol.chi2),
        "path_rms_mm": _f64_col(path_rms),
        "path_max_mm": _f64_col(path_max),
        "n_path_samples": _i64_col(n_samples),
        "calibration": pa.array(calibration, type=pa.string()),
        "T_W_O_x_mm": _f64_col(t_wo[:, 0]),
        "T_W_O_y_mm": _f64_col(t_wo[:, 1]),
        "T_W_O_z_mm": _f64_col(t_wo[:, 2]),
        "T_W_O_qw": _f64_col(q_wo[:, 0]),
        "T_W_O_qx": _f64_col(q_wo[:, 1]),
        "T_W_O_qy": _f64_col(q_wo[:, 2]),
        "T_W_O_qz": _f64_col(q_wo[:, 3]),
        "program_log_time_ns": _i64_col(program_log_time, has_prog),
    }
    parts_table = _table(out.PARTS, parts_cols, n_parts, provenance)

    f_sel = feats.take(pa.array(f_rows, type=pa.int64()))
    features_cols: dict[str, pa.Array] = {
        "part_id": _take(part_id, f_part),
        "part_seq": _i64_col(f_part),
        "feature_id": _string(f_sel.column("feature_id")),
        "log_time_ns": _i64_col(f_time[f_rows]),
        "nominal_x_mm": _f64_col(nominal[:, 0]),
        "nominal_y_mm": _f64_col(nominal[:, 1]),
        "nominal_z_mm": _f64_col(nominal[:, 2]),
        "measured_x_mm": _f64_col(measured[:, 0]),
        "measured_y_mm": _f64_col(measured[:, 1]),
        "measured_z_mm": _f64_col(measured[:, 2]),
        "sigma_mm": _f64_col(sigma),
        "fitted_x_mm": _f64_col(sol.fitted[:, 0]),
        "fitted_y_mm": _f64_col(sol.fitted[:, 1]),
        "fitted_z_mm": _f64_col(sol.fitted[:, 2]),
        "residual_mm": _f64_col(sol.residual_mm),
        "outlier": pa.array(sol.outlier, type=pa.bool_()),
        "kind": pa.array(
            np.where(is_surface, FeatureKind.SURFACE.value, FeatureKind.POINT.value),
            type=pa.string(),
        ),
        "normal_x": _f64_col(normal[:, 0]),
        "normal_y": _f64_col(normal[:, 1]),
        "normal_z": _f64_col(normal[:, 2]),
    }
    features_table = _table(out.FEATURES, features_cols, f_rows.size, provenance)

    wp_sel = prog.take(pa.array(wp_rows, type=pa.int64()))
    programs_cols: dict[str, pa.Array] = {
        "part_id": _take(part_id, wp_part),
        "part_seq": _i64_col(wp_part),
        "program_id": _take(program_id, wp_part),
        "index": pa.array(pr_index[wp_rows].astype(np.uint32), type=pa.uint32()),
        "x_mm": _f64_col(p_w[:, 0]),
        "y_mm": _f64_col(p_w[:, 1]),
        "z_mm": _f64_col(p_w[:, 2]),
        "qw": _f64_col(q_w[:, 0]),
        "qx": _f64_col(q_w[:, 1]),
        "qy": _f64_col(q_w[:, 2]),
        "qz": _f64_col(q_w[:, 3]),
        "nominal_x_mm": _f64_col(nominal_w[:, 0]),
        "nominal_y_mm": _f64_col(nominal_w[:, 1]),
        "nominal_z_mm": _f64_col(nominal_w[:, 2]),
        "motion": _string(wp_sel.column("motion")),
        "speed_mm_s": _f64_col(_f(wp_sel, "speed_mm_s")),
        "laser_power_w": _f64_col(_f(wp_sel, "laser_power_w")),
    }
    programs_table = _table(out.PROGRAMS, programs_cols, wp_rows.size, provenance)

    path_cols: dict[str, pa.Array] = {
        "part_id": _take(part_id, s_part),
        "part_seq": _i64_col(s_part),
        "log_time_ns": _i64_col(tcp_time[s_rows]),
        "x_mm": _f64_col(s_xyz[0]),
        "y_mm": _f64_col(s_xyz[1]),
        "z_mm": _f64_col(s_xyz[2]),
        "deviation_mm": _f64_col(deviation),
        "segment": pa.array(
            segment.astype(np.int32), type=pa.int32(), mask=None if all_dev else ~has_dev
        ),
    }
    path_table = _table(out.PATH, path_cols, s_rows.size, provenance)
    return CorrectResult(
        parts=parts_table,
        features=features_table,
        programs=programs_table,
        path=path_table,
        warnings=tuple(warnings),
    )

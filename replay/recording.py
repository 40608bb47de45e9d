"""Write one rerun recording (``.rrd``) from the correct stage's output tables.

Everything is logged in millimetres. The 3-D scene lives under ``/world`` = ``{W}``
(robot base, right-handed, z up); each part's feature points sit under a copy of the
part's own fixture calibration ``T_W_O`` so that the transform hierarchy places points
given in ``{O}`` (measured, fitted) and in workpiece coordinates (nominal, shown at the
nominal pose) into ``{W}``. Paths are already in ``{W}`` and are logged without a
transform.

Two timelines: ``time`` (MCAP log time; a part's things at its ``start_ns``, executed
TCP samples at their own ``log_time_ns``) and ``part`` (sequence = ``part_seq``). A part
that has no ``start_ns`` is logged on ``part`` only. Scrubbing shows one part at a time;
the series keep history. Everything bulk is sent columnar (``send_columns``).

Entity tree (``{part}`` / ``{fixture}`` are escaped ids, see :func:`part_entity_path`).
A part's things sit under ``{root}``: in the *shift* layout one ``/world/part`` for every
part, a row per part (thousands of parts are a few dozen chunks; a part that lacks one
of them has a ``Clear`` row there); in the *part* layout (a trace) ``/world/parts/{part}``
per part, a re-run under the same id (a later ``part_seq``) ``{part}#2``, ``#3``, ...,
recursively cleared at the next part's index (see :mod:`replay.parts`)::

    /world                                   ViewCoordinates RIGHT_HAND_Z_UP
    /world/focus                             Transform3D per part: the part's frame at its
                                             bounding box (centre in x, y; bottom in z);
                                             the 3-D views' origin: the camera follows it
    /world/fixtures/{fixture}/nominal        Transform3D T_W_O per part, TransformAxes3D
    {root}                                   AnyValues: ids, label, status, method, dofs, ...
    {root}/nominal                           Transform3D T_W_O ({O} of this part), axes
    {root}/nominal/features/nominal          Points3D, workpiece coords
    {root}/nominal/features/measured         Points3D, {O}, inlier point features
    {root}/nominal/features/surface          Points3D, {O}, inlier surface points (touch
                                             searches), labelled with the signed residual
    {root}/nominal/features/outliers         Points3D, {O}, rejected features (both kinds)
    {root}/nominal/features/normals          Arrows3D per surface point: from the measured
                                             point along its nominal normal (out of the
                                             material), {O}; normal_arrow_mm long
    {root}/nominal/features/residuals        Arrows3D fitted → measured, scaled
    {root}/actual                            Transform3D T_W_M = T_W_O · T_O_M, axes
    {root}/paths/nominal                     LineStrips3D, {W}
    {root}/paths/corrected                   LineStrips3D, {W}
    {root}/paths/executed                    LineStrips3D, {W} (maybe decimated)
    /world/robot/tcp                         Points3D per executed sample, {W}
    /metrics/fit/{rms_mm,max_mm}             Scalars per part
    /metrics/path/{rms_mm,max_mm}            Scalars per part
    /metrics/angles/{A_deg,B_deg,C_deg}      Scalars per part
    /metrics/offset/{px_mm,py_mm,pz_mm}      Scalars per part
    /metrics/deviation/executed_mm           Scalars per executed sample
    /status                                  TextLog per part (WARN unless ok)
    /notes/replay, /notes/lineage            TextDocument (markdown)
    /part/summary                            TextDocument per part (one-part layout only):
                                             offsets with sigmas, gates, features
    /part/residual_mm                        BarChart per part (one-part layout only):
                                             residual per feature, in the summary's order

Layouts (the default blueprint): a recording whose parts all share one ``part_id`` (what
``trace`` writes) gets the *part* layout — the 3-D view beside the part's summary table
and its residual bar chart; any other gets the *shift* layout — the 3-D view beside the
residual and pose series and the status log. Both 3-D views have ``/world/focus`` as
origin and an eye set from the parts' typical size, so the current part fills the view
without mouse work, and a grid line every 50 mm.
"""

from __future__ import annotations

import json
import uuid
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np
import numpy.typing as npt
import pyarrow as pa
import pyarrow.compute as pc
import rerun as rr

from replay.blueprint import default_blueprint
from replay.columns import OPTIONAL_COLUMNS, PART_EXTRA_INFO, PART_INFO, REQUIRED_COLUMNS
from replay.columns import f64_column as _f64
from replay.entities import (
    _DEVIATION,
    _EMPTY_ID,
    _FIXTURE_AXIS_MM,
    _OFFSETS,
    _ORANGE,
    _SERIES,
    _STATUS_OK,
    APP_PART,
    APP_SHIFT,
    DEFAULT_RESIDUAL_SCALE,
    FOCUS,
    NOTES,
    PART,
    STATUS,
    TCP,
    TIMELINE_PART,
    TIMELINE_TIME,
    WORLD,
    Layout,
    _md,
    fixture_entity_path,
    held_dofs,
    normal_arrow_mm,
    part_entity_path,
)
from replay.errors import MissingColumnsError, ReplayError
from replay.onepart import _write_part_summaries
from replay.parts import write_parts

__all__ = [
    "DEFAULT_RESIDUAL_SCALE",
    "RecordingSummary",
    "default_blueprint",
    "fixture_entity_path",
    "part_entity_path",
    "write_recording",
]

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
Mask = npt.NDArray[np.bool_]


@dataclass(frozen=True, slots=True)
class RecordingSummary:
    """What :func:`write_recording` wrote.

    ``rows`` counts the rows sent per entity path (static rows included), which is what
    a reader finds in the file's chunks for that entity. ``unmatched_rows`` counts rows of
    ``features`` / ``programs`` / ``path`` whose ``part_seq`` is not in ``parts``; they are
    not shown. ``part_entities`` maps each part's ``part_seq`` to the root of its things:
    ``/world/part`` for every part in the shift layout; in the part layout its own
    subtree (a part re-run under the same id gets ``#2``, ``#3``, ... in order of
    ``part_seq``).
    """

    path: Path
    recording_id: str
    entity_paths: tuple[str, ...]
    rows: Mapping[str, int]
    parts: int
    path_samples_total: int
    path_samples_written: int
    path_decimated: bool
    unmatched_rows: Mapping[str, int]
    size_bytes: int
    part_entities: Mapping[int, str]


def write_recording(
    path: Path,
    *,
    parts: pa.Table,
    features: pa.Table,
    programs: pa.Table,
    path_samples: pa.Table,
    lineage: Mapping[str, str],
    application_id: str | None = None,
    recording_id: str | None = None,
    max_path_points_per_part: int | None = None,
    residual_scale: float = DEFAULT_RESIDUAL_SCALE,
    layout: Layout = "auto",
) -> RecordingSummary:
    """Write one ``.rrd`` with every part of ``parts``; atomic (temp file, then rename).

    Parameters
    ----------
    path
        Output file; its directory must exist. Replaced atomically if present.
    parts, features, programs, path_samples
        Tables with (at least) the columns of ``correct.schema`` PARTS, FEATURES,
        PROGRAMS, PATH that the recording shows. Rows of the last three are matched to
        parts by ``part_seq``, which must therefore be unique in ``parts``; ``part_id``
        may repeat (a part re-run under the same serial number).
    lineage
        Provenance (posetrail version, config hash, source files, ...); stored as the
        recording property ``lineage`` and as the ``/notes/lineage`` document.
    application_id
        ``None``: ``posetrail`` for the shift layout, ``posetrail-part`` for the part
        layout. The viewer keeps one active blueprint per application id, so a trace
        opened after a shift would otherwise be shown in the shift's layout.
    recording_id
        ``None`` derives a stable id from ``application_id``, ``lineage`` and the part
        ids (a random one when ``lineage`` is empty), so rewriting the same inputs gives
        the same id and the viewer does not merge different recordings.
    max_path_points_per_part
        Decimate each part's executed path (strip, TCP points, deviation series) to at
        most this many samples, first and last kept, for display only; ``None`` keeps all.
    residual_scale
        Residual arrows are drawn this many times longer than the residual.
    layout
        The default blueprint (see the module docstring): ``part`` adds the part summary
        and residual bar chart entities; ``auto`` picks ``part`` when every part has the
        same ``part_id``.

    Raises
    ------
    ReplayError
        Missing columns, duplicate ``part_seq``, bad arguments, missing directory.
    """
    path = Path(path)
    if max_path_points_per_part is not None and max_path_points_per_part < 2:
        raise ReplayError(f"max_path_points_per_part must be >= 2, got {max_path_points_per_part}")
    if not (np.isfinite(residual_scale) and residual_scale > 0):
        raise ReplayError(f"residual_scale must be a positive number, got {residual_scale!r}")
    if not path.parent.is_dir():
        raise ReplayError(f"output directory does not exist: {path.parent}")
    if layout not in ("auto", "shift", "part"):
        raise ReplayError(f"layout must be 'auto', 'shift' or 'part', got {layout!r}")
    for name, table in (
        ("parts", parts),
        ("features", features),
        ("programs", programs),
        ("path", path_samples),
    ):
        missing = set(REQUIRED_COLUMNS[name]) - set(table.column_names)
        missing -= OPTIONAL_COLUMNS.get(name, frozenset())
        if missing:
            raise MissingColumnsError(name, missing)

    shift = _Shift.build(parts, features, programs, path_samples, max_path_points_per_part)
    one_part = layout == "part" or (layout == "auto" and len(set(shift.part_id)) == 1)
    focus = _Focus.build(shift)
    app_id = application_id or (APP_PART if one_part else APP_SHIFT)
    blueprint = default_blueprint(
        layout="part" if one_part else "shift",
        part_size_mm=focus.size_mm,
        part_label=shift.part_id[0] if one_part and shift.n else "",
    )
    rid = (
        recording_id
        if recording_id is not None
        else _stable_recording_id(app_id, lineage, shift.part_id)
    )

    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
    rec = rr.RecordingStream(app_id, recording_id=rid)
    try:
        try:
            rec.set_log_time_enabled(False)
            rec.save(tmp, default_blueprint=blueprint)
            rec.send_recording_name(path.stem)
            writer = _Writer(rec)
            _write_all(
                writer, shift, focus, lineage, residual_scale, max_path_points_per_part, one_part
            )
            if one_part:
                _write_part_summaries(writer, shift, lineage)
            rec.flush()
        finally:
            rec.disconnect()
        tmp.replace(path)  # os.replace: atomic within the directory
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise

    return RecordingSummary(
        path=path,
        recording_id=rid,
        entity_paths=tuple(sorted(writer.rows)),
        rows=MappingProxyType(dict(writer.rows)),
        parts=shift.n,
        path_samples_total=shift.path_total,
        path_samples_written=len(shift.path_kept),
        path_decimated=shift.path_decimated,
        unmatched_rows=MappingProxyType(dict(shift.unmatched)),
        size_bytes=path.stat().st_size,
        part_entities=MappingProxyType(
            {
                int(q): e if one_part else PART
                for q, e in zip(shift.seq.tolist(), shift.entity, strict=True)
            }
        ),
    )


# --------------------------------------------------------------------------- tables


def _xyz(table: pa.Table, prefix: str, suffix: str = "_mm") -> F64:
    cols = [_f64(table, f"{prefix}{axis}{suffix}") for axis in "xyz"]
    return np.stack(cols, axis=1) if cols[0].size else np.zeros((0, 3))


def _strings(table: pa.Table, name: str) -> list[str]:
    return ["" if v is None else str(v) for v in table.column(name).to_pylist()]


def _codes(table: pa.Table, part_seqs: pa.Array) -> I64:
    """Row → index of its part (by ``part_seq``) in the sorted parts table; -1 when unknown."""
    if table.num_rows == 0:
        return np.zeros(0, dtype=np.int64)
    seq = pc.cast(table.column("part_seq"), pa.int64())
    idx = pc.fill_null(pc.index_in(seq, value_set=part_seqs), -1)
    return np.asarray(idx.to_numpy(), dtype=np.int64)


@dataclass(frozen=True, slots=True)
class _Groups:
    """Rows of one table grouped by part: ``order[start[i]:stop[i]]`` are part i's rows."""

    order: I64
    start: I64
    stop: I64

    @staticmethod
    def build(codes: I64, n_parts: int, key: npt.NDArray[Any] | None = None) -> _Groups:
        keep = np.flatnonzero(codes >= 0)
        by = codes[keep]
        o = np.argsort(by, kind="stable") if key is None else np.lexsort((key[keep], by))
        order = keep[o].astype(np.int64)
        sorted_codes = by[o]
        ids = np.arange(n_parts)
        start = np.searchsorted(sorted_codes, ids, side="left").astype(np.int64)
        stop = np.searchsorted(sorted_codes, ids, side="right").astype(np.int64)
        return _Groups(order, start, stop)

    def rows(self, i: int) -> I64:
        return self.order[self.start[i] : self.stop[i]]


def _unit_wxyz(q_wxyz: F64) -> tuple[F64, Mask]:
    """Normalised quaternions and a mask of the usable ones (finite, non-zero)."""
    norm = np.linalg.norm(q_wxyz, axis=1) if q_wxyz.size else np.zeros(0)
    ok = np.isfinite(q_wxyz).all(axis=1) & (norm > 1e-9)
    safe = np.where(ok, norm, 1.0)
    return np.where(ok[:, None], q_wxyz / safe[:, None], np.nan), ok


def _quat_mul_wxyz(a: F64, b: F64) -> F64:
    """Hamilton product ``a ⊗ b`` of batched ``wxyz`` quaternions, shape (n, 4)."""
    aw, ax, ay, az = a.T
    bw, bx, by, bz = b.T
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=1,
    )


def _quat_rotate_wxyz(q: F64, v: F64) -> F64:
    """Rotate vectors ``v`` (n, 3) by unit quaternions ``q`` (n, 4, ``wxyz``)."""
    w = q[:, :1]
    u = q[:, 1:]
    uv = np.cross(u, v)
    return v + 2.0 * w * uv + 2.0 * np.cross(u, uv)


def _xyzw(q_wxyz: F64) -> F64:
    # posetrail is scalar-first; rerun takes scalar-last: convert here, at the boundary.
    return q_wxyz[..., [1, 2, 3, 0]]


@dataclass(frozen=True, slots=True)
class _Shift:
    """The input tables as numpy arrays, parts sorted by ``part_seq``."""

    n: int
    part_id: list[str]
    label: list[str]  # part_id, or part_id#k for the k-th run of the same id
    entity: list[str]
    info: dict[str, list[str]]
    dofs: list[str]  # parts/dofs, "" where null or absent
    seq: I64
    start_ns: I64
    has_t: Mask
    values: dict[str, F64]
    sigma: dict[str, F64]  # sigma_{A_deg,...,pz_mm}; NaN where the column is absent
    t_O_M: F64
    q_O_M: F64
    t_W_O: F64
    q_W_O: F64
    W_O_ok: Mask
    t_W_M: F64
    q_W_M: F64
    W_M_ok: Mask
    feature_id: npt.NDArray[np.object_]
    outlier: Mask
    nominal_O: F64  # workpiece coordinates, shown at the nominal pose, i.e. in {O}
    measured_O: F64
    fitted_O: F64
    residual_mm: F64  # point: |measured - fitted|; surface point: signed, along R·n
    surface: Mask  # kind == "surface" (or, without a kind, a finite normal)
    normal: F64  # a surface point's unit normal, workpiece coordinates; NaN for a point
    feature_groups: _Groups
    program_nominal_W: F64
    program_corrected_W: F64
    program_groups: _Groups
    path_xyz: F64
    path_t_ns: I64
    path_dev: F64
    path_code: I64
    path_kept: I64  # rows of path_* to show, grouped by part, in time order
    path_kept_groups: _Groups
    path_total: int
    path_decimated: bool
    unmatched: dict[str, int]

    @staticmethod
    def build(
        parts: pa.Table,
        features: pa.Table,
        programs: pa.Table,
        path: pa.Table,
        max_points: int | None,
    ) -> _Shift:
        parts = parts.take(pc.sort_indices(parts, [("part_seq", "ascending")]))
        n = parts.num_rows
        part_id = _strings(parts, "part_id")
        if parts.column("part_seq").null_count:
            raise ReplayError("part_seq is null in parts; every part needs one")
        seq_arr = np.asarray(
            pc.cast(parts.column("part_seq"), pa.int64()).to_numpy(), dtype=np.int64
        )
        if n and np.any(np.diff(seq_arr) == 0):
            dupes = sorted(set(seq_arr[1:][np.diff(seq_arr) == 0].tolist()))
            raise ReplayError(
                f"part_seq not unique in parts: {', '.join(map(str, dupes[:5]))}; "
                "features, programs and path are matched to parts by part_seq"
            )
        label, entity = _part_entities(part_id)
        extra_info = {
            name: _strings(parts, name) for name in PART_EXTRA_INFO if name in parts.column_names
        }

        start_col = parts.column("start_ns")
        has_t = np.asarray(pc.is_valid(start_col).to_numpy(zero_copy_only=False), dtype=np.bool_)
        start_ns = np.asarray(pc.fill_null(start_col, 0).to_numpy(), dtype=np.int64)
        values = {name: _f64(parts, name) for _, name, _ in _SERIES}

        # T_W_O per part, and T_W_M = T_W_O · T_O_M where p_O = R · p_M + t (CONTRACT.md).
        t_W_O = _xyz(parts, "T_W_O_", "_mm")
        q_W_O, W_O_ok = _unit_wxyz(
            np.stack([_f64(parts, f"T_W_O_q{c}") for c in "wxyz"], axis=1)
            if n
            else np.zeros((0, 4))
        )
        W_O_ok &= np.isfinite(t_W_O).all(axis=1)
        t_O_M = _xyz(parts, "p", "_mm")
        q_O_M, O_M_ok = _unit_wxyz(
            np.stack([_f64(parts, f"q{c}") for c in "wxyz"], axis=1) if n else np.zeros((0, 4))
        )
        W_M_ok = W_O_ok & O_M_ok & np.isfinite(t_O_M).all(axis=1)
        q_W_M = _quat_mul_wxyz(q_W_O, q_O_M)
        t_W_M = _quat_rotate_wxyz(q_W_O, t_O_M) + t_W_O

        surface, normal = _feature_kinds(features)
        ids = pa.array(seq_arr, type=pa.int64())
        unmatched: dict[str, int] = {}

        f_codes = _codes(features, ids)
        unmatched["features"] = int((f_codes < 0).sum())
        p_codes = _codes(programs, ids)
        unmatched["programs"] = int((p_codes < 0).sum())
        p_index = np.asarray(programs.column("index").to_numpy(), dtype=np.int64)

        path_code = _codes(path, ids)
        unmatched["path"] = int((path_code < 0).sum())
        path_xyz = _xyz(path, "", "_mm")
        path_t_ns = np.asarray(path.column("log_time_ns").to_numpy(), dtype=np.int64)
        path_dev = _f64(path, "deviation_mm")
        valid = (path_code >= 0) & np.isfinite(path_xyz).all(axis=1)
        path_total = int(valid.sum())
        groups = _Groups.build(np.where(valid, path_code, -1), n, path_t_ns)
        kept = _decimate(groups, n, max_points)
        kept_groups = _Groups.build(
            path_code[kept], n, np.arange(len(kept))
        )  # positions into `kept`
        return _Shift(
            n=n,
            part_id=part_id,
            label=label,
            entity=entity,
            info={name: _strings(parts, name) for name in PART_INFO} | extra_info,
            dofs=extra_info.get("dofs", [""] * n),
            seq=seq_arr,
            start_ns=start_ns,
            has_t=has_t,
            values=values,
            sigma={
                name: _f64(parts, f"sigma_{name}")
                if f"sigma_{name}" in parts.column_names
                else np.full(n, np.nan)
                for name in _OFFSETS
            },
            t_O_M=t_O_M,
            q_O_M=q_O_M,
            t_W_O=t_W_O,
            q_W_O=q_W_O,
            W_O_ok=W_O_ok,
            t_W_M=t_W_M,
            q_W_M=q_W_M,
            W_M_ok=W_M_ok,
            feature_id=np.array(_strings(features, "feature_id"), dtype=object),
            outlier=np.asarray(
                pc.fill_null(features.column("outlier"), False).to_numpy(), dtype=np.bool_
            ),
            nominal_O=_xyz(features, "nominal_"),
            measured_O=_xyz(features, "measured_"),
            fitted_O=_xyz(features, "fitted_"),
            residual_mm=_f64(features, "residual_mm"),
            surface=surface,
            normal=normal,
            feature_groups=_Groups.build(f_codes, n),
            program_nominal_W=_xyz(programs, "nominal_"),
            program_corrected_W=_xyz(programs, ""),
            program_groups=_Groups.build(p_codes, n, p_index),
            path_xyz=path_xyz,
            path_t_ns=path_t_ns,
            path_dev=path_dev,
            path_code=path_code,
            path_kept=kept,
            path_kept_groups=kept_groups,
            path_total=path_total,
            path_decimated=len(kept) < path_total,
            unmatched=unmatched,
        )


def _feature_kinds(features: pa.Table) -> tuple[Mask, F64]:
    """Per feature row: is it a surface point, and its unit normal (NaN for a point).

    ``kind`` decides where it is given; a row without one (a table from before surface
    points) is a surface point when it has a finite, non-zero normal."""
    n = features.num_rows
    names = set(features.column_names)
    if {"normal_x", "normal_y", "normal_z"} <= names:
        normal = _xyz(features, "normal_", "")
    else:
        normal = np.full((n, 3), np.nan)
    length = np.linalg.norm(normal, axis=1) if n else np.zeros(0)
    usable = np.isfinite(normal).all(axis=1) & (length > 1e-9)
    kind = _strings(features, "kind") if "kind" in names else [""] * n
    surface = np.array(
        [k == "surface" or (not k and u) for k, u in zip(kind, usable.tolist(), strict=True)],
        dtype=np.bool_,
    )
    unit = normal / np.where(usable, length, 1.0)[:, None]
    return surface, np.where((surface & usable)[:, None], unit, np.nan)


def _part_entities(part_ids: Sequence[str]) -> tuple[list[str], list[str]]:
    """Display label and entity path per part, in ``part_seq`` order: a re-run of an id
    seen before gets ``#2``, ``#3``, ...; the suffix is bumped past any literal id it
    would hit (and past the empty-id placeholder)."""
    used: set[str] = set()
    seen: dict[str, int] = {}
    labels: list[str] = []
    entities: list[str] = []
    for pid in part_ids:
        k = seen.get(pid, 0) + 1
        seen[pid] = k
        label = pid if k == 1 else f"{pid or _EMPTY_ID}#{k}"
        while part_entity_path(label) in used:
            k += 1
            label = f"{pid or _EMPTY_ID}#{k}"
        used.add(part_entity_path(label))
        labels.append(label)
        entities.append(part_entity_path(label))
    return labels, entities


def _decimate(groups: _Groups, n_parts: int, max_points: int | None) -> I64:
    """Rows to keep, evenly spaced within each part, first and last included."""
    if max_points is None:
        return groups.order
    counts = groups.stop - groups.start
    m = np.minimum(counts, max_points)
    part = np.repeat(np.arange(n_parts), m)
    offsets = np.cumsum(m) - m
    j = np.arange(int(m.sum())) - offsets[part]
    denom = np.maximum(m[part] - 1, 1)
    within = (j * (counts[part] - 1)) // denom
    return np.asarray(groups.order[groups.start[part] + within], dtype=np.int64)


def _stable_recording_id(
    application_id: str, lineage: Mapping[str, str], part_ids: Sequence[str]
) -> str:
    if not lineage:
        return str(uuid.uuid4())
    # The parts are in the key so that per-part recordings of one shift stay apart.
    key = json.dumps(
        [application_id, sorted(lineage.items()), sorted(part_ids)], ensure_ascii=False
    )
    return str(uuid.uuid5(uuid.NAMESPACE_URL, f"posetrail:{key}"))


def _group_codes(groups: _Groups) -> I64:
    """Part index of each row of ``groups.order``."""
    return np.repeat(np.arange(groups.start.size), groups.stop - groups.start)


def _group_extent(xyz: F64, counts: I64) -> tuple[F64, F64]:
    """Per group of consecutive rows (``counts`` rows each) the min and max of the finite
    rows; ``inf`` / ``-inf`` for a group without any."""
    finite = np.isfinite(xyz).all(axis=1, keepdims=True)
    lo = np.full((counts.size, 3), np.inf)
    hi = np.full((counts.size, 3), -np.inf)
    has = counts > 0
    if xyz.size and has.any():
        starts = (np.cumsum(counts) - counts)[has]
        lo[has] = np.minimum.reduceat(np.where(finite, xyz, np.inf), starts, axis=0)
        hi[has] = np.maximum.reduceat(np.where(finite, xyz, -np.inf), starts, axis=0)
    return lo, hi


@dataclass(frozen=True, slots=True)
class _Focus:
    """Per part the frame ``{F}`` the 3-D view looks from: ``T_W_O``'s rotation (identity
    without a usable ``T_W_O``) at the centre (x, y) and bottom (z) of the bounding box,
    in those axes, of what the part shows: feature points, programs, executed path ends.
    ``size_mm`` is the median box extent over the parts (``None`` without any)."""

    ok: Mask
    t_W_F: F64
    q_W_F: F64  # wxyz
    size_mm: tuple[float, float, float] | None

    @staticmethod
    def build(s: _Shift) -> _Focus:
        n = s.n
        q = np.where(s.W_O_ok[:, None], s.q_W_O, np.array([1.0, 0.0, 0.0, 0.0]))
        t = np.where(s.W_O_ok[:, None], s.t_W_O, 0.0)
        q_inv = q * np.array([1.0, -1.0, -1.0, -1.0])
        lo = np.full((n, 3), np.inf)
        hi = np.full((n, 3), -np.inf)
        # Each source's rows are grouped by part: reduce each group, then across sources.
        f = s.feature_groups
        f_ok = np.repeat(s.W_O_ok, f.stop - f.start)  # feature points are in {O}: need T_W_O
        p_code = _group_codes(s.program_groups)
        # Of the executed path only each part's first and last sample: it follows the
        # corrected program within millimetres, and a shift has millions of samples.
        xg = s.path_kept_groups
        has_x = xg.stop > xg.start
        ends = np.column_stack([xg.start, xg.stop - 1])[has_x].ravel()
        x_rows = s.path_kept[xg.order[ends]]
        x_code = np.repeat(np.flatnonzero(has_x), 2)
        x_groups = _Groups(
            np.arange(ends.size), np.cumsum(2 * has_x) - 2 * has_x, np.cumsum(2 * has_x)
        )
        sources = [
            (np.where(f_ok[:, None], s.nominal_O[f.order], np.nan), f),
            (np.where(f_ok[:, None], s.measured_O[f.order], np.nan), f),
        ] + [
            (_quat_rotate_wxyz(q_inv[code], xyz[rows] - t[code]), groups)
            for xyz, rows, code, groups in (
                (s.program_nominal_W, s.program_groups.order, p_code, s.program_groups),
                (s.program_corrected_W, s.program_groups.order, p_code, s.program_groups),
                (s.path_xyz, x_rows, x_code, x_groups),
            )
        ]
        for xyz, groups in sources:
            g_lo, g_hi = _group_extent(xyz, groups.stop - groups.start)
            np.minimum(lo, g_lo, out=lo)
            np.maximum(hi, g_hi, out=hi)
        ok = np.isfinite(lo).all(axis=1)
        lo, hi = np.where(ok[:, None], lo, 0.0), np.where(ok[:, None], hi, 0.0)
        centre = np.column_stack([(lo[:, :2] + hi[:, :2]) / 2, lo[:, 2]])
        size = np.median(hi[ok] - lo[ok], axis=0) if ok.any() else None
        return _Focus(
            ok=ok,
            t_W_F=t + _quat_rotate_wxyz(q, centre),
            q_W_F=q,
            size_mm=None if size is None else (float(size[0]), float(size[1]), float(size[2])),
        )


# --------------------------------------------------------------------------- writing


# The most rows (parts, for rows of parts) one ``send_columns`` call carries. rerun
# keeps memory of a sent chunk at several times the size of its columns (a flush does
# not give it back): the 8-hour shift's 394k executed samples sent whole raised the
# writer's peak by 100 MB, in pieces of 65,536 by 34 MB, of 16,384 by 7 MB. Pieces keep
# the peak flat with the shift's length and the chunks few (25 an entity there).
SEND_ROWS = 16_384
SEND_PARTS = 512


def _pieces(rows: I64, step: int) -> Iterator[I64]:
    for start in range(0, rows.size, step):
        yield rows[start : start + step]


class _Writer:
    """The recording stream plus a count of the rows sent per entity."""

    def __init__(self, rec: rr.RecordingStream) -> None:
        self.rec = rec
        self.rows: dict[str, int] = {}

    def count(self, entity: str, n: int) -> None:
        self.rows[entity] = self.rows.get(entity, 0) + n

    def log(self, entity: str, archetype: Any, *extra: Any, static: bool = False) -> None:
        self.rec.log(entity, archetype, *extra, static=static)  # one row, however many
        self.count(entity, 1)

    def at_part(self, seq: int, t_ns: int | None) -> None:
        self.rec.reset_time()
        self.rec.set_time(TIMELINE_PART, sequence=seq)
        if t_ns is not None:
            self.rec.set_time(TIMELINE_TIME, timestamp=np.datetime64(t_ns, "ns"))

    def columns(self, entity: str, indexes: Sequence[Any], columns: Iterable[Any], n: int) -> None:
        if n == 0:
            return
        self.rec.send_columns(entity, indexes=indexes, columns=columns)
        self.count(entity, n)

    def by_part(
        self,
        entity: str,
        shift: _Shift,
        rows: I64,
        make: Callable[[I64], Iterable[Any]],
    ) -> None:
        """Send part rows ``rows`` columnar: on both timelines where the part has a start
        time, on ``part`` alone otherwise (a null start must not become time 0)."""
        for with_time in (True, False):
            for sel in _pieces(rows[shift.has_t[rows] == with_time], SEND_PARTS):
                idx = [rr.TimeColumn(TIMELINE_PART, sequence=shift.seq[sel])]
                if with_time:
                    stamps = shift.start_ns[sel].astype("datetime64[ns]")
                    idx.insert(0, rr.TimeColumn(TIMELINE_TIME, timestamp=stamps))
                self.columns(entity, idx, make(sel), int(sel.size))

    def samples(self, entity: str, s: _Shift, rows: I64, make: Callable[[I64], Any]) -> None:
        """Send executed-path rows ``rows`` (into ``s.path_*``) on both timelines, in
        pieces of at most :data:`SEND_ROWS`."""
        for sel in _pieces(rows, SEND_ROWS):
            idx = [
                rr.TimeColumn(TIMELINE_TIME, timestamp=s.path_t_ns[sel].astype("datetime64[ns]")),
                rr.TimeColumn(TIMELINE_PART, sequence=s.seq[s.path_code[sel]]),
            ]
            self.columns(entity, idx, make(sel), int(sel.size))


def _write_all(
    w: _Writer,
    s: _Shift,
    focus: _Focus,
    lineage: Mapping[str, str],
    residual_scale: float,
    max_points: int | None,
    per_part: bool,
) -> None:
    w.log(WORLD, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    normal_mm = normal_arrow_mm(focus.size_mm)
    _write_notes(w, s, lineage, residual_scale, max_points, normal_mm)
    _write_fixtures(w, s)
    _write_focus(w, s, focus)
    _write_series(w, s)
    _write_status(w, s)
    _write_executed(w, s)
    roots = s.entity if per_part else [PART] * s.n
    write_parts(w, s, roots, not per_part, residual_scale, normal_mm)


def _write_notes(
    w: _Writer,
    s: _Shift,
    lineage: Mapping[str, str],
    residual_scale: float,
    max_points: int | None,
    normal_mm: float,
) -> None:
    shown = {k: str(v) for k, v in lineage.items() if str(v)}  # AnyValues drops "" anyway
    if shown:
        w.rec.send_property("lineage", rr.AnyValues(**shown))
        w.count("/__properties/lineage", 1)
    rows = "\n".join(f"| {_md(k)} | {_md(v)} |" for k, v in lineage.items())
    doc = "# Lineage\n\n| key | value |\n|---|---|\n" + rows if lineage else "# Lineage\n\nnone"
    w.log(f"{NOTES}/lineage", rr.TextDocument(doc, media_type=rr.MediaType.MARKDOWN), static=True)

    if s.path_decimated:
        path_note = (
            f"Executed paths are **decimated for display** to at most {max_points} samples "
            f"per part (first and last kept): {len(s.path_kept)} of {s.path_total} samples "
            "shown. The full data stays in the Parquet `path/` dataset."
        )
    else:
        path_note = f"Executed paths: all {s.path_total} samples shown."
    unmatched = ", ".join(f"{k}: {v}" for k, v in s.unmatched.items() if v)
    text = (
        "# posetrail replay\n\n"
        "- Units: millimetres, degrees in the series; `{W}` = robot base, z up.\n"
        "- Timelines: `part` (part_seq) and `time` (MCAP log time).\n"
        "- Feature points sit under each part's `nominal` frame (`T_W_O`): measured and "
        "fitted points are in `{O}`, nominal points in workpiece coordinates at the "
        "nominal pose. `actual` is `T_W_M = T_W_O · T_O_M`.\n"
        f"- Residual arrows (fitted → measured) are drawn **×{residual_scale:g}**; labels "
        "give the true residual. Outliers are red.\n"
        "- Surface points (touch searches) are cyan, labelled with the signed distance "
        "from the fitted face (+ out of the material); the cyan arrow at each is its "
        f"face's normal ({normal_mm:g} mm long): the face the search "
        "touched. Parameters a part's features do not determine are held at 0 "
        "(`dofs`, and `held` in the part status).\n"
        "- Paths: nominal grey, corrected green, executed orange.\n"
        f"- {path_note}\n"
        + (f"- Rows without a matching part, not shown: {unmatched}\n" if unmatched else "")
    )
    w.log(f"{NOTES}/replay", rr.TextDocument(text, media_type=rr.MediaType.MARKDOWN), static=True)


def _write_fixtures(w: _Writer, s: _Shift) -> None:
    fixture_ids = s.info["fixture_id"]
    for fixture in sorted(set(fixture_ids)):
        rows = np.flatnonzero(np.array([f == fixture for f in fixture_ids]) & s.W_O_ok)
        if rows.size == 0:
            continue
        entity = fixture_entity_path(fixture)
        w.log(entity, rr.TransformAxes3D(_FIXTURE_AXIS_MM), static=True)
        w.by_part(
            entity,
            s,
            rows,
            lambda sel: rr.Transform3D.columns(
                translation=s.t_W_O[sel], quaternion=_xyzw(s.q_W_O[sel])
            ),
        )


def _write_focus(w: _Writer, s: _Shift, focus: _Focus) -> None:
    w.by_part(
        FOCUS,
        s,
        np.flatnonzero(focus.ok),
        lambda sel: rr.Transform3D.columns(
            translation=focus.t_W_F[sel], quaternion=_xyzw(focus.q_W_F[sel])
        ),
    )


def _write_series(w: _Writer, s: _Shift) -> None:
    all_rows = np.arange(s.n)
    for entity, column, label in _SERIES:
        v = s.values[column]
        rows = all_rows[np.isfinite(v)]
        if rows.size == 0:
            continue
        w.log(entity, rr.SeriesLines(names=label), static=True)
        w.by_part(entity, s, rows, _scalar_columns(v))


def _scalar_columns(values: F64) -> Callable[[I64], Iterable[Any]]:
    def make(sel: I64) -> Iterable[Any]:
        return rr.Scalars.columns(scalars=values[sel])  # type: ignore[no-any-return]

    return make


def _write_status(w: _Writer, s: _Shift) -> None:
    status, method, reason = s.info["status"], s.info["method"], s.info["status_reason"]
    held = [", held " + ",".join(h) if h else "" for h in map(held_dofs, s.dofs)]
    text = np.array(
        [
            f"{pid}: {st} [{me}{hd}]" + (f" — {re}" if re else "")
            for pid, st, me, hd, re in zip(s.label, status, method, held, reason, strict=True)
        ],
        dtype=object,
    )
    level = np.array(
        [rr.TextLogLevel.INFO if st == _STATUS_OK else rr.TextLogLevel.WARN for st in status],
        dtype=object,
    )
    w.by_part(
        STATUS,
        s,
        np.arange(s.n),
        lambda sel: rr.TextLog.columns(text=text[sel].tolist(), level=level[sel].tolist()),
    )


def _write_executed(w: _Writer, s: _Shift) -> None:
    kept = s.path_kept
    if kept.size == 0:
        return
    w.log(TCP, rr.Points3D.from_fields(colors=[_ORANGE], radii=[-4.0]), static=True)
    w.samples(TCP, s, kept, lambda sel: rr.Points3D.columns(positions=s.path_xyz[sel]))
    rows = kept[np.isfinite(s.path_dev[kept])]
    if rows.size:
        w.log(_DEVIATION, rr.SeriesLines(names="executed − corrected (mm)"), static=True)
        w.samples(_DEVIATION, s, rows, lambda sel: rr.Scalars.columns(scalars=s.path_dev[sel]))

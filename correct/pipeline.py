"""Canonical tables of one log → the parts, features, programs and path tables.

Association rules (shared/CONTRACT.md, refined where the contract is silent):

- **Parts.** Events are ordered per ``part_id`` by ``log_time_ns`` (log order on ties).
  A ``start`` immediately followed, in its part's sequence, by an ``end`` makes a
  complete part with window ``[start, end]`` (both inclusive). A ``start`` followed by
  another ``start`` of the same part, or by nothing, is ``incomplete``: ``end_ns`` is
  null and its window runs up to just before the next ``start`` event of *any* part
  (the robot has moved on) or, if there is none, to the last log time of the log.
  An ``end`` not preceded by its part's ``start`` is no part; it is reported in
  ``CorrectResult.warnings``. ``part_seq`` is the order of the start events in the log;
  metadata (``job_id``, ``program_id``, ``fixture_id``) comes from the start event.
- **Features** belong to the part whose window, for the same ``part_id``, contains
  their ``log_time_ns``; a re-run of a part id therefore gets only its own points.
  Feature rows outside every window of their part are dropped and counted in
  ``warnings``.
- **Method** (``CorrectConfig.method``, per program in ``CorrectConfig.programs``, per
  fixture in ``CorrectConfig.fixtures``; a fixture's settings win over its program's,
  which win over the run's): ``auto`` uses the paper's closed-form
  :func:`~correct.solvers.two_point` for 2 points and weighted 6-DOF least squares for 3
  or more (with leave-one-out outlier rejection from ``outlier_min_points`` points on).
  ``two_point`` uses the first two points by log time (the others get residuals
  against that solution but do not enter the fit statistics); ``lsq5`` (the paper's
  model by least squares), ``lsq6``, ``z_rotation`` (rotation about z and
  translation) and ``translation`` use all points, with outlier rejection like
  ``auto``. ``lock`` holds further parameters of ``(A, C, B, px, py, pz)`` at 0 (not
  with ``two_point``; ``auto`` with locks is a locked least-squares fit for every part).
  Too few points for the method (2 for ``two_point``/``auto``/``lsq5``, 3 for
  ``lsq6``, 1 for ``translation``; with locks, what the free parameters need) are
  ``insufficient_points`` with method ``none``. A fit whose scaled normal matrix has a
  condition number above ``max_condition`` is ``degenerate`` ("ill-conditioned").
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
  separated by ``"; "``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import numpy.typing as npt
import pyarrow as pa
import pyarrow.compute as pc

from correct import schema as out
from correct.errors import ConfigError, TableSchemaError
from correct.geometry import apply, matrix_to_quat, quat_multiply, quat_normalize, quat_to_matrix
from correct.path import DEFAULT_CHUNK_ELEMENTS, path_deviation
from correct.schema import Method, Provenance, Status
from correct.solvers import (
    PARAMS,
    PoseFit,
    free_params,
    lsq5,
    lsq6,
    lsq_constrained,
    robust,
    two_point,
)
from ingest.schema import SCHEMAS as IN_SCHEMAS
from ingest.schema import Role

__all__ = ["CorrectConfig", "CorrectResult", "MethodOverride", "Tolerances", "correct_log"]

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
Bool = npt.NDArray[np.bool_]

MethodName = Literal["auto", "two_point", "lsq5", "lsq6", "z_rotation", "translation"]
_METHODS: tuple[str, ...] = ("auto", "two_point", "lsq5", "lsq6", "z_rotation", "translation")
# Locks implied by a method name (the rest come from ``lock``).
_METHOD_LOCKS: dict[str, tuple[str, ...]] = {
    "lsq5": ("B",),
    "z_rotation": ("A", "B"),
    "translation": ("A", "C", "B"),
}

EVENT_START = "start"
EVENT_END = "end"
BASE_FRAME = "base"
WORKPIECE_FRAME = "workpiece"
CALIBRATION_FIXTURE = "fixture"
CALIBRATION_WORKPIECE = "workpiece"
CALIBRATION_IDENTITY = "identity"
_MAX_NAMED = 10  # part ids quoted in one warning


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
            ``translation`` (see the module docstring).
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


@dataclass(frozen=True)
class _Setup:
    """The method settings in force for a group of parts."""

    method: str
    lock: tuple[str, ...]
    outlier_k_sigma: float

    @property
    def free(self) -> tuple[bool, ...]:
        return free_params((*_METHOD_LOCKS.get(self.method, ()), *self.lock))

    @property
    def need(self) -> int:
        """Fewest points the method needs."""
        if self.method in ("two_point", "lsq5") or (self.method == "auto" and not self.lock):
            return 2
        n_rot = sum(self.free[:3])
        return 1 if n_rot == 0 else (2 if n_rot <= 2 else 3)


def _setups(
    cfg: CorrectConfig, program_id: pa.Array, fixture_id: pa.Array
) -> tuple[list[_Setup], I64]:
    """The distinct settings in force and, per part, the index of its own."""
    n = len(program_id)
    base = _Setup(cfg.method, cfg.lock, cfg.outlier_k_sigma)
    if not cfg.programs and not cfg.fixtures:
        return [base], np.zeros(n, dtype=np.int64)
    p_code, f_code = _codes(program_id), _codes(fixture_id)
    pair = p_code[0] * (int(f_code[0].max(initial=0)) + 1) + f_code[0]
    uniq, first, inverse = np.unique(pair, return_index=True, return_inverse=True)
    programs, fixtures = program_id.to_pylist(), fixture_id.to_pylist()
    setups: list[_Setup] = []
    index: dict[_Setup, int] = {}
    of_pair = np.zeros(uniq.size, dtype=np.int64)
    for u, row in enumerate(first.tolist()):
        setup = base
        for override in (cfg.programs.get(programs[row]), cfg.fixtures.get(fixtures[row])):
            if override is None:
                continue
            setup = _Setup(
                override.method if override.method is not None else setup.method,
                override.lock if override.lock is not None else setup.lock,
                override.outlier_k_sigma
                if override.outlier_k_sigma is not None
                else setup.outlier_k_sigma,
            )
        _check_method(f"part settings (program {programs[row]!r}, fixture {fixtures[row]!r}): ",
                      setup.method, setup.lock)  # fmt: skip
        of_pair[u] = index.setdefault(setup, len(setups))
        if of_pair[u] == len(setups):
            setups.append(setup)
    return setups, of_pair[inverse.reshape(-1)]


@dataclass(frozen=True)
class CorrectResult:
    """The four output tables (``correct.schema``) and findings about the input."""

    parts: pa.Table
    features: pa.Table
    programs: pa.Table
    path: pa.Table
    warnings: tuple[str, ...] = ()


# --------------------------------------------------------------------------- helpers


def _canonical(role: Role, table: pa.Table | None) -> pa.Table:
    target: pa.Schema = IN_SCHEMAS[role]
    if table is None:
        return target.empty_table()
    missing = [name for name in target.names if name not in table.column_names]
    if missing:
        raise TableSchemaError(
            role.value, f"missing columns {missing}; received columns {table.column_names}"
        )
    try:
        return table.select(target.names).cast(target)
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError, pa.ArrowTypeError) as exc:
        raise TableSchemaError(role.value, f"cannot cast to the canonical schema: {exc}") from exc


def _np(table: pa.Table, name: str) -> npt.NDArray[np.generic]:
    column = table.column(name)
    if column.num_chunks == 0:
        return np.asarray(pa.array([], type=column.type).to_numpy(zero_copy_only=False))
    return np.asarray(column.to_numpy())


def _f(table: pa.Table, name: str) -> F64:
    return np.asarray(_np(table, name), dtype=np.float64)


def _i(table: pa.Table, name: str) -> I64:
    return np.asarray(_np(table, name), dtype=np.int64)


def _xyz(table: pa.Table, prefix: str = "") -> F64:
    return np.stack([_f(table, f"{prefix}{c}_mm") for c in "xyz"], axis=-1).reshape(-1, 3)


def _quat(table: pa.Table, prefix: str = "") -> F64:
    return np.stack([_f(table, f"{prefix}{c}") for c in ("qw", "qx", "qy", "qz")], -1).reshape(
        -1, 4
    )


def _string(values: pa.ChunkedArray | pa.Array) -> pa.Array:
    if isinstance(values, pa.ChunkedArray):
        values = values.combine_chunks()
    return values.cast(pa.string())


def _codes(*columns: pa.ChunkedArray | pa.Array) -> list[I64]:
    """Integer codes of string columns over one shared dictionary."""
    arrays = [_string(c) for c in columns]
    joined = pa.concat_arrays(arrays) if arrays else pa.array([], pa.string())
    codes = np.asarray(
        joined.dictionary_encode().indices.to_numpy(zero_copy_only=False), dtype=np.int64
    )
    bounds = np.cumsum([len(a) for a in arrays])[:-1]
    return list(np.split(codes, bounds))


def _take(values: pa.ChunkedArray | pa.Array, rows: I64) -> pa.Array:
    return _string(values).take(pa.array(rows, type=pa.int64()))


def _asof(
    key_code: I64,
    key_time: I64,
    q_code: I64,
    q_time: I64,
    *,
    earliest_fallback: bool,
) -> I64:
    """For each query, the key row with the same code and the latest time <= the query.

    Ties go to the later row. With ``earliest_fallback`` a query earlier than all keys
    of its code gets the earliest of them. -1 where no key of that code exists.
    """
    n = key_code.size
    if n == 0 or q_code.size == 0:
        return np.full(q_code.size, -1, dtype=np.int64)
    order = np.lexsort((np.arange(n), key_time, key_code))
    sc, st = key_code[order], key_time[order]
    # Rank the times jointly so that (code, rank) packs into one sortable int64.
    _, inverse = np.unique(np.concatenate([st, q_time]), return_inverse=True)
    m = int(inverse.max()) + 2
    packed_k = sc * m + inverse[:n]
    packed_q = q_code * m + inverse[n:]
    pos = np.searchsorted(packed_k, packed_q, side="right") - 1
    safe = np.clip(pos, 0, n - 1)
    found = (pos >= 0) & (sc[safe] == q_code)
    if earliest_fallback:
        first = np.searchsorted(sc, q_code, side="left")
        first_safe = np.clip(first, 0, n - 1)
        has = (first < n) & (sc[first_safe] == q_code)
        pos = np.where(found, pos, np.where(has, first_safe, -1))
        found = found | has
    return np.where(found, order[np.clip(pos, 0, n - 1)], -1).astype(np.int64)


def _segments_of(counts: I64) -> tuple[I64, I64]:
    """Flattened (group, position-in-group) indices for groups of the given sizes."""
    total = int(counts.sum())
    group = np.repeat(np.arange(counts.size, dtype=np.int64), counts)
    starts = np.cumsum(counts) - counts
    within = np.arange(total, dtype=np.int64) - np.repeat(starts, counts)
    return group, within


def _name_list(names: list[str], total: int | None = None) -> str:
    quoted = ", ".join(repr(s) for s in names[:_MAX_NAMED])
    more = (len(names) if total is None else total) - _MAX_NAMED
    return quoted + (f" and {more} more" if more > 0 else "")


def _f64_col(values: F64) -> pa.Array:
    v = np.asarray(values, dtype=np.float64)
    return pa.array(v, type=pa.float64(), mask=np.isnan(v))


def _i64_col(values: I64, valid: Bool | None = None) -> pa.Array:
    mask = None if valid is None else ~valid
    return pa.array(np.asarray(values, dtype=np.int64), type=pa.int64(), mask=mask)


def _table(
    schema: pa.Schema, columns: Mapping[str, pa.Array], n: int, prov: Provenance
) -> pa.Table:
    cols = dict(columns)
    for name in ("source_file", "source_sha256", "posetrail_version", "config_hash"):
        cols[name] = pa.repeat(pa.scalar(getattr(prov, name), pa.string()), n)
    return pa.Table.from_arrays([cols[f.name] for f in schema], schema=schema)


def _reason_column(parts: list[tuple[Bool, npt.NDArray[np.str_]]], n: int) -> pa.Array:
    """Join per-part findings (in order) with "; "; "" where a part has none."""
    joined = np.full(n, "", dtype=object)
    for flag, text in parts:
        head = joined[flag]
        sep = np.where(head == "", "", "; ").astype(object)
        joined[flag] = head + sep + np.asarray(text, dtype=object)
    return pa.array(joined, type=pa.string())


# --------------------------------------------------------------------------- stages


@dataclass(frozen=True)
class _Parts:
    """Per-part arrays, in ``part_seq`` order."""

    start_row: I64  # row of the start event
    start_ns: I64
    end_ns: I64
    complete: Bool
    window_end_ns: I64  # inclusive


def _find_parts(events: pa.Table, last_log_ns: int, warnings: list[str]) -> _Parts:
    n_ev = events.num_rows
    time = _i(events, "log_time_ns")
    kind = _string(events.column("event"))
    is_start = np.asarray(pc.equal(kind, EVENT_START).to_numpy(zero_copy_only=False), dtype=bool)
    is_end = np.asarray(pc.equal(kind, EVENT_END).to_numpy(zero_copy_only=False), dtype=bool)
    other = ~(is_start | is_end)
    if np.any(other):
        values = pc.unique(kind.filter(pa.array(other))).to_pylist()
        warnings.append(
            f"{int(other.sum())} part event(s) with an unknown event value ignored: "
            f"{_name_list([str(v) for v in values])}"
        )
    (pid,) = _codes(events.column("part_id"))
    rows = np.flatnonzero(~other)
    order = rows[np.lexsort((rows, time[rows], pid[rows]))]
    sp, ss, se = pid[order], is_start[order], is_end[order]
    same_next = np.zeros(order.size, dtype=bool)
    same_next[:-1] = sp[:-1] == sp[1:]
    next_end = np.zeros(order.size, dtype=bool)
    next_end[:-1] = se[1:]
    prev_start = np.zeros(order.size, dtype=bool)
    prev_start[1:] = ss[:-1] & same_next[:-1]
    closed = ss & same_next & next_end
    orphan = se & ~prev_start
    if np.any(orphan):
        orphan_rows = order[orphan]
        names = _take(events.column("part_id"), orphan_rows[:_MAX_NAMED]).to_pylist()
        warnings.append(
            f"{orphan_rows.size} end event(s) without a start event ignored, part_id "
            f"{_name_list([str(s) for s in names], orphan_rows.size)}"
        )
    start_pos = np.flatnonzero(ss)
    end_pos = np.clip(start_pos + 1, 0, max(order.size - 1, 0))
    start_row = order[start_pos]
    complete = closed[start_pos]
    end_row = np.where(complete, order[end_pos] if order.size else 0, -1)
    # part_seq: the order of the start events in the log.
    seq = np.lexsort((start_row, time[start_row]))
    start_row, complete, end_row = start_row[seq], complete[seq], end_row[seq]
    start_ns = time[start_row]
    end_ns = np.where(complete, time[np.clip(end_row, 0, max(n_ev - 1, 0))], 0)
    next_start = np.full(start_ns.size, np.iinfo(np.int64).max, dtype=np.int64)
    next_start[:-1] = start_ns[1:]
    open_end = np.where(next_start == np.iinfo(np.int64).max, last_log_ns, next_start - 1)
    window_end = np.where(complete, end_ns, np.maximum(open_end, start_ns))
    return _Parts(
        start_row=start_row.astype(np.int64),
        start_ns=start_ns.astype(np.int64),
        end_ns=end_ns.astype(np.int64),
        complete=complete,
        window_end_ns=window_end.astype(np.int64),
    )


@dataclass
class _Solution:
    """Per-part and per-feature solver outputs, filled group by group."""

    n_parts: int
    n_feat: int
    method: npt.NDArray[np.object_] = field(init=False)
    has_solution: Bool = field(init=False)
    degenerate: Bool = field(init=False)
    insufficient: Bool = field(init=False)
    reason: npt.NDArray[np.object_] = field(init=False)
    rotation: F64 = field(init=False)
    translation: F64 = field(init=False)
    angles: F64 = field(init=False)
    quat: F64 = field(init=False)
    sigma: F64 = field(init=False)
    fit_rms: F64 = field(init=False)
    fit_max: F64 = field(init=False)
    n_outliers: I64 = field(init=False)
    fitted: F64 = field(init=False)
    residual_mm: F64 = field(init=False)
    outlier: Bool = field(init=False)
    condition: F64 = field(init=False)
    chi2: F64 = field(init=False)
    locked: npt.NDArray[np.object_] = field(init=False)
    need: I64 = field(init=False)

    def __post_init__(self) -> None:
        p, f = self.n_parts, self.n_feat
        self.method = np.full(p, Method.NONE.value, dtype=object)
        self.has_solution = np.zeros(p, dtype=bool)
        self.degenerate = np.zeros(p, dtype=bool)
        self.insufficient = np.zeros(p, dtype=bool)
        self.reason = np.full(p, "", dtype=object)
        self.rotation = np.full((p, 3, 3), np.nan)
        self.translation = np.full((p, 3), np.nan)
        self.angles = np.full((p, 3), np.nan)
        self.quat = np.full((p, 4), np.nan)
        self.sigma = np.full((p, 6), np.nan)
        self.fit_rms = np.full(p, np.nan)
        self.fit_max = np.full(p, np.nan)
        self.n_outliers = np.zeros(p, dtype=np.int64)
        self.fitted = np.full((f, 3), np.nan)
        self.residual_mm = np.full(f, np.nan)
        self.outlier = np.zeros(f, dtype=bool)
        self.condition = np.full(p, np.nan)
        self.chi2 = np.full(p, np.nan)
        self.locked = np.full(p, "", dtype=object)
        self.need = np.zeros(p, dtype=np.int64)

    def store(
        self, parts: I64, rows: I64, fit: PoseFit, nom: F64, meas: F64, used_cols: int | None
    ) -> None:
        """Record ``fit`` for ``parts`` whose feature rows are ``rows`` (n, k)."""
        ok = fit.ok
        self.method[parts] = fit.method.value
        self.has_solution[parts] = ok
        self.degenerate[parts] = fit.degenerate
        self.reason[parts] = np.array(fit.reason, dtype=object)
        self.rotation[parts] = fit.rotation
        self.translation[parts] = fit.translation
        self.angles[parts] = fit.angles
        self.quat[parts] = fit.quat_wxyz
        self.sigma[parts] = fit.sigma
        self.fit_rms[parts] = fit.fit_rms_mm
        self.fit_max[parts] = fit.fit_max_mm
        self.condition[parts] = fit.condition
        self.chi2[parts] = fit.chi2_reduced
        self.locked[parts] = ",".join(fit.locked)
        if used_cols is None:
            fitted, resid, outlier = fit.fitted, fit.residual_mm, fit.outlier
        else:
            # The solver saw the first ``used_cols`` points; the rest get residuals too.
            fitted = apply(fit.rotation, fit.translation, nom)
            resid = np.linalg.norm(meas - fitted, axis=-1)
            outlier = np.zeros(rows.shape, dtype=bool)
        self.n_outliers[parts] = outlier.sum(axis=1)
        self.fitted[rows] = fitted
        self.residual_mm[rows] = resid
        self.outlier[rows] = outlier


def _solver_for(config: CorrectConfig, setup: _Setup, k: int) -> Callable[..., PoseFit]:
    """``solve(nom, meas, sig) -> PoseFit`` for ``k`` points under ``setup``."""
    mc = config.max_condition
    msa = config.max_small_angle_deg
    method, lock = setup.method, setup.lock

    def base(nom: F64, meas: F64, sig: F64, mask: Bool | None = None) -> PoseFit:
        if method == "lsq5":
            return lsq5(nom, meas, sig, mask=mask, lock=lock, max_small_angle_deg=msa,
                        max_condition=mc)  # fmt: skip
        locks = (*_METHOD_LOCKS.get(method, ()), *lock)
        if locks:
            return lsq_constrained(nom, meas, sig, lock=locks, mask=mask, max_condition=mc)
        return lsq6(nom, meas, sig, mask=mask, max_condition=mc)

    if config.reject_outliers and k >= config.outlier_min_points:

        def solve(nom: F64, meas: F64, sig: F64) -> PoseFit:
            return robust(
                base,
                nom,
                meas,
                sig,
                k_sigma=setup.outlier_k_sigma,
                floor_mm=config.outlier_floor_mm,
                min_points=config.outlier_min_points,
            )

        return solve
    return base


def _solve(
    config: CorrectConfig,
    setups: list[_Setup],
    setup_of_part: I64,
    counts: I64,
    offsets: I64,
    nominal: F64,
    measured: F64,
    sigma: F64,
    n_feat: int,
) -> _Solution:
    sol = _Solution(counts.size, n_feat)
    needs = np.array([st.need for st in setups], dtype=np.int64)
    sol.need[:] = needs[setup_of_part]
    sol.insufficient[:] = counts < sol.need
    group = setup_of_part * (int(counts.max(initial=0)) + 1) + counts
    for g in np.unique(group[~sol.insufficient]).tolist():
        parts = np.flatnonzero((group == g) & ~sol.insufficient)
        setup = setups[int(setup_of_part[parts[0]])]
        k = int(counts[parts[0]])
        rows = offsets[parts][:, None] + np.arange(k)[None, :]
        nom, meas, sig = nominal[rows], measured[rows], sigma[rows]
        used_cols: int | None = None
        fit: PoseFit
        if setup.method == "two_point" or (setup.method == "auto" and not setup.lock and k == 2):
            fit = two_point(
                nom[:, :2],
                meas[:, :2],
                sig[:, :2],
                max_small_angle_deg=config.max_small_angle_deg,
                max_condition=config.max_condition,
            )
            used_cols = 2 if k > 2 else None
        else:
            fit = _solver_for(config, setup, k)(nom, meas, sig)
        sol.store(parts, rows, fit, nom, meas, used_cols)
        if setup.method == "auto" and config.collinear_fallback and fit.method is Method.LSQ6:
            redo = np.flatnonzero(
                fit.degenerate & np.char.startswith(np.asarray(fit.reason, dtype=str), "collinear")
            )
            if redo.size:
                fit5 = lsq5(
                    nom[redo],
                    meas[redo],
                    sig[redo],
                    lock=setup.lock,
                    max_small_angle_deg=config.max_small_angle_deg,
                    max_condition=config.max_condition,
                )
                sol.store(parts[redo], rows[redo], fit5, nom[redo], meas[redo], None)
    return sol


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
    setups, setup_of_part = _setups(cfg, program_id, fixture_id)
    sol = _solve(cfg, setups, setup_of_part, counts, offsets, nominal, measured, sigma, f_rows.size)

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
    q_x = quat_normalize(_quat(prog)[wp_rows])
    p_o = apply(sol.rotation[wp_part], sol.translation[wp_part], x_m[:, None, :])[:, 0]
    p_w = apply(r_wo[wp_part], t_wo[wp_part], p_o[:, None, :])[:, 0]
    nominal_w = apply(r_wo[wp_part], t_wo[wp_part], x_m[:, None, :])[:, 0]
    q_om = matrix_to_quat(sol.rotation[wp_part])
    q_w = quat_normalize(quat_multiply(quat_multiply(q_wo[wp_part], q_om), q_x))

    # ---- path: TCP samples inside each part's window
    tcp = t[Role.TCP_POSE]
    tcp_time = _i(tcp, "log_time_ns")
    tcp_order = np.lexsort((np.arange(tcp_time.size), tcp_time))
    sorted_time = tcp_time[tcp_order]
    lo = np.searchsorted(sorted_time, parts.start_ns, side="left")
    hi = np.searchsorted(sorted_time, parts.window_end_ns, side="right")
    n_samples = (hi - lo).astype(np.int64)
    s_part, s_within = _segments_of(n_samples)
    s_rows = tcp_order[lo[s_part] + s_within]
    s_xyz = _xyz(tcp)[s_rows]
    deviation, segment = path_deviation(
        s_xyz, s_part, p_w, wp_count, chunk_elements=cfg.path_chunk_elements
    )
    has_dev = np.isfinite(deviation)
    dev_n = np.bincount(s_part[has_dev], minlength=n_parts)
    dev_sq = np.bincount(s_part[has_dev], weights=deviation[has_dev] ** 2, minlength=n_parts)
    dev_max = np.full(n_parts, -np.inf)
    np.maximum.at(dev_max, s_part[has_dev], deviation[has_dev])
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
        "x_mm": _f64_col(s_xyz[:, 0]),
        "y_mm": _f64_col(s_xyz[:, 1]),
        "z_mm": _f64_col(s_xyz[:, 2]),
        "deviation_mm": _f64_col(deviation),
        "segment": pa.array(segment.astype(np.int32), type=pa.int32(), mask=~has_dev),
    }
    path_table = _table(out.PATH, path_cols, s_rows.size, provenance)
    return CorrectResult(
        parts=parts_table,
        features=features_table,
        programs=programs_table,
        path=path_table,
        warnings=tuple(warnings),
    )

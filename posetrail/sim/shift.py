"""A simulated shift of a laser-cutting cell, as canonical Arrow tables plus ground truth.

The tables are exactly what a perfect ingest (``ingest.schema``) produces from a log of
the shift: millimetres, nanoseconds, scalar-first quaternions, one table per contract
role, each sorted by ``log_time_ns``. ``truth`` holds, per part, the pose offset the
simulator applied and which awkward case the part is.

Frames follow shared/CONTRACT.md: ``p_O = R · p_M + t`` with ``R = Rz(C) · Rx(A) · Ry(B)``.

- Each fixture's calibration ``T_W_O`` is a TRANSFORM row (parent ``base``, child = the
  fixture id) logged at the start of the shift, plus a ``workpiece`` transform that a
  correct ingest must *not* prefer over the fixture's own.
- Programs are logged at the start (one row per waypoint, one ``log_time_ns`` per
  message); one program is re-logged mid-shift with one waypoint moved, so parts before
  and after the re-log run different versions (truth ``program_log_time_ns``).
- A part is a PART_EVENT ``start``, its FEATURE rows (``measured = R · nominal + t +
  noise`` in ``{O}``, ``nominal`` in workpiece coordinates), TCP poses and joint states
  while the robot runs the program, then a PART_EVENT ``end``. Robot state is only
  logged while a part is processed, so every TCP sample lies inside a part's window.
- The robot runs ``T_W_O · T_O_M · X`` (the corrected program), every segment traversed
  as a straight line at the speed of the waypoint it moves to (``circ`` waypoints end a
  short arc whose chord is what the simulated robot follows), with white tracking noise.

Awkward cases (truth ``case``), placed only when ``n_parts >= 8`` and
``awkward_cases`` is set, at parts ``int(n_parts * f)`` for ``f`` in
``_CASE_FRACTIONS``:

- ``one_point``: a single probed point; the cell ran the uncorrected program.
- ``degenerate_pair``: two points whose nominal difference is along x only; the cell ran
  the uncorrected program.
- ``outlier``: six points, one of them off by ``outlier_mm`` (truth
  ``outlier_feature_id``); the cell ran the truly corrected program.
- ``uncorrected_path``: a normal measurement, but the robot ran ``T_W_O · X``.

Two-point ``normal`` parts use the paper's model (``B = 0``) and a well-conditioned
pair: both points on the top plane with a large y difference (the closed form of
Zhao & Xiao eq. 8 divides by ``y_o21² + z_o21²`` and has a sign ambiguity when
``z_o21 != 0``). Parts with three or more points get a small ``B`` as well.

Positions of TCP poses and transforms are snapped so that ``(x / 1000) * 1000 == x``
in float64: those messages travel in metres (REP 103), and a writer that divides by
1000.0 and an ingest that multiplies by 1000.0 then reproduce the tables bit for bit.
"""

from __future__ import annotations

import datetime as dt
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Final

import numpy as np
import numpy.typing as npt
import pyarrow as pa
import pyarrow.parquet as pq

from correct.geometry import (
    matrix_from_angles,
    matrix_to_quat,
    quat_multiply,
    quat_normalize,
    rot_x,
    rot_y,
    rot_z,
)
from ingest.schema import SCHEMAS, Role

__all__ = [
    "TRUTH",
    "Shift",
    "SimConfig",
    "SimConfigError",
    "simulate_shift",
    "write_truth",
]

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]

# Wire strings the simulated cell uses. Topic names are free (roles go by schema name);
# these are what a typical ROS 2 cell would call its channels.
TOPIC_PART_EVENTS: Final = "/cell/part_events"
TOPIC_FEATURES: Final = "/cell/probe/features"
TOPIC_PROGRAMS: Final = "/cell/programs"
TOPIC_TCP_POSE: Final = "/robot/tcp_pose"
TOPIC_TF_STATIC: Final = "/tf_static"
TOPIC_JOINT_STATES: Final = "/robot/joint_states"
BASE_FRAME: Final = "base"
WORKPIECE_FRAME: Final = "workpiece"
EVENT_START: Final = "start"
EVENT_END: Final = "end"
MOTION_PTP: Final = "ptp"
MOTION_LIN: Final = "lin"
MOTION_CIRC: Final = "circ"
JOINT_NAMES: Final = tuple(f"joint_{i}" for i in range(1, 7))

CASE_NORMAL: Final = "normal"
CASE_ONE_POINT: Final = "one_point"
CASE_DEGENERATE_PAIR: Final = "degenerate_pair"
CASE_OUTLIER: Final = "outlier"
CASE_UNCORRECTED_PATH: Final = "uncorrected_path"
# Where the awkward cases sit in the shift, as fractions of n_parts.
_CASE_FRACTIONS: Final = (
    (CASE_ONE_POINT, 0.15),
    (CASE_DEGENERATE_PAIR, 0.35),
    (CASE_OUTLIER, 0.55),
    (CASE_UNCORRECTED_PATH, 0.75),
)
MIN_PARTS_FOR_CASES: Final = 8

_MM_PER_M: Final = 1000.0
_NS_PER_S: Final = 1_000_000_000
_PARTS_PER_JOB: Final = 10

TRUTH: Final = pa.schema(
    [
        pa.field("part_id", pa.string(), nullable=False),
        pa.field("part_seq", pa.int64(), nullable=False),
        pa.field("case", pa.string(), nullable=False),
        pa.field("n_points", pa.int64(), nullable=False),
        pa.field("A_deg", pa.float64(), nullable=False),
        pa.field("C_deg", pa.float64(), nullable=False),
        pa.field("B_deg", pa.float64(), nullable=False),
        pa.field("px_mm", pa.float64(), nullable=False),
        pa.field("py_mm", pa.float64(), nullable=False),
        pa.field("pz_mm", pa.float64(), nullable=False),
        pa.field("qw", pa.float64(), nullable=False),
        pa.field("qx", pa.float64(), nullable=False),
        pa.field("qy", pa.float64(), nullable=False),
        pa.field("qz", pa.float64(), nullable=False),
        pa.field("sigma_mm", pa.float64(), nullable=False),
        pa.field("outlier_feature_id", pa.string(), nullable=True),
        pa.field("ran_corrected", pa.bool_(), nullable=False),
        pa.field("fixture_id", pa.string(), nullable=False),
        pa.field("program_id", pa.string(), nullable=False),
        # More than the brief asks, for tests of correct/: which program version the
        # part ran (the log time of that Program message), its job and its window.
        pa.field("job_id", pa.string(), nullable=False),
        pa.field("program_log_time_ns", pa.int64(), nullable=False),
        pa.field("start_log_time_ns", pa.int64(), nullable=False),
        pa.field("end_log_time_ns", pa.int64(), nullable=False),
    ]
)


class SimConfigError(ValueError):
    """A simulation configuration that cannot describe a shift."""

    def __init__(self, name: str, value: object, need: str) -> None:
        super().__init__(f"SimConfig.{name} = {value!r}: need {need}")
        self.name = name
        self.value = value


@dataclass(frozen=True)
class SimConfig:
    """What the simulated shift looks like. Lengths in mm, angles in degrees."""

    n_parts: int = 40
    seed: int = 0
    start_ns: int = 1_765_000_000_000_000_000  # 2025-12-06T05:46:40Z
    tcp_rate_hz: float = 250.0
    joint_rate_hz: float = 100.0
    n_fixtures: int = 2
    n_programs: int = 2
    # One touch probe per fixture (cycled when there are more fixtures than entries).
    probe_sigma_mm: tuple[float, ...] = (0.005, 0.008)
    tracking_noise_mm: float = 0.02
    tracking_noise_rad: float = 2e-5
    max_tilt_deg: float = 1.5  # |A|, |C|
    max_b_deg: float = 0.5  # |B| on parts with three or more points
    max_offset_mm: float = 2.0  # each component of t
    outlier_mm: float = 1.5
    two_point_fraction: float = 0.5
    gap_s: tuple[float, float] = (8.0, 15.0)  # unload/load between parts
    latency_ms: tuple[float, float] = (0.1, 2.0)  # log_time - stamp
    awkward_cases: bool = True
    relog_program: bool = True
    workpiece_transform: bool = True
    first_serial: int = 123

    def __post_init__(self) -> None:
        if self.n_parts < 0:
            raise SimConfigError("n_parts", self.n_parts, ">= 0")
        if not 1 <= self.n_fixtures <= len(_FIXTURE_LAYOUT):
            raise SimConfigError("n_fixtures", self.n_fixtures, f"1..{len(_FIXTURE_LAYOUT)}")
        if not 1 <= self.n_programs <= len(_WORKPIECES):
            raise SimConfigError("n_programs", self.n_programs, f"1..{len(_WORKPIECES)}")
        if self.tcp_rate_hz <= 0 or self.joint_rate_hz <= 0:
            raise SimConfigError("tcp_rate_hz/joint_rate_hz", self.tcp_rate_hz, "> 0")
        if not self.probe_sigma_mm or min(self.probe_sigma_mm) < 0:
            raise SimConfigError("probe_sigma_mm", self.probe_sigma_mm, "sigmas >= 0")
        lo, hi = self.latency_ms
        if not 0 <= lo <= hi or (hi - lo) * 1e6 >= _NS_PER_S / max(
            self.tcp_rate_hz, self.joint_rate_hz
        ):
            raise SimConfigError(
                "latency_ms",
                self.latency_ms,
                "0 <= lo <= hi, hi - lo below the fastest stream's period",
            )
        if not 0 < self.gap_s[0] <= self.gap_s[1]:
            raise SimConfigError("gap_s", self.gap_s, "0 < lo <= hi")
        if not 0 <= self.two_point_fraction <= 1:
            raise SimConfigError("two_point_fraction", self.two_point_fraction, "0..1")


@dataclass(frozen=True)
class Shift:
    """The canonical tables of one simulated shift and its per-part ground truth."""

    tables: dict[Role, pa.Table]
    truth: pa.Table


# ----------------------------------------------------------------------------- geometry


def _snap_metre_roundtrip(x_mm: F64) -> F64:
    """Nudge values so that ``(x / 1000) * 1000 == x`` exactly in float64.

    A value that leaves in metres and comes back in mm is then reproduced bit for bit.
    The map ``x -> (x / 1000) * 1000`` moves a value by at most an ulp or two and
    reaches a fixed point within a few steps.
    """
    x = np.asarray(x_mm, dtype=np.float64)
    for _ in range(8):
        back = (x / _MM_PER_M) * _MM_PER_M
        if np.array_equal(back, x):
            break
        x = back
    return x


# ----------------------------------------------------------------------------- the cell


@dataclass(frozen=True)
class _Workpiece:
    """A plate ``length × width × height`` mm; workpiece frame at a bottom corner."""

    program_id: str
    length: float
    width: float
    height: float

    def features(self) -> dict[str, F64]:
        """CAD feature points: four holes on the top plane, two points on side faces."""
        lx, wy, h = self.length, self.width, self.height
        mx, my = 0.1 * lx, 0.1 * wy
        return {
            "F1": np.array([mx, my, h]),
            "F2": np.array([lx - mx, wy - my, h]),
            "F3": np.array([lx - mx, my, h]),
            "F4": np.array([mx, wy - my, h]),
            "F5": np.array([lx, 0.5 * wy, 0.5 * h]),
            "F6": np.array([0.5 * lx, 0.0, 0.5 * h]),
        }


_WORKPIECES: Final = (
    _Workpiece("PRG-BRACKET-A", 400.0, 300.0, 20.0),
    _Workpiece("PRG-COVER-B", 300.0, 200.0, 12.0),
    _Workpiece("PRG-FLANGE-C", 250.0, 250.0, 15.0),
)
# Well-conditioned pairs for the paper's two-point method: top plane, large y difference.
_GOOD_PAIRS: Final = (("F1", "F2"), ("F3", "F4"), ("F1", "F4"), ("F3", "F2"))
_DEGENERATE_PAIR: Final = ("F1", "F3")  # nominal difference along x only
# Nominal fixture poses in the base frame: (x, y, z) mm and yaw in degrees.
_FIXTURE_LAYOUT: Final = (
    (800.0, 300.0, 150.0, 1.2),
    (800.0, -300.0, 150.0, -0.7),
    (1100.0, 350.0, 160.0, 0.4),
    (1100.0, -350.0, 160.0, -1.6),
)
_TOOL_DOWN_WXYZ: Final = np.array([0.0, 1.0, 0.0, 0.0])  # 180° about x: tool z points down
_APPROACH_MM: Final = 50.0
_CUT_SPEED_MM_S: Final = 120.0
_CUT_POWER_W: Final = 2200.0
_RELOG_SHIFT_MM: Final = np.array([3.0, 0.0, 0.0])  # the re-logged program's modified waypoint
_RELOG_INDEX: Final = 5


@dataclass(frozen=True)
class _Program:
    program_id: str
    positions: F64  # (n, 3) workpiece frame, mm
    motion: tuple[str, ...]
    speed_mm_s: F64
    laser_power_w: F64

    def moved(self, index: int, delta: F64) -> _Program:
        positions = self.positions.copy()
        positions[index] += delta
        return _Program(
            self.program_id, positions, self.motion, self.speed_mm_s, self.laser_power_w
        )


def _make_program(wp: _Workpiece) -> _Program:
    """A rectangular cutout on the top surface with one chamfered (circ) corner."""
    lx, wy, h = wp.length, wp.width, wp.height
    x0, x1 = 0.25 * lx, 0.75 * lx
    y0, y1 = 0.3 * wy, 0.7 * wy
    r = 10.0
    contour: list[tuple[float, float, str]] = [(x0, y0, MOTION_LIN)]
    for k in (1, 2):  # bottom edge, three segments
        contour.append((x0 + (x1 - x0) * k / 3, y0, MOTION_LIN))
    contour.append((x1, y0, MOTION_LIN))
    for k in (1, 2):
        contour.append((x1, y0 + (y1 - y0) * k / 3, MOTION_LIN))
    contour.append((x1, y1 - r, MOTION_LIN))
    contour.append((x1 - r, y1, MOTION_CIRC))  # rounded corner, traversed as its chord
    for k in (1, 2):
        contour.append((x1 - (x1 - x0) * k / 3, y1, MOTION_LIN))
    contour.append((x0, y1, MOTION_LIN))
    for k in (1, 2):
        contour.append((x0, y1 - (y1 - y0) * k / 3, MOTION_LIN))
    contour.append((x0, y0, MOTION_LIN))  # close the contour

    z_up = h + _APPROACH_MM
    pts: list[tuple[float, float, float]] = [(x0, y0, z_up)]
    motion = [MOTION_PTP]
    speed = [500.0]
    power = [0.0]
    # Pierce: move down onto the surface, laser still off.
    pts.append((x0, y0, h))
    motion.append(MOTION_LIN)
    speed.append(50.0)
    power.append(0.0)
    for x, y, kind in contour[1:]:
        pts.append((x, y, h))
        motion.append(kind)
        speed.append(_CUT_SPEED_MM_S)
        power.append(_CUT_POWER_W)
    pts.append((x0, y0, z_up))  # retract
    motion.append(MOTION_LIN)
    speed.append(300.0)
    power.append(0.0)
    return _Program(
        wp.program_id,
        np.array(pts, dtype=np.float64),
        tuple(motion),
        np.array(speed),
        np.array(power),
    )


@dataclass(frozen=True)
class _Fixture:
    fixture_id: str
    rot: F64  # R_W_O
    trans: F64  # t_W_O, mm
    sensor_id: str
    sigma_mm: float


def _make_fixtures(config: SimConfig, rng: np.random.Generator) -> list[_Fixture]:
    fixtures = []
    for i in range(config.n_fixtures):
        x, y, z, yaw_deg = _FIXTURE_LAYOUT[i]
        # Calibration is never exactly the drawing: a fraction of a mm and a tiny tilt.
        trans = _snap_metre_roundtrip(np.array([x, y, z]) + rng.uniform(-0.5, 0.5, 3))
        tilt = np.deg2rad(rng.uniform(-0.05, 0.05, 2))
        rot = rot_z(np.deg2rad(yaw_deg)) @ rot_x(tilt[0]) @ rot_y(tilt[1])
        fixtures.append(
            _Fixture(
                fixture_id=f"FX-{i + 1:02d}",
                rot=rot,
                trans=trans,
                sensor_id=f"TP-FX{i + 1:02d}",
                sigma_mm=config.probe_sigma_mm[i % len(config.probe_sigma_mm)],
            )
        )
    return fixtures


# ------------------------------------------------------------------------- robot motion


def _timing(program: _Program) -> F64:
    """Cumulative arrival time (s) at each waypoint, constant speed per segment."""
    seg = np.linalg.norm(np.diff(program.positions, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(seg / program.speed_mm_s[1:])])


def _path_at(program: _Program, arrival_s: F64, t_s: F64) -> F64:
    """TCP positions (workpiece frame) at times ``t_s``, linear along the waypoints."""
    p = program.positions
    return np.stack([np.interp(t_s, arrival_s, p[:, k]) for k in range(3)], axis=1)


# A simple 6R arm for plausible joint values: shoulder offset, two links, spherical wrist.
_D1, _A1, _A2, _A3, _D6 = 450.0, 150.0, 700.0, 750.0, 215.0


def _joint_positions(p_w: F64, yaw_rad: float) -> F64:
    """Approximate inverse kinematics (elbow up, tool pointing down), shape (n, 6)."""
    wc = p_w + np.array([0.0, 0.0, _D6])  # wrist centre above the downward tool
    j1 = np.arctan2(wc[:, 1], wc[:, 0])
    r = np.hypot(wc[:, 0], wc[:, 1]) - _A1
    s = wc[:, 2] - _D1
    cos3 = np.clip((r**2 + s**2 - _A2**2 - _A3**2) / (2 * _A2 * _A3), -1.0, 1.0)
    elbow = -np.arccos(cos3)
    shoulder = np.arctan2(s, r) - np.arctan2(_A3 * np.sin(elbow), _A2 + _A3 * np.cos(elbow))
    j2 = -shoulder  # industrial sign convention: positive j2 tilts the arm down
    j3 = -elbow - 0.5 * np.pi
    j5 = -(0.5 * np.pi + shoulder + elbow)  # bends the wrist so the tool axis is vertical
    j4 = np.zeros_like(j1)
    j6 = j1 - yaw_rad
    return np.stack([j1, j2, j3, j4, j5, j6], axis=1)


def _joint_effort(q: F64, qd: F64) -> F64:
    """Gravity on joints 2 and 3, viscous friction elsewhere, N·m."""
    shoulder = -q[:, 1]
    elbow = -(q[:, 2] + 0.5 * np.pi)
    eff = 8.0 * qd
    eff[:, 1] += 820.0 * np.cos(shoulder) + 260.0 * np.cos(shoulder + elbow)
    eff[:, 2] += 260.0 * np.cos(shoulder + elbow)
    eff[:, 4] += 12.0 * np.cos(q[:, 4])
    return eff


# ------------------------------------------------------------------------- table helpers


def _const_str(value: str, n: int) -> pa.Array:
    return pa.repeat(pa.scalar(value, pa.string()), n)


def _table(role: Role, columns: dict[str, object]) -> pa.Table:
    schema = SCHEMAS[role]
    arrays = []
    for f in schema:
        col = columns[f.name]
        arr = col if isinstance(col, pa.Array | pa.ChunkedArray) else pa.array(col, f.type)
        arrays.append(arr.cast(f.type) if arr.type != f.type else arr)
    return pa.Table.from_arrays(arrays, schema=schema)


def _sorted(table: pa.Table) -> pa.Table:
    t = table.column("log_time_ns").to_numpy()
    if t.size < 2 or bool(np.all(np.diff(t) >= 0)):
        return table
    return table.take(pa.array(np.argsort(t, kind="stable")))


@dataclass
class _Acc:
    """Column lists of one role, concatenated once at the end."""

    cols: dict[str, list[object]] = field(default_factory=dict)

    def add(self, **kw: object) -> None:
        for k, v in kw.items():
            self.cols.setdefault(k, []).append(v)


def _pose_fields(p_mm: F64, q_wxyz: F64) -> dict[str, float]:
    """The pose columns of a TRANSFORM or PROGRAMS row."""
    x, y, z = (float(v) for v in p_mm)
    qw, qx, qy, qz = (float(v) for v in q_wxyz)
    return {"x_mm": x, "y_mm": y, "z_mm": z, "qw": qw, "qx": qx, "qy": qy, "qz": qz}


def _latency_ns(rng: np.random.Generator, config: SimConfig, n: int) -> I64:
    lo, hi = config.latency_ms
    return np.round(rng.uniform(lo, hi, n) * 1e6).astype(np.int64)


# ------------------------------------------------------------------------------ the shift


@dataclass(frozen=True)
class _PartPlan:
    seq: int
    case: str
    features: tuple[str, ...]
    outlier: str | None
    angles_deg: F64  # A, C, B
    trans: F64
    ran_corrected: bool


def _case_positions(n_parts: int, enabled: bool) -> dict[int, str]:
    if not enabled or n_parts < MIN_PARTS_FOR_CASES:
        return {}
    positions = {int(n_parts * f): case for case, f in _CASE_FRACTIONS}
    assert len(positions) == len(_CASE_FRACTIONS)  # distinct for n_parts >= 8
    return positions


def _plan_part(seq: int, case: str, config: SimConfig, rng: np.random.Generator) -> _PartPlan:
    names = ("F1", "F2", "F3", "F4", "F5", "F6")
    a, c = rng.uniform(-config.max_tilt_deg, config.max_tilt_deg, 2)
    trans = rng.uniform(-config.max_offset_mm, config.max_offset_mm, 3)
    outlier: str | None = None
    ran_corrected = True
    if case == CASE_ONE_POINT:
        feats: tuple[str, ...] = ("F1",)
        ran_corrected = False
    elif case == CASE_DEGENERATE_PAIR:
        feats = _DEGENERATE_PAIR
        ran_corrected = False
    elif case == CASE_OUTLIER:
        feats = names
        outlier = names[int(rng.integers(len(names)))]
    else:
        if rng.uniform() < config.two_point_fraction:
            feats = _GOOD_PAIRS[int(rng.integers(len(_GOOD_PAIRS)))]
        else:
            k = int(rng.integers(3, 7))
            pick = np.sort(rng.choice(len(names), size=k, replace=False))
            feats = tuple(names[i] for i in pick)
        ran_corrected = case != CASE_UNCORRECTED_PATH
    b = rng.uniform(-config.max_b_deg, config.max_b_deg) if len(feats) >= 3 else 0.0
    return _PartPlan(seq, case, feats, outlier, np.array([a, c, b]), trans, ran_corrected)


def simulate_shift(config: SimConfig) -> Shift:
    """Simulate one shift of the cell; deterministic for a given ``config``."""
    rng = np.random.default_rng([config.seed, 0])
    fixtures = _make_fixtures(config, rng)
    workpieces = _WORKPIECES[: config.n_programs]
    programs = [_make_program(wp) for wp in workpieces]
    year = dt.datetime.fromtimestamp(config.start_ns // _NS_PER_S, tz=dt.UTC).year

    ev, fe, pr, tf = _Acc(), _Acc(), _Acc(), _Acc()
    tcp_chunks: list[dict[str, np.ndarray]] = []
    js_chunks: list[dict[str, np.ndarray]] = []
    truth = _Acc()

    # --- start of shift: calibrations, then programs.
    t_tf = config.start_ns
    tf_rows: list[tuple[str, F64, F64]] = [(f.fixture_id, f.trans, f.rot) for f in fixtures]
    if config.workpiece_transform:
        # A generic cell-level workpiece frame, deliberately not any fixture's pose.
        rot_wp = rot_z(np.deg2rad(0.5))
        tf_rows.append(
            (WORKPIECE_FRAME, _snap_metre_roundtrip(np.array([950.0, 0.0, 150.0])), rot_wp)
        )
    stamp_tf = t_tf - int(_latency_ns(rng, config, 1)[0])
    for child, trans, rot in tf_rows:
        q = matrix_to_quat(rot)
        tf.add(
            log_time_ns=t_tf,
            stamp_ns=stamp_tf,
            parent_frame=BASE_FRAME,
            child_frame=child,
            **_pose_fields(trans, q),
            topic=TOPIC_TF_STATIC,
        )

    # versions[i] = list of (log_time_ns, program) in log order
    versions: list[list[tuple[int, _Program]]] = [[] for _ in programs]

    def log_program(i: int, prog: _Program, t_log: int) -> None:
        stamp = t_log - int(_latency_ns(rng, config, 1)[0])
        for k in range(len(prog.motion)):
            p = prog.positions[k]
            pr.add(
                log_time_ns=t_log,
                stamp_ns=stamp,
                program_id=prog.program_id,
                index=k,
                **_pose_fields(p, _TOOL_DOWN_WXYZ),
                motion=prog.motion[k],
                speed_mm_s=float(prog.speed_mm_s[k]),
                laser_power_w=float(prog.laser_power_w[k]),
                topic=TOPIC_PROGRAMS,
            )
        versions[i].append((t_log, prog))

    for i, prog in enumerate(programs):
        log_program(i, prog, config.start_ns + 50_000_000 + i * 10_000_000)

    # --- parts
    cases = _case_positions(config.n_parts, config.awkward_cases)
    relog_before = config.n_parts // 2 if config.relog_program and config.n_parts >= 2 else -1
    tcp_dt_ns = round(_NS_PER_S / config.tcp_rate_hz)
    js_dt_ns = round(_NS_PER_S / config.joint_rate_hz)
    t_cursor = config.start_ns + 2 * _NS_PER_S

    for seq in range(config.n_parts):
        prng = np.random.default_rng([config.seed, 1, seq])
        plan = _plan_part(seq, cases.get(seq, CASE_NORMAL), config, prng)
        job = seq // _PARTS_PER_JOB
        prog_i = job % len(programs)
        fixture = fixtures[seq % len(fixtures)]
        wp = workpieces[prog_i]
        part_id = f"SN-{year}-{config.first_serial + seq:06d}"
        job_id = f"JOB-{year}-{job + 1:04d}"

        if seq == relog_before:
            # Re-log this part's program in the gap before it, with one waypoint moved.
            t_relog = t_cursor - int(prng.uniform(1.0, 3.0) * _NS_PER_S)
            moved = versions[prog_i][-1][1].moved(_RELOG_INDEX, _RELOG_SHIFT_MM)
            log_program(prog_i, moved, t_relog)
        prog_log_ns, prog = max(
            (v for v in versions[prog_i] if v[0] <= t_cursor), key=lambda v: v[0]
        )

        a_deg, c_deg, b_deg = plan.angles_deg
        rot_om = matrix_from_angles(np.deg2rad(a_deg), np.deg2rad(c_deg), np.deg2rad(b_deg))
        q_om = matrix_to_quat(rot_om)
        t_om = plan.trans

        # Start event, then the probe cycle.
        t_start = t_cursor
        event_common = {
            "part_id": part_id,
            "job_id": job_id,
            "program_id": wp.program_id,
            "fixture_id": fixture.fixture_id,
            "topic": TOPIC_PART_EVENTS,
        }
        ev.add(
            log_time_ns=t_start,
            stamp_ns=t_start - int(_latency_ns(prng, config, 1)[0]),
            event=EVENT_START,
            **event_common,
        )
        cad = wp.features()
        nominal = np.array([cad[f] for f in plan.features])
        measured = nominal @ rot_om.T + t_om
        measured += prng.normal(0.0, fixture.sigma_mm, measured.shape)
        if plan.outlier is not None:
            j = plan.features.index(plan.outlier)
            direction = prng.normal(size=3)
            measured[j] += config.outlier_mm * direction / np.linalg.norm(direction)
        n_f = len(plan.features)
        t_feat = (
            t_start
            + int(0.5 * _NS_PER_S)
            + np.arange(n_f, dtype=np.int64) * int(0.6 * _NS_PER_S)
            + prng.integers(0, 50_000_000, n_f)
        )
        lat_f = _latency_ns(prng, config, n_f)
        for k, fid in enumerate(plan.features):
            fe.add(
                log_time_ns=int(t_feat[k]),
                stamp_ns=int(t_feat[k] - lat_f[k]),
                part_id=part_id,
                feature_id=fid,
                nominal_x_mm=float(nominal[k, 0]),
                nominal_y_mm=float(nominal[k, 1]),
                nominal_z_mm=float(nominal[k, 2]),
                measured_x_mm=float(measured[k, 0]),
                measured_y_mm=float(measured[k, 1]),
                measured_z_mm=float(measured[k, 2]),
                sigma_mm=fixture.sigma_mm,
                sensor_id=fixture.sensor_id,
                topic=TOPIC_FEATURES,
            )

        # The robot runs the program: T_W_O · T_O_M · X (or T_W_O · X uncorrected).
        t_motion = int(t_feat[-1]) + int(0.4 * _NS_PER_S)
        arrival = _timing(prog)
        duration_ns = int(arrival[-1] * _NS_PER_S)
        if plan.ran_corrected:
            rot_wm = fixture.rot @ rot_om
            trans_wm = fixture.rot @ t_om + fixture.trans
        else:
            rot_wm = fixture.rot
            trans_wm = fixture.trans
        q_wm = matrix_to_quat(rot_wm)

        n_tcp = duration_ns // tcp_dt_ns + 1
        stamp_tcp = t_motion + np.arange(n_tcp, dtype=np.int64) * tcp_dt_ns
        ts = (stamp_tcp - t_motion).astype(np.float64) / _NS_PER_S
        p_m = _path_at(prog, arrival, ts)
        p_w = p_m @ rot_wm.T + trans_wm
        p_w_noisy = _snap_metre_roundtrip(
            p_w + prng.normal(0.0, config.tracking_noise_mm, p_w.shape)
        )
        q_tool = quat_multiply(q_wm, _TOOL_DOWN_WXYZ)
        dq = np.concatenate(
            [
                np.ones((n_tcp, 1)),
                0.5 * prng.normal(0.0, config.tracking_noise_rad, (n_tcp, 3)),
            ],
            axis=1,
        )
        q_tcp = quat_normalize(quat_multiply(np.broadcast_to(q_tool, (n_tcp, 4)), dq))
        tcp_chunks.append(
            {
                "log_time_ns": stamp_tcp + _latency_ns(prng, config, n_tcp),
                "stamp_ns": stamp_tcp,
                "pos": p_w_noisy,
                "quat": q_tcp,
            }
        )

        n_js = duration_ns // js_dt_ns + 1
        stamp_js = t_motion + np.arange(n_js, dtype=np.int64) * js_dt_ns
        tj = (stamp_js - t_motion).astype(np.float64) / _NS_PER_S
        pj_w = _path_at(prog, arrival, tj) @ rot_wm.T + trans_wm
        yaw = float(np.arctan2(rot_wm[1, 0], rot_wm[0, 0]))
        qpos = _joint_positions(pj_w, yaw)
        qvel = np.gradient(qpos, tj, axis=0) if n_js > 1 else np.zeros_like(qpos)
        effort = _joint_effort(qpos, qvel) + prng.normal(0.0, 0.3, qpos.shape)
        qpos = qpos + prng.normal(0.0, 2e-6, qpos.shape)  # encoder quantisation noise
        js_chunks.append(
            {
                "log_time_ns": stamp_js + _latency_ns(prng, config, n_js),
                "stamp_ns": stamp_js,
                "position": qpos,
                "velocity": qvel,
                "effort": effort,
            }
        )

        t_end = t_motion + duration_ns + int(0.3 * _NS_PER_S)
        ev.add(
            log_time_ns=t_end,
            stamp_ns=t_end - int(_latency_ns(prng, config, 1)[0]),
            event=EVENT_END,
            **event_common,
        )
        truth.add(
            part_id=part_id,
            part_seq=seq,
            case=plan.case,
            n_points=n_f,
            A_deg=float(a_deg),
            C_deg=float(c_deg),
            B_deg=float(b_deg),
            px_mm=float(t_om[0]),
            py_mm=float(t_om[1]),
            pz_mm=float(t_om[2]),
            qw=float(q_om[0]),
            qx=float(q_om[1]),
            qy=float(q_om[2]),
            qz=float(q_om[3]),
            sigma_mm=fixture.sigma_mm,
            outlier_feature_id=plan.outlier,
            ran_corrected=plan.ran_corrected,
            fixture_id=fixture.fixture_id,
            program_id=wp.program_id,
            job_id=job_id,
            program_log_time_ns=prog_log_ns,
            start_log_time_ns=t_start,
            end_log_time_ns=t_end,
        )
        gap = prng.uniform(*config.gap_s)
        t_cursor = t_end + int(gap * _NS_PER_S)

    tables = {
        Role.PART_EVENT: _from_acc(Role.PART_EVENT, ev),
        Role.FEATURE: _from_acc(Role.FEATURE, fe),
        Role.PROGRAM: _from_acc(Role.PROGRAM, pr),
        Role.TRANSFORM: _from_acc(Role.TRANSFORM, tf),
        Role.TCP_POSE: _tcp_table(tcp_chunks),
        Role.JOINT_STATE: _joint_table(js_chunks),
    }
    truth_table = pa.Table.from_pydict(
        {f.name: truth.cols.get(f.name, []) for f in TRUTH}, schema=TRUTH
    )
    return Shift(tables=tables, truth=truth_table)


def _from_acc(role: Role, acc: _Acc) -> pa.Table:
    schema = SCHEMAS[role]
    if not acc.cols:
        return schema.empty_table()
    n = len(next(iter(acc.cols.values())))
    cols = {f.name: acc.cols.get(f.name, [None] * n) for f in schema}  # nullable extras
    return _sorted(pa.Table.from_pydict(cols, schema=schema))


def _tcp_table(chunks: list[dict[str, np.ndarray]]) -> pa.Table:
    if not chunks:
        return SCHEMAS[Role.TCP_POSE].empty_table()
    pos = np.concatenate([c["pos"] for c in chunks])
    quat = np.concatenate([c["quat"] for c in chunks])
    n = pos.shape[0]
    return _table(
        Role.TCP_POSE,
        {
            "log_time_ns": np.concatenate([c["log_time_ns"] for c in chunks]),
            "stamp_ns": np.concatenate([c["stamp_ns"] for c in chunks]),
            "frame_id": _const_str(BASE_FRAME, n),
            "x_mm": pos[:, 0],
            "y_mm": pos[:, 1],
            "z_mm": pos[:, 2],
            "qw": quat[:, 0],
            "qx": quat[:, 1],
            "qy": quat[:, 2],
            "qz": quat[:, 3],
            "topic": _const_str(TOPIC_TCP_POSE, n),
        },
    )


def _joint_table(chunks: list[dict[str, np.ndarray]]) -> pa.Table:
    if not chunks:
        return SCHEMAS[Role.JOINT_STATE].empty_table()
    n_j = len(JOINT_NAMES)
    log_t = np.concatenate([c["log_time_ns"] for c in chunks])
    stamp = np.concatenate([c["stamp_ns"] for c in chunks])
    n = log_t.size * n_j
    # Long format: one row per joint per message, joints in message order.
    names = pa.DictionaryArray.from_arrays(
        pa.array(np.tile(np.arange(n_j, dtype=np.int32), log_t.size)),
        pa.array(JOINT_NAMES, pa.string()),
    ).cast(pa.string())
    return _table(
        Role.JOINT_STATE,
        {
            "log_time_ns": np.repeat(log_t, n_j),
            "stamp_ns": np.repeat(stamp, n_j),
            "joint": names,
            "position": np.concatenate([c["position"] for c in chunks]).reshape(n),
            "velocity": np.concatenate([c["velocity"] for c in chunks]).reshape(n),
            "effort": np.concatenate([c["effort"] for c in chunks]).reshape(n),
            "topic": _const_str(TOPIC_JOINT_STATES, n),
        },
    )


def write_truth(truth: pa.Table, path: str | os.PathLike[str]) -> Path:
    """Write the truth table as Parquet atomically (temporary file, then rename)."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    os.close(fd)
    try:
        pq.write_table(truth.cast(TRUTH), tmp)
        Path(tmp).replace(target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return target

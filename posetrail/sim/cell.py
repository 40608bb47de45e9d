"""A simulated shift written the way a real cell logs it, with the mapping that reads it.

:func:`write_cell_log` takes the :class:`~posetrail.sim.shift.Shift` that
:func:`~posetrail.sim.shift.simulate_shift` returns — the same parts, truth, probed points,
TCP path and programs — and writes it in a real cell's shape (shared/CONTRACT.md,
"Mapping a cell's own log"): no ``posetrail.*`` / ``posetrail_msgs`` schema and no
``PoseStamped`` TCP anywhere. Beside the log go ``posetrail.toml`` (the mapping, with the
nominal feature geometry, which is not in the log), a features CSV for every program but
the first, and one ABB RAPID module per program (programs are not in the log either;
pass them with ``--program``).

Encodings (``encoding``):

- ``"ros2"`` — an MCAP file from ``mcap_ros2``'s writer (``cdr`` / ``ros2msg``);
- ``"rosbag2"`` — the same messages as a rosbag2 directory (MCAP storage) from ``rosbags``;
- ``"json"`` — an MCAP file from ``mcap.writer`` with JSON messages and jsonschema schemas.

The ROS 2 logs (topics are free; these are a typical cell's):

- ``/tf_static`` (``tf2_msgs/msg/TFMessage``), once at the start: ``base_link →
  fixture_<FX>`` (``T_W_O``) per fixture, ``base_link → workpiece``, ``flange → tool0``;
- ``/tf`` (TFMessage): per TCP sample one message with ``base_link → link_a`` and
  ``link_a → flange``; ``map → odom`` at 2 Hz (an unrelated tree);
- ``/cell/part`` (``std_msgs/msg/String``): ``START <part> <program> <fixture> <job>``,
  ``END <part>``;
- ``/cell/probe/result`` (``cell_msgs/msg/ProbeResult``): one probed point, metres in
  ``base_link`` ({W}), sigma in metres;
- ``/joint_states`` (``sensor_msgs/msg/JointState``) as in the native shift, and
  ``/rosout`` (``rcl_interfaces/msg/Log``) with a few node messages.

The JSON log: ``/cell/part`` (``cell.PartEvent``: ``state``, ``serial``, ``recipe``,
``station``, ``order``, ``stamp``), ``/cell/probe`` (``cell.Probe``: ``id``, ``serial``,
``p`` in mm in the fixture frame {O}, ``sigma`` in mm, ``sensor``, ``stamp``), the same TF
links as ``foxglove.FrameTransform`` (metres, one message per link), ``foxglove.JointStates``
and ``foxglove.Log``.

The TCP exists only through the tree: ``base_link → link_a → flange → tool0`` composes
to the native shift's TCP pose at every TCP sample (``link_a`` moves smoothly, ``flange =
inv(link_a) · tcp · inv(tool)``), at the TCP sample's ``log_time`` and stamp.

Programs: a RAPID module holds one version of a program; a program the native shift
re-logs mid-shift (``SimConfig.relog_program``) is written in its first version and named
in :attr:`CellLog.relogged_programs` — simulate with ``relog_program=False`` when the
cell log must give exactly the native parts.
"""

from __future__ import annotations

import json
import os
import re
import shutil
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final, Literal

import numpy as np
import numpy.typing as npt
import pyarrow as pa
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from mcap_ros2._dynamic import serialize_dynamic
from mcap_ros2.writer import Writer as Ros2Writer

from correct.geometry import matrix_to_quat, quat_multiply, quat_to_matrix, rot_y, rot_z
from ingest import wellknown as wk
from ingest.schema import Role

from .shift import EVENT_START, WORKPIECE_FRAME, Shift

__all__ = [
    "CELL_CONFIG_NAME",
    "CELL_ENCODINGS",
    "CELL_FIXTURE_FRAME",
    "CELL_TCP_FRAME",
    "CELL_WORLD_FRAME",
    "PART_PATTERN",
    "PROBE_MSGDEF",
    "PROBE_TYPE",
    "CellLog",
    "RapidWriter",
    "write_cell_log",
]

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
CellEncoding = Literal["ros2", "rosbag2", "json"]
# (module, program_id, waypoints, header lines) -> RAPID module text. The waypoints are
# mappings with the fields of posetrail.controllers.Waypoint (x_mm, y_mm, z_mm, quat_wxyz,
# motion, speed_mm_s, laser_power_w): posetrail.sim sits beside posetrail.controllers in
# the import layers, so the caller hands in controllers.write_rapid (see RapidWriter use
# in tests/sim/test_cell.py).
RapidWriter = Callable[[str, str, Sequence[Mapping[str, Any]], Sequence[str]], str]

CELL_ENCODINGS: Final = ("ros2", "rosbag2", "json")
CELL_CONFIG_NAME: Final = "posetrail.toml"
CELL_WORLD_FRAME: Final = "base_link"
CELL_TCP_FRAME: Final = "tool0"
CELL_FLANGE_FRAME: Final = "flange"
CELL_LINK_FRAME: Final = "link_a"
CELL_FIXTURE_FRAME: Final = "fixture_{fixture_id}"
MAP_FRAME: Final = "map"
ODOM_FRAME: Final = "odom"

TOPIC_TF: Final = "/tf"
TOPIC_TF_STATIC: Final = "/tf_static"
TOPIC_PART: Final = "/cell/part"
TOPIC_PROBE_ROS2: Final = "/cell/probe/result"
TOPIC_PROBE_JSON: Final = "/cell/probe"
TOPIC_JOINTS: Final = "/joint_states"
TOPIC_ROSOUT: Final = "/rosout"
TOPIC_LOG_JSON: Final = "/log"

PROBE_TYPE: Final = "cell_msgs/msg/ProbeResult"
PROBE_MSGDEF: Final = (
    "std_msgs/Header header\nstring serial\nstring feature\ngeometry_msgs/Point position\n"
    "float64 sigma\n"
)
JSON_EVENT_SCHEMA: Final = "cell.PartEvent"
JSON_PROBE_SCHEMA: Final = "cell.Probe"
# START <part> <program> <fixture> <job>; END <part>. The job is beyond the contract's
# example pattern (the issue asks for job_id "in the same style").
PART_PATTERN: Final = (
    r"^(?P<event>START|END)\s+(?P<part_id>\S+)"
    r"(?:\s+(?P<program_id>\S+)\s+(?P<fixture_id>\S+)(?:\s+(?P<job_id>\S+))?)?$"
)
EVENT_WORDS: Final = {"start": "START", "end": "END"}

_NS: Final = 1_000_000_000
_MM_PER_M: Final = 1000.0
_ODOM_PERIOD_NS: Final = 500_000_000
# The tool (flange → tool0): 215 mm along the flange z, turned 15° about z and 5° about y.
_TOOL_T_M: Final = np.array([0.0, 0.012, 0.215])
_TOOL_ROT: Final = rot_z(np.deg2rad(15.0)) @ rot_y(np.deg2rad(5.0))
_SEP: Final = "=" * 80 + "\n"

_TIME_DEF: Final = ("builtin_interfaces/Time", "int32 sec\nuint32 nanosec\n")
_HEADER_DEF: Final = ("std_msgs/Header", "builtin_interfaces/Time stamp\nstring frame_id\n")
_POINT_DEF: Final = ("geometry_msgs/Point", "float64 x\nfloat64 y\nfloat64 z\n")
_LOG_MAIN: Final = (
    "byte DEBUG=10\nbyte INFO=20\nbyte WARN=30\nbyte ERROR=40\nbyte FATAL=50\n"
    "builtin_interfaces/Time stamp\nuint8 level\nstring name\nstring msg\nstring file\n"
    "string function\nuint32 line\n"
)


def _msgdef(main: str, *deps: tuple[str, str]) -> str:
    return main + "".join(f"{_SEP}MSG: {name}\n{text}" for name, text in deps)


_ROS2_MSGDEFS: Final[dict[str, str]] = {
    "tf2_msgs/msg/TFMessage": wk.ROS2_MSGDEFS["tf2_msgs/msg/TFMessage"],
    "sensor_msgs/msg/JointState": wk.ROS2_MSGDEFS["sensor_msgs/msg/JointState"],
    "std_msgs/msg/String": "string data\n",
    "rcl_interfaces/msg/Log": _msgdef(_LOG_MAIN, _TIME_DEF),
    PROBE_TYPE: _msgdef(PROBE_MSGDEF, _HEADER_DEF, _TIME_DEF, _POINT_DEF),
}
_ROS2_TOPIC_TYPES: Final = {
    TOPIC_TF_STATIC: "tf2_msgs/msg/TFMessage",
    TOPIC_TF: "tf2_msgs/msg/TFMessage",
    TOPIC_PART: "std_msgs/msg/String",
    TOPIC_PROBE_ROS2: PROBE_TYPE,
    TOPIC_JOINTS: "sensor_msgs/msg/JointState",
    TOPIC_ROSOUT: "rcl_interfaces/msg/Log",
}

_TIME_JS: Final = {
    "type": "object",
    "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}},
    "required": ["sec", "nsec"],
}
_XYZ_JS: Final = {
    "type": "object",
    "properties": {k: {"type": "number"} for k in "xyz"},
    "required": list("xyz"),
}
_JS_TYPES: Final = {"s": {"type": "string"}, "n": {"type": "number"}, "i": {"type": "integer"}}


def _json_schema(title: str, **fields: Any) -> bytes:
    """A jsonschema object; every field required; ``"s"``/``"n"``/``"i"`` name a type."""
    props = {k: _JS_TYPES[v] if isinstance(v, str) else v for k, v in fields.items()}
    schema = {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "type": "object",
        "properties": props,
        "required": list(props),
    }
    return json.dumps(schema, separators=(",", ":")).encode()


_JSON_SCHEMAS: Final[dict[str, bytes]] = {
    JSON_EVENT_SCHEMA: _json_schema(
        JSON_EVENT_SCHEMA,
        stamp=_TIME_JS,
        state={"type": "string", "enum": ["START", "END"]},
        serial="s",
        recipe="s",
        station="s",
        order="s",
    ),
    JSON_PROBE_SCHEMA: _json_schema(
        JSON_PROBE_SCHEMA, stamp=_TIME_JS, id="s", serial="s", p=_XYZ_JS, sigma="n", sensor="s"
    ),
    "foxglove.Log": _json_schema(
        "foxglove.Log", timestamp=_TIME_JS, level="i", message="s", name="s", file="s", line="i"
    ),
    "foxglove.FrameTransform": wk.json_schema_bytes("foxglove.FrameTransform"),
    "foxglove.JointStates": wk.json_schema_bytes("foxglove.JointStates"),
}
_JSON_TOPIC_SCHEMAS: Final = {
    TOPIC_TF_STATIC: "foxglove.FrameTransform",
    TOPIC_TF: "foxglove.FrameTransform",
    TOPIC_PART: JSON_EVENT_SCHEMA,
    TOPIC_PROBE_JSON: JSON_PROBE_SCHEMA,
    TOPIC_JOINTS: "foxglove.JointStates",
    TOPIC_LOG_JSON: "foxglove.Log",
}


@dataclass(frozen=True)
class CellLog:
    """What :func:`write_cell_log` wrote: the log, its mapping and its program files."""

    encoding: str
    log_path: Path  # an .mcap file, or the rosbag2 directory
    config_path: Path  # posetrail.toml beside the log
    program_paths: tuple[Path, ...]  # one RAPID module per program (``--program``)
    features_paths: tuple[Path, ...]  # the features_file CSVs the mapping names
    relogged_programs: tuple[str, ...]  # re-logged mid-shift: only the first version written


# ------------------------------------------------------------------------ the cell's data

# A TF link: (parent, child, stamp_ns, [tx, ty, tz, qx, qy, qz, qw]) in metres.
_TfLink = tuple[str, str, int, list[float]]


@dataclass(frozen=True)
class _Cell:
    """The shift as the cell's nodes publish it; the big streams as numpy rows."""

    static_time_ns: int
    statics: list[_TfLink]
    tf_time_ns: I64
    tf_stamp_ns: I64
    tf_rows: F64  # (n, 14): link_a t(3) q(4 xyzw), flange t(3) q(4 xyzw); metres
    odom_time_ns: I64
    odom_rows: F64  # (k, 7) map → odom
    events: list[dict[str, Any]]  # PART_EVENT rows
    probes: list[dict[str, Any]]  # FEATURE rows
    probe_w_m: F64  # (p, 3) measured points in base_link {W}, metres
    joint_time_ns: I64
    joint_stamp_ns: I64
    joint_names: list[str]
    joint_values: F64  # (m, 3 * n_joints): position, velocity, effort
    logs: list[tuple[int, int, str]]  # (log_time_ns, level, text)


def _xyzw(q_wxyz: F64) -> F64:
    return np.concatenate([q_wxyz[..., 1:], q_wxyz[..., :1]], axis=-1)


def _conj(q_wxyz: F64) -> F64:
    out: F64 = q_wxyz * np.array([1.0, -1.0, -1.0, -1.0])
    return out


def _col(table: pa.Table, name: str, dtype: type = np.float64) -> npt.NDArray[Any]:
    return np.asarray(table.column(name).to_numpy(zero_copy_only=False), dtype=dtype)


def _link_a(t_s: F64) -> tuple[F64, F64]:
    """A smooth motion of the first moving link: a turn about z and a sway along x."""
    theta = 0.4 * np.sin(2 * np.pi * t_s / 47.0) + 0.1
    zero = np.zeros_like(t_s)
    t = np.stack([0.02 * np.sin(2 * np.pi * t_s / 31.0), zero, zero + 0.45], axis=-1)
    q = np.stack([np.cos(theta / 2), zero, zero, np.sin(theta / 2)], axis=-1)
    return t, q


def _tf_chain(shift: Shift, t0_ns: int) -> tuple[I64, I64, F64]:
    """The two moving links whose composition with the tool is the native TCP pose."""
    tcp = shift.tables[Role.TCP_POSE]
    stamp = _col(tcp, "stamp_ns", np.int64)
    p_tcp = np.stack([_col(tcp, f"{k}_mm") for k in "xyz"], axis=-1) / _MM_PER_M
    q_tcp = np.stack([_col(tcp, k) for k in ("qw", "qx", "qy", "qz")], axis=-1)
    t_a, q_a = _link_a((stamp - t0_ns).astype(np.float64) / _NS)
    # flange = inv(A) · TCP · inv(tool)
    q_f = quat_multiply(quat_multiply(_conj(q_a), q_tcp), _conj(matrix_to_quat(_TOOL_ROT)))
    q_f /= np.linalg.norm(q_f, axis=-1, keepdims=True)
    r_a, r_f = quat_to_matrix(q_a), quat_to_matrix(q_f)
    t_f = np.einsum("nji,nj->ni", r_a, p_tcp - t_a) - np.einsum("nij,j->ni", r_f, _TOOL_T_M)
    rows = np.concatenate([t_a, _xyzw(q_a), t_f, _xyzw(q_f)], axis=-1)
    return _col(tcp, "log_time_ns", np.int64), stamp, rows


def _build(shift: Shift) -> _Cell:
    tables = shift.tables
    tf = tables[Role.TRANSFORM]
    t_first = int(_col(tf, "log_time_ns", np.int64).min()) if tf.num_rows else 0
    fixture_pose: dict[str, tuple[F64, F64]] = {}
    statics: list[_TfLink] = []
    for r in tf.to_pylist():
        child = str(r["child_frame"])
        t_mm = np.array([r["x_mm"], r["y_mm"], r["z_mm"]])
        q = np.array([r["qw"], r["qx"], r["qy"], r["qz"]])
        if child != WORKPIECE_FRAME:
            fixture_pose[child] = (quat_to_matrix(q), t_mm)
            child = CELL_FIXTURE_FRAME.format(fixture_id=child)
        v = [*(t_mm / _MM_PER_M).tolist(), *_xyzw(q).tolist()]
        statics.append((CELL_WORLD_FRAME, child, int(r["stamp_ns"]), v))
    tool = [*_TOOL_T_M.tolist(), *_xyzw(matrix_to_quat(_TOOL_ROT)).tolist()]
    statics.append((CELL_FLANGE_FRAME, CELL_TCP_FRAME, statics[0][2] if statics else 0, tool))
    tf_time, tf_stamp, tf_rows = _tf_chain(shift, t_first)

    events = tables[Role.PART_EVENT].to_pylist()
    part_fixture = {e["part_id"]: e["fixture_id"] for e in events if e["event"] == EVENT_START}
    probes = tables[Role.FEATURE].to_pylist()
    p_w = np.empty((len(probes), 3))
    for k, r in enumerate(probes):
        rot, t_mm = fixture_pose[part_fixture[r["part_id"]]]
        p_o = np.array([r["measured_x_mm"], r["measured_y_mm"], r["measured_z_mm"]])
        p_w[k] = (rot @ p_o + t_mm) / _MM_PER_M

    js = tables[Role.JOINT_STATE]
    js_time = _col(js, "log_time_ns", np.int64)
    first = np.ones(js_time.size, dtype=bool)
    first[1:] = js_time[1:] != js_time[:-1]
    n_msgs = int(first.sum())
    n_j = js.num_rows // n_msgs if n_msgs else 0
    values = [np.nan_to_num(_col(js, c)).reshape(n_msgs, n_j) for c in _JOINT_COLS]

    t_end = max([t_first, *(e["log_time_ns"] for e in events), *tf_time[-1:].tolist()])
    odom_time = np.arange(t_first, t_end + 1, _ODOM_PERIOD_NS, dtype=np.int64)
    s = (odom_time - t_first).astype(np.float64) / _NS
    zero, yaw = np.zeros_like(s), 1e-4 * s
    odom = [3.5 + 1e-6 * s, zero - 1.25, zero, zero, zero, np.sin(yaw / 2), np.cos(yaw / 2)]

    logs = [(t_first + 1, 20, "cell_controller: shift started")]
    jobs = {e["job_id"]: e["log_time_ns"] for e in reversed(events)}  # each job's first event
    logs += [(t - 1, 20, f"cell_controller: job {job} loaded") for job, t in jobs.items()]
    logs.append((t_end + 1, 30, "cell_controller: shift ended, probe battery at 20%"))

    return _Cell(
        static_time_ns=t_first,
        statics=statics,
        tf_time_ns=tf_time,
        tf_stamp_ns=tf_stamp,
        tf_rows=tf_rows,
        odom_time_ns=odom_time,
        odom_rows=np.stack(odom, axis=-1),
        events=events,
        probes=probes,
        probe_w_m=p_w,
        joint_time_ns=js_time[first],
        joint_stamp_ns=_col(js, "stamp_ns", np.int64)[first],
        joint_names=[str(v) for v in js.column("joint").to_pylist()[:n_j]],
        joint_values=np.concatenate(values, axis=1),
        logs=sorted(logs),
    )


# --------------------------------------------------------------------------- the messages

# Message kinds, in the order a tie in log_time is written.
_K_STATIC, _K_EVENT, _K_PROBE, _K_TF, _K_JOINT, _K_ODOM, _K_LOG = range(7)
_JOINT_COLS: Final = ("position", "velocity", "effort")


def _schedule(cell: _Cell) -> tuple[list[int], list[int], list[int]]:
    """(log_time, kind, index into the kind's rows) of every message, in log order."""
    parts = [
        (np.array([cell.static_time_ns], dtype=np.int64), _K_STATIC),
        (np.array([e["log_time_ns"] for e in cell.events], dtype=np.int64), _K_EVENT),
        (np.array([r["log_time_ns"] for r in cell.probes], dtype=np.int64), _K_PROBE),
        (cell.tf_time_ns, _K_TF),
        (cell.joint_time_ns, _K_JOINT),
        (cell.odom_time_ns, _K_ODOM),
        (np.array([t for t, _, _ in cell.logs], dtype=np.int64), _K_LOG),
    ]
    times = np.concatenate([t for t, _ in parts])
    kinds = np.concatenate([np.full(t.size, k, dtype=np.int8) for t, k in parts])
    index = np.concatenate([np.arange(t.size, dtype=np.int64) for t, _ in parts])
    order = np.lexsort((kinds, times))
    return times[order].tolist(), kinds[order].tolist(), index[order].tolist()


def _tf_links(cell: _Cell, kind: int, i: int) -> tuple[str, list[_TfLink]] | None:
    """(topic, links) of a TF message; None for other kinds."""
    if kind == _K_TF:
        ns, v = int(cell.tf_stamp_ns[i]), cell.tf_rows[i].tolist()
        links = [(CELL_WORLD_FRAME, CELL_LINK_FRAME, ns, v[:7])]
        return TOPIC_TF, [*links, (CELL_LINK_FRAME, CELL_FLANGE_FRAME, ns, v[7:])]
    if kind == _K_ODOM:
        ns = int(cell.odom_time_ns[i])
        return TOPIC_TF, [(MAP_FRAME, ODOM_FRAME, ns, cell.odom_rows[i].tolist())]
    if kind == _K_STATIC:
        return TOPIC_TF_STATIC, cell.statics
    return None


def _event_text(e: Mapping[str, Any]) -> str:
    word = EVENT_WORDS[e["event"]]
    if e["event"] == EVENT_START:
        return f"{word} {e['part_id']} {e['program_id']} {e['fixture_id']} {e['job_id']}"
    return f"{word} {e['part_id']}"


def _ros_time(ns: int) -> dict[str, int]:
    return {"sec": ns // _NS, "nanosec": ns % _NS}


def _xyz(v: Sequence[float]) -> dict[str, float]:
    return {"x": v[0], "y": v[1], "z": v[2]}


def _ros_tf(link: _TfLink) -> dict[str, Any]:
    parent, child, ns, v = link
    return {
        "header": {"stamp": _ros_time(ns), "frame_id": parent},
        "child_frame_id": child,
        "transform": {
            "translation": _xyz(v),
            "rotation": {"x": v[3], "y": v[4], "z": v[5], "w": v[6]},
        },
    }


def _ros2_message(cell: _Cell, kind: int, i: int) -> tuple[str, dict[str, Any]]:
    """(topic, ROS 2 message as a dict) of one scheduled message."""
    tf = _tf_links(cell, kind, i)
    if tf is not None:
        return tf[0], {"transforms": [_ros_tf(link) for link in tf[1]]}
    if kind == _K_JOINT:
        n_j = len(cell.joint_names)
        v = cell.joint_values[i].tolist()
        return TOPIC_JOINTS, {
            "header": {"stamp": _ros_time(int(cell.joint_stamp_ns[i])), "frame_id": ""},
            "name": cell.joint_names,
            **{c: v[k * n_j : (k + 1) * n_j] for k, c in enumerate(_JOINT_COLS)},
        }
    if kind == _K_PROBE:
        r = cell.probes[i]
        return TOPIC_PROBE_ROS2, {
            "header": {"stamp": _ros_time(r["stamp_ns"]), "frame_id": CELL_WORLD_FRAME},
            "serial": r["part_id"],
            "feature": r["feature_id"],
            "position": _xyz(cell.probe_w_m[i].tolist()),
            "sigma": r["sigma_mm"] / _MM_PER_M,
        }
    if kind == _K_EVENT:
        return TOPIC_PART, {"data": _event_text(cell.events[i])}
    t, level, text = cell.logs[i]
    return TOPIC_ROSOUT, {
        "stamp": _ros_time(t),
        "level": level,
        "name": "cell_controller",
        "msg": text,
        "file": "cell_controller.cpp",
        "function": "on_event",
        "line": 120 + i,
    }


def _json_time(ns: int) -> dict[str, int]:
    return {"sec": ns // _NS, "nsec": ns % _NS}


def _json_messages(cell: _Cell, kind: int, i: int) -> tuple[str, list[dict[str, Any]]]:
    """(topic, JSON messages) of one scheduled message; a TF message gives one per link."""
    tf = _tf_links(cell, kind, i)
    if tf is not None:
        return tf[0], [
            {
                "timestamp": _json_time(ns),
                "parent_frame_id": parent,
                "child_frame_id": child,
                "translation": _xyz(v),
                "rotation": {"x": v[3], "y": v[4], "z": v[5], "w": v[6]},
            }
            for parent, child, ns, v in tf[1]
        ]
    if kind == _K_JOINT:
        n_j = len(cell.joint_names)
        v = cell.joint_values[i].tolist()
        joints = [
            {"name": name, "position": v[j], "velocity": v[n_j + j], "effort": v[2 * n_j + j]}
            for j, name in enumerate(cell.joint_names)
        ]
        stamp = _json_time(int(cell.joint_stamp_ns[i]))
        return TOPIC_JOINTS, [{"timestamp": stamp, "joints": joints}]
    if kind == _K_PROBE:
        r = cell.probes[i]
        p = [r["measured_x_mm"], r["measured_y_mm"], r["measured_z_mm"]]  # {O}, mm
        return TOPIC_PROBE_JSON, [
            {
                "stamp": _json_time(r["stamp_ns"]),
                "id": r["feature_id"],
                "serial": r["part_id"],
                "p": _xyz(p),
                "sigma": r["sigma_mm"],
                "sensor": r["sensor_id"],
            }
        ]
    if kind == _K_EVENT:
        e = cell.events[i]
        return TOPIC_PART, [
            {
                "stamp": _json_time(e["stamp_ns"]),
                "state": EVENT_WORDS[e["event"]],
                "serial": e["part_id"],
                "recipe": e["program_id"],
                "station": e["fixture_id"],
                "order": e["job_id"],
            }
        ]
    t, level, text = cell.logs[i]
    return TOPIC_LOG_JSON, [
        {
            "timestamp": _json_time(t),
            "level": 2 if level == 20 else 3,  # foxglove.LogLevel INFO / WARNING
            "message": text,
            "name": "cell_controller",
            "file": "cell_controller.cpp",
            "line": 120 + i,
        }
    ]


# ----------------------------------------------------------------------------- the sinks


def _tmp(target: Path) -> Path:
    return target.with_name(f".{target.name}.tmp-{os.getpid()}")


def _write_ros2_mcap(cell: _Cell, target: Path, compression: CompressionType) -> None:
    times, kinds, index = _schedule(cell)
    tmp = _tmp(target)
    try:
        with tmp.open("wb") as fh:
            w = Ros2Writer(fh, compression=compression)
            schemas = {name: w.register_msgdef(name, text) for name, text in _ROS2_MSGDEFS.items()}
            for t, k, i in zip(times, kinds, index, strict=True):
                topic, msg = _ros2_message(cell, k, i)
                schema = schemas[_ROS2_TOPIC_TYPES[topic]]
                w.write_message(topic, schema, msg, log_time=t, publish_time=t)
            w.finish()
        tmp.replace(target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _write_rosbag2(cell: _Cell, target: Path) -> None:
    try:
        from rosbags.rosbag2 import StoragePlugin
        from rosbags.rosbag2 import Writer as BagWriter
        from rosbags.typesys import Stores, get_types_from_msg, get_typestore
    except ImportError as exc:  # pragma: no cover - rosbags is a dev dependency
        raise RuntimeError("encoding 'rosbag2' needs the rosbags package") from exc
    store = get_typestore(Stores.ROS2_HUMBLE)
    store.register(get_types_from_msg(PROBE_MSGDEF, PROBE_TYPE))
    encoders: dict[str, Callable[[Any], bytes]] = {}
    for name in set(_ROS2_TOPIC_TYPES.values()):
        encoders[name] = serialize_dynamic(name, _ROS2_MSGDEFS[name])[name]
    times, kinds, index = _schedule(cell)
    # rosbags names the storage file after the bag directory: write under the final name
    # inside a temporary parent, then move the bag into place.
    parent = _tmp(target)
    shutil.rmtree(parent, ignore_errors=True)
    parent.mkdir()
    bag = parent / target.name
    try:
        with BagWriter(bag, version=9, storage_plugin=StoragePlugin.MCAP) as w:
            conns = {
                topic: w.add_connection(topic, name, typestore=store)
                for topic, name in _ROS2_TOPIC_TYPES.items()
            }
            for t, k, i in zip(times, kinds, index, strict=True):
                topic, msg = _ros2_message(cell, k, i)
                w.write(conns[topic], t, encoders[_ROS2_TOPIC_TYPES[topic]](msg))
        if target.exists():
            shutil.rmtree(target)
        bag.replace(target)
    finally:
        shutil.rmtree(parent, ignore_errors=True)


def _write_json_mcap(cell: _Cell, target: Path, compression: CompressionType) -> None:
    times, kinds, index = _schedule(cell)
    tmp = _tmp(target)
    try:
        with tmp.open("wb") as fh:
            w = McapWriter(fh, compression=compression)
            w.start(profile="", library="cell-recorder 2.3 (posetrail.sim.cell)")
            schema_ids = {
                name: w.register_schema(name, wk.SCHEMA_ENCODING_JSONSCHEMA, data)
                for name, data in _JSON_SCHEMAS.items()
            }
            channels = {
                topic: w.register_channel(topic, wk.ENCODING_JSON, schema_ids[name])
                for topic, name in _JSON_TOPIC_SCHEMAS.items()
            }
            for t, k, i in zip(times, kinds, index, strict=True):
                topic, msgs = _json_messages(cell, k, i)
                for msg in msgs:
                    w.add_message(
                        channels[topic],
                        log_time=t,
                        data=json.dumps(msg, separators=(",", ":")).encode(),
                        publish_time=t,
                    )
            w.finish()
        tmp.replace(target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


# -------------------------------------------------------------- programs and the mapping


def _write_text(path: Path, text: str) -> Path:
    tmp = _tmp(path)
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(path)
    return path


def _programs(shift: Shift) -> tuple[dict[str, list[dict[str, Any]]], tuple[str, ...]]:
    """The first logged version of every program, and the ids logged more than once."""
    versions: dict[str, dict[int, list[dict[str, Any]]]] = {}
    for r in shift.tables[Role.PROGRAM].to_pylist():
        wp: dict[str, Any] = {k: r[k] for k in ("x_mm", "y_mm", "z_mm", "motion")}
        wp |= {"speed_mm_s": r["speed_mm_s"], "laser_power_w": r["laser_power_w"]}
        wp["quat_wxyz"] = (r["qw"], r["qx"], r["qy"], r["qz"])
        by_time = versions.setdefault(str(r["program_id"]), {})
        by_time.setdefault(int(r["log_time_ns"]), []).append(wp)
    first = {pid: v[min(v)] for pid, v in versions.items()}
    relogged = tuple(sorted(pid for pid, v in versions.items() if len(v) > 1))
    return first, relogged


def _nominals(shift: Shift) -> dict[str, dict[str, tuple[float, float, float]]]:
    """program id → feature id → nominal point (workpiece frame, mm), from the features."""
    program_of = {
        str(r["part_id"]): str(r["program_id"])
        for r in shift.tables[Role.PART_EVENT].to_pylist()
        if r["event"] == EVENT_START
    }
    out: dict[str, dict[str, tuple[float, float, float]]] = {}
    for r in shift.tables[Role.FEATURE].to_pylist():
        point = (float(r["nominal_x_mm"]), float(r["nominal_y_mm"]), float(r["nominal_z_mm"]))
        feats = out.setdefault(program_of[str(r["part_id"])], {})
        if feats.setdefault(str(r["feature_id"]), point) != point:
            raise ValueError(f"feature {r['feature_id']!r}: two nominal points in one program")
    return {pid: dict(sorted(f.items())) for pid, f in sorted(out.items())}


def _toml_str(text: str) -> str:
    return json.dumps(text, ensure_ascii=False)


def _toml_key(key: str) -> str:
    return key if re.fullmatch(r"[A-Za-z0-9_-]+", key) else _toml_str(key)


def _toml_floats(values: Sequence[float]) -> str:
    return "[" + ", ".join(repr(float(v)) for v in values) + "]"


_Entry = dict[str, str | list[str]]


def _channels(encoding: str) -> list[tuple[str, _Entry]]:
    """The ``[[channels]]`` entries: (comment, keys and values in order)."""
    if encoding == "json":
        event: _Entry = {"topic": TOPIC_PART, "schema": JSON_EVENT_SCHEMA, "role": "part_event"}
        event |= {"event": "state", "part_id": "serial", "program_id": "recipe"}
        event |= {"fixture_id": "station", "job_id": "order", "start": ["START"], "end": ["END"]}
        probe: _Entry = {"topic": TOPIC_PROBE_JSON, "schema": JSON_PROBE_SCHEMA, "role": "feature"}
        probe |= {"feature_id": "id", "part_id": "serial", "point": "p", "unit": "mm"}
        probe |= {"frame": CELL_FIXTURE_FRAME, "sigma": "sigma", "time": "stamp"}
        return [("the PLC's part record", event), ("the probe: mm in the fixture frame", probe)]
    event = {"topic": TOPIC_PART, "role": "part_event", "text": "data", "pattern": PART_PATTERN}
    probe = {"topic": TOPIC_PROBE_ROS2, "role": "feature", "feature_id": "feature"}
    probe |= {"part_id": "serial", "point": "position", "unit": "m", "frame": CELL_WORLD_FRAME}
    probe |= {"sigma": "sigma", "time": "header.stamp"}
    return [("the PLC's part events, std_msgs/String", event), ("the probe: m in base_link", probe)]


def _toml_value(key: str, value: str | list[str]) -> str:
    if isinstance(value, list):
        return "[" + ", ".join(_toml_str(v) for v in value) + "]"
    return f"'{value}'" if key == "pattern" else _toml_str(value)  # a literal string


def _mapping_toml(
    encoding: str,
    nominals: Mapping[str, Mapping[str, tuple[float, float, float]]],
    files: Mapping[str, str],
) -> str:
    lines = [
        f"# posetrail mapping for a simulated cell log ({encoding}), posetrail.sim.cell.",
        "# shared/CONTRACT.md, 'Mapping a cell's own log'.",
        "",
        "[frames]",
        f"world = {_toml_str(CELL_WORLD_FRAME)}",
        f"tcp = {_toml_str(CELL_TCP_FRAME)}",
        f"fixture = {_toml_str(CELL_FIXTURE_FRAME)}",
    ]
    for comment, entry in _channels(encoding):
        lines += ["", f"[[channels]]  # {comment}"]
        lines += [f"{k} = {_toml_value(k, v)}" for k, v in entry.items()]
    for pid, feats in nominals.items():
        lines += ["", f"[programs.{_toml_str(pid)}]"]
        if pid in files:
            lines.append(f"features_file = {_toml_str(files[pid])}")
            continue
        lines += [
            f"features.{_toml_key(f)} = {{ point = {_toml_floats(p)} }}" for f, p in feats.items()
        ]
    return "\n".join(lines) + "\n"


def _features_csv(feats: Mapping[str, tuple[float, float, float]]) -> str:
    rows = ["feature_id,x_mm,y_mm,z_mm"]
    rows += [f"{f},{p[0]!r},{p[1]!r},{p[2]!r}" for f, p in feats.items()]
    return "\n".join(rows) + "\n"


def _module_name(program_id: str) -> str:
    """A RAPID module name (an identifier of at most 28 characters) for a program id."""
    core = re.sub(r"[^A-Za-z0-9]+", "_", program_id).strip("_")
    core = core if core[:1].isalpha() else "P" + core
    return core[:28].rstrip("_")


# ------------------------------------------------------------------------------- the API


def write_cell_log(
    shift: Shift,
    out_dir: str | os.PathLike[str],
    encoding: CellEncoding,
    *,
    rapid: RapidWriter | None = None,
    name: str = "cell",
    compression: Literal["zstd", "lz4", "none"] = "zstd",
) -> CellLog:
    """Write ``shift`` as a real cell's log in ``out_dir``, with its mapping and programs.

    ``out_dir`` holds one log: ``<name>.mcap`` (``ros2``, ``json``) or the rosbag2
    directory ``<name>/`` (``rosbag2``), ``posetrail.toml``, ``<program>.csv`` for the
    programs after the first and, given ``rapid`` (``posetrail.controllers.write_rapid``
    as a :data:`RapidWriter`), ``<module>.mod`` for every program. Deterministic:
    the same shift gives the same files. Every file is written atomically.
    """
    if encoding not in CELL_ENCODINGS:
        raise ValueError(f"unknown encoding {encoding!r}; expected one of {CELL_ENCODINGS}")
    comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
    if compression not in comp:
        raise ValueError(f"unknown compression {compression!r}; expected zstd, lz4 or none")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cell = _build(shift)
    if encoding == "rosbag2":
        log_path = out / name
        _write_rosbag2(cell, log_path)
    elif encoding == "ros2":
        log_path = out / f"{name}.mcap"
        _write_ros2_mcap(cell, log_path, comp[compression])
    else:
        log_path = out / f"{name}.mcap"
        _write_json_mcap(cell, log_path, comp[compression])

    programs, relogged = _programs(shift)
    program_paths = []
    rapid = rapid or _controllers_rapid
    for pid, waypoints in programs.items():
        if rapid is None:
            break
        module = _module_name(pid)
        header = [
            f"posetrail.sim.cell: program {pid}, workpiece coordinates (mm)",
            "the cell's log does not carry its programs: pass this file with --program",
        ]
        text = rapid(module, pid, waypoints, header)
        program_paths.append(_write_text(out / f"{module}.mod", text))

    nominals = _nominals(shift)
    files: dict[str, str] = {}
    features_paths = []
    for pid in list(nominals)[1:]:
        files[pid] = f"{pid if re.fullmatch(r'[A-Za-z0-9_.-]+', pid) else _module_name(pid)}.csv"
        features_paths.append(_write_text(out / files[pid], _features_csv(nominals[pid])))
    config_path = _write_text(out / CELL_CONFIG_NAME, _mapping_toml(encoding, nominals, files))
    return CellLog(
        encoding=encoding,
        log_path=log_path,
        config_path=config_path,
        program_paths=tuple(program_paths),
        features_paths=tuple(features_paths),
        relogged_programs=relogged,
    )


def _controllers_rapid(
    module: str, program_id: str, waypoints: Sequence[Mapping[str, Any]], header: Sequence[str]
) -> str:
    """``posetrail.controllers.write_rapid`` as a :data:`RapidWriter` (the default)."""
    from posetrail.controllers import Waypoint, write_rapid

    return write_rapid(module, program_id, [Waypoint(**w) for w in waypoints], header)

"""Canonical Arrow tables that ingest emits: one schema per contract role.

Units are normalised on ingest: lengths in millimetres, times in nanoseconds (int64),
quaternions scalar-first (``qw, qx, qy, qz``). ``log_time_ns`` is the MCAP record's
log time; ``stamp_ns`` is the message's own timestamp. ``topic`` keeps the channel.
"""

from __future__ import annotations

from enum import StrEnum

import pyarrow as pa


class Role(StrEnum):
    """What a channel carries, decided by its schema name (shared/CONTRACT.md)."""

    PART_EVENT = "part_event"
    FEATURE = "feature"
    PROGRAM = "program"
    TCP_POSE = "tcp_pose"
    TRANSFORM = "transform"
    JOINT_STATE = "joint_state"


def _mm(name: str) -> pa.Field:
    return pa.field(name, pa.float64(), nullable=False, metadata={"unit": "mm"})


def _unitless(name: str) -> pa.Field:
    return pa.field(name, pa.float64(), nullable=False)


_TIME = [
    pa.field("log_time_ns", pa.int64(), nullable=False, metadata={"unit": "ns"}),
    pa.field("stamp_ns", pa.int64(), nullable=False, metadata={"unit": "ns"}),
]
_QUAT = [_unitless("qw"), _unitless("qx"), _unitless("qy"), _unitless("qz")]
_TOPIC = pa.field("topic", pa.string(), nullable=False)

PART_EVENTS = pa.schema(
    [
        *_TIME,
        pa.field("part_id", pa.string(), nullable=False),
        pa.field("job_id", pa.string(), nullable=False),
        pa.field("program_id", pa.string(), nullable=False),
        pa.field("fixture_id", pa.string(), nullable=False),
        pa.field("event", pa.string(), nullable=False),
        _TOPIC,
    ]
)

FEATURES = pa.schema(
    [
        *_TIME,
        pa.field("part_id", pa.string(), nullable=False),
        pa.field("feature_id", pa.string(), nullable=False),
        _mm("nominal_x_mm"),
        _mm("nominal_y_mm"),
        _mm("nominal_z_mm"),
        _mm("measured_x_mm"),
        _mm("measured_y_mm"),
        _mm("measured_z_mm"),
        _mm("sigma_mm"),
        # A surface point's unit normal (workpiece frame, out of the material); null for a
        # point feature. shared/CONTRACT.md, "Surface points".
        pa.field("normal_x", pa.float64(), nullable=True),
        pa.field("normal_y", pa.float64(), nullable=True),
        pa.field("normal_z", pa.float64(), nullable=True),
        pa.field("sensor_id", pa.string(), nullable=False),
        _TOPIC,
    ]
)

# One row per waypoint; a program message is identified by (program_id, log_time_ns).
PROGRAMS = pa.schema(
    [
        *_TIME,
        pa.field("program_id", pa.string(), nullable=False),
        pa.field("index", pa.uint32(), nullable=False),
        _mm("x_mm"),
        _mm("y_mm"),
        _mm("z_mm"),
        *_QUAT,
        pa.field("motion", pa.string(), nullable=False),
        pa.field("speed_mm_s", pa.float64(), nullable=False, metadata={"unit": "mm/s"}),
        pa.field("laser_power_w", pa.float64(), nullable=False, metadata={"unit": "W"}),
        _TOPIC,
    ]
)

TCP_POSES = pa.schema(
    [
        *_TIME,
        pa.field("frame_id", pa.string(), nullable=False),
        _mm("x_mm"),
        _mm("y_mm"),
        _mm("z_mm"),
        *_QUAT,
        _TOPIC,
    ]
)

TRANSFORMS = pa.schema(
    [
        *_TIME,
        pa.field("parent_frame", pa.string(), nullable=False),
        pa.field("child_frame", pa.string(), nullable=False),
        _mm("x_mm"),
        _mm("y_mm"),
        _mm("z_mm"),
        *_QUAT,
        _TOPIC,
    ]
)

# Long format: one row per joint per message. Positions are as recorded (rad for
# revolute joints); the contract does not convert joint values.
JOINT_STATES = pa.schema(
    [
        *_TIME,
        pa.field("joint", pa.string(), nullable=False),
        pa.field("position", pa.float64(), nullable=False),
        pa.field("velocity", pa.float64(), nullable=True),
        pa.field("effort", pa.float64(), nullable=True),
        _TOPIC,
    ]
)

SCHEMAS: dict[Role, pa.Schema] = {
    Role.PART_EVENT: PART_EVENTS,
    Role.FEATURE: FEATURES,
    Role.PROGRAM: PROGRAMS,
    Role.TCP_POSE: TCP_POSES,
    Role.TRANSFORM: TRANSFORMS,
    Role.JOINT_STATE: JOINT_STATES,
}

# Per-file accounting (the `ingest/` output dataset).
INGEST_REPORT = pa.schema(
    [
        pa.field("source_file", pa.string(), nullable=False),
        pa.field("source_sha256", pa.string(), nullable=False),
        pa.field("messages_read", pa.int64(), nullable=False),
        pa.field("messages_decoded", pa.int64(), nullable=False),
        pa.field("messages_ignored", pa.int64(), nullable=False),
        pa.field("messages_lost", pa.int64(), nullable=False),
        pa.field("truncated", pa.bool_(), nullable=False),
        pa.field("damaged", pa.bool_(), nullable=False),
        pa.field("stopped_at_byte", pa.int64(), nullable=True),
        pa.field("reader", pa.string(), nullable=False),
        pa.field("posetrail_version", pa.string(), nullable=False),
        # What reading met that is not a lost message: no footer, where it stopped, ...
        pa.field("problems", pa.string(), nullable=False),
    ]
)

# Per-topic accounting, with the reasons for anything not decoded.
TOPIC_REPORT = pa.schema(
    [
        pa.field("source_file", pa.string(), nullable=False),
        pa.field("topic", pa.string(), nullable=False),
        pa.field("schema_name", pa.string(), nullable=False),
        pa.field("message_encoding", pa.string(), nullable=False),
        pa.field("role", pa.string(), nullable=True),
        pa.field("messages_read", pa.int64(), nullable=False),
        pa.field("messages_decoded", pa.int64(), nullable=False),
        pa.field("messages_ignored", pa.int64(), nullable=False),
        pa.field("messages_lost", pa.int64(), nullable=False),
        pa.field("reasons", pa.string(), nullable=False),
        # Messages decoded one by one (irregular ones, low-rate roles, mapped channels)
        # rather than column-wise; null in reports written before it was counted.
        pa.field("messages_slow_path", pa.int64(), nullable=True),
    ]
)


def empty(role: Role) -> pa.Table:
    """An empty table of the role's canonical schema."""
    return SCHEMAS[role].empty_table()

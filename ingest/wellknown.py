"""Wire-level names and message definitions of shared/CONTRACT.md, as named constants.

The three encodings carry the same six roles:

- ``json`` messages with ``jsonschema`` schemas (Foxglove's JSON form, ``{"sec", "nsec"}``
  timestamps),
- ``protobuf`` messages with a ``FileDescriptorSet`` schema,
- ``cdr`` messages with ``ros2msg`` schemas (ROS 2).

The protobuf classes (:mod:`ingest.protoschemas`) are what posetrail's own writer
serialises; a reader never relies on them: it decodes with the descriptor embedded in
each file.
"""

from __future__ import annotations

import json
from typing import Any, Final

from .schema import Role

ENCODING_JSON: Final = "json"
ENCODING_PROTOBUF: Final = "protobuf"
ENCODING_CDR: Final = "cdr"
SCHEMA_ENCODING_JSONSCHEMA: Final = "jsonschema"
SCHEMA_ENCODING_PROTOBUF: Final = "protobuf"
SCHEMA_ENCODING_ROS2MSG: Final = "ros2msg"

# Names shared by json and protobuf.
FOXGLOVE_NAMES: Final[dict[str, Role]] = {
    "posetrail.PartEvent": Role.PART_EVENT,
    "posetrail.FeatureMeasurement": Role.FEATURE,
    "posetrail.Program": Role.PROGRAM,
    "foxglove.PoseInFrame": Role.TCP_POSE,
    "foxglove.FrameTransform": Role.TRANSFORM,
    "foxglove.JointStates": Role.JOINT_STATE,
}
ROS2_NAMES: Final[dict[str, Role]] = {
    "posetrail_msgs/msg/PartEvent": Role.PART_EVENT,
    "posetrail_msgs/msg/FeatureMeasurement": Role.FEATURE,
    "posetrail_msgs/msg/Program": Role.PROGRAM,
    "geometry_msgs/msg/PoseStamped": Role.TCP_POSE,
    "tf2_msgs/msg/TFMessage": Role.TRANSFORM,
    "sensor_msgs/msg/JointState": Role.JOINT_STATE,
}
ROLE_TO_FOXGLOVE: Final = {role: name for name, role in FOXGLOVE_NAMES.items()}
ROLE_TO_ROS2: Final = {role: name for name, role in ROS2_NAMES.items()}

# Which roles are in metres on the wire (REP 103); posetrail's own messages are in mm.
METRE_ROLES: Final = frozenset({Role.TCP_POSE, Role.TRANSFORM})
MM_PER_M: Final = 1000.0

EVENT_START: Final = "start"
EVENT_END: Final = "end"
BASE_FRAME: Final = "base"
WORKPIECE_FRAME: Final = "workpiece"


def role_of(schema_encoding: str, schema_name: str) -> Role | None:
    """The contract role of a channel, by schema name only (never by topic)."""
    if schema_encoding == SCHEMA_ENCODING_ROS2MSG:
        return ROS2_NAMES.get(schema_name)
    if schema_encoding in (SCHEMA_ENCODING_JSONSCHEMA, SCHEMA_ENCODING_PROTOBUF):
        return FOXGLOVE_NAMES.get(schema_name)
    return None


# --------------------------------------------------------------------------- ROS 2 (.msg)
_SEP = "=" * 80 + "\n"


def _msgdef(main: str, *deps: tuple[str, str]) -> str:
    return main + "".join(f"{_SEP}MSG: {name}\n{text}" for name, text in deps)


_HEADER = ("std_msgs/Header", "builtin_interfaces/Time stamp\nstring frame_id\n")
_POINT = ("geometry_msgs/Point", "float64 x\nfloat64 y\nfloat64 z\n")
_VECTOR3 = ("geometry_msgs/Vector3", "float64 x\nfloat64 y\nfloat64 z\n")
_QUATERNION = (
    "geometry_msgs/Quaternion",
    "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n",
)
_POSE = ("geometry_msgs/Pose", "Point position\nQuaternion orientation\n")
_TRANSFORM = ("geometry_msgs/Transform", "Vector3 translation\nQuaternion rotation\n")
_TRANSFORM_STAMPED = (
    "geometry_msgs/TransformStamped",
    "std_msgs/Header header\nstring child_frame_id\nTransform transform\n",
)
_WAYPOINT = (
    "posetrail_msgs/Waypoint",
    "uint32 index\ngeometry_msgs/Pose pose\nstring motion\nfloat64 speed_mm_s\n"
    "float64 laser_power_w\n",
)

ROS2_MSGDEFS: Final[dict[str, str]] = {
    "posetrail_msgs/msg/PartEvent": (
        "builtin_interfaces/Time stamp\nstring part_id\nstring job_id\nstring program_id\n"
        "string fixture_id\nstring event\n"
    ),
    "posetrail_msgs/msg/FeatureMeasurement": _msgdef(
        "builtin_interfaces/Time stamp\nstring part_id\nstring feature_id\n"
        "geometry_msgs/Point nominal\ngeometry_msgs/Point measured\nfloat64 sigma_mm\n"
        "string sensor_id\n",
        _POINT,
    ),
    "posetrail_msgs/msg/Program": _msgdef(
        "builtin_interfaces/Time stamp\nstring program_id\nposetrail_msgs/Waypoint[] waypoints\n",
        _WAYPOINT,
        _POSE,
        _POINT,
        _QUATERNION,
    ),
    "geometry_msgs/msg/PoseStamped": _msgdef(
        "std_msgs/Header header\ngeometry_msgs/Pose pose\n", _HEADER, _POSE, _POINT, _QUATERNION
    ),
    "tf2_msgs/msg/TFMessage": _msgdef(
        "geometry_msgs/TransformStamped[] transforms\n",
        _TRANSFORM_STAMPED,
        _HEADER,
        _TRANSFORM,
        _VECTOR3,
        _QUATERNION,
    ),
    "sensor_msgs/msg/JointState": _msgdef(
        "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\n"
        "float64[] effort\n",
        _HEADER,
    ),
}

# --------------------------------------------------------------------------- JSON Schema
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
_QUAT_JS: Final = {
    "type": "object",
    "properties": {k: {"type": "number"} for k in "xyzw"},
    "required": list("xyzw"),
}
_POSE_JS: Final = {
    "type": "object",
    "properties": {"position": _XYZ_JS, "orientation": _QUAT_JS},
    "required": ["position", "orientation"],
}


def _obj(title: str, props: dict[str, Any]) -> dict[str, Any]:
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "type": "object",
        "properties": props,
        "required": list(props),
    }


_S: Final = {"type": "string"}
_N: Final = {"type": "number"}
JSON_SCHEMAS: Final[dict[str, dict[str, Any]]] = {
    "posetrail.PartEvent": _obj(
        "posetrail.PartEvent",
        {
            "timestamp": _TIME_JS,
            "part_id": _S,
            "job_id": _S,
            "program_id": _S,
            "fixture_id": _S,
            "event": {"type": "string", "enum": [EVENT_START, EVENT_END]},
        },
    ),
    "posetrail.FeatureMeasurement": _obj(
        "posetrail.FeatureMeasurement",
        {
            "timestamp": _TIME_JS,
            "part_id": _S,
            "feature_id": _S,
            "nominal": _XYZ_JS,
            "measured": _XYZ_JS,
            "sigma_mm": _N,
            "sensor_id": _S,
        },
    ),
    "posetrail.Program": _obj(
        "posetrail.Program",
        {
            "timestamp": _TIME_JS,
            "program_id": _S,
            "waypoints": {
                "type": "array",
                "items": {
                    "type": "object",
                    "properties": {
                        "index": {"type": "integer", "minimum": 0},
                        "pose": _POSE_JS,
                        "motion": {"type": "string", "enum": ["ptp", "lin", "circ"]},
                        "speed_mm_s": _N,
                        "laser_power_w": _N,
                    },
                },
            },
        },
    ),
    "foxglove.PoseInFrame": _obj(
        "foxglove.PoseInFrame", {"timestamp": _TIME_JS, "frame_id": _S, "pose": _POSE_JS}
    ),
    "foxglove.FrameTransform": _obj(
        "foxglove.FrameTransform",
        {
            "timestamp": _TIME_JS,
            "parent_frame_id": _S,
            "child_frame_id": _S,
            "translation": _XYZ_JS,
            "rotation": _QUAT_JS,
        },
    ),
    "foxglove.JointStates": _obj(
        "foxglove.JointStates",
        {
            "timestamp": _TIME_JS,
            "joints": {
                "type": "array",
                "items": {
                    "type": "object",
                    "properties": {"name": _S, "position": _N, "velocity": _N, "effort": _N},
                },
            },
        },
    ),
}


def json_schema_bytes(name: str) -> bytes:
    return json.dumps(JSON_SCHEMAS[name], separators=(",", ":")).encode()


def protobuf_class(full_name: str) -> Any:
    """posetrail's own protobuf message class for a contract schema name
    (:mod:`ingest.protoschemas`, imported on first use)."""
    from .protoschemas import protobuf_class as of

    return of(full_name)

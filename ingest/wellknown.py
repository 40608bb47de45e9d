"""Wire-level names and message definitions of shared/CONTRACT.md, as named constants.

The three encodings carry the same six roles:

- ``json`` messages with ``jsonschema`` schemas (Foxglove's JSON form, ``{"sec", "nsec"}``
  timestamps),
- ``protobuf`` messages with a ``FileDescriptorSet`` schema,
- ``cdr`` messages with ``ros2msg`` schemas (ROS 2).

The protobuf classes here are what posetrail's own writer serialises; a reader never
relies on them: it decodes with the descriptor embedded in each file.
"""

from __future__ import annotations

import json
from typing import Any, Final

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory, timestamp_pb2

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


# --------------------------------------------------------------------------- protobuf
_F = descriptor_pb2.FieldDescriptorProto


def _field(
    name: str, number: int, kind: int, type_name: str | None = None, *, repeated: bool = False
) -> descriptor_pb2.FieldDescriptorProto:
    f = _F(name=name, number=number, type=kind)  # type: ignore[arg-type]
    f.label = _F.LABEL_REPEATED if repeated else _F.LABEL_OPTIONAL
    if type_name:
        f.type_name = type_name
    return f


def _message(
    name: str, *fields: descriptor_pb2.FieldDescriptorProto
) -> descriptor_pb2.DescriptorProto:
    m = descriptor_pb2.DescriptorProto(name=name)
    m.field.extend(fields)
    return m


_STR, _DBL, _U32, _MSG = _F.TYPE_STRING, _F.TYPE_DOUBLE, _F.TYPE_UINT32, _F.TYPE_MESSAGE
_TS = ".google.protobuf.Timestamp"


def _build_pool() -> descriptor_pool.DescriptorPool:
    pool = descriptor_pool.DescriptorPool()
    ts = descriptor_pb2.FileDescriptorProto()
    timestamp_pb2.DESCRIPTOR.CopyToProto(ts)
    pool.Add(ts)

    # Field numbers follow Foxglove's published .proto files for the foxglove package.
    fox = descriptor_pb2.FileDescriptorProto(
        name="foxglove/posetrail_foxglove.proto", package="foxglove", syntax="proto3"
    )
    fox.dependency.append("google/protobuf/timestamp.proto")
    fox.message_type.extend(
        [
            _message("Vector3", *(_field(k, i + 1, _DBL) for i, k in enumerate("xyz"))),
            _message("Quaternion", *(_field(k, i + 1, _DBL) for i, k in enumerate("xyzw"))),
            _message(
                "Pose",
                _field("position", 1, _MSG, ".foxglove.Vector3"),
                _field("orientation", 2, _MSG, ".foxglove.Quaternion"),
            ),
            _message(
                "PoseInFrame",
                _field("timestamp", 1, _MSG, _TS),
                _field("frame_id", 2, _STR),
                _field("pose", 3, _MSG, ".foxglove.Pose"),
            ),
            _message(
                "FrameTransform",
                _field("timestamp", 1, _MSG, _TS),
                _field("parent_frame_id", 2, _STR),
                _field("child_frame_id", 3, _STR),
                _field("translation", 4, _MSG, ".foxglove.Vector3"),
                _field("rotation", 5, _MSG, ".foxglove.Quaternion"),
            ),
            _message(
                "JointState",
                _field("name", 1, _STR),
                _field("position", 2, _DBL),
                _field("velocity", 3, _DBL),
                _field("effort", 4, _DBL),
            ),
            _message(
                "JointStates",
                _field("timestamp", 1, _MSG, _TS),
                _field("joints", 2, _MSG, ".foxglove.JointState", repeated=True),
            ),
        ]
    )
    pool.Add(fox)

    pt = descriptor_pb2.FileDescriptorProto(
        name="posetrail/posetrail.proto", package="posetrail", syntax="proto3"
    )
    pt.dependency.extend(["google/protobuf/timestamp.proto", "foxglove/posetrail_foxglove.proto"])
    pt.message_type.extend(
        [
            _message(
                "PartEvent",
                _field("timestamp", 1, _MSG, _TS),
                *(
                    _field(k, i + 2, _STR)
                    for i, k in enumerate(
                        ["part_id", "job_id", "program_id", "fixture_id", "event"]
                    )
                ),
            ),
            _message(
                "FeatureMeasurement",
                _field("timestamp", 1, _MSG, _TS),
                _field("part_id", 2, _STR),
                _field("feature_id", 3, _STR),
                _field("nominal", 4, _MSG, ".foxglove.Vector3"),
                _field("measured", 5, _MSG, ".foxglove.Vector3"),
                _field("sigma_mm", 6, _DBL),
                _field("sensor_id", 7, _STR),
            ),
            _message(
                "Waypoint",
                _field("index", 1, _U32),
                _field("pose", 2, _MSG, ".foxglove.Pose"),
                _field("motion", 3, _STR),
                _field("speed_mm_s", 4, _DBL),
                _field("laser_power_w", 5, _DBL),
            ),
            _message(
                "Program",
                _field("timestamp", 1, _MSG, _TS),
                _field("program_id", 2, _STR),
                _field("waypoints", 3, _MSG, ".posetrail.Waypoint", repeated=True),
            ),
        ]
    )
    pool.Add(pt)
    return pool


_POOL: Final = _build_pool()


def protobuf_class(full_name: str) -> Any:
    """posetrail's own protobuf message class for a contract schema name."""
    return message_factory.GetMessageClass(_POOL.FindMessageTypeByName(full_name))

"""posetrail's own protobuf message classes (the contract's protobuf schemas), for
writers and tests: the descriptors of ``foxglove.*`` and ``posetrail.*`` built once, on
first use. Apart from :mod:`ingest.wellknown` so that reading a log that has no
protobuf channel does not import google.protobuf (30-40 ms a process)."""

from __future__ import annotations

from typing import Any, Final

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory, timestamp_pb2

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

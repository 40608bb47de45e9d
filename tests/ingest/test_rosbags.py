"""ROS 2 bags written by the `rosbags` library (as rosbag2 would) are ingested."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from ingest import wellknown as wk
from ingest.errors import UnreadableLogError
from ingest.reader import read_log
from ingest.schema import Role

from .conftest import T0


def _typestore():
    store = get_typestore(Stores.ROS2_HUMBLE)
    text = wk.ROS2_MSGDEFS["posetrail_msgs/msg/PartEvent"]
    store.register(get_types_from_msg(text, "posetrail_msgs/msg/PartEvent"))
    return store


def _write_bag(path: Path, n: int = 50) -> None:
    store = _typestore()
    pose_t = store.types["geometry_msgs/msg/PoseStamped"]
    header_t = store.types["std_msgs/msg/Header"]
    time_t = store.types["builtin_interfaces/msg/Time"]
    pose = store.types["geometry_msgs/msg/Pose"]
    point = store.types["geometry_msgs/msg/Point"]
    quat = store.types["geometry_msgs/msg/Quaternion"]
    event_t = store.types["posetrail_msgs/msg/PartEvent"]
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        tcp = w.add_connection("/robot/tcp", pose_t.__msgtype__, typestore=store)
        ev = w.add_connection("/cell/events", event_t.__msgtype__, typestore=store)
        for i, part in enumerate(("SN-A", "SN-B")):
            t = T0 + i
            msg = event_t(
                stamp=time_t(sec=t // 10**9, nanosec=t % 10**9),
                part_id=part,
                job_id="J",
                program_id="PRG",
                fixture_id="FX-01",
                event="start",
            )
            w.write(ev, t, store.serialize_cdr(msg, event_t.__msgtype__))
        for i in range(n):
            t = T0 + 1000 + i * 4_000_000
            msg = pose_t(
                header=header_t(stamp=time_t(sec=t // 10**9, nanosec=t % 10**9), frame_id="base"),
                pose=pose(
                    position=point(x=0.5 + i * 1e-3, y=-0.25, z=0.125),
                    orientation=quat(x=0.0, y=1.0, z=0.0, w=0.0),
                ),
            )
            w.write(tcp, t, store.serialize_cdr(msg, pose_t.__msgtype__))


def test_bag_directory_and_its_mcap_file(tmp_path: Path) -> None:
    bag = tmp_path / "shift_bag"
    _write_bag(bag)
    (mcap_file,) = bag.glob("*.mcap")
    for source in (bag, mcap_file):
        result = read_log(source)
        r = result.report
        assert (r.messages_read, r.messages_decoded, r.messages_lost) == (52, 52, 0)
        tcp = result.tables[Role.TCP_POSE]
        assert tcp.num_rows == 50
        np.testing.assert_allclose(tcp.column("x_mm").to_numpy()[:3], [500.0, 501.0, 502.0])
        assert set(tcp.column("qy").to_pylist()) == {1.0}
        assert result.tables[Role.PART_EVENT].column("part_id").to_pylist() == ["SN-A", "SN-B"]
    assert read_log(bag).report.source_file == str(bag)


def test_directory_without_bag_metadata(tmp_path: Path) -> None:
    with pytest.raises(UnreadableLogError, match=r"without metadata\.yaml"):
        read_log(tmp_path)
    (tmp_path / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
    (tmp_path / "x.db3").write_bytes(b"")
    with pytest.raises(UnreadableLogError, match="sqlite3 bag"):
        read_log(tmp_path)

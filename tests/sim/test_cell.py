"""The simulated shift in a real cell's shape, read back with the real readers.

Each log is decoded by a reader posetrail does not own (``mcap`` + ``mcap_ros2``'s
decoder, ``rosbags``' AnyReader, ``json.loads``) and checked against the native shift:
the TF tree composes to the native TCP, the probe points map back to the native measured
points, the part events parse with the mapping's own pattern.
"""

from __future__ import annotations

import json
import re
import tomllib
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.highlevel import AnyReader
from scipy.spatial.transform import Rotation

from ingest.schema import Role
from posetrail.controllers import Waypoint, load_program_files, parse_rapid, write_rapid
from posetrail.sim import CellLog, Shift, SimConfig, simulate_shift, write_cell_log

# (topic, schema name, log_time_ns, message) — ROS messages as objects, JSON as dicts.
Msg = tuple[str, str, int, Any]

ROS2_SCHEMAS = {
    "tf2_msgs/msg/TFMessage",
    "std_msgs/msg/String",
    "cell_msgs/msg/ProbeResult",
    "sensor_msgs/msg/JointState",
    "rcl_interfaces/msg/Log",
}
JSON_SCHEMAS = {
    "cell.PartEvent",
    "cell.Probe",
    "foxglove.FrameTransform",
    "foxglove.JointStates",
    "foxglove.Log",
}
# Every key of shared/CONTRACT.md, "Mapping a cell's own log".
FRAME_KEYS = {"world", "tcp", "fixture"}
CHANNEL_KEYS = {
    "topic",
    "schema",
    "role",
    "text",
    "pattern",
    "event",
    "part_id",
    "program_id",
    "fixture_id",
    "job_id",
    "start",
    "end",
    "feature_id",
    "point",
    "unit",
    "frame",
    "sigma",
    "time",
}
PROGRAM_KEYS = {"features", "features_file"}


@pytest.fixture(scope="module")
def shift() -> Shift:
    # Three jobs, so both programs run; slower streams keep the test quick.
    return simulate_shift(SimConfig(n_parts=24, seed=7, tcp_rate_hz=100.0, joint_rate_hz=50.0))


def rapid(
    module: str, program_id: str, waypoints: Sequence[Mapping[str, Any]], header: Sequence[str]
) -> str:
    """posetrail.controllers.write_rapid as a posetrail.sim.cell.RapidWriter."""
    return write_rapid(module, program_id, [Waypoint(**w) for w in waypoints], header)


@pytest.fixture(scope="module")
def logs(shift: Shift, tmp_path_factory: pytest.TempPathFactory) -> dict[str, CellLog]:
    root = tmp_path_factory.mktemp("cell")
    return {
        enc: write_cell_log(shift, root / enc, enc, rapid=rapid)
        for enc in ("ros2", "rosbag2", "json")
    }


def _read_mcap_ros2(path: Path) -> Iterator[Msg]:
    with path.open("rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            assert schema is not None
            yield channel.topic, schema.name, message.log_time, decoded


def _read_bag(path: Path) -> Iterator[Msg]:
    with AnyReader([path]) as reader:
        for conn, t, raw in reader.messages():
            yield conn.topic, conn.msgtype, t, reader.deserialize(raw, conn.msgtype)


def _read_json(path: Path) -> Iterator[Msg]:
    with path.open("rb") as fh:
        reader = make_reader(fh)
        for schema, channel, message in reader.iter_messages():
            assert schema is not None and channel.message_encoding == "json"
            yield channel.topic, schema.name, message.log_time, json.loads(message.data)


_READ_CACHE: dict[Path, list[Msg]] = {}


def _messages(log: CellLog) -> list[Msg]:
    """Every message of the log, in file order (decoded once per log)."""
    if log.log_path not in _READ_CACHE:
        read = {"ros2": _read_mcap_ros2, "rosbag2": _read_bag, "json": _read_json}[log.encoding]
        _READ_CACHE[log.log_path] = list(read(log.log_path))
    return _READ_CACHE[log.log_path]


# (parent, child) -> (log times, translations m, quaternions xyzw)
Links = dict[tuple[str, str], tuple[list[int], list[list[float]], list[list[float]]]]


def _links(msgs: list[Msg], json_form: bool) -> Links:
    links: Links = {}

    def add(t: int, parent: str, child: str, tr: Any, rot: Any, get: Any) -> None:
        times, trs, rots = links.setdefault((parent, child), ([], [], []))
        times.append(t)
        trs.append([get(tr, k) for k in "xyz"])
        rots.append([get(rot, k) for k in "xyzw"])

    for _, schema, t, m in msgs:
        if json_form and schema == "foxglove.FrameTransform":
            get = dict.__getitem__
            add(t, m["parent_frame_id"], m["child_frame_id"], m["translation"], m["rotation"], get)
        elif not json_form and schema == "tf2_msgs/msg/TFMessage":
            for ts in m.transforms:
                tf = ts.transform
                add(t, ts.header.frame_id, ts.child_frame_id, tf.translation, tf.rotation, getattr)
    return links


def _compose(links: Links) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """base_link → tool0 at the samples of link_a → flange: (times, p mm, q xyzw)."""
    t_a, p_a, q_a = links[("base_link", "link_a")]
    t_f, p_f, q_f = links[("link_a", "flange")]
    (_, p_tool, q_tool) = links[("flange", "tool0")]
    assert t_a == t_f  # both moving links in every TF sample
    r_a, r_f, r_t = Rotation.from_quat(q_a), Rotation.from_quat(q_f), Rotation.from_quat(q_tool)
    p = np.asarray(p_a) + r_a.apply(np.asarray(p_f) + r_f.apply(np.asarray(p_tool[0])))
    q = (r_a * r_f * r_t[0]).as_quat()
    return np.asarray(t_f), p * 1000.0, q


def _native_tcp(shift: Shift) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    tcp = shift.tables[Role.TCP_POSE]
    col = tcp.column
    p = np.stack([col(f"{k}_mm").to_numpy() for k in "xyz"], axis=1)
    q = np.stack([col(k).to_numpy() for k in ("qx", "qy", "qz", "qw")], axis=1)
    return col("log_time_ns").to_numpy(), p, q


@pytest.mark.parametrize("encoding", ["ros2", "rosbag2", "json"])
def test_schemas_are_the_cells_own(logs: dict[str, CellLog], encoding: str) -> None:
    msgs = _messages(logs[encoding])
    schemas = {s for _, s, _, _ in msgs}
    assert schemas == (JSON_SCHEMAS if encoding == "json" else ROS2_SCHEMAS)
    assert not any(s.startswith(("posetrail", "posetrail_msgs")) for s in schemas)
    assert "geometry_msgs/msg/PoseStamped" not in schemas
    topics = {t for t, _, _, _ in msgs}
    assert {"/tf", "/tf_static", "/cell/part", "/joint_states"} <= topics
    assert ("/rosout" if encoding != "json" else "/log") in topics
    times = [t for _, _, t, _ in msgs]
    assert times == sorted(times)


@pytest.mark.parametrize("encoding", ["ros2", "rosbag2", "json"])
def test_tf_tree_composes_to_the_native_tcp(
    shift: Shift, logs: dict[str, CellLog], encoding: str
) -> None:
    msgs = _messages(logs[encoding])
    links = _links(msgs, encoding == "json")
    static = {k for k, (t, _, _) in links.items() if len(t) == 1}
    assert {("base_link", "fixture_FX-01"), ("base_link", "fixture_FX-02")} <= static
    assert {("flange", "tool0"), ("base_link", "workpiece")} <= static
    assert len(links[("map", "odom")][0]) > 1  # an unrelated moving tree beside the cell's
    # Written once at the start: one TFMessage, or one FrameTransform per link.
    n_static = len([m for m in msgs if m[0] == "/tf_static"])
    assert n_static == (4 if encoding == "json" else 1)
    t, p, q = _compose(links)
    t_n, p_n, q_n = _native_tcp(shift)
    np.testing.assert_array_equal(t, t_n)
    assert np.max(np.abs(p - p_n)) < 1e-9
    sign = np.sign(np.sum(q * q_n, axis=1))[:, None]
    assert np.max(np.abs(q * sign - q_n)) < 1e-12


def _fixture_poses(links: Links) -> dict[str, tuple[Rotation, np.ndarray]]:
    out = {}
    for (parent, child), (_, p, q) in links.items():
        if parent == "base_link" and child.startswith("fixture_"):
            out[child] = (Rotation.from_quat(q[0]), np.asarray(p[0]) * 1000.0)
    return out


@pytest.mark.parametrize("encoding", ["ros2", "rosbag2", "json"])
def test_probe_points_are_the_native_measurements(
    shift: Shift, logs: dict[str, CellLog], encoding: str
) -> None:
    msgs = _messages(logs[encoding])
    fe = shift.tables[Role.FEATURE]
    measured = np.stack([fe.column(f"measured_{k}_mm").to_numpy() for k in "xyz"], axis=1)
    fixture_of = {r["part_id"]: r["fixture_id"] for r in shift.tables[Role.PART_EVENT].to_pylist()}
    probes = [(t, m) for topic, _, t, m in msgs if topic.startswith("/cell/probe")]
    assert [t for t, _ in probes] == fe.column("log_time_ns").to_pylist()
    got = []
    if encoding == "json":
        for _, m in probes:
            got.append([m["p"][k] for k in "xyz"])
        ids = [(m["serial"], m["id"]) for _, m in probes]
        sigma = [m["sigma"] for _, m in probes]
        stamps = [m["stamp"]["sec"] * 10**9 + m["stamp"]["nsec"] for _, m in probes]
    else:
        poses = _fixture_poses(_links(msgs, json_form=False))
        for _, m in probes:
            assert m.header.frame_id == "base_link"
            rot, trans = poses[f"fixture_{fixture_of[m.serial]}"]
            p_w_mm = np.array([m.position.x, m.position.y, m.position.z]) * 1000.0
            got.append(rot.inv().apply(p_w_mm - trans))
        ids = [(m.serial, m.feature) for _, m in probes]
        sigma = [m.sigma * 1000.0 for _, m in probes]
        stamps = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for _, m in probes]
    assert np.max(np.abs(np.asarray(got) - measured)) < 1e-9
    native_ids = zip(
        fe.column("part_id").to_pylist(), fe.column("feature_id").to_pylist(), strict=True
    )
    assert ids == list(native_ids)
    np.testing.assert_allclose(sigma, fe.column("sigma_mm").to_pylist(), rtol=1e-12)
    assert stamps == fe.column("stamp_ns").to_pylist()


def _config(log: CellLog) -> dict[str, Any]:
    with log.config_path.open("rb") as fh:
        return tomllib.load(fh)


@pytest.mark.parametrize("encoding", ["ros2", "rosbag2", "json"])
def test_part_events_parse_with_the_mapping(
    shift: Shift, logs: dict[str, CellLog], encoding: str
) -> None:
    log = logs[encoding]
    cfg = _config(log)
    (entry,) = [c for c in cfg["channels"] if c["role"] == "part_event"]
    events = [(t, m) for topic, _, t, m in _messages(log) if topic == entry["topic"]]
    native = shift.tables[Role.PART_EVENT].to_pylist()
    assert [t for t, _ in events] == [r["log_time_ns"] for r in native]
    for (_, m), r in zip(events, native, strict=True):
        if encoding == "json":
            fields = {k: m[entry[k]] for k in ("event", "part_id", "program_id", "fixture_id")}
            fields["job_id"] = m[entry["job_id"]]
            word = fields.pop("event")
            fields["event"] = "start" if word in entry["start"] else "end"
            assert word in entry["start"] + entry["end"]
        else:
            match = re.match(entry["pattern"], getattr(m, entry["text"]))
            assert match is not None
            fields = {k: v for k, v in match.groupdict().items() if v is not None}
            fields["event"] = fields["event"].lower()
        if r["event"] == "end" and encoding != "json":
            # An end event names only its part; the rest comes from its start.
            assert fields == {"event": "end", "part_id": r["part_id"]}
        else:
            assert fields == {
                k: r[k] for k in ("event", "part_id", "program_id", "fixture_id", "job_id")
            }


@pytest.mark.parametrize("encoding", ["ros2", "rosbag2", "json"])
def test_mapping_has_the_contracts_keys(
    shift: Shift, logs: dict[str, CellLog], encoding: str
) -> None:
    log = logs[encoding]
    assert log.config_path == log.log_path.parent / "posetrail.toml"
    cfg = _config(log)
    assert set(cfg) == {"frames", "channels", "programs"}
    assert cfg["frames"] == {
        "world": "base_link",
        "tcp": "tool0",
        "fixture": "fixture_{fixture_id}",
    }
    assert set(cfg["frames"]) == FRAME_KEYS
    roles = sorted(c["role"] for c in cfg["channels"])
    assert roles == ["feature", "part_event"]
    for c in cfg["channels"]:
        assert set(c) <= CHANNEL_KEYS, set(c) - CHANNEL_KEYS
    (feature,) = [c for c in cfg["channels"] if c["role"] == "feature"]
    if encoding == "json":
        assert (feature["unit"], feature["frame"]) == ("mm", "fixture_{fixture_id}")
    else:
        assert (feature["unit"], feature["frame"]) == ("m", "base_link")

    # Nominal geometry: inline for the first program, a CSV beside the log for the other.
    fe = shift.tables[Role.FEATURE].to_pylist()
    program_of = {r["part_id"]: r["program_id"] for r in shift.tables[Role.PART_EVENT].to_pylist()}
    expected: dict[str, dict[str, list[float]]] = {}
    for r in fe:
        point = [r[f"nominal_{k}_mm"] for k in "xyz"]
        expected.setdefault(program_of[r["part_id"]], {})[r["feature_id"]] = point
    programs = cfg["programs"]
    assert set(programs) == set(expected) == {"PRG-BRACKET-A", "PRG-COVER-B"}
    got: dict[str, dict[str, list[float]]] = {}
    for pid, prog in programs.items():
        assert set(prog) <= PROGRAM_KEYS and len(prog) == 1
        if "features" in prog:
            got[pid] = {f: v["point"] for f, v in prog["features"].items()}
            assert all(set(v) == {"point"} for v in prog["features"].values())
        else:
            csv = log.config_path.parent / prog["features_file"]
            assert csv in log.features_paths
            lines = csv.read_text().splitlines()
            assert lines[0] == "feature_id,x_mm,y_mm,z_mm"
            got[pid] = {ln.split(",")[0]: [float(v) for v in ln.split(",")[1:]] for ln in lines[1:]}
    assert "features" in programs["PRG-BRACKET-A"]
    assert programs["PRG-COVER-B"] == {"features_file": "PRG-COVER-B.csv"}
    assert got == expected


@pytest.mark.parametrize("encoding", ["ros2", "rosbag2", "json"])
def test_rapid_modules_hold_the_first_program_versions(
    shift: Shift, logs: dict[str, CellLog], encoding: str
) -> None:
    log = logs[encoding]
    assert len(log.program_paths) == 2
    pr = shift.tables[Role.PROGRAM].to_pylist()
    versions: dict[str, set[int]] = {}
    for r in pr:
        versions.setdefault(r["program_id"], set()).add(r["log_time_ns"])
    relogged = tuple(sorted(pid for pid, v in versions.items() if len(v) > 1))
    assert log.relogged_programs == relogged and len(relogged) == 1  # the sim re-logs one
    loaded = load_program_files(log.program_paths).table  # as --program reads them
    assert set(loaded.column("program_id").to_pylist()) == set(versions)
    for path in log.program_paths:
        assert path.parent == log.log_path.parent and path.suffix == ".mod"
        (prog,) = parse_rapid(path.read_text(), str(path))
        rows = [r for r in pr if r["program_id"] == prog.program_id]
        first = [r for r in rows if r["log_time_ns"] == rows[0]["log_time_ns"]]
        assert len(prog.waypoints) == len(first)
        for wp, r in zip(prog.waypoints, first, strict=True):
            assert wp.motion == r["motion"]
            assert max(abs(getattr(wp, k) - r[k]) for k in ("x_mm", "y_mm", "z_mm")) < 1e-9
            assert (
                max(
                    abs(a - r[k])
                    for a, k in zip(wp.quat_wxyz, ("qw", "qx", "qy", "qz"), strict=True)
                )
                < 1e-11
            )
            assert (wp.speed_mm_s, wp.laser_power_w) == (r["speed_mm_s"], r["laser_power_w"])


def test_joint_states_are_the_native_ones(shift: Shift, logs: dict[str, CellLog]) -> None:
    js = shift.tables[Role.JOINT_STATE]
    msgs = [m for topic, _, _, m in _messages(logs["ros2"]) if topic == "/joint_states"]
    assert len(msgs) * 6 == js.num_rows
    pos = np.concatenate([np.asarray(m.position) for m in msgs])
    np.testing.assert_array_equal(pos, js.column("position").to_numpy())


def test_deterministic_and_relog_free(tmp_path: Path) -> None:
    cfg = SimConfig(n_parts=3, seed=11, relog_program=False)
    # without a writer given, controllers.write_rapid writes one module per program
    default = write_cell_log(simulate_shift(cfg), tmp_path / "n", "ros2").program_paths
    assert [p.suffix for p in default] == [".mod"] * 2
    assert load_program_files(list(default)).table.num_rows > 0
    a = write_cell_log(simulate_shift(cfg), tmp_path / "a", "ros2")
    b = write_cell_log(simulate_shift(cfg), tmp_path / "b", "ros2")
    assert a.log_path.read_bytes() == b.log_path.read_bytes()
    assert a.config_path.read_text() == b.config_path.read_text()
    assert a.relogged_programs == ()
    j = write_cell_log(simulate_shift(cfg), tmp_path / "j", "json")
    k = write_cell_log(simulate_shift(cfg), tmp_path / "k", "json")
    assert j.log_path.read_bytes() == k.log_path.read_bytes()


def test_rosbag2_directory_is_a_plain_bag(logs: dict[str, CellLog]) -> None:
    bag = logs["rosbag2"].log_path
    assert bag.is_dir()
    assert sorted(p.name for p in bag.iterdir()) == ["cell.mcap", "metadata.yaml"]
    assert not [p for p in bag.parent.iterdir() if p.name.startswith(".")]


def test_unknown_encoding(shift: Shift, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="unknown encoding"):
        write_cell_log(shift, tmp_path, "protobuf")  # type: ignore[arg-type]

"""Decoding in batches: ``ingest.reader`` decodes a channel's messages of many chunks in
one call (``BATCH_MESSAGES`` / ``BATCH_BYTES``, a segment decision, the end of the file).
The segments (their cuts and every table) and the account must be those of decoding
every chunk as it comes, which ``BATCH_MESSAGES = 1`` brings back."""

from __future__ import annotations

import random
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from mcap_ros2._dynamic import serialize_dynamic
from mcap_ros2.writer import Writer as Ros2Writer

import ingest.reader as reader
from ingest import wellknown as wk
from ingest.decode import decode_channel
from ingest.mapping import LogMapping
from ingest.reader import FileReport, LogReader, merge_pieces
from ingest.schema import Role
from ingest.writer import write_log
from posetrail.config import load_settings
from posetrail.sim import SimConfig, simulate_shift
from posetrail.sim.cell import write_cell_log

T0 = 1_765_000_000 * 1_000_000_000
Segments = list[dict[Role, pa.Table]]

# (BATCH_MESSAGES, BATCH_BYTES): every chunk decoded as it comes (the reference), a
# batch of a few chunks, and a batch as long as a segment decision allows.
OFF = (1, 1)
SMALL = (400, 1 << 30)
WHOLE = (10**9, 1 << 40)


def _read(
    monkeypatch: pytest.MonkeyPatch,
    path: Path,
    batch: tuple[int, int],
    rows: int | None,
    mapping: LogMapping | None = None,
) -> tuple[Segments, FileReport, int]:
    """The segments and report of one read, and how many decode calls it made."""
    calls = 0
    real = reader.decode_channel

    def counted(*a: object, **k: object) -> object:
        nonlocal calls
        calls += 1
        return real(*a, **k)  # type: ignore[arg-type]

    with monkeypatch.context() as m:
        m.setattr(reader, "BATCH_MESSAGES", batch[0])
        m.setattr(reader, "BATCH_BYTES", batch[1])
        m.setattr(reader, "decode_channel", counted)
        r = LogReader(path, segment_rows=rows, mapping=mapping, sha256="x")
        segments = list(r.segments())
    assert r.report is not None
    return segments, r.report, calls


def _assert_same(got: tuple[Segments, FileReport, int], want: tuple[Segments, FileReport, int]):
    segs, report, _ = got
    ref, ref_report, _ = want
    assert len(segs) == len(ref)
    for i, (a, b) in enumerate(zip(segs, ref, strict=True)):
        assert a.keys() == b.keys()
        for role in b:
            assert a[role].schema.equals(b[role].schema), (i, role)
            assert a[role].equals(b[role]), (i, role)  # rows, values and their order
    assert report == ref_report  # counts, reasons in their order, slow paths, problems


def _chunks(path: Path) -> int:
    with path.open("rb") as fh:
        return sum(1 for _ in make_reader(fh).get_summary().chunk_indexes)  # type: ignore[union-attr]


@pytest.fixture(scope="module")
def shift_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A simulated shift in small chunks: part events, features and programs spread
    thinly over them, as in a long log."""
    shift = simulate_shift(SimConfig(n_parts=14, seed=11))
    path = tmp_path_factory.mktemp("batches") / "shift.mcap"
    return write_log(shift.tables, path, "ros2", chunk_size=24_000)


@pytest.mark.parametrize("rows", [None, 1_500, 9_000])
def test_batches_give_the_segments_and_account_of_chunk_by_chunk(
    monkeypatch: pytest.MonkeyPatch, shift_log: Path, rows: int | None
) -> None:
    assert _chunks(shift_log) > 40
    ref = _read(monkeypatch, shift_log, OFF, rows)
    small = _read(monkeypatch, shift_log, SMALL, rows)
    _assert_same(small, ref)
    whole = _read(monkeypatch, shift_log, WHOLE, rows)
    _assert_same(whole, ref)
    assert whole[2] <= small[2] < ref[2]  # batches did happen: fewer decode calls
    if rows is None or rows > 50_000:  # (a short segment's cut decodes every chunk)
        assert whole[2] < ref[2] / 3
    if rows is not None and rows < 10_000:
        assert len(ref[0]) > 3  # cuts were decided along the way


def _hostile_tables(n_parts: int, seed: int) -> dict[Role, pa.Table]:
    """A shift with damaged values here and there: lost messages on several channels,
    two reasons of the same count on one channel whose first ones come in separate
    chunks, in the opposite order to the one the columnar decoder counts them in."""
    tables = dict(simulate_shift(SimConfig(n_parts=n_parts, seed=seed)).tables)

    def spoil(role: Role, column: str, rows: list[int], value: object) -> None:
        t = tables[role]
        values = t.column(column).to_pylist()
        for i in rows:
            values[i] = value
        k = t.schema.get_field_index(column)
        tables[role] = t.set_column(k, t.schema.field(k), pa.array(values, t.schema.field(k).type))

    n_tcp = tables[Role.TCP_POSE].num_rows
    spoil(Role.TCP_POSE, "qw", [n_tcp // 10, n_tcp // 2], 3.0)  # not a unit quaternion ...
    spoil(Role.TCP_POSE, "x_mm", [n_tcp // 3, (4 * n_tcp) // 5], float("nan"))  # ... later
    n_js = tables[Role.JOINT_STATE].num_rows
    spoil(Role.JOINT_STATE, "position", [n_js // 4, n_js // 4 + 1, (3 * n_js) // 4], np.inf)
    n_ev = tables[Role.PART_EVENT].num_rows
    spoil(Role.PART_EVENT, "part_id", [n_ev // 3], "")
    spoil(Role.PART_EVENT, "event", [n_ev // 2], "paused")
    n_ft = tables[Role.FEATURE].num_rows
    spoil(Role.FEATURE, "sigma_mm", [1, n_ft // 2], -1.0)
    return tables


def _rewrite(src: Path, dst: Path, seed: int) -> int:
    """``src`` message for message, a few payloads cut short or bit-flipped (undecodable
    or irregular: the per-message decoder's work), in small chunks."""
    rng = random.Random(seed)
    spoiled = 0
    with src.open("rb") as fin, dst.open("wb") as fout:
        w = McapWriter(fout, chunk_size=16_000, compression=CompressionType.ZSTD)
        w.start()
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        for schema, channel, message in make_reader(fin).iter_messages():
            assert schema is not None
            if schema.id not in schemas:
                schemas[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = w.register_channel(
                    channel.topic, channel.message_encoding, schemas[schema.id], channel.metadata
                )
            data = message.data
            if rng.random() < 0.004:
                spoiled += 1
                if rng.random() < 0.5:
                    data = data[: rng.randrange(len(data))]
                else:
                    b = bytearray(data)
                    b[rng.randrange(4, len(b))] ^= 1 << rng.randrange(8)
                    data = bytes(b)
            w.add_message(channels[channel.id], message.log_time, data, message.publish_time)
        w.finish()
    return spoiled


@pytest.fixture(scope="module")
def damaged_logs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("damaged")
    clean = write_log(_hostile_tables(10, 4), root / "values.mcap", "ros2", chunk_size=20_000)
    out = {"values": clean}
    assert _rewrite(clean, root / "bytes.mcap", 9) > 10
    out["bytes"] = root / "bytes.mcap"
    data = bytearray(clean.read_bytes())
    out["truncated"] = root / "truncated.mcap"
    out["truncated"].write_bytes(bytes(data[: int(len(data) * 0.63)]))
    plain = write_log(
        _hostile_tables(6, 8), root / "plain.mcap", "ros2", chunk_size=20_000, compression="none"
    )
    data = bytearray(plain.read_bytes())
    for at in (len(data) // 3, (2 * len(data)) // 3):  # inside two chunks: their CRCs fail
        data[at : at + 24] = bytes(b ^ 0x5A for b in data[at : at + 24])
    out["bad_chunks"] = root / "bad_chunks.mcap"
    out["bad_chunks"].write_bytes(bytes(data))
    return out


@pytest.mark.parametrize("name", ["values", "bytes", "truncated", "bad_chunks"])
def test_damaged_logs_account_the_same_in_batches(
    monkeypatch: pytest.MonkeyPatch, damaged_logs: dict[str, Path], name: str
) -> None:
    """In segments (whose cuts decode what waits, damaged or not) and to the end."""
    path, rows = damaged_logs[name], 2_000
    ref = _read(monkeypatch, path, OFF, rows)
    assert ref[1].messages_lost > 0
    if name in ("truncated", "bad_chunks"):
        assert ref[1].truncated or ref[1].damaged
    for batch in (SMALL, WHOLE):
        _assert_same(_read(monkeypatch, path, batch, rows), ref)


def test_reasons_keep_the_order_they_first_came_in(
    monkeypatch: pytest.MonkeyPatch, damaged_logs: dict[str, Path]
) -> None:
    """Two TCP reasons of one count: the quaternion one came first (an earlier chunk),
    the columnar decoder counts non-finite coordinates first: a batch holding both
    must not swap them in the report."""
    _, report, _ = _read(monkeypatch, damaged_logs["values"], WHOLE, None)
    (tcp,) = [t for t in report.topics if t.role is Role.TCP_POSE]
    assert tcp.reasons == (
        ("orientation is not a unit quaternion", 2),
        ("non-finite coordinates", 2),
    )


def _pair_log(path: Path) -> Path:
    """Two JointState channels (left and right arm) and two TCP channels stamped alike,
    the right arm's messages written first at each time (but the first), in small chunks:
    a chunk often ends between the two arms' messages of one time."""
    joint_def = wk.ROS2_MSGDEFS["sensor_msgs/msg/JointState"]
    pose_def = wk.ROS2_MSGDEFS["geometry_msgs/msg/PoseStamped"]
    ev_def = wk.ROS2_MSGDEFS["posetrail_msgs/msg/PartEvent"]
    with path.open("wb") as fh:
        w = Ros2Writer(fh, chunk_size=3_000, compression=CompressionType.ZSTD)
        js = w.register_msgdef("sensor_msgs/msg/JointState", joint_def)
        ps = w.register_msgdef("geometry_msgs/msg/PoseStamped", pose_def)
        ev = w.register_msgdef("posetrail_msgs/msg/PartEvent", ev_def)
        rng = np.random.default_rng(5)

        def stamp(t: int) -> dict[str, int]:
            return {"sec": t // 1_000_000_000, "nanosec": t % 1_000_000_000}

        for k in range(500):
            t = T0 + k * 4_000_000
            if k % 50 == 0:
                event = "start" if k % 100 == 0 else "end"
                msg = {
                    "stamp": stamp(t),
                    "part_id": f"SN-{k // 100}",
                    "job_id": "J",
                    "program_id": "P",
                    "fixture_id": "FX",
                    "event": event,
                }
                w.write_message("/cell/part_events", ev, msg, log_time=t, publish_time=t)
            # left's channels come first (the lower ids), then right's message of each
            # time is written first
            for arm in ("left", "right") if k == 0 else ("right", "left"):
                names = [f"{arm}_{j}" for j in range(rng.integers(1, 7))]
                q = rng.normal(size=4)
                q /= np.linalg.norm(q)
                joints = {
                    "header": {"stamp": stamp(t), "frame_id": arm},
                    "name": names,
                    "position": rng.normal(size=len(names)).tolist(),
                    "velocity": [] if k % 7 == 0 else rng.normal(size=len(names)).tolist(),
                    "effort": [],
                }
                pose = {
                    "header": {"stamp": stamp(t), "frame_id": "base"},
                    "pose": {
                        "position": dict(zip("xyz", rng.normal(size=3).tolist(), strict=True)),
                        "orientation": dict(zip("xyzw", q.tolist(), strict=True)),
                    },
                }
                w.write_message(f"/{arm}/joint_states", js, joints, log_time=t, publish_time=t)
                w.write_message(f"/{arm}/tcp_pose", ps, pose, log_time=t, publish_time=t)
        w.finish()
    return path


@pytest.fixture(scope="module")
def pair_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _pair_log(tmp_path_factory.mktemp("pair") / "pair.mcap")


@pytest.mark.parametrize("rows", [None, 700])
def test_two_channels_of_one_role_keep_their_row_order(
    monkeypatch: pytest.MonkeyPatch, pair_log: Path, rows: int | None
) -> None:
    """Rows of one log time from two channels come in the order the chunks brought their
    tables (the sort is stable): batches must not gather one channel's ahead."""
    path = pair_log
    ref = _read(monkeypatch, path, OFF, rows)
    joints = pa.concat_tables([s[Role.JOINT_STATE] for s in ref[0]])
    times = joints.column("log_time_ns").to_numpy()
    topics = np.asarray(joints.column("topic").to_pylist())
    tie = (times[1:] == times[:-1]) & (topics[1:] != topics[:-1])
    assert tie.any()
    for batch in (SMALL, WHOLE):
        _assert_same(_read(monkeypatch, path, batch, rows), ref)


@pytest.fixture(scope="module")
def cell_log(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, LogMapping | None]:
    shift = simulate_shift(SimConfig(n_parts=16, seed=3, relog_program=False))
    cell = write_cell_log(shift, tmp_path_factory.mktemp("cell") / "ros2", "ros2")
    return cell.log_path, load_settings(cell.config_path).mapping


@pytest.mark.parametrize("rows", [None, 20_000])
def test_mapped_log_with_tf_reads_the_same_in_batches(
    monkeypatch: pytest.MonkeyPatch, cell_log: tuple[Path, LogMapping | None], rows: int | None
) -> None:
    """A cell's own log through its mapping: TCP composed from /tf, mapped probe results
    and String part events (their decoder keeps state across calls)."""
    path, mapping = cell_log
    ref = _read(monkeypatch, path, OFF, rows, mapping)
    assert ref[0][-1][Role.TCP_POSE].num_rows or len(ref[0]) > 1
    for batch in (SMALL, WHOLE):
        _assert_same(_read(monkeypatch, path, batch, rows, mapping), ref)


@pytest.mark.parametrize("encoding", ["json", "protobuf"])
def test_json_and_protobuf_logs_read_the_same_in_batches(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, encoding: str
) -> None:
    shift = simulate_shift(SimConfig(n_parts=4, seed=6))
    path = write_log(shift.tables, tmp_path / f"{encoding}.mcap", encoding, chunk_size=30_000)
    for rows in (None, 3_000):
        ref = _read(monkeypatch, path, OFF, rows)
        for batch in (SMALL, WHOLE):
            _assert_same(_read(monkeypatch, path, batch, rows), ref)


# ------------------------------------------------------------- merged pieces, directly
_POSE = serialize_dynamic(
    "geometry_msgs/msg/PoseStamped", wk.ROS2_MSGDEFS["geometry_msgs/msg/PoseStamped"]
)["geometry_msgs/msg/PoseStamped"]
_JOINTS = serialize_dynamic(
    "sensor_msgs/msg/JointState", wk.ROS2_MSGDEFS["sensor_msgs/msg/JointState"]
)["sensor_msgs/msg/JointState"]
_EVENT = serialize_dynamic(
    "posetrail_msgs/msg/PartEvent", wk.ROS2_MSGDEFS["posetrail_msgs/msg/PartEvent"]
)["posetrail_msgs/msg/PartEvent"]


def _payloads(role: Role, rng: random.Random, n: int) -> Iterator[bytes]:
    for i in range(n):
        stamp = {"sec": 1_765_000_000 + i, "nanosec": rng.randrange(10**9)}
        if role is Role.TCP_POSE:
            frame = rng.choice(["base", "base", "wörld", "b" * rng.randrange(9)])
            q = [rng.choice([0.0, 0.5, 1.0]) for _ in range(4)]
            msg = {
                "header": {"stamp": stamp, "frame_id": frame},
                "pose": {
                    "position": {"x": rng.random(), "y": float("nan") if i % 37 == 5 else 1.0},
                    "orientation": dict(zip("xyzw", q, strict=True)),
                },
            }
            data = _POSE(msg)
        elif role is Role.JOINT_STATE:
            k = rng.choice([6, 6, 6, 2, 0])
            names = [rng.choice(["j1", "j2", "joint_3", "ä"]) for _ in range(k)]
            msg = {
                "header": {"stamp": stamp, "frame_id": "arm"},
                "name": names,
                "position": [rng.choice([0.1, 2.0, float("inf")]) for _ in range(k)],
                "velocity": [0.0] * rng.choice([k, 0]),
                "effort": [1.0] * rng.choice([k, 1]),
            }
            data = _JOINTS(msg)
        else:
            msg = {
                "stamp": stamp,
                "part_id": rng.choice(["SN-1", "", "SN-ü"]),
                "job_id": "J",
                "program_id": "P",
                "fixture_id": "F",
                "event": rng.choice(["start", "end", "paused"]),
            }
            data = _EVENT(msg)
        roll = rng.random()
        if roll < 0.1:  # cut short
            data = data[: rng.randrange(len(data) + 1)]
        elif roll < 0.2:  # a flipped bit
            b = bytearray(data)
            b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
            data = bytes(b)
        yield bytes(data)


def _piece(payloads: list[bytes], rng: random.Random) -> reader.Piece:
    """The payloads laid in one buffer with gaps of other bytes between them (as a
    chunk's other records sit between one channel's messages)."""
    out = bytearray(rng.randbytes(rng.randrange(40)))
    starts, lengths = [], []
    for p in payloads:
        starts.append(len(out))
        lengths.append(len(p))
        out += p + rng.randbytes(rng.randrange(60))
    t = np.arange(len(payloads), dtype=np.int64) + T0
    return (
        np.frombuffer(bytes(out), np.uint8),
        np.asarray(starts, np.int64),
        np.asarray(lengths, np.int64),
        t,
    )


_ROLES = {
    Role.TCP_POSE: "geometry_msgs/msg/PoseStamped",
    Role.JOINT_STATE: "sensor_msgs/msg/JointState",
    Role.PART_EVENT: "posetrail_msgs/msg/PartEvent",
}


@pytest.mark.parametrize("few", [0, 10**9])  # merge_pieces with numpy, or a slice each
@pytest.mark.parametrize("seed", range(12))
@pytest.mark.parametrize("role", list(_ROLES))
def test_a_merged_piece_decodes_as_its_pieces(
    monkeypatch: pytest.MonkeyPatch, role: Role, seed: int, few: int
) -> None:
    """Hostile payloads in pieces: the merged piece gives the pieces' rows, reasons and
    slow-path count (a piece its columnar decoder refuses sends the batch piece by
    piece, as before)."""
    monkeypatch.setattr(reader, "_FEW", few)
    rng = random.Random(seed * 7 + len(role.value))
    pieces = [_piece(list(_payloads(role, rng, rng.randrange(0, 40))), rng) for _ in range(5)]
    name = _ROLES[role]
    data = wk.ROS2_MSGDEFS[name].encode()
    args = (role, wk.ENCODING_CDR, name, data, "/t")
    ref = decode_channel(*args, pieces)
    merged = merge_pieces(pieces)
    assert merged[1].size == sum(p[1].size for p in pieces)
    got = decode_channel(*args, pieces, merged=merged)
    assert got.table.equals(ref.table)
    assert dict(got.lost) == dict(ref.lost)
    assert got.slow == ref.slow

"""JointState by layout against the lockstep walker, on logs written by mcap_ros2: the
same rows, row-to-message map, reasons and irregular messages, whatever mixes of layouts
a piece holds (names, frame ids, empty or short velocity/effort, NaN, more layouts than
templates, payloads no writer produces)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from ingest import wellknown as wk
from ingest.cdr_joints import _MAX_LAYOUTS, cdr_joint_state_by_layout
from ingest.columnar import cdr_joint_state
from ingest.walk import scan
from tests.ingest.test_fastpaths import TOPIC, _compare, _ros2, _stamp

NAME = "sensor_msgs/msg/JointState"


def _msg(i: int, names: list[str], frame: str = "base") -> dict[str, object]:
    n = len(names)
    return {
        "header": {"stamp": _stamp(i), "frame_id": frame},
        "name": names,
        "position": [0.01 * i + k for k in range(n)],
        "velocity": [0.1 * k for k in range(n)],
        "effort": [1.5 * k for k in range(n)],
    }


def _check_pieces(path: Path) -> int:
    """Every piece decoded both ways, identically; returns the pieces compared."""
    raw = scan(path)
    (buf,) = raw.channels.values()
    for piece in buf.pieces:
        a, b = cdr_joint_state(piece, TOPIC), cdr_joint_state_by_layout(piece, TOPIC)
        assert b.table.equals(a.table)
        assert np.array_equal(a.row_msg, b.row_msg)
        assert a.lost == b.lost
        assert np.array_equal(a.irregular, b.irregular)
    return len(buf.pieces)


@pytest.mark.parametrize("layouts", [1, 3, _MAX_LAYOUTS + 3])
def test_layout_mixes_match_the_walker(tmp_path: Path, layouts: int) -> None:
    shapes = [[f"joint_{k}" for k in range(1, 7 + j)] for j in range(layouts)]
    frames = ["base", "", "böse_frame"]
    msgs = [_msg(i, shapes[(i // 3) % layouts], frames[(i // 7) % len(frames)]) for i in range(700)]
    msgs[10]["position"][1] = math.nan  # lost in either path
    msgs[11]["velocity"] = []  # nulls
    msgs[12]["effort"] = [1.0]  # short: nulls
    msgs[13]["position"] = [0.0]  # fewer positions than names: per message
    msgs[14]["name"], msgs[14]["position"] = [], []  # no joints, no rows
    msgs[15]["velocity"] = [math.inf] * len(msgs[15]["name"])  # kept
    path = tmp_path / "joints.mcap"
    _ros2(path, NAME, msgs, raw=[b"\x00\x01\x00\x00" + b"\x07" * 40, b"\x00\x01"])
    assert _check_pieces(path) > 1
    _compare(path)  # through decode_channel, against the per-message decoder


def test_all_empty_velocity_and_effort(tmp_path: Path) -> None:
    names = [f"j{k}" for k in range(6)]
    msgs = []
    for i in range(300):
        m = _msg(i, names)
        m["velocity"], m["effort"] = [], []
        msgs.append(m)
    path = tmp_path / "empty.mcap"
    _ros2(path, NAME, msgs)
    _check_pieces(path)
    assert _compare(path) == {TOPIC: 0}


def test_simulated_joint_states(tmp_path: Path) -> None:
    from ingest.writer import write_log
    from tests.ingest.conftest import small_tables

    path = tmp_path / "small.ros2.mcap"
    write_log(small_tables(), path, "ros2")
    raw = scan(path)
    for buf in raw.channels.values():
        schema = raw.schemas[buf.channel.schema_id]
        if wk.role_of(schema.encoding, schema.name) is wk.Role.JOINT_STATE:
            for piece in buf.pieces:
                a = cdr_joint_state(piece, buf.channel.topic)
                b = cdr_joint_state_by_layout(piece, buf.channel.topic)
                assert b.table.equals(a.table) and a.lost == b.lost

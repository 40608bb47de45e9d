"""Hostile messages and schemas in mapped channels are lost with a reason, never a crash.

The payloads of a cell log's mapped channels (the probe's custom message, the string
part events, JSON probe and event objects) are replaced by mutated bytes — random flips,
truncations, a sequence length of 2³¹, JSON nested 100,000 deep — and written again with
the real writer's records. Every message must still be accounted for.
"""

from __future__ import annotations

import json
import random
import struct
from pathlib import Path

import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap.writer import Writer

from ingest.mapping import parse_mapping
from ingest.reader import read_log
from posetrail.sim import SimConfig, simulate_shift
from posetrail.sim.cell import write_cell_log

MAPPED = ("/cell/probe/result", "/cell/part", "/cell/probe")


@pytest.fixture(scope="module")
def cells(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[Path, Path]]:
    root = tmp_path_factory.mktemp("hostile")
    shift = simulate_shift(SimConfig(n_parts=3, seed=2, relog_program=False))
    out = {}
    for enc in ("ros2", "json"):
        cell = write_cell_log(shift, root / enc, enc)
        out[enc] = (cell.log_path, cell.config_path)
    return out


def _hostile(payload: bytes, rng: random.Random, enc: str) -> bytes:
    kind = rng.randrange(5)
    if kind == 0:  # bit flips
        b = bytearray(payload)
        for _ in range(rng.randint(1, 8)):
            b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
        return bytes(b)
    if kind == 1:  # truncated
        return payload[: rng.randrange(len(payload))]
    if kind == 2 and enc == "ros2":  # a length prefix of 2**31 right after the header
        return payload[:4] + struct.pack("<I", 2**31) + payload[8:]
    if kind == 3 and enc == "json":
        return b"[" * 100_000 + b"]" * 100_000
    if kind == 4 and enc == "json":
        value = json.loads(payload)
        key = rng.choice(sorted(value))
        value[key] = rng.choice([None, "x", [1, 2], {"y": 1}, 1e400, -1])
        return json.dumps(value).encode()
    return bytes(rng.randrange(256) for _ in range(rng.randrange(64)))


def _rewrite(src: Path, dst: Path, rng: random.Random, enc: str) -> int:
    """Copy ``src`` to ``dst``, mutating some payloads of the mapped channels."""
    changed = 0
    with src.open("rb") as f, dst.open("wb") as g:
        reader = make_reader(f)
        w = Writer(g)
        w.start()
        summary = reader.get_summary()
        assert summary is not None
        ids: dict[int, int] = {}
        for sid, s in summary.schemas.items():
            ids[sid] = w.register_schema(s.name, s.encoding, s.data)
        chans = {
            cid: w.register_channel(c.topic, c.message_encoding, ids[c.schema_id])
            for cid, c in summary.channels.items()
        }
        for _schema, channel, m in reader.iter_messages():
            data = m.data
            if channel.topic in MAPPED and rng.random() < 0.3:
                data = _hostile(data, rng, enc)
                changed += 1
            w.add_message(chans[channel.id], m.log_time, data, m.publish_time)
        w.finish()
    return changed


@settings(
    max_examples=24, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(seed=st.integers(0, 2**32 - 1), enc=st.sampled_from(["ros2", "json"]))
@example(seed=4541, enc="json")  # a stamp past 2262 once overflowed the int64 column
def test_hostile_payloads_in_mapped_channels(
    cells: dict[str, tuple[Path, Path]], tmp_path: Path, seed: int, enc: str
) -> None:
    import tomllib

    log, config = cells[enc]
    mapping = parse_mapping(tomllib.loads(config.read_text()), config.parent)
    bad = tmp_path / f"{enc}-{seed}.mcap"
    changed = _rewrite(log, bad, random.Random(seed), enc)
    report = read_log(bad, mapping).report
    assert report.messages_read == (
        report.messages_decoded + report.messages_ignored + report.messages_lost
    )
    for t in report.topics:
        assert t.messages_read == t.messages_decoded + t.messages_ignored + t.messages_lost
    for t in report.topics:
        if t.topic not in MAPPED:  # the untouched channels decode as before
            assert t.messages_lost == 0, (t.topic, t.reasons)
        lost = sum(n for why, n in t.reasons if not why.startswith("ignored"))
        assert lost == t.messages_lost  # every lost message has its reason
    assert (
        changed == 0
        or any(t.messages_lost for t in report.topics if t.topic in MAPPED)
        or (
            report.messages_lost == 0  # a flip that still decodes is a valid message
        )
    )


RECURSIVE = (
    "string feature\ncell_msgs/Node root\n"
    + "=" * 80
    + "\nMSG: cell_msgs/Node\nfloat64 v\ncell_msgs/Node[] kids\n"
)


def test_a_recursive_schema_is_lost_with_its_reason(tmp_path: Path) -> None:
    path = tmp_path / "rec.mcap"
    with path.open("wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("cell_msgs/msg/Probe", "ros2msg", RECURSIVE.encode())
        cid = w.register_channel("/probe", "cdr", sid)
        for i in range(5):
            w.add_message(cid, 10**18 + i, b"\x00\x01\x00\x00" + b"\x00" * 16, 10**18 + i)
        w.finish()
    mapping = parse_mapping(
        {
            "channels": [
                {
                    "topic": "/probe",
                    "role": "feature",
                    "feature_id": "feature",
                    "point": "root",
                    "unit": "mm",
                    "frame": "base",
                }
            ]
        },
        tmp_path,
    )
    report = read_log(path, mapping).report
    probe = next(t for t in report.topics if t.topic == "/probe")
    assert probe.messages_lost == 5
    assert probe.messages_read == 5
    assert all(why.startswith("undecodable payload") for why, _ in probe.reasons)

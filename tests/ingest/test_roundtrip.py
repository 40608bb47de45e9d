"""Canonical tables → MCAP through the real writers → ingest → the same tables."""

from __future__ import annotations

from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory
from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory

from ingest.reader import read_log
from ingest.schema import Role
from ingest.writer import write_log

from .conftest import assert_tables_close


@pytest.mark.parametrize("encoding", ["ros2", "json", "protobuf"])
def test_round_trip_every_role(tmp_path: Path, tables, encoding: str) -> None:
    path = write_log(tables, tmp_path / f"log-{encoding}.mcap", encoding)
    result = read_log(path)
    r = result.report
    assert r.messages_lost == 0 and r.messages_ignored == 0
    assert r.messages_read == r.messages_decoded
    assert not r.truncated and not r.damaged and r.stopped_at_byte is None
    for role in Role:
        # Standard messages carry metres on the wire; mm → m → mm costs ~1e-13 mm.
        assert_tables_close(result.tables[role], tables[role], atol=1e-9)


@pytest.mark.parametrize(
    ("encoding", "factory"),
    [("ros2", Ros2DecoderFactory), ("protobuf", ProtobufDecoderFactory)],
)
def test_files_decode_with_the_official_decoders(tmp_path: Path, tables, encoding, factory):
    """Files we write are ordinary MCAP: the official decoders read every message."""
    path = write_log(tables, tmp_path / "log.mcap", encoding)
    with path.open("rb") as fh:
        reader = make_reader(fh, decoder_factories=[factory()])
        n = sum(1 for _ in reader.iter_decoded_messages())
    assert n == read_log(path).report.messages_read


def test_tcp_positions_are_converted_from_metres(tmp_path: Path, tables) -> None:
    path = write_log(tables, tmp_path / "log.mcap", "ros2")
    with path.open("rb") as fh:
        reader = make_reader(fh, decoder_factories=[Ros2DecoderFactory()])
        first = next(
            m for _, ch, _, m in reader.iter_decoded_messages() if ch.topic == "/robot/tcp_pose"
        )
    x_m = first.pose.position.x
    x_mm = read_log(path).tables[Role.TCP_POSE].column("x_mm")[0].as_py()
    assert x_mm == pytest.approx(x_m * 1000.0, abs=1e-12)

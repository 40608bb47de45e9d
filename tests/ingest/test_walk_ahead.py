"""Chunks decompressed ahead of the walk (``ingest.walk._Ahead``) read the same as chunks
decompressed where the walk reaches them, on whole, damaged and cut-off logs."""

from __future__ import annotations

import struct
from pathlib import Path

import pyarrow as pa
import pytest

from ingest import fastscan as fs
from ingest import walk
from ingest.reader import LogReader, read_log
from ingest.schema import Role
from ingest.writer import write_log

from .conftest import small_tables


@pytest.fixture(scope="module")
def log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A zstd log of many small chunks (a few hundred)."""
    path = tmp_path_factory.mktemp("ahead") / "log.mcap"
    return write_log(small_tables(n_tcp=3000), path, "ros2", chunk_size=2048)


def _chunks(data: bytes) -> list[tuple[int, int]]:
    """(record start, record length) of every chunk record."""
    pos, out = 8, []
    while pos + 9 <= len(data):
        op, length = struct.unpack_from("<BQ", data, pos)
        if op == fs.OP_CHUNK:
            out.append((pos, length))
        if op == fs.OP_FOOTER:
            break
        pos += 9 + length
    return out


def _flip_inside(data: bytearray, at: int, length: int) -> None:
    """Flip 16 bytes in the middle of a chunk's compressed records."""
    mid = at + 9 + length // 2
    data[mid : mid + 16] = bytes(b ^ 0xFF for b in data[mid : mid + 16])


def _damaged(log: Path, tmp_path: Path, how: str) -> Path:
    data = bytearray(log.read_bytes())
    chunks = _chunks(bytes(data))
    assert len(chunks) > 40
    at, length = chunks[len(chunks) // 2]
    if how == "flipped":  # two damaged chunks, a few apart: both inside one look ahead
        _flip_inside(data, at, length)
        _flip_inside(data, *chunks[len(chunks) // 2 + 2])
    elif how == "overlong":  # a chunk's length runs past the end of the file
        struct.pack_into("<Q", data, at + 1, len(data))
    elif how == "cut":  # the file ends inside a chunk
        del data[at + length // 2 :]
    elif how == "garbage":  # an unknown record in the way, its length past the end
        struct.pack_into("<BQ", data, at, 0x55, len(data))
    out = tmp_path / f"{how}.mcap"
    out.write_bytes(bytes(data))
    return out


def _read(path: Path, depth: int, monkeypatch: pytest.MonkeyPatch) -> tuple[object, ...]:
    monkeypatch.setattr(walk._Ahead, "DEPTH", depth)
    got = read_log(path)
    tables = {role: got.tables[role] for role in Role}
    return tables, got.report


def _same(a: tuple[object, ...], b: tuple[object, ...]) -> None:
    tables_a, report_a = a
    tables_b, report_b = b
    assert isinstance(tables_a, dict) and isinstance(tables_b, dict)
    for role in Role:
        ta, tb = tables_a[role], tables_b[role]
        assert isinstance(ta, pa.Table) and ta.equals(tb), role
    assert report_a == report_b


@pytest.mark.parametrize("how", ["whole", "flipped", "overlong", "cut", "garbage"])
def test_read_ahead_or_in_place_gives_the_same_read(
    log: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, how: str
) -> None:
    path = log if how == "whole" else _damaged(log, tmp_path, how)
    taken: list[bool] = []  # per chunk: was it decompressed ahead?
    real_take = walk._Ahead.take

    def take(self: walk._Ahead, body: int, length: int) -> bytes:
        taken.append(body in self.futures)
        return real_take(self, body, length)

    monkeypatch.setattr(walk._Ahead, "take", take)
    in_place = _read(path, 0, monkeypatch)
    assert taken and not any(taken)
    taken.clear()
    ahead = _read(path, 4, monkeypatch)
    assert sum(taken) >= len(taken) // 2  # most chunks were decompressed ahead
    _same(in_place, ahead)
    report = ahead[1]
    if how != "whole":
        assert report.damaged or report.truncated  # type: ignore[attr-defined]
        assert report.messages_read == (  # type: ignore[attr-defined]
            report.messages_decoded + report.messages_ignored + report.messages_lost  # type: ignore[attr-defined]
        )


def test_a_walk_left_early_drops_its_look_ahead(log: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A consumer that stops after the first segment leaves no decompression queued."""
    looks: list[walk._Ahead] = []
    real_init = walk._Ahead.__init__

    def init(self: walk._Ahead, *args: object) -> None:
        real_init(self, *args)  # type: ignore[arg-type]
        looks.append(self)

    monkeypatch.setattr(walk._Ahead, "__init__", init)
    reader = LogReader(log, segment_rows=500)
    segments = reader.segments()
    next(segments)
    assert not reader.last_segment
    assert looks and looks[0].futures  # chunks were in flight
    segments.close()
    assert not looks[0].futures


def test_the_look_ahead_holds_a_bounded_number_of_bytes(
    log: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Chunks in flight decompress to ``BYTES`` at most (a log of big chunks would
    otherwise hold ``DEPTH`` of them), and the read is the same."""
    whole = read_log(log)
    sizes = [
        struct.unpack_from("<Q", log.read_bytes(), at + 9 + 16)[0]
        for at, _ in _chunks(log.read_bytes())
    ]
    monkeypatch.setattr(walk._Ahead, "BYTES", 2 * max(sizes) + 1)
    held: list[int] = []
    real_fill = walk._Ahead.fill

    def fill(self: walk._Ahead, pos: int) -> None:
        real_fill(self, pos)
        held.append(sum(n for _, n in self.futures.values()))

    monkeypatch.setattr(walk._Ahead, "fill", fill)
    bounded = read_log(log)
    assert 0 < max(held) <= 2 * max(sizes) + 1
    for role in Role:
        assert bounded.tables[role].equals(whole.tables[role]), role
    assert bounded.report == whole.report


@pytest.mark.parametrize(("cores", "threads"), [(1, 1), (2, 2), (8, 2)])
def test_a_read_decompresses_on_the_cores_it_is_given(
    log: Path, monkeypatch: pytest.MonkeyPatch, cores: int, threads: int
) -> None:
    """``--jobs 1`` (a batch of as many logs as jobs) decompresses on one thread; a log
    given two cores or more, on two."""
    pools: list[int] = []
    real_init = walk._Ahead.__init__

    def init(self: walk._Ahead, mm: object, size: int, n: int = 1) -> None:
        real_init(self, mm, size, n)  # type: ignore[arg-type]
        pools.append(self.pool._max_workers)

    monkeypatch.setattr(walk._Ahead, "__init__", init)
    got = read_log(log, cores=cores)
    assert pools == [threads]
    assert got.tables[Role.TCP_POSE].equals(read_log(log, cores=1).tables[Role.TCP_POSE])

"""A log read by a child process (ingest.child.ChildReader): the same segments and
report as a LogReader, its errors raised here as themselves, its death said clearly."""

from __future__ import annotations

import os
import signal
from pathlib import Path

import pytest

from ingest.child import ChildReader
from ingest.errors import IngestError, UnreadableLogError
from ingest.reader import LogReader
from ingest.schema import Role
from tests.store.test_store import write_shift

SEGMENT_ROWS = 4_000


@pytest.fixture(scope="module")
def log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_shift(tmp_path_factory.mktemp("child") / "shift.mcap", parts=12, seed=3)


def test_child_gives_the_same_segments_and_report(log: Path) -> None:
    here = LogReader(log, segment_rows=SEGMENT_ROWS)
    there = ChildReader(log, segment_rows=SEGMENT_ROWS, ahead=1)
    assert there.sha256 == here.sha256
    mine = list(here.segments())
    theirs = list(there.segments())
    assert len(mine) == len(theirs) == here.n_segments == there.n_segments >= 3
    for a, b in zip(mine, theirs, strict=True):
        assert a.keys() == b.keys()
        for role in a:
            assert b[role].equals(a[role], check_metadata=True), role
    assert there.report == here.report


def test_a_child_hands_over_the_roles_asked_for_and_accounts_for_all(log: Path) -> None:
    """A run takes no joint states: the child decodes and counts them (the same report)
    and hands over the other tables; the joint states come as empty tables."""
    here = LogReader(log, segment_rows=SEGMENT_ROWS)
    roles = frozenset(Role) - {Role.JOINT_STATE}
    there = ChildReader(log, segment_rows=SEGMENT_ROWS, roles=roles)
    mine, theirs = list(here.segments()), list(there.segments())
    assert len(mine) == len(theirs) >= 3
    assert sum(s[Role.JOINT_STATE].num_rows for s in mine) > 0
    for a, b in zip(mine, theirs, strict=True):
        assert a.keys() == b.keys()
        for role in roles:
            assert b[role].equals(a[role], check_metadata=True), role
        assert b[Role.JOINT_STATE].num_rows == 0
        assert b[Role.JOINT_STATE].schema == a[Role.JOINT_STATE].schema
    assert there.report == here.report


def test_the_last_segment_is_known_when_it_is_handed_out(log: Path) -> None:
    """``last_segment``: false with every segment but the last, true with the last, in
    this process and across the child's pipe (a run then starts its recording early)."""
    for reader in (
        LogReader(log, segment_rows=SEGMENT_ROWS),
        ChildReader(log, segment_rows=SEGMENT_ROWS, ahead=2),
    ):
        flags = [reader.last_segment for _ in reader.segments()]
        assert flags == [False] * (len(flags) - 1) + [True] and len(flags) >= 3
    whole = LogReader(log, segment_rows=None)
    assert [whole.last_segment for _ in whole.segments()] == [True]


def test_child_errors_are_raised_as_themselves(tmp_path: Path) -> None:
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"\x89MCAX0\r\n" + bytes(200))
    with pytest.raises(UnreadableLogError, match=r"bad\.mcap: not an MCAP file") as got:
        list(ChildReader(bad).segments())
    assert got.value.source == str(bad) and got.value.reason.startswith("not an MCAP")
    with pytest.raises(UnreadableLogError, match="no such file"):
        ChildReader(tmp_path / "missing.mcap")  # checked here, before any child starts


def _children() -> list[int]:
    out = []
    for task in Path(f"/proc/{os.getpid()}/task").glob("*/children"):
        out += [int(c) for c in task.read_text().split()]
    return out


def test_a_dead_child_is_said_and_leaves_no_spool(log: Path) -> None:
    before = set(Path("/dev/shm").glob("posetrail-segments-*"))
    others = set(_children())  # other tests' servers and workers: left alone
    reader = ChildReader(log, segment_rows=SEGMENT_ROWS, ahead=1)
    segments = reader.segments()
    next(segments)
    (child,) = set(_children()) - others
    os.kill(child, signal.SIGKILL)
    with pytest.raises(IngestError, match=r"shift.mcap: the reading process stopped \(exit -9\)"):
        list(segments)
    assert set(Path("/dev/shm").glob("posetrail-segments-*")) <= before


def test_the_child_reads_while_the_log_is_hashed_and_close_stops_it(log: Path) -> None:
    """The child starts before the digest is computed here (it reads meanwhile); a
    reader closed unread (the run failed before reading) leaves no child and no spool."""
    before = set(Path("/dev/shm").glob("posetrail-segments-*"))
    others = set(_children())  # other tests' servers and workers
    reader = ChildReader(log, segment_rows=SEGMENT_ROWS)
    assert reader.sha256 == LogReader(log).sha256
    assert len(set(_children()) - others) == 1  # running as soon as the reader exists
    reader.close()
    reader.close()  # idempotent
    assert set(_children()) - others == set()
    assert set(Path("/dev/shm").glob("posetrail-segments-*")) <= before
    with pytest.raises(RuntimeError, match="after close"):
        next(reader.segments())
    given = ChildReader(log, segment_rows=SEGMENT_ROWS, sha256="ab" * 32)  # not hashed again
    list(given.segments())
    assert given.sha256 == "ab" * 32 and given.report is not None
    assert given.report.source_sha256 == "ab" * 32
    assert set(_children()) - others == set()


def test_spool_leaves_a_small_shm_alone(log: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A container's /dev/shm (64 MiB) cannot hold a segment: the spool goes to the
    temporary directory instead, and the segments are the same."""
    import ingest.child as child

    assert child._spool_root() in ("/dev/shm", None)
    monkeypatch.setattr(child, "_SHM_MIN_FREE", 1 << 62)
    assert child._spool_root() is None  # tempfile.mkdtemp(dir=None): the temp directory
    here = list(LogReader(log, segment_rows=SEGMENT_ROWS).segments())
    there = list(ChildReader(log, segment_rows=SEGMENT_ROWS).segments())
    assert len(here) == len(there)
    for a, b in zip(here, there, strict=True):
        assert all(b[role].equals(a[role]) for role in a)


def test_every_ingest_error_crosses_a_process_boundary() -> None:
    """The child hands its error over by pickle: each error type, with its own
    constructor, comes back as itself, message and attributes."""
    import pickle

    from ingest.errors import (
        DynamicChainError,
        FrameConflictError,
        FrameCycleError,
        FrameNotConnectedError,
        MessagePathError,
        SchemaTreeError,
    )

    errors = [
        UnreadableLogError("a.mcap", "not an MCAP file (bad magic)"),
        FrameNotConnectedError("tool0", "world", [("map", ("map", "odom"))], "is not in any tree"),
        FrameConflictError("tool0", [("flange", 3), ("wrist", 1)]),
        FrameCycleError(["a", "b", "a"]),
        DynamicChainError("world", "fixture", ("base_link", "tool0")),
        SchemaTreeError("cell/Probe", "recursive"),
        MessagePathError("point.q", "no field 'q'"),
    ]
    for exc in errors:
        back = pickle.loads(pickle.dumps(exc))
        assert type(back) is type(exc) and str(back) == str(exc)
        assert back.__dict__ == exc.__dict__

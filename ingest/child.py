"""A log read by a child process, on a core of its own, while this one goes on.

Decoding is mostly short numpy and pyarrow calls between stretches of Python: on a
second thread of the same process it keeps the GIL from whoever corrects and writes the
segment before (a run on two threads gained 5-14 %). :class:`ChildReader` runs a
:class:`~ingest.reader.LogReader` in ``python -m ingest.child`` instead and hands its
segments over as Arrow IPC files in a spool directory (``/dev/shm`` where there is one),
which this process maps without copying. It has LogReader's interface (``sha256``,
``segments()``, ``last_segment``, then ``report`` and ``n_segments``), and yields the
same tables: the child is the same reader, and an IPC round trip keeps every buffer,
type and schema metadata.

The child reads at most ``ahead`` segments past the one this process has taken last, so
memory stays bounded by a few segments whatever the log's length. Errors in the child
(an unreadable log, a bad mapping) are raised here as the same exception; a child that
dies says so with the end of its stderr.

The wire: this process sends the job (a pickle) on the child's stdin, then one byte
each time it takes a segment; the child answers on stdout with pickles:
``("segment", k, {role: file}, last)`` per segment (``last``: no segment follows), then
``("done", report, n_segments)`` or ``("error", exception)``. A closed stdin stops the
child.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import pickle
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Collection, Iterator
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

import pyarrow as pa

from ingest.errors import IngestError
from ingest.pandas_probe import pandas_withheld
from ingest.reader import FileReport, LogReader, sha256_of
from ingest.schema import Role, empty
from ingest.spawn import spawn

if TYPE_CHECKING:
    from ingest.mapping import LogMapping

AHEAD = 2  # segments the child may read beyond the last one taken


# /dev/shm is used only with room for a few segments to spare: a container's default is
# 64 MiB, less than one segment of a 250 Hz cell (~60 MB of columns).
_SHM_MIN_FREE = 1 << 30


def _spool_root() -> str | None:
    """``/dev/shm`` where it is writable and has room; else the temporary directory."""
    shm = Path("/dev/shm")
    if not (shm.is_dir() and os.access(shm, os.W_OK)):
        return None
    try:
        st = os.statvfs(shm)
    except OSError:
        return None
    return str(shm) if st.f_bavail * st.f_frsize >= _SHM_MIN_FREE else None


def _load(file: str) -> pa.Table:
    """The table of one IPC file, mapped (no copy); the name is gone at once, the pages
    stay until the table is freed."""
    with pa.memory_map(file) as source:
        table = pa.ipc.open_file(source).read_all()
    Path(file).unlink()
    return table


class ChildReader:
    """LogReader's segments, read by a child process (see the module docstring).

    The child starts at once, before this process hashes the log (half a second for
    an 8-hour shift): it reads while the digest is computed here, and its report gets
    the digest when it is handed over. Call :meth:`segments` once, or :meth:`close`.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        segment_rows: int | None = None,
        mapping: LogMapping | None = None,
        sha256: str | None = None,
        ahead: int = AHEAD,
        cores: int | None = None,
        roles: Collection[Role] | None = None,
    ) -> None:
        """``roles``: the tables this process takes (None: all). The child decodes and
        accounts for every message as before, and hands over only these; the others
        come as empty tables (a run has no use for the joint states, the largest of a
        shift's tables: 368 MiB of the 8-hour shift's 573 MiB of columns)."""
        # The same checks as a LogReader here, before any child starts (its digest is
        # not needed to read: "" until it is known).
        local = LogReader(path, segment_rows=segment_rows, mapping=mapping, sha256=sha256 or "")
        self.path = local.path
        self.report: FileReport | None = None
        self.n_segments = 0
        self.last_segment = False  # as LogReader's: true with the last segment
        self._spool = tempfile.mkdtemp(prefix="posetrail-segments-", dir=_spool_root())
        proc, self._errors = spawn()  # the spare started with the command, if there is one
        self._proc: subprocess.Popen[bytes] | None = proc
        job = {
            "path": str(local.path),
            "segment_rows": segment_rows,
            "mapping": local.mapping,
            "sha256": local.sha256,
            "ahead": ahead,
            "spool": self._spool,
            "cores": cores,
            "roles": None if roles is None else sorted(r.value for r in roles),
        }
        try:
            assert self._proc.stdin is not None
            pickle.dump(job, self._proc.stdin)
            self._proc.stdin.flush()
            self.sha256 = sha256 if sha256 is not None else sha256_of(local.path)
        except BaseException:
            self.close()
            raise

    def segments(self) -> Iterator[dict[Role, pa.Table]]:
        proc = self._proc
        if proc is None:
            raise RuntimeError("ChildReader.segments() called twice, or after close()")
        assert proc.stdin is not None and proc.stdout is not None
        try:
            while True:
                try:
                    message = pickle.load(proc.stdout)
                except EOFError:
                    proc.wait()
                    self._errors.seek(0)
                    tail = self._errors.read().decode(errors="replace").strip()[-2000:]
                    raise IngestError(
                        f"{self.path}: the reading process stopped (exit {proc.returncode})"
                        + (f": {tail}" if tail else "")
                    ) from None
                if message[0] == "segment":
                    tables = {Role(role): _load(file) for role, file in message[2].items()}
                    for role in Role:  # those not handed over
                        tables.setdefault(role, empty(role))
                    self.last_segment = message[3]
                    yield tables
                    del tables
                    try:
                        proc.stdin.write(b"\x01")  # taken: the child may read one more
                        proc.stdin.flush()
                    except BrokenPipeError:
                        pass  # the child is gone: the next load says why
                elif message[0] == "done":
                    report: FileReport = message[1]
                    self.report = dataclasses.replace(report, source_sha256=self.sha256)
                    self.n_segments = message[2]
                    return
                else:
                    raise message[1]
        finally:
            self.close()

    def close(self) -> None:
        """Stop the child (if it still runs) and remove its spool; idempotent."""
        proc, self._proc = self._proc, None
        if proc is None:
            return
        if proc.poll() is None:
            proc.kill()
        for pipe in (proc.stdin, proc.stdout):
            if pipe is not None:
                with contextlib.suppress(BrokenPipeError):
                    pipe.close()
        proc.wait()
        self._errors.close()
        shutil.rmtree(self._spool, ignore_errors=True)

    def __del__(self) -> None:  # a reader dropped unread (the run failed before it)
        with contextlib.suppress(Exception):
            self.close()


def _send(stdout: IO[bytes], message: tuple[Any, ...]) -> None:
    pickle.dump(message, stdout, protocol=pickle.HIGHEST_PROTOCOL)
    stdout.flush()


def _write(table: pa.Table, file: Path) -> str:
    with pa.OSFile(str(file), "wb") as sink, pa.ipc.new_file(sink, table.schema) as writer:
        writer.write_table(table)
    return str(file)


def _serve(stdin: IO[bytes], stdout: IO[bytes]) -> int:
    job = pickle.load(stdin)
    spool = Path(job["spool"])
    try:
        reader = LogReader(
            job["path"],
            segment_rows=job["segment_rows"],
            mapping=job["mapping"],
            sha256=job["sha256"],
            cores=job["cores"],
        )
        segments = reader.segments()
        k = 0
        while True:
            if k >= job["ahead"] and not stdin.read(1):
                return 0  # the parent is gone
            segment = next(segments, None)
            if segment is None:
                break
            files = {
                role.value: _write(table, spool / f"{k}-{role.value}.arrow")
                for role, table in segment.items()
                if job["roles"] is None or role.value in job["roles"]
            }
            del segment
            _send(stdout, ("segment", k, files, reader.last_segment))
            k += 1
    except Exception as exc:  # handed to the parent, which raises it
        try:
            pickle.loads(pickle.dumps(exc))
        except Exception:  # not picklable: its type and message then
            exc = IngestError(f"{job['path']}: {type(exc).__name__}: {exc}")
        _send(stdout, ("error", exc))
        return 1
    _send(stdout, ("done", reader.report, reader.n_segments))
    return 0


if __name__ == "__main__":
    # The answers go on a copy of stdout; whatever else writes to fd 1 lands on stderr.
    answers = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)
    with pandas_withheld():
        code = _serve(sys.stdin.buffer, answers)
    sys.exit(code)

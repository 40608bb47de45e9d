"""A recording written by a child process, on a core of its own.

``rerun`` takes about half a second to import and a recording a few tenths more to
encode; a run with a spare core need not wait for either. :meth:`RecordingWorker.start`
spawns ``python -m replay.worker`` at the start of a run: the child imports
``replay.recording`` (and with it rerun) while the parent reads and corrects the log,
then waits for one job on its stdin. :meth:`RecordingWorker.send` hands it the tables;
the parent writes its Parquet meanwhile, and :meth:`RecordingWorker.wait` collects the
answer. The child calls :func:`replay.recording.write_recording` exactly as the parent
would, so the file is the same.

The job on the pipe: a frame (8-byte little-endian length, then that many bytes) of
JSON (the output path and the keyword arguments), then one frame per table, each an
Arrow IPC stream. The answer: one JSON line on stdout (``{"ok": true, ...}`` or
``{"ok": false, "error": ...}``). A child whose stdin closes before a whole job
arrives (the parent failed, or was killed) exits having written nothing.
"""

from __future__ import annotations

import contextlib
import importlib.abc
import json
import os
import struct
import subprocess
import sys
import tempfile
import threading
from collections.abc import Mapping
from pathlib import Path
from typing import IO, Any

import pyarrow as pa

from replay.errors import ReplayError
from replay.spawn import spawn

TABLES = ("parts", "features", "programs", "path_samples")
NICE = 5  # the child's priority below its parent's (see __main__)
_LEN = struct.Struct("<Q")


def _frame(stream: IO[bytes], payload: bytes | memoryview) -> None:
    stream.write(_LEN.pack(len(payload)))
    stream.write(payload)


def _read_exact(stream: IO[bytes], n: int) -> bytes | None:
    chunks = [b""]
    while n:
        got = stream.read(n)
        if not got:
            return None
        chunks.append(got)
        n -= len(got)
    return b"".join(chunks)


def _read_frame(stream: IO[bytes]) -> bytes | None:
    head = _read_exact(stream, _LEN.size)
    if head is None:
        return None
    (n,) = _LEN.unpack(head)
    return _read_exact(stream, n)


def _ipc(table: pa.Table) -> pa.Buffer:
    sink = pa.BufferOutputStream()
    with pa.ipc.new_stream(sink, table.schema) as writer:
        writer.write_table(table)
    return sink.getvalue()


def _frames(header: Mapping[str, Any], tables: Mapping[str, pa.Table]) -> list[bytes | pa.Buffer]:
    """One job's frames: the header's JSON, then each table as an Arrow IPC stream."""
    return [json.dumps(header).encode(), *(_ipc(tables[name]) for name in TABLES)]


class RecordingWorker:
    """One child process that writes one recording (see the module docstring)."""

    def __init__(self, proc: subprocess.Popen[bytes], errors: IO[bytes]) -> None:
        self._proc = proc
        self._errors = errors  # the child's stderr: a file, so that it never blocks
        self._sent = False
        self._writer: threading.Thread | None = None  # the job going down the pipe
        self._broken = False  # the pipe closed before the whole job was in it

    @classmethod
    def start(cls, warm_up: Mapping[str, pa.Schema] | None = None) -> RecordingWorker:
        """Spawn the child; it starts importing rerun at once. ``warm_up``: the schemas
        of the four tables (``TABLES``), for a recording of empty tables that the child
        writes and throws away before the job comes. rerun loads much of itself on its
        first recording (0.5 s of a 1.0 s first recording of an 8-hour shift; the same
        recording took 0.5 s after the warm-up's 0.2 s), and that then happens while
        this process is still reading. The child is the one :func:`replay.spawn.prestart`
        started with the run where there is one (it has been importing rerun since)."""
        proc, errors = spawn()  # the spare started with the run, if there is one
        worker = cls(proc, errors)
        if warm_up is not None:
            worker._put({"warm_up": True}, {n: warm_up[n].empty_table() for n in TABLES})
        return worker

    def _put(self, header: Mapping[str, Any], tables: Mapping[str, pa.Table]) -> None:
        self._write(_frames(header, tables))

    def _write(self, frames: list[bytes | pa.Buffer]) -> None:
        stdin = self._proc.stdin
        assert stdin is not None
        for payload in frames:
            _frame(stdin, memoryview(payload))
        stdin.flush()

    def send(
        self,
        path: Path,
        *,
        parts: pa.Table,
        features: pa.Table,
        programs: pa.Table,
        path_samples: pa.Table,
        lineage: Mapping[str, str],
        recording_id: str | None = None,
        max_path_points_per_part: int | None = None,
    ) -> None:
        """Hand over the job: the tables are encoded here, then written down the pipe
        on a thread of their own, since the child reads them only once it has imported
        rerun (it may still be importing; the pipe holds 64 KiB) and this process has
        its own tables to write meanwhile. :meth:`wait` says whether the child took it."""
        if self._sent:
            raise ReplayError("a recording worker takes one job")
        self._sent = True
        header = {
            "path": str(path),
            "lineage": dict(lineage),
            "recording_id": recording_id,
            "max_path_points_per_part": max_path_points_per_part,
        }
        tables = dict(parts=parts, features=features, programs=programs, path_samples=path_samples)
        frames = _frames(header, tables)

        def write() -> None:
            try:
                self._write(frames)
                self._close_stdin()
            except (BrokenPipeError, OSError, ValueError):  # ValueError: closed meanwhile
                self._broken = True

        self._writer = threading.Thread(target=write, name="posetrail-recording-job")
        self._writer.start()

    def _join_writer(self) -> None:
        if self._writer is not None:
            self._writer.join()
            self._writer = None

    def wait(self) -> dict[str, Any]:
        """The child's answer once the recording is written; a ReplayError if it failed."""
        self._join_writer()
        self._close_stdin()
        assert self._proc.stdout is not None
        answer: dict[str, Any] = {}
        # The answer line, not the child's exit: the file is whole once it is written,
        # and the interpreter's teardown after it (rerun's, 0.2 s) is nobody's wait.
        for line in iter(self._proc.stdout.readline, b""):
            try:
                got = json.loads(line)
            except ValueError:
                continue  # not the answer (something else the child printed)
            if isinstance(got, dict) and "ok" in got:
                answer = got
                break
        if answer.get("ok"):
            return answer
        self._proc.stdout.read()
        self._proc.wait()
        self._errors.seek(0)
        err = self._errors.read().decode(errors="replace").strip()
        why = answer.get("error") or err[-2000:]
        if self._broken and not why:
            why = "it stopped before it took the job"
        raise ReplayError(
            f"the recording worker failed (exit {self._proc.returncode}): {why or 'no output'}"
        )

    def _close_stdin(self) -> None:
        stdin = self._proc.stdin
        if stdin is not None and not stdin.closed:
            with contextlib.suppress(BrokenPipeError):
                stdin.close()

    def close(self) -> None:
        """Stop the child if it is still running: a run that failed before its end, or
        a child that has answered and is still in its interpreter's teardown."""
        if self._proc.poll() is None:
            self._proc.kill()
        self._join_writer()  # its pipe broken by the kill, if it was still writing
        self._close_stdin()
        self._proc.wait()
        if self._proc.stdout is not None:
            self._proc.stdout.close()
        self._errors.close()


def _job(stdin: IO[bytes]) -> tuple[dict[str, Any], dict[str, pa.Table]] | None:
    """The next job on the pipe; None where the pipe closes before a whole one."""
    head = _read_frame(stdin)
    if head is None:
        return None
    tables: dict[str, pa.Table] = {}
    for name in TABLES:
        body = _read_frame(stdin)
        if body is None:
            return None
        tables[name] = pa.ipc.open_stream(pa.py_buffer(body)).read_all()
    return json.loads(head), tables


def _serve(stdin: IO[bytes], stdout: IO[bytes]) -> int:
    from replay.recording import write_recording  # rerun: while the parent works

    job = _job(stdin)
    if job is not None and job[0].get("warm_up"):
        with (
            tempfile.TemporaryDirectory(prefix="posetrail-warm-") as tmp,
            contextlib.suppress(ReplayError),  # the real job reports for itself
        ):
            write_recording(Path(tmp) / "warm.rrd", lineage={}, **job[1])
        job = _job(stdin)
    if job is None:
        return 0  # no job, or one cut short: the parent went away; write nothing
    header, tables = job
    try:
        summary = write_recording(
            Path(header["path"]),
            lineage=header["lineage"],
            recording_id=header["recording_id"],
            max_path_points_per_part=header["max_path_points_per_part"],
            **tables,
        )
    except ReplayError as exc:
        stdout.write(json.dumps({"ok": False, "error": str(exc)}).encode() + b"\n")
        return 1
    answer = {"ok": True, "size_bytes": summary.size_bytes, "parts": summary.parts}
    stdout.write(json.dumps(answer).encode() + b"\n")
    stdout.flush()  # the parent goes on from here (the recording is whole)
    return 0


class _WithoutPandas(importlib.abc.MetaPathFinder):
    """rerun and pyarrow look for pandas objects, importing pandas to do so (0.23 s);
    the child is handed none, so it refuses the import (pyarrow then answers "no")."""

    def find_spec(self, name: str, path: Any = None, target: Any = None) -> None:
        if name == "pandas" or name.startswith("pandas."):
            raise ImportError("no pandas in the recording worker")


if __name__ == "__main__":
    # Below the reading child and the parent: what this process does before its job (the
    # imports, the warm-up) need only be done by the end of the run, and on two cores it
    # would otherwise take CPU from the reading, the run's critical path.
    with contextlib.suppress(OSError, AttributeError):  # AttributeError: not POSIX
        os.nice(NICE)
    if "pandas" not in sys.modules:
        sys.meta_path.insert(0, _WithoutPandas())
    sys.exit(_serve(sys.stdin.buffer, sys.stdout.buffer))

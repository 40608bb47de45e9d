"""The recording worker's process, started before its parent has imported anything heavy.

A run that writes its recording in a child (:class:`replay.worker.RecordingWorker`)
waits at its end for the child to have imported rerun (half a second) and encoded the
recording. Spawned when the run begins rather than when its log is opened, the child
imports rerun while the parent still imports numpy, pyarrow and the stages: on the
1,200-part shift of ``bench/run.py`` that moves the spawn from 0.33 s to 0.02 s into
the run. This module imports the standard library only, so that a command can call
:func:`prestart` first thing.

:func:`prestart` keeps one spare child; :func:`spawn` gives it to the first worker that
starts (or a new child if there is none, or the spare has died). A spare nobody took is
killed when the interpreter exits; a parent killed outright closes the child's stdin,
and the child then exits having written nothing (``replay.worker``).
"""

from __future__ import annotations

import atexit
import contextlib
import os
import subprocess
import sys
import tempfile
from typing import IO

Spawned = tuple["subprocess.Popen[bytes]", IO[bytes]]

_spare: list[Spawned] = []  # the one spare, while nobody has taken it


def _start() -> Spawned:
    errors = tempfile.TemporaryFile()  # noqa: SIM115 (the worker closes it)
    proc = subprocess.Popen(
        [sys.executable, "-m", "replay.worker"],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=errors,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    return proc, errors


def prestart() -> None:
    """Start a spare worker process now, for the next :func:`spawn` to take."""
    if not _spare:
        _spare.append(_start())
        atexit.register(discard)


def spawn() -> Spawned:
    """A worker process waiting for its job: the spare if it is alive, else a new one."""
    while _spare:
        spare = _spare.pop()
        if spare[0].poll() is None:
            return spare
        _close(spare)
    return _start()


def discard() -> None:
    """Kill the spare, if nobody took it."""
    while _spare:
        _close(_spare.pop())


def _close(spawned: Spawned) -> None:
    proc, errors = spawned
    if proc.poll() is None:
        proc.kill()
    for stream in (proc.stdin, proc.stdout):
        if stream is not None:
            with contextlib.suppress(OSError):  # a pipe whose reader is gone
                stream.close()
    proc.wait()
    errors.close()

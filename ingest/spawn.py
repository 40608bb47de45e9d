"""The reading child's process (``python -m ingest.child``), started before its parent
has imported anything heavy.

A big log on two or more cores is read by a child (:class:`ingest.child.ChildReader`),
whose reading is then the run's critical path: the sooner it starts, the sooner the run
ends. Spawned when the command begins rather than when the log is opened, the child
imports numpy, pyarrow and the reader while its parent still imports the stages. This
module imports the standard library only, so that a command can call :func:`prestart`
first thing; :data:`CHILD_READER_BYTES` is the size from which a log is read so.

:func:`prestart` keeps one spare child; :func:`spawn` gives it to the first reader that
starts (or a new child if there is none, or the spare has died). A spare nobody took is
killed when the interpreter exits; a parent killed outright closes the child's stdin,
and the child then exits having read nothing.
"""

from __future__ import annotations

import atexit
import contextlib
import subprocess
import sys
import tempfile
from typing import IO

# A log at least this big is read by a child process when the run has a spare core:
# from about two segments of a 250 Hz cell on, reading segment k + 1 there while the
# parent corrects and writes segment k beats the child's start-up (~0.3 s: a Python with
# numpy and pyarrow); a smaller log is one segment, nothing to overlap.
CHILD_READER_BYTES = 64 << 20

Spawned = tuple["subprocess.Popen[bytes]", IO[bytes]]

_spare: list[Spawned] = []  # the one spare, while nobody has taken it


def _start() -> Spawned:
    errors = tempfile.TemporaryFile()  # noqa: SIM115 (the reader closes it)
    proc = subprocess.Popen(
        [sys.executable, "-m", "ingest.child"],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=errors,
    )
    return proc, errors


def prestart() -> None:
    """Start a spare reading process now, for the next :func:`spawn` to take."""
    if not _spare:
        _spare.append(_start())
        atexit.register(discard)


def spawn() -> Spawned:
    """A reading process waiting for its job: the spare if it is alive, else a new one."""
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

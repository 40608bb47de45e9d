"""The CLI's one progress bar, on stderr: done / total, rates, elapsed time and ETA.

On a terminal the line is redrawn in place (at most ten times a second). Into a file or
a pipe it is either silent (``tty_only``: quick reports keep their output clean) or a
plain line every few seconds, so CI logs of long batch runs stay readable. ``delay_s``
keeps work that finishes quickly from drawing anything at all.

``Progress(n, unit="logs", parts=True)`` counts logs and the parts in them (``posetrail
run``); ``with Progress(n, unit="charts", label=..., tty_only=True) as bar`` is a plain
step counter whose label names the stage being worked on (``posetrail audit``).
"""

from __future__ import annotations

import sys
import time
from types import TracebackType
from typing import TextIO

__all__ = ["Progress"]

_WIDTH = 24
_LABEL = 30
_TTY_INTERVAL_S = 0.1
_PIPE_INTERVAL_S = 5.0


class Progress:
    def __init__(
        self,
        total: int,
        *,
        unit: str = "logs",
        parts: bool = True,
        label: str = "",
        stream: TextIO | None = None,
        enabled: bool = True,
        tty_only: bool = False,
        delay_s: float = 0.0,
        interval_s: float | None = None,
    ) -> None:
        self.total = total
        self.unit = unit
        self.show_parts = parts
        self.label = label
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.enabled = enabled and (self.tty or not tty_only)
        self.delay_s = delay_s
        self.interval_s = (
            interval_s
            if interval_s is not None
            else (_TTY_INTERVAL_S if self.tty else _PIPE_INTERVAL_S)
        )
        self.done = 0
        self.skipped = 0
        self.failed = 0
        self.parts = 0
        self.t0 = time.perf_counter()
        self._last = 0.0
        self._open_line = False  # a redrawn line is on the terminal without its newline

    def __enter__(self) -> Progress:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def advance(
        self, n: int = 1, *, parts: int = 0, skipped: bool = False, failed: bool = False
    ) -> None:
        self.done += n
        self.parts += parts
        self.skipped += skipped
        self.failed += failed
        self._maybe_draw()

    def step(self, label: str) -> None:
        """Change the label (the stage being worked on) without advancing."""
        self.label = label
        self._maybe_draw()

    def line(self) -> str:
        elapsed = max(time.perf_counter() - self.t0, 1e-9)
        frac = self.done / self.total if self.total else 1.0
        filled = int(frac * _WIDTH)
        bar = "=" * filled + (">" if filled < _WIDTH else "") + " " * (_WIDTH - filled - 1)
        rate = self.done / elapsed
        eta = (self.total - self.done) / rate if rate > 0 else 0.0
        extra = f"  {self.skipped} skipped" if self.skipped else ""
        extra += f"  {self.failed} failed" if self.failed else ""
        parts = f"  {self.parts} parts" if self.show_parts else ""
        parts_rate = f"  {self.parts / elapsed:.1f} parts/s" if self.show_parts else ""
        label = f"  {self.label[:_LABEL]}" if self.label else ""
        return (
            f"[{bar[:_WIDTH]}] {self.done}/{self.total} {self.unit}{extra}{parts}"
            f"  {rate:.2f} {self.unit}/s{parts_rate}"
            f"  {elapsed:.1f} s" + (f"  ETA {eta:.0f} s" if self.done < self.total else "") + label
        )

    def _maybe_draw(self) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        if now - self.t0 < self.delay_s:
            return
        if self.done >= self.total or now - self._last >= self.interval_s:
            self._last = now
            self._draw()

    def _draw(self) -> None:
        if self.tty:
            end = "\n" if self.done >= self.total else ""
            self.stream.write("\r\x1b[2K" + self.line() + end)
            self._open_line = not end
        else:
            self.stream.write(self.line() + "\n")
        self.stream.flush()

    def break_line(self) -> None:
        """End a line redrawn in place, so that a message can follow on its own line."""
        if self._open_line:
            self.stream.write("\n")
            self.stream.flush()
            self._open_line = False

    def close(self) -> None:
        """Finish the line if the work stopped early (an error or Ctrl-C)."""
        self.break_line()

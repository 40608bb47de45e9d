"""A one-line progress bar on stderr: logs and parts per second, skipped, failed, ETA.

On a terminal the line is redrawn in place (at most ten times a second); into a file or
a pipe a plain line is printed every few seconds instead, so CI logs stay readable.
"""

from __future__ import annotations

import sys
import time
from typing import TextIO

__all__ = ["Progress"]

_WIDTH = 24


class Progress:
    def __init__(
        self,
        total: int,
        *,
        stream: TextIO | None = None,
        enabled: bool = True,
        interval_s: float | None = None,
    ) -> None:
        self.total = total
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.interval_s = interval_s if interval_s is not None else (0.1 if self.tty else 5.0)
        self.done = 0
        self.skipped = 0
        self.failed = 0
        self.parts = 0
        self.t0 = time.perf_counter()
        self._last = 0.0

    def advance(self, *, parts: int = 0, skipped: bool = False, failed: bool = False) -> None:
        self.done += 1
        self.parts += parts
        self.skipped += skipped
        self.failed += failed
        now = time.perf_counter()
        if self.done == self.total or now - self._last >= self.interval_s:
            self._last = now
            self._draw()

    def line(self) -> str:
        elapsed = max(time.perf_counter() - self.t0, 1e-9)
        frac = self.done / self.total if self.total else 1.0
        filled = int(frac * _WIDTH)
        bar = "=" * filled + (">" if filled < _WIDTH else "") + " " * (_WIDTH - filled - 1)
        rate = self.done / elapsed
        eta = (self.total - self.done) / rate if rate > 0 else 0.0
        extra = f"  {self.skipped} skipped" if self.skipped else ""
        extra += f"  {self.failed} failed" if self.failed else ""
        return (
            f"[{bar[:_WIDTH]}] {self.done}/{self.total} logs{extra}  {self.parts} parts"
            f"  {rate:.2f} logs/s  {self.parts / elapsed:.1f} parts/s"
            f"  {elapsed:.1f} s" + (f"  ETA {eta:.0f} s" if self.done < self.total else "")
        )

    def _draw(self) -> None:
        if not self.enabled:
            return
        if self.tty:
            end = "\n" if self.done == self.total else ""
            self.stream.write("\r\x1b[2K" + self.line() + end)
        else:
            self.stream.write(self.line() + "\n")
        self.stream.flush()

    def close(self) -> None:
        """Finish the line if the run stopped early (an error or Ctrl-C)."""
        if self.enabled and self.tty and self.done != self.total:
            self.stream.write("\n")
            self.stream.flush()

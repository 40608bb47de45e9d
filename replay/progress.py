"""A tiny progress bar on stderr: silent when not a terminal or when the work is quick."""

from __future__ import annotations

import sys
import time
from types import TracebackType
from typing import Final, TextIO

_DELAY_S: Final = 0.7  # nothing is drawn for work that finishes faster than this
_REDRAW_S: Final = 0.1
_WIDTH: Final = 28


class Progress:
    """``with Progress("audit", total=n) as bar: ... bar.advance()``.

    Drawn on ``stream`` (stderr) only if it is a TTY, and only once the work has run
    for longer than ~0.7 s, so quick commands and pipes stay clean.
    """

    def __init__(
        self,
        label: str,
        total: int,
        *,
        stream: TextIO | None = None,
        enabled: bool | None = None,
    ) -> None:
        self.label = label
        self.total = max(int(total), 1)
        self.done = 0
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = self.stream.isatty() if enabled is None else enabled
        self._t0 = time.perf_counter()
        self._last = 0.0
        self._drawn = False

    def __enter__(self) -> Progress:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def step(self, label: str) -> None:
        """Change the label (the stage being worked on) without advancing."""
        self.label = label
        self._draw(force=False)

    def advance(self, n: int = 1) -> None:
        self.done = min(self.done + n, self.total)
        self._draw(force=False)

    def _draw(self, *, force: bool) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        if not force and (now - self._t0 < _DELAY_S or now - self._last < _REDRAW_S):
            return
        self._last = now
        frac = self.done / self.total
        filled = round(frac * _WIDTH)
        bar = "█" * filled + "·" * (_WIDTH - filled)
        self.stream.write(
            f"\r{self.label[:30]:<30} {bar} {self.done}/{self.total} {now - self._t0:5.1f}s"
        )
        self.stream.flush()
        self._drawn = True

    def close(self) -> None:
        if self._drawn:
            self._draw(force=True)
            self.stream.write("\n")
            self.stream.flush()
            self._drawn = False

"""The shift simulator: realistic logs, with their truth, for tests, benchmarks and the demo.

- :mod:`.shift` — a simulated shift written to posetrail's own contract, with the awkward
  cases real cells produce (one point, a degenerate pair, an outlier, an uncorrected part).
- :mod:`.cell` — the same shift written the way a real cell logs it (a custom probe type,
  string part events, the TCP only through a moving TF chain), with the ``posetrail.toml``
  mapping, the features CSVs and the RAPID programs beside the log.
"""

from __future__ import annotations

from .cell import CELL_ENCODINGS, CellLog, write_cell_log
from .shift import TRUTH, Shift, SimConfig, SimConfigError, simulate_shift, write_truth

__all__ = [
    "CELL_ENCODINGS",
    "TRUTH",
    "CellLog",
    "Shift",
    "SimConfig",
    "SimConfigError",
    "simulate_shift",
    "write_cell_log",
    "write_truth",
]

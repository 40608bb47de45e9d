"""The shift simulator: realistic logs, with their truth, for tests, benchmarks and the demo.

- :mod:`.shift` — a simulated shift written to posetrail's own contract, with the awkward
  cases real cells produce (one point, a degenerate pair, an outlier, an uncorrected part).
"""

from __future__ import annotations

from .shift import TRUTH, Shift, SimConfig, SimConfigError, simulate_shift, write_truth

__all__ = ["TRUTH", "Shift", "SimConfig", "SimConfigError", "simulate_shift", "write_truth"]

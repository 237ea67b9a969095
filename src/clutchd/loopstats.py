"""The fixed-step loop's own account of its timing (openpilot Ratekeeper style).

Lateness of each tick (wake-up time minus scheduled time) goes into a ring
buffer allocated once; skipped ticks (the loop woke after the *next* tick was
already due) are counted, never replayed. Summaries are computed on demand
(STATUS line, benchmarks), not per tick.
"""

from __future__ import annotations

import numpy as np


class LoopStats:
    def __init__(self, window: int):
        self._lateness_s = np.zeros(window)
        self._n = 0
        self.ticks = 0
        self.skipped = 0
        self.max_lateness_s = 0.0

    def record(self, lateness_s: float, skipped: int) -> None:
        self._lateness_s[self._n % self._lateness_s.size] = lateness_s
        self._n += 1
        self.ticks += 1
        self.skipped += skipped
        if lateness_s > self.max_lateness_s:
            self.max_lateness_s = lateness_s

    def lateness(self) -> np.ndarray:
        """The lateness samples currently in the window, in seconds."""
        return self._lateness_s[: min(self._n, self._lateness_s.size)]

    def summary(self) -> dict[str, float]:
        lat = self.lateness()
        if lat.size == 0:
            return {"ticks": 0, "skipped": self.skipped, "median_ms": 0.0, "p99_ms": 0.0, "max_ms": 0.0}
        return {
            "ticks": self.ticks,
            "skipped": self.skipped,
            "median_ms": float(np.median(lat)) * 1e3,
            "p99_ms": float(np.percentile(lat, 99)) * 1e3,
            "max_ms": self.max_lateness_s * 1e3,
        }

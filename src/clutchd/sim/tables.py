"""Piecewise-linear tables of the plant (the sim imports nothing of the estimator's core).

A ``Table`` holds a strictly increasing x axis and y values and interpolates
linearly, holding the end values outside the axis. It is called at the 1 ms
plant step, so it uses ``bisect`` (C) and no per-call allocation.
"""

from __future__ import annotations

from bisect import bisect_right

from clutchd.params import require, require_increasing


class Table:
    """y(x) by linear interpolation, clamped to the end values."""

    __slots__ = ("x", "y", "_slope", "_n")

    def __init__(self, x: tuple[float, ...], y: tuple[float, ...], name: str = "table") -> None:
        require_increasing(f"{name} x", x)
        require(len(x) == len(y), f"{name}: {len(x)} x values but {len(y)} y values")
        self.x = tuple(float(v) for v in x)
        self.y = tuple(float(v) for v in y)
        self._slope = tuple((self.y[i + 1] - self.y[i]) / (self.x[i + 1] - self.x[i])
                            for i in range(len(x) - 1))
        self._n = len(x)

    def __call__(self, x: float) -> float:
        i = bisect_right(self.x, x)
        if i == 0:
            return self.y[0]
        if i >= self._n:
            return self.y[-1]
        i -= 1
        return self.y[i] + self._slope[i] * (x - self.x[i])

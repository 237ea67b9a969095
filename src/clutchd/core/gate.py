"""Output gate: the last check between the controller and the bus.

The shell calls ``OutputGate.apply(out)`` on every tick's ``TickOutputs``. For
the two actuator commands (target pressure, solenoid current), in this order:

    1. non-finite          -> the last safe value           (counter *_nonfinite)
    2. outside [min, max]  -> clamped                        (counter *_abs)
    3. step > rate * dt    -> limited to rate * dt           (counter *_rate)

the result becomes the new last safe value (it starts at the configured safe
value). Telemetry floats that are not finite are replaced by 0.0
(``telemetry_nonfinite``); the controller never produces them, the gate makes
sure no path does.
"""

from __future__ import annotations

import math
import operator
from dataclasses import dataclass

from clutchd.params import param, require
from clutchd.core.types import TickOutputs

COUNTER_NAMES: tuple[str, ...] = (
    "pressure_nonfinite", "pressure_abs", "pressure_rate",
    "current_nonfinite", "current_abs", "current_rate",
    "telemetry_nonfinite",
)
_TELEMETRY_FLOATS: tuple[str, ...] = (
    "est_clutch_torque_nm", "est_clutch_torque_paper_nm", "est_clutch_torque_fused_nm", "est_eng_torque_nm", "slope_gain", "parallel_shift_bar", "torque_constant",
)
_telemetry = operator.attrgetter(*_TELEMETRY_FLOATS)


@dataclass(frozen=True)
class GateParams:
    """Absolute and rate limits of the actuator commands."""

    p_min_bar: float = param(0.0, 0.0, 100.0, "bar", "lowest target pressure sent")
    p_max_bar: float = param(12.0, 0.0, 100.0, "bar", "highest target pressure sent")
    p_rate_bar_s: float = param(100.0, 0.01, 1e6, "bar/s", "largest target pressure change per second")
    c_min_ma: float = param(0.0, 0.0, 10000.0, "mA", "lowest solenoid current sent")
    c_max_ma: float = param(1000.0, 0.0, 10000.0, "mA", "highest solenoid current sent")
    c_rate_ma_s: float = param(30000.0, 0.01, 1e8, "mA/s", "largest solenoid current change per second")
    safe_pressure_bar: float = param(0.0, 0.0, 100.0, "bar", "initial last-safe target pressure")
    safe_current_ma: float = param(0.0, 0.0, 10000.0, "mA", "initial last-safe solenoid current")

    def __post_init__(self) -> None:
        require(self.p_min_bar < self.p_max_bar, "gate: p_min_bar must be < p_max_bar")
        require(self.c_min_ma < self.c_max_ma, "gate: c_min_ma must be < c_max_ma")
        require(self.p_min_bar <= self.safe_pressure_bar <= self.p_max_bar, "gate: safe_pressure_bar outside limits")
        require(self.c_min_ma <= self.safe_current_ma <= self.c_max_ma, "gate: safe_current_ma outside limits")


class OutputGate:
    """Finite, absolute and rate limits on p_t and c_t, in place; ``counters`` counts violations."""

    __slots__ = ("params", "_p_step", "_c_step", "last_pressure_bar", "last_current_ma", "counters")

    def __init__(self, params: GateParams, dt_s: float) -> None:
        self.params = params
        self._p_step = params.p_rate_bar_s * dt_s
        self._c_step = params.c_rate_ma_s * dt_s
        self.last_pressure_bar = params.safe_pressure_bar
        self.last_current_ma = params.safe_current_ma
        self.counters: dict[str, int] = {name: 0 for name in COUNTER_NAMES}

    def _limit(self, value: float, last: float, lo: float, hi: float, step: float, kind: str) -> float:
        # the usual tick: inside both limits, passes unchanged (NaN fails the first comparison)
        if lo <= value <= hi and -step <= value - last <= step:
            return value
        counters = self.counters
        if not math.isfinite(value):
            counters[kind + "_nonfinite"] += 1
            return last
        if value < lo or value > hi:
            counters[kind + "_abs"] += 1
            value = lo if value < lo else hi
        if value - last > step or last - value > step:
            counters[kind + "_rate"] += 1
            value = last + step if value > last else last - step
        return value

    def apply(self, out: TickOutputs) -> TickOutputs:
        p = self.params
        out.target_pressure_bar = self.last_pressure_bar = self._limit(
            out.target_pressure_bar, self.last_pressure_bar, p.p_min_bar, p.p_max_bar, self._p_step, "pressure")
        out.target_current_ma = self.last_current_ma = self._limit(
            out.target_current_ma, self.last_current_ma, p.c_min_ma, p.c_max_ma, self._c_step, "current")
        # the sum of finite floats is finite unless it overflows; then each is checked anyway
        if not math.isfinite(sum(_telemetry(out))):
            for name in _TELEMETRY_FLOATS:
                if not math.isfinite(getattr(out, name)):
                    self.counters["telemetry_nonfinite"] += 1
                    setattr(out, name, 0.0)
        return out

"""Which vehicles the fleet report flags, and why: the rules, their thresholds, their verdicts.

The rules are configuration (``--rules FILE``, YAML, validated like clutchd's config
by ``configload``: unknown keys and out-of-range values name file, line and key)::

    touch_point:                 # the clutch wearing: the touch point falling
      max_fall_bar_per_1000: 0.05    # beta's least-squares slope over the cumulative
      settle_engagements: 50         #   engagement count, after the first N (the adapter
      min_engagements: 200           #   converging from nominal), from at least M of them
    slope_gain:  {low: 0.80, high: 1.25}   # alpha after the vehicle's last good log
    torque_constant:                       # l: the engine ECU's torque map off
      low: 0.92
      high: 1.08
      min_periods: 2                 # judged only once l has learned from this many periods
                                     # (l: the torque constant clutchd uses at the end)

``evaluate`` is a pure function: per-vehicle facts in, ``Flag``s out, each with its
rule and the evidence (the numbers it compared) in words and as values.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from clutchd.params import param, require


@dataclass(frozen=True)
class TouchPointRule:
    """The touch point (learned beta) falling faster than ``max_fall_bar_per_1000``."""

    # a wet pack's touch point moves a few tenths of a bar over its life (~1e5 engagements)
    max_fall_bar_per_1000: float = param(0.05, 0.0, 1e4, "bar/1000 engagements")
    settle_engagements: int = param(50, 0, 1_000_000, "", "the vehicle's first engagements left out")
    min_engagements: int = param(200, 2, 1_000_000, "", "engagements needed to judge the trend")


@dataclass(frozen=True)
class BandRule:
    """A learned value within [low, high]."""

    low: float = param(0.0, None, None)
    high: float = param(1.0, None, None)

    def __post_init__(self) -> None:
        require(math.isfinite(self.low) and math.isfinite(self.high) and self.low < self.high,
                f"band: low ({self.low}) must be below high ({self.high})")


@dataclass(frozen=True)
class TorqueConstantRule(BandRule):
    """l within [low, high], judged once it has learned from ``min_periods`` net-torque periods."""

    min_periods: int = param(2, 0, 1_000_000, "", "net-torque periods before l is judged")


@dataclass(frozen=True)
class FleetRules:
    touch_point: TouchPointRule = field(default_factory=TouchPointRule)
    slope_gain: BandRule = field(default_factory=lambda: BandRule(0.80, 1.25))
    torque_constant: TorqueConstantRule = field(default_factory=lambda: TorqueConstantRule(0.92, 1.08))


def load_rules(path: str | Path | None) -> FleetRules:
    """The rules of a YAML file (None: the defaults); raises ``configload.ConfigError``."""
    if path is None:
        return FleetRules()
    from clutchd.configload import load_dataclass
    return load_dataclass(FleetRules, Path(path))


@dataclass(frozen=True)
class VehicleFacts:
    """What the rules look at for one vehicle (``report.vehicle_facts`` builds it)."""

    vehicle_id: str
    engagements: tuple[int, ...]         # the cumulative engagement count after each engagement
    beta_bar: tuple[float, ...]          # learned beta after each engagement
    alpha_final: float
    l_final: float                       # the torque constant in use at the end
    periods_final: int


@dataclass(frozen=True)
class Flag:
    vehicle_id: str
    rule: str                            # touch_point | slope_gain | torque_constant
    evidence: str
    values: dict[str, Any]


def slope_per_1000(x: tuple[int, ...], y: tuple[float, ...]) -> float:
    """Least-squares slope of y over x, times 1000 (NaN with fewer than 2 distinct x)."""
    n = len(x)
    if n < 2:
        return math.nan
    mx, my = sum(x) / n, sum(y) / n
    sxx = sum((a - mx) ** 2 for a in x)
    if sxx == 0:
        return math.nan
    # b = sum (x - mx)(y - my) / sum (x - mx)^2
    return 1000.0 * sum((a - mx) * (b - my) for a, b in zip(x, y)) / sxx


def touch_point_trend(facts: VehicleFacts, rule: TouchPointRule) -> tuple[float, int]:
    """(beta's slope in bar per 1000 engagements, engagements used) after the settling ones."""
    pairs = [(e, b) for e, b in zip(facts.engagements, facts.beta_bar)
             if e > rule.settle_engagements and math.isfinite(b)]
    if len(pairs) < rule.min_engagements:
        return math.nan, len(pairs)
    xs, ys = zip(*pairs)
    return slope_per_1000(xs, ys), len(pairs)


def evaluate(vehicles: list[VehicleFacts], rules: FleetRules) -> list[Flag]:
    """Every rule on every vehicle; the flags in vehicle order, then rule order."""
    flags = []
    for v in vehicles:
        tp = rules.touch_point
        slope, used = touch_point_trend(v, tp)
        if math.isfinite(slope) and slope < -tp.max_fall_bar_per_1000:
            flags.append(Flag(v.vehicle_id, "touch_point",
                              f"beta falls {-slope:.3g} bar per 1000 engagements over {used} engagements "
                              f"(limit {tp.max_fall_bar_per_1000:g})",
                              {"slope_bar_per_1000": slope, "engagements": used}))
        band = rules.slope_gain
        if math.isfinite(v.alpha_final) and not band.low <= v.alpha_final <= band.high:
            flags.append(Flag(v.vehicle_id, "slope_gain",
                              f"alpha {v.alpha_final:.4f} outside [{band.low:g}, {band.high:g}]",
                              {"alpha": v.alpha_final}))
        lr = rules.torque_constant
        if (v.periods_final >= lr.min_periods and math.isfinite(v.l_final)
                and not lr.low <= v.l_final <= lr.high):
            flags.append(Flag(v.vehicle_id, "torque_constant",
                              f"l {v.l_final:.4f} outside [{lr.low:g}, {lr.high:g}] "
                              f"after {v.periods_final} net-torque periods",
                              {"l": v.l_final, "periods": v.periods_final}))
    return flags

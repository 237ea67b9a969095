"""Engine clutch actuator: target pressure -> actual piston pressure -> piston position.

The chain, each stage a physical part of a wet clutch actuator (W paper Fig. 2):

    p_t  --dead time tau_d-->  p_cmd  --play h(theta_oil)-->  p_v  --lag tau-->  p_a
         (solenoid driver,          (spool friction and          (piston chamber
          CAN + driver task)         magnetic hysteresis)          filling)

    p_cmd    command in effect after the dead time (0 when CCU_1 times out)
    p_v      valve output: a play (backlash) of width h on p_cmd, so a settled
             rising command gives p_v = p_cmd - h/2 and a falling one p_cmd + h/2
             (the temperature-dependent CPM hysteresis of W Fig. 3 and the
             target/measured offset of W Fig. 13d)
    p_a      actual piston pressure, dp_a/dt = (p_v - p_a)/tau, integrated
             exactly for a piecewise-constant p_v: p_a += (p_v - p_a)(1 - e^(-dt/tau))
    d_a      piston position from p_a (quasi-static): a return spring from its
             preload to the touch point, then the pack compliance (cushion springs)

Symbols and units: pressures in bar, times in s, positions in mm, theta_oil in degC.

The plant integrates the lag inline in its 1 ms loop (``Plant.advance``) for
speed; this class owns the dead-time queue, the play and the parameters.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Literal

from clutchd.params import param, require, require_increasing, table
from clutchd.sim.tables import Table


@dataclass(frozen=True)
class ActuatorParams:
    """Hydraulic actuator and its ECU (true plant values).

    Sources: dead time ~20 ms, lag ~60 ms and a 0.05-0.2 bar hysteresis falling
    with oil temperature are DESIGN.md's virtual-vehicle numbers; they match the
    W paper's description of a wet clutch actuator whose CPM hysteresis depends
    on fluid temperature (Fig. 3) and the ~0.1 bar target/measured offset that
    drifts over repeated engagements (Fig. 13d). The CPM table is DESIGN.md's
    nominal h_n (the true CPM used when the actuator is driven by current).
    """

    dead_time_s: float = param(0.020, 0.0, 0.5, "s", "solenoid driver + valve dead time")
    lag_time_constant_s: float = param(0.060, 0.001, 1.0, "s", "piston chamber first-order lag")
    play_temp_degc: tuple[float, ...] = table((-20.0, 20.0, 50.0, 80.0, 110.0), "degC")
    play_width_bar: tuple[float, ...] = table((0.20, 0.17, 0.12, 0.07, 0.05), "bar",
                                              "full width h of the play, by oil temperature")
    supply_pressure_bar: float = param(16.0, 1.0, 100.0, "bar", "line pressure: the ceiling of p_a")
    command_source: Literal["pressure", "current"] = param(
        "pressure", doc="CCU_1 signal the actuator ECU follows: TargetPistonPress (its own "
                        "pressure control, as in the W paper's vehicle) or TargetSolCurrent")
    cpm_current_ma: tuple[float, ...] = table((0.0, 150.0, 250.0, 400.0, 550.0, 700.0, 850.0, 1000.0), "mA")
    cpm_pressure_bar: tuple[float, ...] = table((0.0, 0.0, 0.6, 2.4, 4.6, 7.0, 9.6, 12.0), "bar",
                                                "true current-to-pressure map (used for 'current')")
    cpm_offset_bar: float = param(0.0, -2.0, 2.0, "bar", "true CPM = table + this offset")
    command_timeout_s: float = param(0.1, 0.01, 5.0, "s",
                                     "no valid CCU_1 for this long -> target 0 (clutch opens)")

    def __post_init__(self) -> None:
        require_increasing("actuator.play_temp_degc", self.play_temp_degc)
        require(len(self.play_temp_degc) == len(self.play_width_bar),
                "actuator.play_width_bar: one width per play_temp_degc point")
        require(all(w >= 0.0 for w in self.play_width_bar), "actuator.play_width_bar: widths must be >= 0")
        require_increasing("actuator.cpm_current_ma", self.cpm_current_ma)
        require_increasing("actuator.cpm_pressure_bar", self.cpm_pressure_bar, strict=False)
        require(len(self.cpm_current_ma) == len(self.cpm_pressure_bar),
                "actuator.cpm_pressure_bar: one pressure per cpm_current_ma point")


@dataclass(frozen=True)
class PistonParams:
    """Piston stroke against the return spring, then the pack compliance.

    DESIGN.md: 0..8 mm stroke, touch point at about 5.5 mm. The preload (piston
    starts to move) is typical of a clutch return spring pack; the pack
    compliance (cushion springs, plate waviness, drum elasticity, lumped) is
    chosen so the torque-carrying range (1-3 bar above the touch point) moves
    the piston 0.6-1.3 mm and lock pressure about 1.9 mm past the touch point.
    """

    preload_bar: float = param(0.3, 0.0, 5.0, "bar", "return spring preload: d_a = 0 below it")
    touch_position_mm: float = param(5.5, 0.1, 20.0, "mm", "piston position where the pack is reached")
    pack_travel_mm: float = param(2.0, 0.0, 10.0, "mm", "pack compliance travel at infinite pressure")
    pack_pressure_bar: float = param(3.0, 0.1, 50.0, "bar", "pressure scale of the pack compliance")
    stroke_mm: float = param(8.0, 0.1, 30.0, "mm", "mechanical end stop")

    def __post_init__(self) -> None:
        require(self.touch_position_mm + self.pack_travel_mm <= self.stroke_mm,
                "piston: touch_position_mm + pack_travel_mm must fit in stroke_mm")

    def position_mm(self, p_a_bar: float, p_kiss_bar: float) -> float:
        """d_a from the actual pressure and the current touch-point pressure."""
        if p_a_bar <= self.preload_bar:
            return 0.0
        if p_a_bar < p_kiss_bar:
            # return spring: linear from the preload to the touch point
            return self.touch_position_mm * (p_a_bar - self.preload_bar) / (p_kiss_bar - self.preload_bar)
        # pack compliance: d_a = x_touch + x_pack (1 - exp(-(p_a - p_kiss)/p_pack))
        return self.touch_position_mm + self.pack_travel_mm * (
            1.0 - math.exp(-(p_a_bar - p_kiss_bar) / self.pack_pressure_bar))


class Actuator:
    """Dead-time queue, play and lag state of the actuator (see module docstring)."""

    __slots__ = ("params", "p_cmd_bar", "p_valve_bar", "p_actual_bar", "play_bar",
                 "next_apply_s", "_queue", "_play_table", "_cpm", "lag_factor")

    def __init__(self, params: ActuatorParams, dt_s: float) -> None:
        self.params = params
        self.p_cmd_bar = 0.0
        self.p_valve_bar = 0.0
        self.p_actual_bar = 0.0
        self._play_table = Table(params.play_temp_degc, params.play_width_bar, "actuator play")
        self._cpm = Table(params.cpm_current_ma, params.cpm_pressure_bar, "actuator cpm")
        self.play_bar = params.play_width_bar[0]
        self._queue: deque[tuple[float, float]] = deque()
        self.next_apply_s = math.inf
        # exact ZOH of dp_a/dt = (p_v - p_a)/tau over one plant step
        self.lag_factor = 1.0 - math.exp(-dt_s / params.lag_time_constant_s)

    def target_from_frame(self, pressure_bar: float, current_ma: float) -> float:
        """The pressure the actuator ECU aims at for one CCU_1 command."""
        p = self.params
        if p.command_source == "current":
            target = self._cpm(current_ma) + p.cpm_offset_bar
        else:
            target = pressure_bar
        return min(max(target, 0.0), p.supply_pressure_bar)

    def command(self, t_s: float, target_bar: float) -> None:
        """A new target received at ``t_s``: it takes effect after the dead time."""
        self._queue.append((t_s + self.params.dead_time_s, target_bar))
        if len(self._queue) == 1:
            self.next_apply_s = self._queue[0][0]

    def apply_due(self, t_s: float) -> None:
        """Take every queued target whose time has come (called by the plant loop)."""
        q = self._queue
        while q and q[0][0] <= t_s:
            self.p_cmd_bar = q.popleft()[1]
        self.next_apply_s = q[0][0] if q else math.inf
        self._update_valve()

    def set_oil_temperature(self, oil_temp_degc: float) -> None:
        """Play width h(theta_oil); a narrower band pulls p_v back inside it."""
        self.play_bar = self._play_table(oil_temp_degc)
        self._update_valve()

    def _update_valve(self) -> None:
        # play of width h: p_v stays put while |p_cmd - p_v| <= h/2, else is dragged along
        half = 0.5 * self.play_bar
        if self.p_cmd_bar - self.p_valve_bar > half:
            self.p_valve_bar = self.p_cmd_bar - half
        elif self.p_valve_bar - self.p_cmd_bar > half:
            self.p_valve_bar = self.p_cmd_bar + half

    @property
    def offset_bar(self) -> float:
        """Settled target/actual offset p_cmd - p_v (+h/2 rising, -h/2 falling branch)."""
        return self.p_cmd_bar - self.p_valve_bar

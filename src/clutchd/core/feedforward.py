"""Feedforward clutch torque control (W37-W39 corrected, method.md 4) and the fallback ramp.

Symbols and units:

    T_ec_t     target engine clutch torque (hybrid controller request)   Nm
    p_t        target piston pressure                                     bar
    c_t        target solenoid current                                    mA
    f_n, h_n   nominal TPTM (tptm.py) and nominal CPM (current -> pressure)
    alpha_hat, beta_hat   learned slope gain and parallel shift

Inverting T = alpha f_n(p - beta) gives

    p_t = f_n^-1(T_ec_t / alpha_hat) + beta_hat          (W37/W38 corrected)
    c_t = h_n^-1(p_t)                                    (W39)

Departure: W37/W38 as printed, p_t = alpha f_n^-1(T) + beta, is the inverse only
for alpha = 1. The request is a torque *capacity*: its magnitude is used (the
sign of the transmitted torque follows the slip, slip.py). p_t is clamped to
[p_min, p_max] and rate-limited. An open request gives 0 bar, or with
``prefill`` a pressure ``prefill_margin_bar`` below the learned touch point
lambda_n + beta_hat; a lock request gives ``p_lock_bar``. At or below the CPM's
dead-zone pressure the solenoid gets the CPM's lowest current (off), not the
end of the dead zone (h_n^-1 of the floor pressure is ambiguous there).

Departure, the valve's play inverted (``play_compensation``): beta_hat is the
shift of the chain on the rising branch (method.md 3), so W37 gives the command
that makes T_ec_t with the valve dragged up. To *lower* the pressure the command
must cross the play first: the valve (tptm.ActuatorModel) moves down only once
p_t is h/2 below it, so a hold whose torque has to come down (the pack's friction
rising as it heats, alpha_hat following it) would see its command creep down
inside the play and the torque rise regardless (on the virtual vehicle's idle
holds +2-5 Nm by their end). With the play inverted the command is

    p_t = p_W37         while the valve must go up or stay (rising branch)
    p_t = p_W37 - h     once it must come down (falling branch: the valve is h/2
                        above p_t, there where p_W37 - h/2 wants it)

switching branch when the wanted valve position p_W37 - h/2 leaves the modelled
valve by more than ``play_deadband_bar`` (no command chatter on alpha_hat's
noise). h is the adapters' nominal play at the oil temperature.
"""

from __future__ import annotations

from dataclasses import dataclass

from clutchd.params import param, require, table
from clutchd.core.tptm import MonotoneMap, validate_monotone_table, valve_after
from clutchd.core.types import CTRL_FALLBACK, CTRL_LOCKED, CTRL_OPEN, CTRL_TORQUE, MODE_REQ_LOCK, MODE_REQ_OPEN


@dataclass(frozen=True)
class FeedforwardParams:
    """Nominal CPM h_n and the limits of the target pressure (W37-W39)."""

    cpm_current_ma: tuple[float, ...] = table((0.0, 150.0, 250.0, 400.0, 550.0, 700.0, 850.0, 1000.0),
                                              "mA", "h_n x axis: solenoid current")
    cpm_pressure_bar: tuple[float, ...] = table((0.0, 0.0, 0.6, 2.4, 4.6, 7.0, 9.6, 12.0),
                                                "bar", "h_n y axis: piston pressure")
    p_min_bar: float = param(0.0, 0.0, 100.0, "bar", "lower clamp of p_t")
    p_max_bar: float = param(10.0, 0.0, 100.0, "bar", "upper clamp of p_t")
    rate_up_bar_s: float = param(40.0, 0.01, 10000.0, "bar/s", "rate limit of a rising p_t")
    rate_down_bar_s: float = param(40.0, 0.01, 10000.0, "bar/s", "rate limit of a falling p_t")
    p_lock_bar: float = param(10.0, 0.0, 100.0, "bar", "p_t on a lock request")
    prefill: bool = param(False, doc="open request: hold p_t just below the learned touch point instead of 0")
    prefill_margin_bar: float = param(0.2, 0.0, 10.0, "bar", "pre-fill pressure = touch point - this")
    torque_abs_max_nm: float = param(2000.0, 1.0, None, "Nm", "a larger |torque request| is treated as invalid")
    play_compensation: bool = param(True, doc="torque mode: invert the valve's play (module docstring)")
    play_deadband_bar: float = param(0.01, 0.0, 1.0, "bar",
                                     "the wanted valve position must leave the modelled one by more than this to "
                                     "switch branch")

    def __post_init__(self) -> None:
        validate_monotone_table("cpm", self.cpm_current_ma, self.cpm_pressure_bar)
        require(self.p_min_bar < self.p_max_bar, f"p_min_bar ({self.p_min_bar}) must be < p_max_bar ({self.p_max_bar})")
        require(self.p_min_bar <= self.p_lock_bar <= self.p_max_bar, "p_lock_bar must lie in [p_min_bar, p_max_bar]")


@dataclass(frozen=True)
class FallbackParams:
    """What p_t does while the request is invalid (CTRL_FALLBACK)."""

    pressure_bar: float = param(0.0, 0.0, 100.0, "bar", "fallback target pressure (0 = open)")
    rate_bar_s: float = param(5.0, 0.01, 10000.0, "bar/s", "ramp rate towards the fallback pressure")


def pressure_for_torque(fn: MonotoneMap, torque_nm: float, alpha: float, beta_bar: float) -> float:
    """W37/W38 corrected: p_t = f_n^-1(T / alpha) + beta (unclamped)."""
    return fn.inverse(torque_nm / alpha) + beta_bar


class Feedforward:
    """Target pressure and current per clutch mode request, clamped and rate-limited."""

    __slots__ = ("params", "fallback", "fn", "hn", "p_bar", "current_ma", "ctrl_mode",
                 "target_bar", "_up", "_down", "_fallback_step", "_valve_bar", "_falling")

    def __init__(self, params: FeedforwardParams, fallback: FallbackParams, fn: MonotoneMap, dt_s: float) -> None:
        self.params = params
        self.fallback = fallback
        self.fn = fn
        self.hn = MonotoneMap(params.cpm_current_ma, params.cpm_pressure_bar, "cpm")
        self._up = params.rate_up_bar_s * dt_s
        self._down = params.rate_down_bar_s * dt_s
        self._fallback_step = fallback.rate_bar_s * dt_s
        self.p_bar = fallback.pressure_bar
        self.current_ma = self.current_for_pressure(self.p_bar)
        self.ctrl_mode = CTRL_FALLBACK
        self._valve_bar = 0.0           # the valve position the commands so far leave (play model)
        self._falling = False           # torque mode on the falling branch of the play
        self.target_bar = self.p_bar    # this tick's target before the rate limit (W37, play, clamps)

    def current_for_pressure(self, p_bar: float) -> float:
        """W39: c_t = h_n^-1(p_t); at or below the CPM floor pressure the lowest current."""
        hn = self.hn
        if p_bar <= hn.y_floor:
            return hn.x[0]
        return hn.inverse(p_bar)

    def step(self, request_ok: bool, mode_req: float, torque_req_nm: float, alpha: float, beta_bar: float,
             touch_point_bar: float, play_half_bar: float = 0.0, drag_nm: float = 0.0) -> float:
        """One tick; returns p_t (also ``p_bar``), sets ``current_ma`` and ``ctrl_mode``.

        ``request_ok`` False: ramp to the fallback pressure (CTRL_FALLBACK). Else
        ``mode_req`` must be one of MODE_REQ_* and, for slip, ``torque_req_nm``
        finite (the controller checks both). ``play_half_bar``: h/2 of the valve's
        play now (module docstring); ``drag_nm``: the pack's drag torque now, which
        the clutch transmits without pressure (tptm.TptmParams.drag_nm_s_rad).
        """
        p = self.params
        if not request_ok:
            target, up, down, mode = self.fallback.pressure_bar, self._fallback_step, self._fallback_step, CTRL_FALLBACK
        else:
            up, down = self._up, self._down
            if mode_req == MODE_REQ_OPEN:
                mode = CTRL_OPEN
                target = touch_point_bar - p.prefill_margin_bar if p.prefill else 0.0
            elif mode_req == MODE_REQ_LOCK:
                mode = CTRL_LOCKED
                target = p.p_lock_bar
            else:
                mode = CTRL_TORQUE
                # the pressure makes what the drag does not
                pressure_made_nm = abs(torque_req_nm) - drag_nm
                target = pressure_for_torque(self.fn, pressure_made_nm if pressure_made_nm > 0.0 else 0.0,
                                             alpha, beta_bar)
                if p.play_compensation:
                    # the valve wanted at target - h/2; cross the play to bring it down
                    wanted = target - play_half_bar - self._valve_bar
                    if wanted < -p.play_deadband_bar:
                        self._falling = True
                    elif wanted > p.play_deadband_bar:
                        self._falling = False
                    if self._falling:
                        target -= 2.0 * play_half_bar
            # clamp, as min(max(target, p_min), p_max) (a NaN passes through)
            target = p.p_min_bar if p.p_min_bar > target else target
            target = p.p_max_bar if p.p_max_bar < target else target
        self.target_bar = target
        # rate limit, as min(max(target - previous, -down), up)
        previous = self.p_bar
        change = target - previous
        change = -down if -down > change else change
        p_t = previous + (up if up < change else change)
        self.p_bar = p_t
        if mode != CTRL_TORQUE:
            self._falling = False
        # the valve follows p_t only beyond +-h/2 (tptm.ActuatorModel, without its dead time)
        self._valve_bar = valve_after(self._valve_bar, p_t, play_half_bar)
        if p_t != previous:     # c_t is a function of p_t alone (W39)
            self.current_ma = self.current_for_pressure(p_t)
        self.ctrl_mode = mode
        return p_t

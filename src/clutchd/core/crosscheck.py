"""Cross-check of the engine side against the motor side before the TPTM learns (not in the papers).

A wrong engine torque (a torque constant l far from the truth: an ECU calibration change, the
N paper's c = 1.5) makes the engine side's clutch torque estimate wrong by the same factor, the
adapters learn a map that fits it, and the feedforward then drives the clutch worse than the
nominal map would. Where both sides see the clutch (slipping in neutral, the motor side valid:
``FusedEstimator`` in its both-sides mode) their estimates are compared:

    D = LP[ T_ec_engine - F[T_ec_motor] ],       |D| > allowed_nm + allowed_rel |T_ec_motor|

``T_ec_engine`` is the paper observer's (W8-W13, engine side alone, with l T_e_nom); the motor
side's (the fused estimate, which there leans on the motor) is passed through the paper
observer's own filter F so both carry the same lag, and LP is a first-order low pass. Each
tick beyond the tolerance is ``suspect``; a disagreement that lasts ``confirm_s`` raises
``disagree`` (a fault: counted, flagged), which falls after ``clear_s`` of agreement (l
re-learned, ``netorque``). While either holds, the adapters take no sample whose estimate leans
on the engine side (the controller's rule): that evidence is the one in doubt, and waiting for
the confirmation would let the first engagement teach a wrong map.

Symbols: T_ec clutch torque (Nm); F = w0^2/(s + w0)^2 (observer.ObserverFilter); LP with time
constant ``time_constant_s``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from clutchd.core.discretize import ticks_covering
from clutchd.core.observer import ObserverCoefficients, ObserverFilter
from clutchd.params import param


@dataclass(frozen=True)
class CrossCheckParams:
    """Tolerances of the engine-versus-motor check (``control.crosscheck``).

    Defaults: the engine ECU's map offset (a few Nm, the fused filter's d_e) and the MCU's
    (about 1 Nm) are normal and sit within ``allowed_nm``; ``allowed_rel`` tolerates an l off by
    that share. Closed loop, idle-slip-hard seed 1, 300 s, the paper observer in use (the
    engine side): by (allowed_nm, allowed_rel) (6, 0.15) / (4, 0.1), tracking over the last
    three engagements at c = 1.5 9.0 / 7.1 Nm, at c = 0.7 16.8 / 1.7 Nm (nothing learned:
    14.0); no episode at c = 1.0 with either, nor with the fused estimate in use.
    """

    enabled: bool = True
    allowed_nm: float = param(4.0, 0.0, 1000.0, "Nm", "disagreement tolerated at any torque")
    allowed_rel: float = param(0.1, 0.0, 10.0, "-", "and this share of the clutch torque")
    time_constant_s: float = param(0.3, 0.0, 60.0, "s", "low pass of the disagreement")
    confirm_s: float = param(2.0, 0.0, 600.0, "s", "a disagreement this long (observable ticks) is raised")
    clear_s: float = param(5.0, 0.0, 600.0, "s", "an agreement this long (observable ticks) clears it")


class CrossCheck:
    """``step(t_engine_nm, t_motor_nm, observable) -> held``: learning from the engine side held
    (``suspect`` or ``disagree``); counts the episodes and the ticks held."""

    __slots__ = ("_enabled", "_allowed_nm", "_allowed_rel", "_k_lp", "_confirm_ticks", "_clear_ticks", "_filter",
                 "disagreement_nm", "suspect", "disagree", "episodes", "_bad_ticks", "_good_ticks")

    def __init__(self, params: CrossCheckParams, coeffs: ObserverCoefficients, dt_s: float) -> None:
        self._enabled = params.enabled
        self._allowed_nm, self._allowed_rel = params.allowed_nm, params.allowed_rel
        # LP: D += (d - D)(1 - exp(-dt/tau)), exact for d held over the tick
        tau = params.time_constant_s
        self._k_lp = 1.0 - math.exp(-dt_s / tau) if tau > 0.0 else 1.0
        self._confirm_ticks = ticks_covering(params.confirm_s, dt_s)
        self._clear_ticks = ticks_covering(params.clear_s, dt_s)
        self._filter = ObserverFilter(coeffs)
        self.disagreement_nm = 0.0
        self.suspect = False
        self.disagree = False
        self.episodes = 0
        self._bad_ticks = 0
        self._good_ticks = 0

    def step(self, t_engine_nm: float, t_motor_nm: float, observable: bool) -> bool:
        # the motor side through the engine side's filter, every tick, so it is settled when needed
        motor = self._filter.step(t_motor_nm if math.isfinite(t_motor_nm) else 0.0)
        if not (self._enabled and observable and math.isfinite(t_engine_nm) and math.isfinite(t_motor_nm)):
            self.suspect = False
            return self.disagree
        self.disagreement_nm += (t_engine_nm - motor - self.disagreement_nm) * self._k_lp
        self.suspect = abs(self.disagreement_nm) > self._allowed_nm + self._allowed_rel * abs(motor)
        if self.suspect:
            self._bad_ticks += 1
            self._good_ticks = 0
            if not self.disagree and self._bad_ticks >= self._confirm_ticks:
                self.disagree = True
                self.episodes += 1
        else:
            self._good_ticks += 1
            self._bad_ticks = 0
            if self.disagree and self._good_ticks >= self._clear_ticks:
                self.disagree = False
        return self.suspect or self.disagree

"""Slip-engagement detection (W14-W16, method.md 2).

An *engagement* is a run of ticks where all of

    c1 < p_t < c2                (W14, target piston pressure, bar)
    c3 < |w_e - w_m|             (W15, slip speed, rad/s)
    c4 < sign(w_e - w_m) T_ec_hat   (W16, transmitted torque, Nm)

hold and the torque estimate is settled, where gaps shorter than
``hold_off_s`` do not end it (noise on T_ec_hat near c4 must not split one
engagement into many). A change of slip direction always starts a new one.
``count`` counts engagements (it increments when one starts).

The clutch torque acts in the direction of slip, so T_ec_hat is signed by
sign(w_e - w_m) before W16 and before it reaches the adapters (departure:
W16 as printed compares T_ec_hat itself, which rejects every engagement with
the motor faster than the engine, where T_ec_hat < 0).

Data for the adapters (``data_ok``): inside an engagement, on every tick where
W14, W15, the settled estimate and the engagement's slip direction hold. Departure: W16 is not applied per
sample. Applied per sample, it selects samples by their own noise (near c4
only those with positive noise pass), which biases the TPTM towards more
torque at low pressure; the adapters select samples on their noise-free model
torque instead (tptm.py).

``released``: this tick the clutch is open and slipping with a settled estimate
(W15 holds, W16 does not, no engagement): the state a slip engagement starts
from. After a fault the controller learns again only once it has seen one
(controller.py).
"""

from __future__ import annotations

from dataclasses import dataclass

from clutchd.params import param, require


@dataclass(frozen=True)
class SlipParams:
    """Thresholds c1..c4 of W14-W16 and the hold-off joining one engagement."""

    c1_bar: float = param(0.3, 0.0, 100.0, "bar", "W14: data only while c1 < p_t")
    c2_bar: float = param(9.0, 0.0, 100.0, "bar", "W14: data only while p_t < c2")
    c3_rad_s: float = param(10.0, 0.0, 1000.0, "rad/s", "W15: data only while c3 < |w_e - w_m|")
    c4_nm: float = param(5.0, 0.0, 1000.0, "Nm", "W16: data only while c4 < transmitted T_ec_hat")
    hold_off_s: float = param(0.2, 0.0, 10.0, "s",
                              "a gap in the conditions shorter than this does not end an engagement")

    def __post_init__(self) -> None:
        require(self.c1_bar < self.c2_bar, f"c1_bar ({self.c1_bar}) must be < c2_bar ({self.c2_bar})")


class SlipDetector:
    """Per tick: where do engagements start and end, and may this tick's data be used.

    After ``step``: ``data_ok`` (use this tick's data), ``engaged``, the one-tick
    events ``started`` / ``ended`` (both can be True on a direction change:
    the old engagement ended, a new one started), ``direction`` of the current
    or last engagement (+1 engine faster than motor, -1 otherwise), ``slip_direction``
    the same of this tick's slip, ``released``
    (open and slipping, see the module docstring) and
    ``torque_nm`` = sign(w_e - w_m) * T_ec_hat, the transmitted torque the
    adapters use.
    """

    __slots__ = ("params", "_hold_off_ticks", "count", "engaged", "data_ok", "started", "ended",
                 "direction", "slip_direction", "torque_nm", "released", "_gap_ticks")

    def __init__(self, params: SlipParams, dt_s: float, count: int = 0) -> None:
        self.params = params
        self._hold_off_ticks = round(params.hold_off_s / dt_s)
        self.count = count
        self.engaged = False
        self.data_ok = False
        self.started = False
        self.ended = False
        self.direction = 1
        self.slip_direction = 1
        self.torque_nm = 0.0
        self.released = False
        self._gap_ticks = 0

    def step(self, p_t_bar: float, slip_rad_s: float, t_ec_hat_nm: float, estimate_ok: bool) -> bool:
        """One tick; returns ``data_ok``. NaN inputs fail every comparison, so they give no data."""
        p = self.params
        direction = self.slip_direction = 1 if slip_rad_s >= 0.0 else -1
        torque = direction * t_ec_hat_nm
        self.torque_nm = torque
        # W14, W15
        slipping = estimate_ok and p.c3_rad_s < abs(slip_rad_s)
        usable = slipping and p.c1_bar < p_t_bar < p.c2_bar
        started = ended = False
        # W16 (with W14, W15) starts or continues an engagement
        if usable and p.c4_nm < torque:
            if self.engaged and direction != self.direction:
                ended = True
                self.engaged = False
            if not self.engaged:
                started = True
                self.engaged = True
                self.direction = direction
                self.count += 1
            self._gap_ticks = 0
        elif self.engaged:
            self._gap_ticks += 1
            if self._gap_ticks > self._hold_off_ticks:
                ended = True
                self.engaged = False
        ok = usable and self.engaged and direction == self.direction
        self.released = slipping and not self.engaged and torque <= p.c4_nm
        self.data_ok = ok
        self.started = started
        self.ended = ended
        return ok

"""The values that cross the core's boundary, once per control tick.

The shell (service, replay, HIL) owns one ``TickInputs`` and fills it in place
every tick from the latest-value store; the controller owns one ``TickOutputs``
and overwrites it in place. Nothing here is allocated per tick.

Missing data is ``math.nan``: a signal whose frame is stale, failed its E2E
check, is invalid by the leaky bucket, or is not mapped at all reaches the core
as NaN. The core treats NaN as "not measured" and never lets it through to an
output. Units are SI (rad/s, Nm, s) plus bar, mm, mA and degC, as the names say.

Symbols (method.md): w_e engine speed, w_m motor speed, w_t transmission input
speed, w_w wheel speed, T_e_nom nominal engine net torque, T_m motor torque,
d_a piston position, p_t target piston pressure, c_t solenoid current.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

NAN = math.nan

# Clutch mode request from the hybrid controller (HCU_1.ClutchModeReq).
MODE_REQ_OPEN = 0
MODE_REQ_SLIP = 1
MODE_REQ_LOCK = 2

GEAR_NEUTRAL = 0.0               # TCU_1.GearActual of neutral

# Control mode reported by clutchd (CCU_1.CtrlMode).
CTRL_OPEN = 0
CTRL_TORQUE = 1
CTRL_LOCKED = 2
CTRL_FALLBACK = 3


@dataclass(slots=True)
class TickInputs:
    """One tick's sample of every logical input (NaN = not available)."""

    t_s: float = 0.0
    eng_speed_rad_s: float = NAN          # w_e
    eng_torque_nom_nm: float = NAN        # T_e_nom, the engine ECU's own estimate
    mot_speed_rad_s: float = NAN          # w_m
    mot_torque_nm: float = NAN            # T_m
    trans_in_speed_rad_s: float = NAN     # w_t
    gear: float = NAN                     # 0 neutral, 1..8, 15 between gears
    shift_active: float = NAN             # 0/1
    wheel_speed_rad_s: float = NAN        # w_w, mean of the driven wheels
    piston_pos_mm: float = NAN            # d_a
    piston_press_bar: float = NAN         # measured, diagnostic only
    oil_temp_degc: float = NAN
    clutch_torque_req_nm: float = NAN     # T_ec target from the hybrid controller
    clutch_mode_req: float = NAN          # MODE_REQ_*
    # The target pressure that actually drove the clutch, when it was not clutchd's own:
    # replay of a log holding CCU_1 frames (open loop). NaN: adapt on clutchd's own p_t, unless
    # one has come before: then the command that acted is not known, nothing is learned.
    applied_target_pressure_bar: float = NAN
    # Overall validity decided by the shell's leaky buckets (opendbc style):
    # False freezes estimation/adaptation (measurements) or forces fallback (request).
    measurements_valid: bool = False
    request_valid: bool = False
    # clutchd's command of the previous tick reached the bus (the shell's send result): False
    # while sends fail or another node owns clutchd's IDs; the actuator then acts on something
    # else (its timeout: de-energised), so nothing may be learned from it (TptmParams).
    command_delivered: bool = True

    def clear(self) -> None:
        """Mark every signal as missing (used before a snapshot fills it)."""
        for f in _INPUT_SIGNALS:
            setattr(self, f, NAN)
        self.applied_target_pressure_bar = NAN
        self.measurements_valid = False
        self.request_valid = False


# The inputs that come from bus signals (the mapping's logical inputs).
INPUT_SIGNAL_NAMES: tuple[str, ...] = tuple(
    f.name for f in fields(TickInputs)
    if f.name not in ("t_s", "measurements_valid", "request_valid", "applied_target_pressure_bar",
                      "command_delivered")
)
_INPUT_SIGNALS = INPUT_SIGNAL_NAMES


@dataclass(slots=True)
class TickOutputs:
    """What one tick produces: the command for the bus and the telemetry."""

    target_pressure_bar: float = 0.0      # p_t (CCU_1.TargetPistonPress)
    target_current_ma: float = 0.0        # c_t (CCU_1.TargetSolCurrent)
    ctrl_mode: int = CTRL_FALLBACK        # CCU_1.CtrlMode
    est_clutch_torque_nm: float = 0.0     # T_ec_hat (CCU_2.EstClutchTorque), ObserverParams.method's
    est_clutch_torque_paper_nm: float = 0.0   # the paper observer's T_ec_hat (W8-W13)
    est_clutch_torque_fused_nm: float = 0.0   # the fused filter's (fused.py)
    est_eng_torque_nm: float = 0.0        # l_hat * T_e_nom (CCU_2.EstEngTorque)
    slip_engaged: bool = False            # CCU_2.SlipEngaged
    adapt_active: bool = False            # CCU_2.AdaptActive
    engagement_count: int = 0             # CCU_2.EngagementCount
    slope_gain: float = 1.0               # alpha_hat (CCU_3.SlopeGain)
    parallel_shift_bar: float = 0.0       # beta_hat (CCU_3.ParallelShift)
    torque_constant: float = 1.0          # l_hat as used by the observer (CCU_3.TorqueConstant)
    estimation_frozen: bool = True        # measurements invalid: estimation/adaptation held
    estimates_disagree: bool = False      # the engine side contradicts the motor side (crosscheck.py)
    period_count: int = 0                 # accepted net-torque application periods
    fault_flags: int = 0                  # CCU_2.FaultFlags, set by the shell (service.py), not the core


OUTPUT_SIGNAL_NAMES: tuple[str, ...] = tuple(f.name for f in fields(TickOutputs))

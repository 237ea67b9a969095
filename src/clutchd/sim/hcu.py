"""The hybrid controller (HCU) of the virtual vehicle: the scenario's driver and strategy.

It runs every 10 ms with the HCU_1 frame and decides what clutchd is asked
for (HCU_1.ClutchTorqueReq, ClutchModeReq) and what the other ECUs do (engine
start/stop and speed/torque requests, motor torque, brakes, shift inhibit).
Inside the vehicle it reads the true speeds and the engine ECU's reported
torque directly (the vehicle's own network is not clutchd's business).

``IdleSlipHcu``: vehicle held by the brakes in 1st gear, engine idling, motor
at rest; repeated slip engagements, each a torque ramp, a hold and a release
(the W paper's experiments V-B/V-C: 10 engagements in ~400 s, 60 in ~1500 s).
With ``idle_slip.neutral`` the transmission is in neutral instead (its clutch
open, GearActual 0): nothing holds the motor but the motor itself, so the HCU
holds it at ``motor_speed_rpm`` with the clutch request as feedforward and a PI
on the (true) motor speed:

    T_m = -T_ec_req + k_p (w_ref - w_m) + k_i integral(w_ref - w_m) dt

``DriveHcu``: a driver following a speed profile, EV launches, EV->HEV
transitions (engine start by the belt starter, speed synchronisation above the
motor speed, slip engagement, lock, torque handover), HEV driving with gear
shifts, and HEV->EV transitions (torque hand-back with the clutch in torque
control, release, engine stop) - the N paper's application period 1 events.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from clutchd.params import param, require, table
from clutchd.sim.driveline import KPH_PER_M_S
from clutchd.sim.engine import ENGINE_RUNNING, RPM_PER_RAD_S, EngineEcu

MODE_OPEN = 0
MODE_SLIP = 1
MODE_LOCK = 2


@dataclass(slots=True)
class HcuCommands:
    """What the HCU asks for in one period (read by the restbus ECUs)."""

    clutch_torque_req_nm: float = 0.0
    clutch_mode_req: int = MODE_OPEN
    motor_torque_nm: float = 0.0
    brake_torque_nm: float = 0.0
    shift_inhibit: bool = False


def ramp_hold_release(tau_s: float, torque_nm: float, ramp_up_s: float, hold_s: float,
                      ramp_down_s: float) -> float:
    """Torque request ``tau_s`` after the start of a ramp-hold-release engagement."""
    if tau_s < ramp_up_s:
        return torque_nm * tau_s / ramp_up_s
    tau_s -= ramp_up_s
    if tau_s < hold_s:
        return torque_nm
    tau_s -= hold_s
    return torque_nm * max(1.0 - tau_s / ramp_down_s, 0.0) if ramp_down_s > 0.0 else 0.0


@dataclass(frozen=True)
class EngagementBlock:
    """``count`` engagements ``interval_s`` apart from ``start_s``; torques cycle through the list."""

    start_s: float = param(20.0, 0.0, None, "s")
    count: int = param(10, 0, 100000)
    interval_s: float = param(38.0, 0.1, None, "s")
    ramp_up_s: float = param(1.5, 0.0, 60.0, "s")
    hold_s: float = param(3.0, 0.0, 600.0, "s")
    ramp_down_s: float = param(1.0, 0.0, 60.0, "s")
    torque_nm: tuple[float, ...] = table((40.0, 60.0, 80.0, 50.0, 70.0, 30.0, 90.0, 55.0), "Nm")

    def __post_init__(self) -> None:
        require(len(self.torque_nm) >= 1 and all(t >= 0.0 for t in self.torque_nm),
                "engagement block: torque_nm needs >= 1 non-negative value")
        require(self.ramp_up_s + self.hold_s + self.ramp_down_s < self.interval_s,
                "engagement block: ramp_up_s + hold_s + ramp_down_s must be shorter than interval_s")


@dataclass(frozen=True)
class IdleSlipParams:
    # no default entries: a scenario's blocks are its own (the config loader merges tables
    # of sections into their defaults, which would add engagements nobody wrote)
    blocks: dict[str, EngagementBlock] = field(default_factory=dict)
    brake_torque_nm: float = param(3000.0, 0.0, 1e5, "Nm", "brakes hold the vehicle")
    engine_load_feedforward: float = param(1.0, 0.0, 2.0, "",
                                           "share of the clutch torque request the EMS is told as load")
    neutral: bool = param(False, doc="transmission in neutral, the motor held at motor_speed_rpm by the HCU")
    motor_speed_rpm: float = param(0.0, 0.0, 6000.0, "rpm", "neutral: motor speed the HCU holds")
    # the loop J_m s^2 + k_p s + k_i with J_m = 0.07 kg m^2: natural frequency 40 rad/s, damping 0.7;
    # gain margin ~2.5 against the ~10 ms from the HCU's sample to the MCU's torque (in the
    # virtual vehicle it oscillates from k_p ~ 10). A torque mismatch ramping at 50 Nm/s (the
    # request turning while the actuator lags) leaves 50/k_i = 0.45 rad/s (4 rpm) of speed error;
    # a mismatch that collapses within the actuator's lag (the clutch releasing) ~20 rpm for a moment
    motor_speed_kp_nm_s_rad: float = param(4.0, 0.0, 100.0, "Nm s/rad", "neutral: motor speed PI, k_p")
    motor_speed_ki_nm_rad: float = param(110.0, 0.0, 1e4, "Nm/rad", "neutral: motor speed PI, k_i")
    motor_integrator_nm: float = param(50.0, 0.0, 1000.0, "Nm", "neutral: integrator limit")


class IdleSlipHcu:
    """Repeated slip engagements at idle (module docstring)."""

    def __init__(self, params: IdleSlipParams) -> None:
        self.p = params
        plan = []
        for b in params.blocks.values():
            for i in range(b.count):
                plan.append((b.start_s + i * b.interval_s, b.torque_nm[i % len(b.torque_nm)],
                             b.ramp_up_s, b.hold_s, b.ramp_down_s))
        plan.sort()
        for (t0, _, ru, h, rd), nxt in zip(plan, plan[1:]):
            require(t0 + ru + h + rd < nxt[0], f"idle-slip: engagement at {t0} s overlaps the next one")
        self.plan = plan
        self._i = 0
        self.motor_integrator_nm = 0.0

    @property
    def engagement_count(self) -> int:
        return len(self.plan)

    def task(self, t_s: float, dt_s: float, plant, ems: EngineEcu, tcu, cmd: HcuCommands) -> None:
        plan = self.plan
        while self._i < len(plan) and t_s > plan[self._i][0] + sum(plan[self._i][2:]):
            self._i += 1
        torque, mode = 0.0, MODE_OPEN
        if self._i < len(plan) and t_s >= plan[self._i][0]:
            t0, peak, ru, h, rd = plan[self._i]
            torque, mode = ramp_hold_release(t_s - t0, peak, ru, h, rd), MODE_SLIP
        cmd.clutch_torque_req_nm = torque
        cmd.clutch_mode_req = mode
        cmd.motor_torque_nm = self._hold_motor(dt_s, plant.w_m, torque) if self.p.neutral else 0.0
        cmd.brake_torque_nm = self.p.brake_torque_nm
        cmd.shift_inhibit = True
        ems.request_speed(ems.idle_speed_rad_s, self.p.engine_load_feedforward * torque)

    def _hold_motor(self, dt_s: float, w_m: float, clutch_request_nm: float) -> float:
        """Neutral: T_m = -T_ec_req + k_p e + k_i integral(e) dt, e = w_ref - w_m (integrator clamped)."""
        p = self.p
        err = p.motor_speed_rpm / RPM_PER_RAD_S - w_m
        lim = p.motor_integrator_nm
        integrated = self.motor_integrator_nm + p.motor_speed_ki_nm_rad * err * dt_s
        self.motor_integrator_nm = max(-lim, min(lim, integrated))
        return -clutch_request_nm + p.motor_speed_kp_nm_s_rad * err + self.motor_integrator_nm


@dataclass(frozen=True)
class Segment:
    """Drive toward ``speed_kph`` (at the profile's acceleration limits) in ``mode`` for ``duration_s``."""

    duration_s: float = param(10.0, 0.1, None, "s")
    speed_kph: float = param(0.0, 0.0, 200.0, "km/h")
    mode: Literal["ev", "hev"] = "ev"


@dataclass(frozen=True)
class DriveParams:
    """Driver, energy management and transition sequencing of the drive scenario.

    Transition timings are those of production P2 hybrids (engine start + sync
    ~1 s, slip engagement 0.5-1 s, torque handover ~1 s).
    """

    # repeated until the scenario ends; no default entries (see IdleSlipParams.blocks)
    cycle: dict[str, Segment] = field(default_factory=dict)
    accel_mps2: float = param(1.2, 0.1, 5.0, "m/s^2", "speed profile acceleration limit")
    decel_mps2: float = param(1.5, 0.1, 8.0, "m/s^2", "speed profile deceleration limit")
    speed_kp_n_s_m: float = param(1500.0, 0.0, 1e5, "N s/m", "driver: force per speed error")
    speed_ki_n_m: float = param(500.0, 0.0, 1e5, "N/m", "driver: force per integrated speed error")
    speed_integrator_n: float = param(1500.0, 0.0, 1e5, "N")
    regen_limit_nm: float = param(80.0, 0.0, 1000.0, "Nm", "motor braking torque limit")
    standstill_brake_nm: float = param(2000.0, 0.0, 1e5, "Nm")
    standstill_m_s: float = param(0.3, 0.0, 5.0, "m/s", "below it with a zero target the brakes hold")
    started_rpm: float = param(720.0, 100.0, 3000.0, "rpm", "engine start complete above this speed")
    min_hev_motor_rpm: float = param(1100.0, 0.0, 8000.0, "rpm", "EV->HEV waits for this motor speed")
    sync_slip_rpm: float = param(150.0, 0.0, 2000.0, "rpm", "engine speed above the motor before engaging")
    sync_timeout_s: float = param(2.0, 0.1, 30.0, "s")
    sync_band_rpm: float = param(60.0, 1.0, 1000.0, "rpm")
    slip_torque_nm: float = param(40.0, 0.0, 500.0, "Nm", "clutch torque request of the slip phase")
    slip_ramp_s: float = param(0.4, 0.01, 10.0, "s")
    slip_sync_s: float = param(0.8, 0.05, 10.0, "s", "engine speed setpoint ramp down to the motor speed")
    slip_timeout_s: float = param(3.0, 0.1, 30.0, "s", "lock anyway after this long in slip")
    lock_slip_rpm: float = param(20.0, 0.1, 500.0, "rpm", "below this slip the lock is requested")
    lock_confirm_s: float = param(0.2, 0.0, 10.0, "s")
    handover_s: float = param(1.0, 0.05, 10.0, "s", "engine <-> motor torque ramp")
    charge_torque_nm: float = param(15.0, 0.0, 200.0, "Nm", "HEV: engine above demand, motor charges")
    engine_rate_nm_s: float = param(150.0, 1.0, 1e4, "Nm/s", "HEV: engine torque request slew rate")
    max_engine_request_nm: float = param(180.0, 0.0, 2000.0, "Nm")
    release_margin_nm: float = param(20.0, 0.0, 500.0, "Nm", "hand-back: clutch request above engine torque")
    stop_delay_s: float = param(0.5, 0.0, 30.0, "s", "engine stopped this long after the clutch release request")
    shift_torque_factor: float = param(0.3, 0.0, 1.0, "", "input torque while ShiftActive")

    @property
    def cycle_s(self) -> float:
        return sum(s.duration_s for s in self.cycle.values())


# drive states
EV, START, SYNC, SLIP, LOCKING, HANDOVER, HEV, HANDBACK, OPENING = range(9)
STATE_NAMES = ("EV", "START", "SYNC", "SLIP", "LOCKING", "HANDOVER", "HEV", "HANDBACK", "OPENING")


class DriveHcu:
    """Speed-profile driver and P2 mode transitions (module docstring)."""

    def __init__(self, params: DriveParams, mass_kg: float, wheel_radius_m: float, plant) -> None:
        self.p = params
        self.mass_kg = mass_kg
        self.r_w = wheel_radius_m
        self.segments = tuple(params.cycle.values())
        self.state = EV
        self.state_s = 0.0
        self.v_ref_m_s = plant.w_w * wheel_radius_m
        self.integrator_n = 0.0
        self.engine_request_nm = 0.0
        self.handover_from_nm = 0.0
        self.clutch_request_nm = 0.0
        self.lock_wait_s = 0.0
        self.transitions_to_hev = 0
        self.transitions_to_ev = 0
        self.aborted_transitions = 0
        self._aero = plant.aero_nm_s2
        self._rolling_nm = plant.rolling_nm
        self._grade_nm = plant.grade_torque_nm

    def segment_at(self, t_s: float) -> Segment:
        tau = t_s % self.p.cycle_s
        for seg in self.segments:
            if tau < seg.duration_s:
                return seg
            tau -= seg.duration_s
        return self.segments[-1]

    def _enter(self, state: int) -> None:
        self.state = state
        self.state_s = 0.0

    def _wheel_torque_demand(self, dt_s: float, target_m_s: float, v_m_s: float) -> tuple[float, bool]:
        """Driver: (wheel torque demand, hold at standstill)."""
        p = self.p
        dv = target_m_s - self.v_ref_m_s
        step_up, step_down = p.accel_mps2 * dt_s, p.decel_mps2 * dt_s
        a_ref = max(-p.decel_mps2, min(p.accel_mps2, dv / dt_s))
        self.v_ref_m_s += max(-step_down, min(step_up, dv))
        if self.v_ref_m_s <= 0.0 and v_m_s < p.standstill_m_s:
            self.integrator_n = 0.0
            return 0.0, True
        err = self.v_ref_m_s - v_m_s
        lim = p.speed_integrator_n
        self.integrator_n = max(-lim, min(lim, self.integrator_n + p.speed_ki_n_m * err * dt_s))
        w = v_m_s / self.r_w
        # feedforward m a_ref r_w + road load, plus PI on the speed error
        torque = (self.mass_kg * a_ref * self.r_w + self._rolling_nm + self._grade_nm + self._aero * w * w
                  + (p.speed_kp_n_s_m * err + self.integrator_n) * self.r_w)
        return torque, False

    def task(self, t_s: float, dt_s: float, plant, ems: EngineEcu, tcu, cmd: HcuCommands) -> None:
        p = self.p
        seg = self.segment_at(t_s)
        v = plant.w_w * self.r_w
        wheel_nm, hold = self._wheel_torque_demand(dt_s, seg.speed_kph / KPH_PER_M_S, v)
        ratio = plant.ratio
        t_in = wheel_nm / ratio
        brake = p.standstill_brake_nm if hold else 0.0
        if t_in < -p.regen_limit_nm:
            brake = (-p.regen_limit_nm - t_in) * ratio
            t_in = -p.regen_limit_nm
        if tcu.shift_active:
            t_in *= p.shift_torque_factor
        self.state_s += dt_s
        w_m, w_e = plant.w_m, plant.w_e
        reported = ems.last_nominal_torque_nm
        s = self.state
        clutch_nm, mode, motor = 0.0, MODE_OPEN, t_in
        if s == EV:
            if seg.mode == "hev" and w_m * RPM_PER_RAD_S >= p.min_hev_motor_rpm and not tcu.shift_active:
                ems.request_start()
                self._enter(START)
        elif s == START:
            if ems.state == ENGINE_RUNNING and w_e * RPM_PER_RAD_S >= p.started_rpm:
                self._enter(SYNC)
        elif s == SYNC:
            target = w_m + p.sync_slip_rpm / RPM_PER_RAD_S
            ems.request_speed(target)
            if abs(w_e - target) * RPM_PER_RAD_S < p.sync_band_rpm or self.state_s > p.sync_timeout_s:
                self._enter(SLIP)
        elif s == SLIP:
            clutch_nm = p.slip_torque_nm * min(self.state_s / p.slip_ramp_s, 1.0)
            mode = MODE_SLIP
            above = p.sync_slip_rpm / RPM_PER_RAD_S * max(1.0 - self.state_s / p.slip_sync_s, 0.0)
            ems.request_speed(w_m + above, clutch_nm)
            motor = t_in - clutch_nm
            if abs(w_e - w_m) * RPM_PER_RAD_S < p.lock_slip_rpm or self.state_s > p.slip_timeout_s:
                self.clutch_request_nm = clutch_nm
                self.lock_wait_s = 0.0
                self._enter(LOCKING)
        elif s == LOCKING:
            clutch_nm, mode = self.clutch_request_nm, MODE_LOCK
            ems.request_torque(clutch_nm)
            motor = t_in - reported
            if abs(w_e - w_m) * RPM_PER_RAD_S >= p.lock_slip_rpm:
                self.lock_wait_s += dt_s
                self.state_s = 0.0
                if self.lock_wait_s > p.slip_timeout_s:
                    # the clutch does not lock (clutchd in fallback, say): abort, back to EV
                    self.aborted_transitions += 1
                    self._enter(OPENING)
            elif self.state_s >= p.lock_confirm_s:
                self.handover_from_nm = clutch_nm
                self.transitions_to_hev += 1
                self._enter(HANDOVER)
        elif s == HANDOVER:
            share = min(self.state_s / p.handover_s, 1.0)
            goal = self._engine_goal(t_in)
            self.engine_request_nm = self.handover_from_nm + (goal - self.handover_from_nm) * share
            ems.request_torque(self.engine_request_nm)
            clutch_nm, mode, motor = self.engine_request_nm, MODE_LOCK, t_in - reported
            if share >= 1.0:
                self._enter(HEV)
        elif s == HEV:
            if seg.mode == "ev" and not tcu.shift_active:
                # hand back from the engine torque of the last period (next period ramps it down)
                self.handover_from_nm = self.engine_request_nm
                self._enter(HANDBACK)
            else:
                step = p.engine_rate_nm_s * dt_s
                goal = self._engine_goal(t_in)
                self.engine_request_nm += max(-step, min(step, goal - self.engine_request_nm))
            ems.request_torque(self.engine_request_nm)
            clutch_nm, mode, motor = self.engine_request_nm, MODE_LOCK, t_in - reported
        elif s == HANDBACK:
            share = min(self.state_s / p.handover_s, 1.0)
            self.engine_request_nm = self.handover_from_nm * (1.0 - share)
            ems.request_torque(self.engine_request_nm)
            clutch_nm, mode = self.engine_request_nm + p.release_margin_nm, MODE_SLIP
            motor = t_in - reported
            if share >= 1.0:
                self.transitions_to_ev += 1
                self._enter(OPENING)
        elif s == OPENING:
            ems.request_torque(0.0)
            if self.state_s >= p.stop_delay_s:
                ems.request_stop()
                self._enter(EV)
        cmd.clutch_torque_req_nm = clutch_nm
        cmd.clutch_mode_req = mode
        cmd.motor_torque_nm = motor
        cmd.brake_torque_nm = brake
        cmd.shift_inhibit = self.state not in (EV, HEV)

    def _engine_goal(self, t_in_nm: float) -> float:
        return max(0.0, min(self.p.max_engine_request_nm, t_in_nm + self.p.charge_torque_nm))

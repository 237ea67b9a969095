"""Engine (physics parameters) and engine ECU (idle/speed/torque control, torque report).

Physics, integrated by ``Plant.advance`` at the plant step:

    J_e dw_e/dt   = T_e + T_hsg - T_ec                          (W1, plus the starter)
    dT_ind/dt     = (T_ind_req - T_ind) / tau_e                 torque build-up (air path/spark)
    T_e           = T_ind - T_f(w_e)                            engine net torque
    T_f(w_e)      = V_d/(4 pi) * fmep(N),  fmep = a0 + a1 N/1000 + a2 (N/1000)^2   [bar, N in rpm]

The ECU (``EngineEcu``, its 10 ms task) turns the hybrid controller's demand
into T_ind_req: in speed mode a PI on w_e (idle-speed control at 800 rpm, or
speed synchronisation before an engine clutch engagement), in torque mode the
requested net torque with an idle-speed governor floor. Its reported nominal net
torque (EMS_1.EngTorqueNom) is its own forward model, off by a constant factor
and a slowly varying map error:

    T_e_nom = c * T_e * (1 + e_rel(t)) + e_abs(t)         (N paper: T_e = l T_e_nom, l = 1/c)

Units: rad/s inside, rpm only where named; Nm; s.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass

from clutchd.params import param, require

RPM_PER_RAD_S = 30.0 / math.pi
PA_PER_BAR = 1e5
S_PER_H = 3600.0
STROKE_REVOLUTIONS = 2       # crank revolutions per four-stroke working cycle

ENGINE_OFF = 0
ENGINE_CRANKING = 1
ENGINE_RUNNING = 2

EMS_STOP = 0      # fuel off
EMS_SPEED = 1     # PI on engine speed to a setpoint
EMS_TORQUE = 2    # follow a net torque request (idle governor floor)


@dataclass(frozen=True)
class EngineParams:
    """True engine of the virtual vehicle (1.6 l gasoline, C-segment P2 hybrid).

    Sources: J_e 0.18 kg m^2 (engine + dual-mass flywheel + clutch drum) and
    ~250 Nm peak are DESIGN.md's. Friction mean effective pressure after
    Heywood, "Internal Combustion Engine Fundamentals" (1988), ch. 13 (SI
    engines 0.8-2 l): fmep = 0.97 + 0.15 N/1000 + 0.05 (N/1000)^2 bar -> 14 Nm
    at idle, 24 Nm at 3000 rpm for 1.6 l. Torque build-up tau_e 80 ms: idle
    torque control with spark reserve (Guzzella & Onder, "Introduction to
    Modeling and Control of IC Engine Systems", ch. 4). Belt starter-generator
    crank torque and firing speed typical of a P2 hybrid with an HSG. Air flow
    for EMS_1.EngAirFlow from indicated power, indicated efficiency 0.25,
    stoichiometric AFR 14.7, LHV 43 MJ/kg.
    """

    inertia_kg_m2: float = param(0.18, 0.01, 5.0, "kg m^2")
    displacement_l: float = param(1.6, 0.1, 10.0, "l")
    fmep_a0_bar: float = param(0.97, 0.0, 10.0, "bar")
    fmep_a1_bar: float = param(0.15, 0.0, 10.0, "bar per 1000 rpm")
    fmep_a2_bar: float = param(0.05, 0.0, 10.0, "bar per (1000 rpm)^2")
    torque_time_constant_s: float = param(0.08, 0.001, 2.0, "s")
    max_net_torque_nm: float = param(250.0, 1.0, 2000.0, "Nm")
    hsg_torque_nm: float = param(45.0, 0.0, 500.0, "Nm", "starter torque at the crank while cranking")
    fire_speed_rpm: float = param(450.0, 50.0, 2000.0, "rpm", "combustion starts above this speed")
    indicated_efficiency: float = param(0.25, 0.05, 0.6, "")
    air_fuel_ratio: float = param(14.7, 5.0, 30.0, "")
    fuel_lhv_j_kg: float = param(43e6, 1e6, 1e8, "J/kg")
    cylinders: int = param(4, 1, 16, "", "four-stroke: cylinders/2 firings per crank revolution")

    @property
    def firings_per_rev(self) -> float:
        """Order of the firing pulses on the crank: a four-stroke cylinder fires every 2 revolutions."""
        return self.cylinders / STROKE_REVOLUTIONS

    def friction_coefficients(self) -> tuple[float, float, float]:
        """(f0, f1, f2) with T_f = f0 + f1 w + f2 w^2, w in rad/s."""
        nm_per_bar = PA_PER_BAR * self.displacement_l * 1e-3 / (4.0 * math.pi)
        k = RPM_PER_RAD_S / 1000.0
        return (nm_per_bar * self.fmep_a0_bar, nm_per_bar * self.fmep_a1_bar * k,
                nm_per_bar * self.fmep_a2_bar * k * k)

    def air_flow_kg_h(self, indicated_torque_nm: float, speed_rad_s: float) -> float:
        """m_air = AFR * T_ind w / (eta_i LHV), in kg/h (0 when no torque is produced)."""
        power_w = max(indicated_torque_nm, 0.0) * max(speed_rad_s, 0.0)
        return S_PER_H * self.air_fuel_ratio * power_w / (self.indicated_efficiency * self.fuel_lhv_j_kg)


@dataclass(frozen=True)
class EngineEcuParams:
    """Engine ECU: idle-speed controller and the error of its torque report.

    The PI gains put the idle loop's crossover near 8 rad/s (kp/J_e) with the
    PI zero at 2 rad/s, about 40 deg of phase margin with tau_e = 80 ms and the
    10 ms task. ``torque_factor`` is the scenario constant c of the N paper's
    experiments (0.7, 1.0, 1.5): true torque constant = 1/c.
    """

    idle_speed_rpm: float = param(800.0, 300.0, 2000.0, "rpm")
    speed_kp_nm_s_rad: float = param(1.4, 0.0, 100.0, "Nm s/rad")
    speed_ki_nm_rad: float = param(3.0, 0.0, 1000.0, "Nm/rad")
    integrator_limit_nm: float = param(80.0, 0.0, 1000.0, "Nm")
    setpoint_rate_rpm_s: float = param(1500.0, 1.0, 1e5, "rpm/s", "speed setpoint slew rate")
    governor_margin_rpm: float = param(50.0, 0.0, 500.0, "rpm",
                                       "torque mode: the idle PI acts below idle - margin")
    torque_factor: float = param(1.0, 0.2, 5.0, "", "c: reported nominal torque = c * true torque")
    map_error_rel: float = param(0.02, 0.0, 0.5, "", "amplitude of the relative map error")
    map_error_abs_nm: float = param(1.0, 0.0, 50.0, "Nm", "amplitude of the absolute map error")
    map_error_period_s: float = param(173.0, 1.0, 1e5, "s", "period of the relative map error")
    map_error_abs_period_s: float = param(61.0, 1.0, 1e5, "s", "period of the absolute map error")

    def __post_init__(self) -> None:
        require(self.map_error_rel < 1.0, "engine_ecu.map_error_rel must be < 1")


class EngineEcu:
    """The EMS's 10 ms task: engine state machine, speed/torque control, torque report."""

    __slots__ = ("engine", "p", "state", "mode", "speed_setpoint_rad_s", "setpoint_rad_s",
                 "torque_request_nm", "feedforward_nm", "integrator_nm", "last_nominal_torque_nm", "speed_rad_s",
                 "_phase_rel", "_phase_abs", "_friction")

    def __init__(self, engine: EngineParams, params: EngineEcuParams, rng: random.Random,
                 running: bool) -> None:
        self.engine = engine
        self.p = params
        self.state = ENGINE_RUNNING if running else ENGINE_OFF
        self.mode = EMS_SPEED if running else EMS_STOP
        idle = params.idle_speed_rpm / RPM_PER_RAD_S
        self.speed_setpoint_rad_s = idle   # demanded
        self.setpoint_rad_s = idle         # slew-limited, what the PI tracks
        self.torque_request_nm = 0.0
        self.feedforward_nm = 0.0
        self.integrator_nm = 0.0
        self.last_nominal_torque_nm = 0.0
        self.speed_rad_s = idle if running else 0.0   # w_e at the last task
        self._phase_rel = rng.uniform(0.0, 2.0 * math.pi)
        self._phase_abs = rng.uniform(0.0, 2.0 * math.pi)
        self._friction = engine.friction_coefficients()

    @property
    def idle_speed_rad_s(self) -> float:
        return self.p.idle_speed_rpm / RPM_PER_RAD_S

    # -- requests from the hybrid controller (internal to the vehicle, not on clutchd's bus)
    def request_start(self) -> None:
        if self.state == ENGINE_OFF:
            self.state = ENGINE_CRANKING
        self.mode = EMS_SPEED
        self.speed_setpoint_rad_s = self.idle_speed_rad_s

    def request_stop(self) -> None:
        self.state = ENGINE_OFF
        self.mode = EMS_STOP
        self.integrator_nm = 0.0

    def request_speed(self, setpoint_rad_s: float, feedforward_nm: float = 0.0) -> None:
        """Speed control to ``setpoint`` (never below idle) with a load feedforward; entering
        speed control the slewed setpoint starts from the present speed (bumpless)."""
        if self.state != ENGINE_OFF and self.mode != EMS_SPEED:
            self.mode = EMS_SPEED
            self.setpoint_rad_s = self.speed_rad_s
        self.speed_setpoint_rad_s = max(setpoint_rad_s, self.idle_speed_rad_s)
        self.feedforward_nm = feedforward_nm

    def request_torque(self, net_torque_nm: float) -> None:
        if self.state != ENGINE_OFF:
            self.mode = EMS_TORQUE
        self.torque_request_nm = net_torque_nm

    def friction_nm(self, w_e: float) -> float:
        f0, f1, f2 = self._friction
        return f0 + w_e * (f1 + f2 * w_e) if w_e > 0.0 else 0.0

    def task(self, dt_s: float, w_e: float) -> tuple[float, float]:
        """One ECU period: returns (T_ind_req, T_hsg) for the plant."""
        e = self.engine
        self.speed_rad_s = w_e
        if self.state == ENGINE_OFF:
            return 0.0, 0.0
        if self.state == ENGINE_CRANKING:
            if w_e * RPM_PER_RAD_S < e.fire_speed_rpm:
                return 0.0, e.hsg_torque_nm
            self.state = ENGINE_RUNNING
            self.setpoint_rad_s = w_e
            self.integrator_nm = 0.0
        p = self.p
        # setpoint slew limit
        step = p.setpoint_rate_rpm_s / RPM_PER_RAD_S * dt_s
        err_sp = self.speed_setpoint_rad_s - self.setpoint_rad_s
        self.setpoint_rad_s += max(-step, min(step, err_sp))
        friction = self.friction_nm(w_e)
        if self.mode == EMS_SPEED:
            net = self.feedforward_nm + self._pi(dt_s, self.setpoint_rad_s - w_e, True)
        else:
            # torque mode: idle governor floor; the integrator only acts while it is engaged
            err = self.idle_speed_rad_s - p.governor_margin_rpm / RPM_PER_RAD_S - w_e
            governor = self._pi(dt_s, err, err > 0.0 or self.integrator_nm > 0.0)
            net = self.torque_request_nm + max(governor, 0.0)
        net = min(net, e.max_net_torque_nm)
        # T_ind_req = T_e_req + T_f(w_e), no negative indicated torque (fuel cut)
        return max(net + friction, 0.0), 0.0

    def _pi(self, dt_s: float, err_rad_s: float, integrate: bool) -> float:
        """T = k_p e + k_i integral(e) dt, integrator clamped (anti-windup)."""
        p = self.p
        if integrate:
            lim = p.integrator_limit_nm
            self.integrator_nm = max(-lim, min(lim, self.integrator_nm + p.speed_ki_nm_rad * err_rad_s * dt_s))
        return p.speed_kp_nm_s_rad * err_rad_s + self.integrator_nm

    def report_torque(self, t_s: float, true_net_torque_nm: float) -> float:
        """EMS_1.EngTorqueNom: T_e_nom = c T_e (1 + e_rel(t)) + e_abs(t); 0 when not running.

        Kept in ``last_nominal_torque_nm`` (the hybrid controller's view of the engine)."""
        if self.state != ENGINE_RUNNING:
            self.last_nominal_torque_nm = 0.0
            return 0.0
        p = self.p
        e_rel = p.map_error_rel * math.sin(2.0 * math.pi * t_s / p.map_error_period_s + self._phase_rel)
        e_abs = p.map_error_abs_nm * math.sin(2.0 * math.pi * t_s / p.map_error_abs_period_s + self._phase_abs)
        self.last_nominal_torque_nm = p.torque_factor * true_net_torque_nm * (1.0 + e_rel) + e_abs
        return self.last_nominal_torque_nm

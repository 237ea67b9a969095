"""The P2 hybrid driveline integrated at a fine fixed step (1 ms), cheap scalar Python.

Bodies and couplings (method.md driveline, W1-W7 / N1-N10):

    J_e dw_e = T_e + T_hsg - T_ec                 engine (+ belt starter while cranking)
    J_m dw_m = T_ec + T_m - T_c                   motor
    J_c dw_c = T_c - T_o / R                      transmission input, R = i_t i_f
    J_v dw_w = T_o - T_g - T_a(w_w) - T_fw        vehicle at the wheel
    T_o      = k_o phi + b_o (w_c / R - w_w),   dphi/dt = w_c / R - w_w      (W6 / N10)
               with a driveline lash 2 h (``vehicle.backlash_rad``, default 0): T_o = 0
               while |phi| < h, k_o (phi - sign(phi) h) + b_o (w_c / R - w_w) in contact
    T_g      = r_w m g sin(grade),  T_a = 0.5 rho C_d A r_w^3 w_w |w_w|      (W7)

Three friction couplings with stick-slip logic, each Coulomb with a capacity:
    T_ec   engine clutch, capacity from the actuator pressure (``clutch.py``) plus
           viscous drag while slipping
    T_c    transmission clutch, locked in gear, slipping at the shift capacity in
           the inertia phase of a shift (``driveline.py``)
    T_fw   wheel to ground: brakes + rolling resistance (r_w K_rr m g cos(grade))

Stick-slip (no chatter): a locked coupling carries the torque that keeps its
two sides together (computed from the locked bodies' common acceleration) and
stays locked while that required torque is within its capacity; above it the
coupling breaks away and slips at its capacity in the direction of the required
torque. A slipping coupling locks when its slip speed reaches or crosses zero
and the torque required to stay locked is within its capacity; the two sides
are then merged conserving angular momentum.

Integration: semi-implicit Euler at ``dt_s`` (speeds first, then the shaft
twist with the new speeds). The stiffest mode, the shaft against the input
inertia in 6th gear with the transmission clutch slipping (~32 Hz), is
resolved with ~30 steps per period at 1 ms.

Units: rad/s, rad, Nm, s, bar. Speeds on the bus in rpm are the ECUs' business.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from clutchd.params import param, require
from clutchd.sim.actuator import Actuator, ActuatorParams, PistonParams
from clutchd.sim.clutch import ClutchPack, ClutchParams, ThermalParams
from clutchd.sim.driveline import (GRAVITY_M_S2, KPH_PER_M_S, MotorParams, TransmissionParams,
                                   VehicleParams)
from clutchd.sim.engine import EngineParams


@dataclass(frozen=True)
class InitialState:
    """Where a run starts: gear, speed, engine state (all bodies at consistent speeds)."""

    gear: int = param(1, 1, 8, "", "engaged gear at t = 0")
    vehicle_speed_kph: float = param(0.0, 0.0, 250.0, "km/h")
    engine_running: bool = True
    engine_speed_rpm: float = param(800.0, 0.0, 8000.0, "rpm", "used when engine_running")


@dataclass(frozen=True)
class PlantParams:
    """Every true value of the virtual vehicle (what the daemon must learn or live with)."""

    dt_s: float = param(0.001, 1e-5, 0.005, "s", "internal integration step")
    slow_period_s: float = param(0.01, 1e-4, 1.0, "s",
                                 "update period of heat, friction gain, touch point and play")
    engine: EngineParams = field(default_factory=EngineParams)
    motor: MotorParams = field(default_factory=MotorParams)
    clutch: ClutchParams = field(default_factory=ClutchParams)
    thermal: ThermalParams = field(default_factory=ThermalParams)
    actuator: ActuatorParams = field(default_factory=ActuatorParams)
    piston: PistonParams = field(default_factory=PistonParams)
    transmission: TransmissionParams = field(default_factory=TransmissionParams)
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    initial: InitialState = field(default_factory=InitialState)

    def __post_init__(self) -> None:
        require(self.clutch.kiss_min_bar > self.piston.preload_bar,
                "clutch.kiss_min_bar must be above piston.preload_bar (the piston reaches the pack "
                "only after it has left its rest position)")
        require(self.initial.gear <= len(self.transmission.ratios),
                f"initial.gear {self.initial.gear} exceeds the {len(self.transmission.ratios)} gears")


def _sgn(x: float, if_zero: float) -> float:
    return 1.0 if x > 0.0 else (-1.0 if x < 0.0 else if_zero)


class Plant:
    """Driveline state and its integration; inputs are set by the ECUs between calls."""

    def __init__(self, params: PlantParams) -> None:
        p = params
        self.params = p
        self.dt_s = p.dt_s
        self.n_steps = 0
        self.actuator = Actuator(p.actuator, p.dt_s)
        self.pack = ClutchPack(p.clutch, p.thermal)
        self.actuator.set_oil_temperature(self.pack.oil_temp_degc)
        v = p.vehicle
        self.J_e = p.engine.inertia_kg_m2
        self.J_m = p.motor.inertia_kg_m2
        self.J_c = p.transmission.input_inertia_kg_m2
        self.J_v = v.inertia_kg_m2
        engine_lag_factor = 1.0 - math.exp(-p.dt_s / p.engine.torque_time_constant_s)
        self.ratio = p.transmission.total_ratio(p.initial.gear)
        # road load: grade torque, aero coefficient (at the wheel), rolling resistance as Coulomb
        self.grade_torque_nm = v.wheel_radius_m * v.mass_kg * GRAVITY_M_S2 * math.sin(v.grade_rad)
        self.aero_nm_s2 = 0.5 * v.air_density_kg_m3 * v.drag_coefficient * v.frontal_area_m2 * v.wheel_radius_m ** 3
        self.rolling_nm = v.wheel_radius_m * v.rolling_resistance * v.mass_kg * GRAVITY_M_S2 * math.cos(v.grade_rad)
        # state
        ini = p.initial
        self.w_w = ini.vehicle_speed_kph / KPH_PER_M_S / v.wheel_radius_m
        self.w_c = self.w_w * self.ratio
        self.w_m = self.w_c
        self.w_e = ini.engine_speed_rpm * math.pi / 30.0 if ini.engine_running else 0.0
        self.phi = 0.0
        self.t_ind_nm = 0.0
        self.ec_locked = False
        self.tc_locked = True
        self.wheel_locked = self.w_w == 0.0
        self.dir_ec = 1.0
        self.dir_tc = 1.0
        self.dir_w = 1.0
        # inputs (held between ECU tasks)
        self.t_ind_req_nm = 0.0
        self.hsg_torque_nm = 0.0
        self.motor_torque_nm = 0.0
        self.brake_torque_nm = 0.0
        self.tc_capacity_nm = p.transmission.locked_capacity_nm
        # last values of the step (for the ECUs and the truth)
        self.eng_torque_nm = 0.0
        self.clutch_torque_nm = 0.0
        self.clutch_capacity_nm = 0.0
        self.trans_clutch_torque_nm = 0.0
        self.output_torque_nm = 0.0
        self.slip_energy_j = 0.0
        self._slow_energy_j = 0.0
        self._slow_steps = 0
        self._slow_every = max(1, round(p.slow_period_s / p.dt_s))
        pack = self.pack
        self._clutch_map = (pack.friction_gain, pack.kiss_bar, pack.curve, pack.drag_nm_s_rad)
        f0, f1, f2 = p.engine.friction_coefficients()
        J_e, J_m, J_c = self.J_e, self.J_m, self.J_c
        # constants of the step loop, unpacked at once in advance()
        self._const = (p.dt_s, J_e, J_m, J_c, self.J_v, J_e + J_m, J_m + J_c, J_e + J_m + J_c,
                       f0, f1, f2, self.actuator.lag_factor, engine_lag_factor,
                       v.shaft_stiffness_nm_rad, v.shaft_damping_nm_s_rad, 0.5 * v.backlash_rad,
                       self.grade_torque_nm, self.aero_nm_s2)

    @property
    def t_s(self) -> float:
        return self.n_steps * self.dt_s

    @property
    def vehicle_speed_kph(self) -> float:
        return self.w_w * self.params.vehicle.wheel_radius_m * KPH_PER_M_S

    def piston_position_mm(self) -> float:
        return self.params.piston.position_mm(self.actuator.p_actual_bar, self.pack.kiss_bar)

    def change_ratio(self, ratio: float, tc_capacity_nm: float) -> None:
        """Ratio change of a shift: output speed w_c/R continuous, the transmission clutch slips."""
        self.w_c *= ratio / self.ratio
        self.ratio = ratio
        self.tc_capacity_nm = tc_capacity_nm
        self.tc_locked = False
        self.dir_tc = _sgn(self.w_m - self.w_c, 1.0)

    def advance(self, n: int) -> None:
        """Integrate ``n`` steps; the slow states (heat, friction, touch point, play) are
        updated every ``slow_period_s`` of plant time from the slip energy accumulated."""
        if n <= 0:
            return
        act = self.actuator
        (dt, J_e, J_m, J_c, J_v, J_em, J_mc, J_emc, f0, f1, f2, k_lag, k_eng, k_o, b_o, h_gap, T_g,
         c_aero) = self._const
        inv_R = 1.0 / self.ratio
        C_w = self.rolling_nm + self.brake_torque_nm
        gain, kiss, curve, b_drag = self._clutch_map
        T_ind_req, T_hsg, T_m, cap_tc = self.t_ind_req_nm, self.hsg_torque_nm, self.motor_torque_nm, self.tc_capacity_nm
        w_e, w_m, w_c, w_w, phi, T_ind = self.w_e, self.w_m, self.w_c, self.w_w, self.phi, self.t_ind_nm
        ec_lk, tc_lk, w_lk = self.ec_locked, self.tc_locked, self.wheel_locked
        dir_ec, dir_tc, dir_w = self.dir_ec, self.dir_tc, self.dir_w
        p_a, p_v, next_apply = act.p_actual_bar, act.p_valve_bar, act.next_apply_s
        k = self.n_steps
        energy = 0.0
        T_e = T_ec = T_c = T_o = cap_ec = 0.0
        for _ in range(n):
            k += 1
            if k * dt >= next_apply:
                act.apply_due(k * dt)
                p_v, next_apply = act.p_valve_bar, act.next_apply_s
            # actuator lag: p_a += (p_v - p_a)(1 - exp(-dt/tau))
            p_a += (p_v - p_a) * k_lag
            # engine clutch capacity: T_cap = g F(p_a - p_kiss)
            cap_ec = gain * curve(p_a - kiss) if p_a > kiss else 0.0
            # engine: dT_ind = (T_ind_req - T_ind) dt/tau_e;  T_e = T_ind - T_f(w_e)  (EngineParams)
            T_ind += (T_ind_req - T_ind) * k_eng
            T_e = T_ind - (f0 + w_e * (f1 + f2 * w_e)) if w_e > 0.0 else T_ind
            T_eh = T_e + T_hsg
            # output shaft (W6) with a backlash gap 2 h: in contact T_o = k_o (phi -+ h) + b_o (w_c/R - w_w),
            # inside the gap (|phi| < h) no torque at all;  load on J_c is T_o/R
            if phi >= h_gap:
                T_o = k_o * (phi - h_gap) + b_o * (w_c * inv_R - w_w)
            elif phi <= -h_gap:
                T_o = k_o * (phi + h_gap) + b_o * (w_c * inv_R - w_w)
            else:
                T_o = 0.0
            T_L = T_o * inv_R
            # couplings while slipping: Coulomb at capacity (+ drag on the engine clutch)
            s_ec = w_e - w_m
            s_tc = w_m - w_c
            T_ec = (cap_ec if s_ec > 0.0 else (-cap_ec if s_ec < 0.0 else dir_ec * cap_ec)) + b_drag * s_ec
            T_c = cap_tc if s_tc > 0.0 else (-cap_tc if s_tc < 0.0 else dir_tc * cap_tc)
            # locked couplings carry the torque that keeps their sides together
            if ec_lk and tc_lk:
                a = (T_eh + T_m - T_L) / J_emc
                T_ec = T_eh - J_e * a
                T_c = T_L + J_c * a
                if abs(T_ec) > cap_ec:
                    ec_lk, dir_ec = False, _sgn(T_ec, 1.0)
                    T_ec = dir_ec * cap_ec
                    T_c = T_L + J_c * (T_ec + T_m - T_L) / J_mc
                if abs(T_c) > cap_tc:
                    tc_lk, dir_tc = False, _sgn(T_c, 1.0)
                    T_c = dir_tc * cap_tc
                    if ec_lk:
                        T_ec = T_eh - J_e * (T_eh + T_m - T_c) / J_em
                        if abs(T_ec) > cap_ec:
                            ec_lk, dir_ec = False, _sgn(T_ec, 1.0)
                            T_ec = dir_ec * cap_ec
            elif ec_lk:
                T_ec = T_eh - J_e * (T_eh + T_m - T_c) / J_em
                if abs(T_ec) > cap_ec:
                    ec_lk, dir_ec = False, _sgn(T_ec, 1.0)
                    T_ec = dir_ec * cap_ec
            elif tc_lk:
                T_c = T_L + J_c * (T_ec + T_m - T_L) / J_mc
                if abs(T_c) > cap_tc:
                    tc_lk, dir_tc = False, _sgn(T_c, 1.0)
                    T_c = dir_tc * cap_tc
            if not ec_lk:
                energy += abs(T_ec * s_ec) * dt
            # J dw = sum of torques (locked bodies get the same acceleration by construction)
            if w_e > 0.0 or T_eh - T_ec > f0:
                # an engine at rest stays there until the torque on it beats its breakaway friction
                w_e += (T_eh - T_ec) / J_e * dt
                if w_e < 0.0:
                    w_e = 0.0      # and it does not turn backwards
            w_m += (T_ec + T_m - T_c) / J_m * dt
            w_c += (T_c - T_L) / J_c * dt
            if tc_lk:
                w_c = w_m
            elif (w_m - w_c == 0.0 or (w_m - w_c > 0.0) != (s_tc > 0.0)) and cap_tc > 0.0:
                # transmission clutch slip crossed zero: lock if the required torque fits
                if ec_lk:
                    a = (T_eh + T_m - T_L) / J_emc
                    req = T_L + J_c * a
                else:
                    req = T_L + J_c * (T_ec + T_m - T_L) / J_mc
                if abs(req) <= cap_tc:
                    J_in = J_em if ec_lk else J_m
                    w_m = w_c = (J_in * w_m + J_c * w_c) / (J_in + J_c)
                    tc_lk = True
            if ec_lk:
                w_e = w_m
            elif (w_e - w_m == 0.0 or (w_e - w_m > 0.0) != (s_ec > 0.0)) and cap_ec > 0.0:
                # engine clutch slip crossed zero: lock if the required torque fits
                if tc_lk:
                    req = T_eh - J_e * (T_eh + T_m - T_L) / J_emc
                else:
                    req = T_eh - J_e * (T_eh + T_m - T_c) / J_em
                if abs(req) <= cap_ec:
                    J_out = J_mc if tc_lk else J_m
                    w_e = w_m = (J_e * w_e + J_out * w_m) / (J_e + J_out)
                    if tc_lk:
                        w_c = w_m
                    ec_lk = True
            # wheel: J_v dw_w = T_o - T_g - T_a - T_fw, T_fw Coulomb (brakes + rolling)
            T_w = T_o - T_g - c_aero * w_w * abs(w_w)
            if w_lk and abs(T_w) > C_w:
                w_lk, dir_w = False, _sgn(T_w, 1.0)
            if not w_lk:
                w_old = w_w
                w_w += (T_w - (C_w if w_w > 0.0 else (-C_w if w_w < 0.0 else dir_w * C_w))) / J_v * dt
                if (w_w == 0.0 or (w_w > 0.0) != (w_old > 0.0)) and abs(T_w) <= C_w:
                    w_w = 0.0
                    w_lk = True
            # shaft twist with the new speeds: dphi = (w_c/R - w_w) dt
            phi += (w_c * inv_R - w_w) * dt
        self.n_steps = k
        self.w_e, self.w_m, self.w_c, self.w_w, self.phi, self.t_ind_nm = w_e, w_m, w_c, w_w, phi, T_ind
        self.ec_locked, self.tc_locked, self.wheel_locked = ec_lk, tc_lk, w_lk
        self.dir_ec, self.dir_tc, self.dir_w = dir_ec, dir_tc, dir_w
        act.p_actual_bar = p_a
        self.eng_torque_nm, self.clutch_torque_nm, self.trans_clutch_torque_nm = T_e, T_ec, T_c
        self.output_torque_nm, self.clutch_capacity_nm = T_o, cap_ec
        self.slip_energy_j += energy
        self._slow_energy_j += energy
        self._slow_steps += n
        if self._slow_steps >= self._slow_every:
            self._update_slow()

    def _update_slow(self) -> None:
        pack = self.pack
        pack.heat(self._slow_energy_j, self._slow_steps * self.dt_s)
        self.actuator.set_oil_temperature(pack.oil_temp_degc)
        self._slow_energy_j = 0.0
        self._slow_steps = 0
        self._clutch_map = (pack.friction_gain, pack.kiss_bar, pack.curve, pack.drag_nm_s_rad)

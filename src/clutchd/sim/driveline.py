"""Motor, transmission (gears and shifts) and vehicle of the virtual P2 hybrid.

Transmission model (lumped, method.md driveline): the motor drives the
transmission input J_c through the transmission clutch T_c; J_c drives the
output shaft through the total ratio R = i_t i_f. A shift is

    prepare  torque phase: ShiftActive = 1, GearActual = 15, old ratio, the
             hybrid controller reduces the input torque (intervention)
    inertia  ratio change: w_c is rescaled so the output speed w_c/R stays
             continuous, the transmission clutch slips at the shift capacity
             until w_m = w_c (the input speed is synchronised), then locks
    finish   capacity back to the locked value; GearActual = new gear

Neutral (``Tcu.select_neutral``, the neutral idle-slip scenario): GearActual = 0,
the transmission clutch open (capacity 0) and no shifts, so the motor and the
transmission input are decoupled: J_m dw_m = T_ec + T_m.

Units: rad/s, Nm, s, km/h where named.
"""

from __future__ import annotations

from dataclasses import dataclass

from clutchd.params import param, require, table

KPH_PER_M_S = 3.6
GRAVITY_M_S2 = 9.81
GEAR_BETWEEN = 15        # TCU_1.GearActual while shifting
GEAR_NEUTRAL = 0         # TCU_1.GearActual in neutral


@dataclass(frozen=True)
class MotorParams:
    """Traction motor between engine clutch and transmission.

    Sources: J_m 0.07 kg m^2 (rotor + clutch hub) is DESIGN.md's; 200 Nm / 38 kW
    is the class of the P2 motors of C/D-segment hybrids (e.g. Hyundai's TMED,
    the W/N papers' test vehicle type). The inverter's torque estimate error is
    a scenario choice (0 by default).
    """

    inertia_kg_m2: float = param(0.07, 0.005, 5.0, "kg m^2")
    max_torque_nm: float = param(200.0, 1.0, 2000.0, "Nm")
    max_power_w: float = param(38000.0, 100.0, 1e6, "W")
    torque_report_gain: float = param(1.0, 0.5, 2.0, "", "MCU_1.MotTorque = gain * true torque")

    def limit_nm(self, torque_nm: float, speed_rad_s: float) -> float:
        """The inverter's limits: |T_m| <= min(T_max, P_max / |w_m|)."""
        w = abs(speed_rad_s)
        t_max = min(self.max_torque_nm, self.max_power_w / w) if w > 0.0 else self.max_torque_nm
        return max(-t_max, min(t_max, torque_nm))


@dataclass(frozen=True)
class TransmissionParams:
    """6-speed automatic without torque converter (the P2 motor takes its place).

    Sources: ratios, final drive and J_c are DESIGN.md's (the ratios of Hyundai's
    A6 6-speed family used in its P2 hybrids). Shift times and the shift
    schedule are typical of a 6AT: ~0.15 s torque phase, a 0.2-0.4 s inertia
    phase, upshifts at 1500-2000 rpm input speed under moderate load.
    """

    input_inertia_kg_m2: float = param(0.05, 0.001, 5.0, "kg m^2", "J_c")
    ratios: tuple[float, ...] = table((4.212, 2.637, 1.800, 1.386, 1.000, 0.772), "", "i_t by gear")
    final_drive: float = param(3.195, 0.5, 10.0, "", "i_f")
    locked_capacity_nm: float = param(600.0, 1.0, 1e4, "Nm", "transmission clutch capacity in gear")
    shift_capacity_nm: float = param(140.0, 1.0, 1e4, "Nm", "oncoming clutch capacity, inertia phase")
    prepare_s: float = param(0.15, 0.0, 5.0, "s")
    finish_s: float = param(0.15, 0.0, 5.0, "s")
    inertia_timeout_s: float = param(2.0, 0.1, 10.0, "s", "end the inertia phase even if not synchronised")
    min_gear_hold_s: float = param(1.5, 0.0, 60.0, "s", "no new shift within this time after one")
    upshift_kph: tuple[float, ...] = table((12.0, 25.0, 38.0, 52.0, 68.0), "km/h", "gear g -> g+1 above")
    downshift_kph: tuple[float, ...] = table((7.0, 18.0, 30.0, 44.0, 60.0), "km/h", "gear g+1 -> g below")

    def __post_init__(self) -> None:
        n = len(self.ratios)
        require(1 <= n <= 8, "transmission.ratios: 1..8 gears")
        require(all(r > 0.0 for r in self.ratios), "transmission.ratios must be > 0")
        require(len(self.upshift_kph) == n - 1 and len(self.downshift_kph) == n - 1,
                f"transmission: {n - 1} upshift and downshift speeds for {n} gears")
        require(all(d < u for d, u in zip(self.downshift_kph, self.upshift_kph)),
                "transmission: each downshift speed must be below its upshift speed")

    def total_ratio(self, gear: int) -> float:
        """R = i_t(gear) i_f."""
        return self.ratios[gear - 1] * self.final_drive


@dataclass(frozen=True)
class VehicleParams:
    """Output shaft, wheels, body and brakes.

    Sources: k_o, b_o (half shafts referred to the wheel), r_w, mass and road
    load coefficients are DESIGN.md's (C-segment hatchback: C_d 0.29, A 2.2
    m^2). Four wheels with tyres ~0.9 kg m^2 each. Friction brakes hold up to
    4000 Nm at the wheels (well above 1st-gear engine clutch torque).
    """

    shaft_stiffness_nm_rad: float = param(12000.0, 1.0, 1e7, "Nm/rad", "k_o")
    shaft_damping_nm_s_rad: float = param(60.0, 0.0, 1e5, "Nm s/rad", "b_o")
    backlash_rad: float = param(0.0, 0.0, 0.2, "rad",
                                "driveline lash referred to the output shaft twist: no torque within it")
    wheel_radius_m: float = param(0.317, 0.1, 1.0, "m")
    mass_kg: float = param(1650.0, 100.0, 1e5, "kg")
    wheel_inertia_kg_m2: float = param(3.6, 0.0, 100.0, "kg m^2", "all four wheels")
    rolling_resistance: float = param(0.010, 0.0, 0.1, "", "K_rr")
    air_density_kg_m3: float = param(1.2, 0.5, 2.0, "kg/m^3")
    drag_coefficient: float = param(0.29, 0.0, 2.0, "")
    frontal_area_m2: float = param(2.2, 0.1, 20.0, "m^2")
    grade_rad: float = param(0.0, -0.3, 0.3, "rad")
    max_brake_torque_nm: float = param(4000.0, 0.0, 1e5, "Nm")

    @property
    def inertia_kg_m2(self) -> float:
        """J_v = m r_w^2 + wheel inertias."""
        return self.mass_kg * self.wheel_radius_m ** 2 + self.wheel_inertia_kg_m2


SHIFT_NONE = 0
SHIFT_PREPARE = 1
SHIFT_INERTIA = 2
SHIFT_FINISH = 3


class Tcu:
    """Transmission controller: shift schedule and the shift sequence of the module docstring."""

    __slots__ = ("p", "gear", "target_gear", "phase", "phase_s", "since_shift_s", "neutral")

    def __init__(self, params: TransmissionParams, gear: int) -> None:
        require(1 <= gear <= len(params.ratios), f"initial gear {gear} not in 1..{len(params.ratios)}")
        self.p = params
        self.gear = gear
        self.target_gear = gear
        self.phase = SHIFT_NONE
        self.phase_s = 0.0
        self.since_shift_s = params.min_gear_hold_s
        self.neutral = False

    @property
    def shift_active(self) -> bool:
        return self.phase != SHIFT_NONE

    @property
    def gear_signal(self) -> int:
        """TCU_1.GearActual: the engaged gear, 15 while shifting, 0 in neutral."""
        if self.neutral:
            return GEAR_NEUTRAL
        return GEAR_BETWEEN if self.phase != SHIFT_NONE else self.gear

    def select_neutral(self, plant) -> None:
        """Neutral: the transmission clutch of ``plant`` open (capacity 0), no shifts from now on."""
        self.neutral = True
        plant.tc_capacity_nm = 0.0
        plant.tc_locked = False

    def task(self, dt_s: float, vehicle_speed_kph: float, inhibit: bool, plant) -> None:
        """One TCU period; ``plant`` is a ``Plant`` (ratio and clutch capacity set here)."""
        if self.neutral:
            return
        p = self.p
        self.phase_s += dt_s
        self.since_shift_s += dt_s
        if self.phase == SHIFT_NONE:
            g = self.gear
            want = g
            if g < len(p.ratios) and vehicle_speed_kph > p.upshift_kph[g - 1]:
                want = g + 1
            elif g > 1 and vehicle_speed_kph < p.downshift_kph[g - 2]:
                want = g - 1
            if want != g and not inhibit and self.since_shift_s >= p.min_gear_hold_s:
                self.target_gear = want
                self._enter(SHIFT_PREPARE)
        elif self.phase == SHIFT_PREPARE and self.phase_s >= p.prepare_s:
            plant.change_ratio(p.total_ratio(self.target_gear), p.shift_capacity_nm)
            self._enter(SHIFT_INERTIA)
        elif self.phase == SHIFT_INERTIA and (plant.tc_locked or self.phase_s >= p.inertia_timeout_s):
            self._enter(SHIFT_FINISH)
        elif self.phase == SHIFT_FINISH and self.phase_s >= p.finish_s:
            plant.tc_capacity_nm = p.locked_capacity_nm
            self.gear = self.target_gear
            self.since_shift_s = 0.0
            self._enter(SHIFT_NONE)

    def _enter(self, phase: int) -> None:
        self.phase = phase
        self.phase_s = 0.0

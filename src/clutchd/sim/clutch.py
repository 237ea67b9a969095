"""Wet engine clutch pack: torque capacity from pressure, friction and heat.

Capacity (Coulomb part) and the torque the pack transmits while slipping:

    T_cap = g(theta_p) * F(p_a - p_kiss(theta_p)),   F = 0 at and below 0
    T_ec  = sign(w_e - w_m) * T_cap + b_drag * (w_e - w_m)        (slipping)
    |T_ec| <= T_cap                                                (locked, stick)

    F          pack engagement curve at reference friction: torque vs pressure
               above the touch point (its progressive start is the cushion springs)
    g          friction gain mu(theta_p)/mu_ref, rising with pack temperature
    p_kiss     touch-point pressure p_kiss(theta_o), falling with oil temperature
    b_drag     viscous drag of the open pack (oil shear)

Thermal model, two nodes (pack: plates and drum; oil: transmission fluid):

    C_p d(theta_p)/dt = P_slip - G_po (theta_p - theta_o),   P_slip = |T_ec (w_e - w_m)|
    C_o d(theta_o)/dt = G_po (theta_p - theta_o) - G_oa (theta_o - theta_amb)

so over repeated slip engagements the touch point drifts down and the friction
gain rises (the TPTM of W Fig. 14-15 shifts left and steepens), and the warmer
oil narrows the actuator's play (``actuator.ActuatorParams.play_width_bar``).

Which temperature drives what: friction is a property of the plate interface,
so g follows the pack node, within an engagement. The touch point is where the
piston has taken up the pack clearance against its return spring; the spring and
the clearance barely change with a few kelvin of plate temperature (steel
expands ~12e-6/K: microns over a 1-2 mm clearance), while the oil's temperature
changes the hydraulic side (viscosity, leakage, the balance chamber): p_kiss
follows the oil node, the slow drift of W Fig. 15 over dozens of engagements.
Units: bar, Nm, rad/s, degC, J/K, W/K.
"""

from __future__ import annotations

from dataclasses import dataclass

from clutchd.params import param, require, require_increasing, table
from clutchd.sim.tables import Table


@dataclass(frozen=True)
class ClutchParams:
    """True friction pack of the shipped virtual vehicle.

    Sources: the engagement curve is DESIGN.md's nominal TPTM shifted by its
    1.0 bar intercept (so that truth alpha and beta are exact, see
    ``truth.py``). Its 40 Nm/bar asymptotic slope is a physical pack:
    mu n r_m A_p = 0.12 * 8 faces * 0.075 m * 55.6 cm^2 * 1e5 Pa/bar = 40 Nm/bar
    (mu ~0.12 for paper friction material in ATF). The temperature coefficients
    are chosen so a 60-engagement idle run (pack +50 K, oil +20 K) steepens the map
    by about 15 % and moves the touch point by about -0.2 bar, the trend of W Fig. 15.
    """

    pack_dp_bar: tuple[float, ...] = table((0.0, 0.25, 0.5, 1.0, 1.5, 2.0, 3.0, 4.0, 5.0, 7.0, 9.0), "bar",
                                           "pressure above the touch point")
    pack_torque_nm: tuple[float, ...] = table((0.0, 4.0, 10.0, 26.0, 44.0, 63.0, 102.0, 142.0, 182.0,
                                               262.0, 342.0), "Nm", "capacity at friction gain 1")
    friction_gain_ref: float = param(1.0, 0.2, 5.0, "", "mu/mu_ref at temp_ref_degc")
    friction_gain_per_k: float = param(0.003, -0.02, 0.02, "1/K", "relative change of mu per kelvin")
    kiss_ref_bar: float = param(1.0, 0.1, 10.0, "bar", "touch-point pressure at oil temperature temp_ref_degc")
    kiss_per_k_oil_bar: float = param(-0.01, -0.05, 0.05, "bar/K",
                                      "touch-point pressure change per kelvin of oil temperature")
    kiss_min_bar: float = param(0.4, 0.0, 10.0, "bar", "lower bound of the touch point (spring preload)")
    temp_ref_degc: float = param(40.0, -40.0, 200.0, "degC")
    drag_nm_s_rad: float = param(0.005, 0.0, 1.0, "Nm s/rad", "open-pack viscous drag")
    # wear (off by default, not in the papers): the friction material thins with the energy
    # slipped through it, the piston travels further before it reaches the pack, so the
    # touch-point pressure falls: p_kiss -= wear_bar_per_mj * E_slip, from wear_initial_bar
    wear_bar_per_mj: float = param(0.0, 0.0, 1000.0, "bar/MJ", "touch-point fall per MJ of slip energy")
    wear_initial_bar: float = param(0.0, 0.0, 10.0, "bar", "touch-point fall already worn at the start")

    def __post_init__(self) -> None:
        require_increasing("clutch.pack_dp_bar", self.pack_dp_bar)
        require_increasing("clutch.pack_torque_nm", self.pack_torque_nm, strict=False)
        require(len(self.pack_dp_bar) == len(self.pack_torque_nm),
                "clutch.pack_torque_nm: one torque per pack_dp_bar point")
        require(self.pack_dp_bar[0] == 0.0 and self.pack_torque_nm[0] == 0.0,
                "clutch pack curve must start at (0 bar, 0 Nm): no torque at the touch point")


@dataclass(frozen=True)
class ThermalParams:
    """Pack and oil heat capacities and conductances.

    Sources: pack ~1.6 kg of steel plates (c = 460 J/kg K) plus friction plates
    and drum share -> 900 J/K; ~7 l ATF (0.85 kg/l, c = 1.9 kJ/kg K) -> 12 kJ/K.
    Pack-to-oil conductance of a cooled wet pack (h ~ 500-1000 W/m^2 K over
    ~0.06 m^2) -> 45 W/K, i.e. a 20 s pack time constant; oil to cooler 25 W/K
    (8 min). A 60 Nm idle slip engagement (84 rad/s, ~5 s) puts ~20 kJ into the
    pack, +20 K.
    """

    pack_heat_capacity_j_k: float = param(900.0, 1.0, 1e6, "J/K")
    oil_heat_capacity_j_k: float = param(12000.0, 1.0, 1e7, "J/K")
    pack_to_oil_w_k: float = param(45.0, 0.0, 1e5, "W/K")
    oil_to_ambient_w_k: float = param(25.0, 0.0, 1e5, "W/K")
    ambient_degc: float = param(30.0, -40.0, 150.0, "degC", "oil cooler outlet / surroundings")
    pack_init_degc: float = param(40.0, -40.0, 250.0, "degC")
    oil_init_degc: float = param(40.0, -40.0, 200.0, "degC")


class ClutchPack:
    """Thermal state of the pack and the capacity map it implies."""

    __slots__ = ("params", "thermal", "pack_temp_degc", "oil_temp_degc", "friction_gain",
                 "kiss_bar", "curve", "drag_nm_s_rad", "wear_bar")

    def __init__(self, params: ClutchParams, thermal: ThermalParams) -> None:
        self.params = params
        self.thermal = thermal
        self.curve = Table(params.pack_dp_bar, params.pack_torque_nm, "clutch pack curve")
        self.drag_nm_s_rad = params.drag_nm_s_rad
        self.pack_temp_degc = thermal.pack_init_degc
        self.oil_temp_degc = thermal.oil_init_degc
        self.friction_gain = params.friction_gain_ref
        self.kiss_bar = params.kiss_ref_bar
        self.wear_bar = params.wear_initial_bar
        self._update_map()

    def capacity_nm(self, p_actual_bar: float) -> float:
        """T_cap = g F(p_a - p_kiss) (the plant loop inlines the same expression)."""
        dp = p_actual_bar - self.kiss_bar
        return self.friction_gain * self.curve(dp) if dp > 0.0 else 0.0

    def heat(self, slip_energy_j: float, elapsed_s: float) -> None:
        """Advance both nodes by ``elapsed_s`` with ``slip_energy_j`` put into the pack."""
        th = self.thermal
        q_po = th.pack_to_oil_w_k * (self.pack_temp_degc - self.oil_temp_degc)
        q_oa = th.oil_to_ambient_w_k * (self.oil_temp_degc - th.ambient_degc)
        # C_p d(theta_p) = P_slip dt - G_po (theta_p - theta_o) dt   (explicit Euler: tau >= 20 s >> dt)
        self.pack_temp_degc += (slip_energy_j - q_po * elapsed_s) / th.pack_heat_capacity_j_k
        # C_o d(theta_o) = G_po (theta_p - theta_o) dt - G_oa (theta_o - theta_amb) dt
        self.oil_temp_degc += (q_po - q_oa) * elapsed_s / th.oil_heat_capacity_j_k
        # wear: d(p_wear) = k_wear E_slip  (bar per MJ)
        self.wear_bar += self.params.wear_bar_per_mj * slip_energy_j * 1e-6
        self._update_map()

    def _update_map(self) -> None:
        p = self.params
        # g = g_ref (1 + k_mu (theta_p - theta_ref))
        self.friction_gain = max(
            p.friction_gain_ref * (1.0 + p.friction_gain_per_k * (self.pack_temp_degc - p.temp_ref_degc)), 0.0)
        # p_kiss = p_kiss_ref + k_kiss (theta_o - theta_ref) - p_wear, not below the spring preload
        # (p_wear = 0 without wear: x - 0.0 is x, the shipped scenarios are unchanged to the bit)
        self.kiss_bar = max(p.kiss_ref_bar + p.kiss_per_k_oil_bar * (self.oil_temp_degc - p.temp_ref_degc)
                            - self.wear_bar, p.kiss_min_bar)

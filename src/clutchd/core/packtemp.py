"""Pack temperature from slip energy, and the friction factor it implies (departure: not in the papers).

The TPTM model T = alpha f_n(p - beta) (W17) is one map per clutch state, but a
slipping pack heats within one engagement: on the virtual vehicle's idle slip
engagements the friction rises 3-6 % over one 3 s hold and recovers in the rest,
faster than alpha can be learned without following T_ec_hat's noise. clutchd
predicts that fast part from the heat the slip puts into the pack, as production
clutch controllers do with their clutch temperature models, and the adapters
learn the slow rest:

    C_p d(Delta)/dt = P_slip - G_po Delta,   P_slip = T_ec |w_e - w_m|   (pack above the oil, K)
    theta_p = theta_oil + Delta                                      (theta_oil measured)
    phi_mu = 1 + k_mu (theta_p - theta_ref)                          (friction relative to the pack at theta_ref)
    T = alpha phi_mu f_n(p - beta)                                   (W17 with the temperature predicted)

so alpha is the slope gain of a pack at ``TptmParams.temp_ref_degc``, the value
learned and persisted. With ``friction_per_k`` = 0 the factor is 1: the papers'
model. Before the first oil temperature theta_oil is taken as theta_ref, and a
missing one keeps the last. Exact ZOH of the first-order node with P_slip held
over the tick.

Symbols: Delta ``rise_k`` (K), C_p ``heat_capacity_j_k`` (J/K), G_po
``to_oil_w_k`` (W/K), k_mu ``friction_per_k`` (1/K), P_slip W.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from clutchd.params import param

FACTOR_MIN = 0.1   # phi_mu's floor: a factor near 0 would ask the feedforward for unbounded pressure


@dataclass(frozen=True)
class PackThermalParams:
    """The pack's thermal node and friction sensitivity (nominal design values).

    Defaults: the shipped virtual vehicle's pack (sim/clutch.py ThermalParams and
    ClutchParams, with their sources): ~1.6 kg of steel plates with friction plates
    and drum, a cooled wet pack's conductance to the oil, and mu +0.3 %/K.
    """

    heat_capacity_j_k: float = param(900.0, 1.0, 1e6, "J/K", "C_p: plates, friction plates and drum")
    to_oil_w_k: float = param(45.0, 0.0, 1e5, "W/K", "G_po: pack to oil conductance")
    friction_per_k: float = param(0.003, -0.02, 0.02, "1/K",
                                  "k_mu: relative change of the friction coefficient per kelvin; 0: no "
                                  "prediction (the papers' model)")
    rise_max_k: float = param(150.0, 0.0, 1000.0, "K", "bound of the predicted rise above the oil")


class PackTemperature:
    """Delta, the pack's rise above the oil, from the slip power; ``factor`` = phi_mu."""

    __slots__ = ("rise_k", "oil_temp_degc", "factor", "_decay", "_gain", "_k_mu", "_rise_max_k", "_temp_ref_degc")

    def __init__(self, params: PackThermalParams, temp_ref_degc: float, dt_s: float) -> None:
        tau_s = params.heat_capacity_j_k / params.to_oil_w_k if params.to_oil_w_k > 0.0 else math.inf
        # Delta_k+1 = e Delta_k + (1 - e) tau P / C_p,  e = exp(-dt/tau)  (exact ZOH; tau = inf: integrator)
        self._decay = math.exp(-dt_s / tau_s)
        self._gain = (tau_s * (1.0 - self._decay) if math.isfinite(tau_s) else dt_s) / params.heat_capacity_j_k
        self._k_mu = params.friction_per_k
        self._rise_max_k = params.rise_max_k
        self._temp_ref_degc = temp_ref_degc
        self.rise_k = 0.0
        self.oil_temp_degc = temp_ref_degc
        self.factor = 1.0

    def step(self, slip_power_w: float, oil_temp_degc: float) -> float:
        """One tick with ``slip_power_w`` put into the pack (a non-finite or negative power counts as 0)."""
        power = slip_power_w if 0.0 < slip_power_w < math.inf else 0.0     # NaN fails the comparisons: 0
        rise = self._decay * self.rise_k + self._gain * power
        self.rise_k = rise if rise < self._rise_max_k else self._rise_max_k
        if math.isfinite(oil_temp_degc):
            self.oil_temp_degc = oil_temp_degc
        # phi_mu = 1 + k_mu (theta_oil + Delta - theta_ref), kept positive (a map must carry torque)
        factor = 1.0 + self._k_mu * (self.oil_temp_degc + self.rise_k - self._temp_ref_degc)
        self.factor = factor if factor > FACTOR_MIN else FACTOR_MIN
        return self.factor

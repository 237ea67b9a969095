"""Pack temperature from slip energy and the friction factor (packtemp.py), against the node's closed form."""

import math

import pytest

from clutchd.core.packtemp import PackTemperature, PackThermalParams

DT = 0.01
PARAMS = PackThermalParams()
TAU_S = PARAMS.heat_capacity_j_k / PARAMS.to_oil_w_k
REF_DEGC = 40.0


def test_constant_power_rises_to_p_over_g_with_the_node_time_constant_and_cools_back():
    pack = PackTemperature(PARAMS, REF_DEGC, DT)
    power_w = 4500.0
    for _ in range(round(TAU_S / DT)):
        pack.step(power_w, REF_DEGC)
    steady_k = power_w / PARAMS.to_oil_w_k
    # Delta(t) = P/G (1 - exp(-t/tau)): exact ZOH, so equal at the ticks to rounding
    assert pack.rise_k == pytest.approx(steady_k * (1.0 - math.exp(-1.0)), rel=1e-9)
    for _ in range(round(10 * TAU_S / DT)):
        pack.step(power_w, REF_DEGC)
    assert pack.rise_k == pytest.approx(steady_k, rel=1e-4)
    start_k = pack.rise_k
    for _ in range(round(TAU_S / DT)):
        pack.step(0.0, REF_DEGC)
    assert pack.rise_k == pytest.approx(start_k * math.exp(-1.0), rel=1e-9)


def test_friction_factor_follows_pack_temperature_above_the_reference():
    pack = PackTemperature(PARAMS, REF_DEGC, DT)
    assert pack.step(0.0, REF_DEGC) == 1.0
    assert pack.step(0.0, 60.0) == pytest.approx(1.0 + PARAMS.friction_per_k * 20.0, rel=1e-12)
    # a missing oil temperature keeps the last; NaN, infinite or negative power heats nothing
    rise = pack.rise_k
    assert pack.step(math.nan, math.nan) == pytest.approx(1.0 + PARAMS.friction_per_k * 20.0, rel=1e-12)
    pack.step(math.inf, 60.0)
    pack.step(-100.0, 60.0)
    assert pack.rise_k == rise == 0.0


def test_no_friction_sensitivity_is_the_papers_model():
    pack = PackTemperature(PackThermalParams(friction_per_k=0.0), REF_DEGC, DT)
    for _ in range(1000):
        assert pack.step(20000.0, 90.0) == 1.0
    assert 0.0 < pack.rise_k <= PARAMS.rise_max_k

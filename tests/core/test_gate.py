"""Output gate: a specification with the limits as class constants, inherited per configuration."""

import math

import pytest

from clutchd.core.gate import COUNTER_NAMES, GateParams, OutputGate
from clutchd.core.types import TickOutputs

DT = 0.01


class GateSpec:
    """Limits of one gate configuration; every test packs values around them."""

    P_MIN, P_MAX, P_RATE = 0.0, 12.0, 100.0
    C_MIN, C_MAX, C_RATE = 0.0, 1000.0, 30000.0
    SAFE_P, SAFE_C = 0.0, 0.0

    def gate(self) -> OutputGate:
        return OutputGate(GateParams(p_min_bar=self.P_MIN, p_max_bar=self.P_MAX, p_rate_bar_s=self.P_RATE,
                                     c_min_ma=self.C_MIN, c_max_ma=self.C_MAX, c_rate_ma_s=self.C_RATE,
                                     safe_pressure_bar=self.SAFE_P, safe_current_ma=self.SAFE_C), DT)

    @staticmethod
    def apply(gate: OutputGate, pressure: float, current: float) -> tuple[float, float]:
        out = TickOutputs(target_pressure_bar=pressure, target_current_ma=current)
        gate.apply(out)
        return out.target_pressure_bar, out.target_current_ma

    def walk_to(self, gate: OutputGate, pressure: float, current: float) -> None:
        """Approach a value within the rate limits."""
        for _ in range(2000):
            p, c = self.apply(gate, pressure, current)
            if p == pressure and c == current:
                return
        raise AssertionError("did not reach the value")

    def test_values_inside_the_limits_pass_unchanged(self):
        gate = self.gate()
        mid_p, mid_c = (self.P_MIN + self.P_MAX) / 2, (self.C_MIN + self.C_MAX) / 2
        self.walk_to(gate, mid_p, mid_c)
        step_p, step_c = 0.999 * self.P_RATE * DT, 0.999 * self.C_RATE * DT
        assert self.apply(gate, mid_p + step_p, mid_c - step_c) == (mid_p + step_p, mid_c - step_c)
        assert all(v == 0 for k, v in gate.counters.items() if k != "pressure_rate" and k != "current_rate")

    def test_absolute_limits(self):
        gate = self.gate()
        self.walk_to(gate, self.P_MAX, self.C_MAX)
        assert self.apply(gate, self.P_MAX + 0.01, self.C_MAX + 0.1) == (self.P_MAX, self.C_MAX)
        assert gate.counters["pressure_abs"] == 1 and gate.counters["current_abs"] == 1
        self.walk_to(gate, self.P_MIN, self.C_MIN)
        assert self.apply(gate, self.P_MIN - 0.01, self.C_MIN - 0.1) == (self.P_MIN, self.C_MIN)
        assert gate.counters["pressure_abs"] == 2 and gate.counters["current_abs"] == 2

    def test_rate_limits(self):
        gate = self.gate()
        start_p, start_c = self.SAFE_P, self.SAFE_C
        p, c = self.apply(gate, self.P_MAX, self.C_MAX)
        assert p == pytest.approx(start_p + self.P_RATE * DT)
        assert c == pytest.approx(start_c + self.C_RATE * DT)
        assert gate.counters["pressure_rate"] == 1 and gate.counters["current_rate"] == 1
        p2, c2 = self.apply(gate, self.P_MIN, self.C_MIN)
        assert p2 == pytest.approx(max(self.P_MIN, p - self.P_RATE * DT))
        assert c2 == pytest.approx(max(self.C_MIN, c - self.C_RATE * DT))

    @pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
    def test_non_finite_commands_keep_the_last_safe_value(self, bad):
        gate = self.gate()
        mid_p, mid_c = (self.P_MIN + self.P_MAX) / 2, (self.C_MIN + self.C_MAX) / 2
        self.walk_to(gate, mid_p, mid_c)
        assert self.apply(gate, bad, bad) == (mid_p, mid_c)
        assert gate.counters["pressure_nonfinite"] == 1 and gate.counters["current_nonfinite"] == 1

    def test_non_finite_telemetry_is_zeroed_and_counted(self):
        gate = self.gate()
        out = TickOutputs(est_clutch_torque_nm=math.nan, slope_gain=math.inf, parallel_shift_bar=0.1)
        gate.apply(out)
        assert out.est_clutch_torque_nm == 0.0 and out.slope_gain == 0.0 and out.parallel_shift_bar == 0.1
        assert gate.counters["telemetry_nonfinite"] == 2
        assert set(gate.counters) == set(COUNTER_NAMES)


class TestDefaultGate(GateSpec):
    def test_defaults_are_these_limits(self):
        p = GateParams()
        assert (p.p_min_bar, p.p_max_bar, p.p_rate_bar_s) == (self.P_MIN, self.P_MAX, self.P_RATE)
        assert (p.c_min_ma, p.c_max_ma, p.c_rate_ma_s) == (self.C_MIN, self.C_MAX, self.C_RATE)


class TestNarrowGate(GateSpec):
    P_MIN, P_MAX, P_RATE = 0.5, 6.0, 10.0
    C_MIN, C_MAX, C_RATE = 100.0, 700.0, 2000.0
    SAFE_P, SAFE_C = 0.5, 100.0


def test_inconsistent_gate_limits_are_rejected():
    with pytest.raises(ValueError):
        GateParams(p_min_bar=5.0, p_max_bar=5.0)
    with pytest.raises(ValueError):
        GateParams(safe_current_ma=2000.0)

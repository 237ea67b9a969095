"""Nominal maps f_n (TPTM) and h_n (CPM): monotone tables, exact inverses, rejected at load."""

import random

import pytest

from clutchd.core.feedforward import FeedforwardParams
from clutchd.core.tptm import MonotoneMap, TptmParams

TPTM = TptmParams()
FF = FeedforwardParams()
F_N = MonotoneMap(TPTM.pressure_bar, TPTM.torque_nm)
H_N = MonotoneMap(FF.cpm_current_ma, FF.cpm_pressure_bar)


def test_table_points_and_interpolation():
    for p, t in zip(TPTM.pressure_bar, TPTM.torque_nm):
        assert F_N.value(p) == pytest.approx(t, abs=1e-12)
    assert F_N.value(1.75) == pytest.approx(18.0)          # between (1.5, 10) and (2.0, 26)
    assert F_N.value(-3.0) == 0.0                           # below the table: flat
    assert F_N.value(11.0) == pytest.approx(382.0)          # above: last slope 40 Nm/bar


def test_x_intercept_is_the_end_of_the_dead_zone():
    assert F_N.x_floor == 1.0
    assert F_N.inverse(0.0) == 1.0
    assert F_N.inverse(-5.0) == 1.0
    assert H_N.x_floor == 150.0


def test_derivative_is_the_segment_slope():
    assert F_N.derivative(0.5) == 0.0
    assert F_N.derivative(1.1) == pytest.approx(16.0)
    assert F_N.derivative(1.25) == pytest.approx(24.0)     # right derivative at a knot
    assert F_N.derivative(20.0) == pytest.approx(40.0)
    assert F_N.derivative(-1.0) == 0.0


@pytest.mark.parametrize("seed", range(5))
def test_tptm_inverse_is_exact_to_the_forward_map(seed):
    rng = random.Random(seed)
    for _ in range(200):
        t = rng.uniform(0.0, 400.0)
        assert F_N.value(F_N.inverse(t)) == pytest.approx(t, abs=1e-9)
        p = rng.uniform(1.0, 12.0)                        # strictly increasing part
        assert F_N.inverse(F_N.value(p)) == pytest.approx(p, abs=1e-9)


def test_cpm_round_trip_within_5_mbar():
    rng = random.Random(7)
    for _ in range(500):
        p = rng.uniform(0.0, 12.0)
        assert abs(H_N.value(H_N.inverse(p)) - p) <= 0.005


@pytest.mark.parametrize("torque", [
    (0.0, 0.0, 4.0, 10.0, 26.0, 44.0, 40.0, 102.0, 142.0, 182.0, 262.0, 342.0),   # decreasing
    (0.0, 0.0, 4.0, 10.0, 10.0, 44.0, 63.0, 102.0, 142.0, 182.0, 262.0, 342.0),   # flat after rising
    (0.0, 0.0, 4.0, 10.0, 26.0, 44.0, 63.0, 102.0, 142.0, 182.0, 342.0, 342.0),   # flat end
    (1.0, 1.0, 4.0, 10.0, 26.0, 44.0, 63.0, 102.0, 142.0, 182.0, 262.0, 342.0),   # torque not 0 below lambda_n
    (0.0, 0.0, 4.0, 10.0, 26.0, 44.0, 63.0, 102.0, 142.0, 182.0, 262.0, float("nan")),
    (0.0, 4.0, 10.0),                                                             # length mismatch
])
def test_non_monotone_tptm_is_rejected_at_load(torque):
    with pytest.raises(ValueError):
        TptmParams(torque_nm=torque)


def test_non_increasing_pressure_axis_is_rejected():
    with pytest.raises(ValueError):
        TptmParams(pressure_bar=(0.0, 1.0, 1.0, 1.5, 2.0, 2.5, 3.0, 4.0, 5.0, 6.0, 8.0, 10.0))


@pytest.mark.parametrize("pressure", [
    (0.0, 0.0, 0.6, 2.4, 2.0, 7.0, 9.6, 12.0),      # decreasing
    (0.0, 0.0, 0.6, 2.4, 2.4, 7.0, 9.6, 12.0),      # flat after rising
])
def test_non_monotone_cpm_is_rejected_at_load(pressure):
    with pytest.raises(ValueError):
        FeedforwardParams(cpm_pressure_bar=pressure)

"""Feedforward (W37-W39 corrected): exact inverse of the adapted TPTM, clamps, rate limits, modes, fallback."""

import random

import pytest

from clutchd.core.feedforward import FallbackParams, Feedforward, FeedforwardParams, pressure_for_torque
from clutchd.core.tptm import ActuatorModel, MonotoneMap, TptmParams
from clutchd.core.types import (CTRL_FALLBACK, CTRL_LOCKED, CTRL_OPEN, CTRL_TORQUE, MODE_REQ_LOCK, MODE_REQ_OPEN,
                                MODE_REQ_SLIP)

DT = 0.01
TPTM = TptmParams()
F_N = MonotoneMap(TPTM.pressure_bar, TPTM.torque_nm)
TORQUES = [0.5 + k * (TPTM.torque_nm[-1] - 0.5) / 49 for k in range(50)]


def random_alpha_beta(rng: random.Random) -> tuple[float, float]:
    return rng.uniform(TPTM.alpha_min, TPTM.alpha_max), rng.uniform(TPTM.beta_min_bar, TPTM.beta_max_bar)


def test_corrected_w37_inverts_the_adapted_tptm_within_0_1_nm():
    rng = random.Random(3)
    for _ in range(100):
        alpha, beta = random_alpha_beta(rng)
        for torque in TORQUES:
            p_t = pressure_for_torque(F_N, torque, alpha, beta)
            assert abs(alpha * F_N.value(p_t - beta) - torque) <= 0.1


def test_printed_w37_is_not_the_inverse_unless_alpha_is_one():
    """W37/W38 as printed, p_t = alpha f_n^-1(T) + beta: the reason for the correction."""
    alpha, beta = 1.25, 0.1
    worst = max(abs(alpha * F_N.value(alpha * F_N.inverse(t) + beta - beta) - t) for t in TORQUES)
    assert worst > 50.0


def run(ff: Feedforward, ticks: int, request_ok=True, mode=MODE_REQ_SLIP, torque=0.0, alpha=1.0, beta=0.0,
        touch=1.0) -> list[float]:
    return [ff.step(request_ok, mode, torque, alpha, beta, touch) for _ in range(ticks)]


def test_slip_mode_reaches_the_inverse_and_reports_torque_control():
    ff = Feedforward(FeedforwardParams(), FallbackParams(), F_N, DT)
    p = run(ff, 100, torque=63.0 * 1.2, alpha=1.2, beta=-0.2)
    assert p[-1] == pytest.approx(3.0 - 0.2, abs=1e-9)
    assert ff.ctrl_mode == CTRL_TORQUE
    # the request is a capacity: a negative request gives the same pressure
    assert run(ff, 1, torque=-63.0 * 1.2, alpha=1.2, beta=-0.2)[-1] == pytest.approx(2.8, abs=1e-9)


def test_the_pressure_makes_the_request_less_the_drag_and_never_less_than_nothing():
    ff = Feedforward(FeedforwardParams(), FallbackParams(), F_N, DT)
    for _ in range(100):
        p_t = ff.step(True, MODE_REQ_SLIP, -40.0, 1.2, -0.2, 1.0, 0.0, 3.0)
    assert 1.2 * F_N.value(p_t + 0.2) == pytest.approx(37.0, abs=0.1)
    for _ in range(100):
        p_t = ff.step(True, MODE_REQ_SLIP, 2.0, 1.2, -0.2, 1.0, 0.0, 3.0)
    assert p_t == pytest.approx(pressure_for_torque(F_N, 0.0, 1.2, -0.2))


def test_target_pressure_is_clamped():
    params = FeedforwardParams(p_min_bar=0.5, p_max_bar=6.0, p_lock_bar=6.0)
    ff = Feedforward(params, FallbackParams(pressure_bar=0.5), F_N, DT)
    assert max(run(ff, 300, torque=1000.0)) == pytest.approx(6.0)
    assert min(run(ff, 300, torque=0.0, beta=-0.9)) == pytest.approx(max(0.5, 1.0 - 0.9))
    assert min(run(ff, 300, mode=MODE_REQ_OPEN)) == pytest.approx(0.5)


def test_rate_limits_hold_up_and_down():
    params = FeedforwardParams(rate_up_bar_s=20.0, rate_down_bar_s=50.0)
    ff = Feedforward(params, FallbackParams(), F_N, DT)
    up = run(ff, 100, torque=400.0)
    steps_up = [b - a for a, b in zip([0.0] + up, up)]
    assert max(steps_up) == pytest.approx(20.0 * DT)
    assert up[-1] == pytest.approx(params.p_max_bar)
    assert up[round(params.p_max_bar / (20.0 * DT)) - 2] < params.p_max_bar
    down = run(ff, 100, mode=MODE_REQ_OPEN)
    steps_down = [a - b for a, b in zip([up[-1]] + down, down)]
    assert max(steps_down) == pytest.approx(50.0 * DT)
    assert down[-1] == 0.0


def test_open_lock_and_prefill_modes():
    ff = Feedforward(FeedforwardParams(), FallbackParams(), F_N, DT)
    assert run(ff, 300, mode=MODE_REQ_LOCK)[-1] == pytest.approx(FeedforwardParams().p_lock_bar)
    assert ff.ctrl_mode == CTRL_LOCKED
    assert run(ff, 300, mode=MODE_REQ_OPEN)[-1] == 0.0
    assert ff.ctrl_mode == CTRL_OPEN
    prefill = Feedforward(FeedforwardParams(prefill=True, prefill_margin_bar=0.2), FallbackParams(), F_N, DT)
    assert run(prefill, 300, mode=MODE_REQ_OPEN, touch=0.85)[-1] == pytest.approx(0.65)


def test_invalid_request_ramps_to_the_fallback_pressure_at_the_fallback_rate():
    fallback = FallbackParams(pressure_bar=0.0, rate_bar_s=5.0)
    ff = Feedforward(FeedforwardParams(), fallback, F_N, DT)
    run(ff, 300, torque=142.0)                      # 5 bar
    assert ff.p_bar == pytest.approx(5.0)
    ramp = run(ff, 150, request_ok=False, torque=142.0)
    assert ff.ctrl_mode == CTRL_FALLBACK
    steps = [a - b for a, b in zip([5.0] + ramp, ramp)]
    assert all(s == pytest.approx(5.0 * DT) for s in steps[:99])
    assert ramp[98] > 0.0 and ramp[-1] == 0.0


def test_current_from_the_inverse_cpm():
    ff = Feedforward(FeedforwardParams(), FallbackParams(), F_N, DT)
    hn = ff.hn
    for p in [0.05, 0.6, 1.0, 2.4, 4.0, 9.6, 12.0]:
        c = ff.current_for_pressure(p)
        assert abs(hn.value(c) - p) <= 0.005
    # no pressure needed: the solenoid is off, not at the end of the dead zone
    assert ff.current_for_pressure(0.0) == 0.0
    run(ff, 100, torque=63.0)
    assert ff.current_ma == pytest.approx(hn.inverse(3.0))


@pytest.mark.parametrize("kwargs", [dict(p_min_bar=5.0, p_max_bar=4.0), dict(p_lock_bar=11.0)])
def test_inconsistent_limits_are_rejected(kwargs):
    with pytest.raises(ValueError):
        FeedforwardParams(**kwargs)


@pytest.mark.parametrize("compensate", [True, False])
def test_a_falling_torque_request_crosses_the_valve_play(compensate):
    """Valve play 0.12 bar. A hold at 40 Nm, then 36 Nm: with the play inverted the command drops
    by the play as well, so the valve (the adapters' model of it, no dead time or lag) comes down to
    where 36 Nm needs it; uninverted the command stays inside the play and the valve, with it the
    torque, stays at 40 Nm. Rising again to 40 Nm, both are back on the rising branch."""
    half = 0.06
    ff = Feedforward(FeedforwardParams(play_compensation=compensate), FallbackParams(), F_N, DT)
    valve = ActuatorModel(0.0, 0.0, (0.0, 100.0), (2 * half, 2 * half), DT)

    def hold(torque_nm: float) -> float:
        for _ in range(50):
            p_model = valve.step(ff.step(True, MODE_REQ_SLIP, torque_nm, 1.0, 0.0, 1.0, half), 50.0)
        return F_N.value(p_model)

    assert hold(40.0) == pytest.approx(40.0, abs=1e-6)
    assert hold(36.0) == pytest.approx(36.0 if compensate else 40.0, abs=1e-6)
    assert hold(40.0) == pytest.approx(40.0, abs=1e-6)

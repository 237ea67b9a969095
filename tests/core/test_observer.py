"""Forward clutch torque observer (W8-W13 corrected): gains, exact discretization, hold/restart."""

import math

import numpy as np
import pytest

from clutchd.core.observer import ClutchTorqueObserver, ObserverFilter, ObserverParams

J_E = 0.18
W_E = 80.0          # rad/s, a constant engine speed where the speed does not matter


def settled_observer(params: ObserverParams, dt: float, t_e: float = 0.0, w_e: float = W_E) -> ClutchTorqueObserver:
    obs = ClutchTorqueObserver(params, J_E, dt)
    for _ in range(round(2.0 * params.settle_s / dt) + 1):
        obs.step(t_e, w_e, True)
    return obs


def sine_amplitude(samples: np.ndarray, t: np.ndarray, w: float) -> float:
    """Least-squares amplitude of the w component (with offset)."""
    basis = np.column_stack([np.sin(w * t), np.cos(w * t), np.ones_like(t)])
    coef, *_ = np.linalg.lstsq(basis, samples, rcond=None)
    return float(math.hypot(coef[0], coef[1]))


def gain_at(params: ObserverParams, w: float, dt: float, through_speed: bool) -> float:
    """|T_ec_hat| / |T_e - J_e dw_e| for a sine at w, injected through T_e or through w_e."""
    obs = settled_observer(params, dt)
    n = round(40 * 2 * math.pi / w / dt)
    t = np.arange(n) * dt
    out = np.empty(n)
    amp_speed = 1.0
    for k in range(n):
        if through_speed:
            out[k] = obs.step(0.0, W_E + amp_speed * math.sin(w * t[k]), True)
        else:
            out[k] = obs.step(math.sin(w * t[k]), W_E, True)
    keep = slice(n // 2, n)
    input_amp = J_E * w * amp_speed if through_speed else 1.0
    return sine_amplitude(out[keep], t[keep], w) / input_amp


def test_dc_gain_is_one_from_engine_torque():
    obs = settled_observer(ObserverParams(), 0.01, t_e=0.0)
    for _ in range(500):
        t_hat = obs.step(120.0, W_E, True)
    assert t_hat == pytest.approx(120.0, abs=1e-9)


def test_dc_gain_is_one_from_engine_inertia_torque():
    """Constant deceleration a: T_ec_hat -> T_e - J_e a (W1), from sampled speeds only."""
    dt, a = 0.01, -20.0
    obs = settled_observer(ObserverParams(), dt, t_e=50.0, w_e=W_E)
    w = W_E
    for _ in range(1000):
        w += a * dt
        t_hat = obs.step(50.0, w, True)
    assert t_hat == pytest.approx(50.0 - J_E * a, abs=0.02)


@pytest.mark.parametrize("through_speed", [False, True])
@pytest.mark.parametrize("hz", [1.0, 2.5, 5.0])
def test_gain_is_half_at_w0(hz, through_speed):
    params = ObserverParams(bandwidth_hz=hz)
    assert gain_at(params, params.w0_rad_s, 0.01, through_speed) == pytest.approx(0.5, rel=0.02)


def test_cutoff_configuration_gives_minus_3db_at_the_cutoff():
    params = ObserverParams(bandwidth_hz=2.0, bandwidth_kind="cutoff_3db")
    assert params.w0_rad_s == pytest.approx(2 * math.pi * 2.0 / 0.6436, rel=1e-3)
    assert gain_at(params, 2 * math.pi * 2.0, 0.01, False) == pytest.approx(1 / math.sqrt(2), rel=0.02)


@pytest.mark.parametrize("dt", [0.01, 0.001])
def test_step_response_matches_the_continuous_solution(dt):
    """T_ec_hat(t) = T (1 - (1 + w0 t) e^{-w0 t}) for a step T in T_e (critically damped 2nd order)."""
    params = ObserverParams()
    w0 = params.w0_rad_s
    obs = ClutchTorqueObserver(params, J_E, dt)
    obs.step(0.0, W_E, True)           # start at rest, steady state
    step_nm = 100.0
    worst = 0.0
    for k in range(1, round(1.5 / dt)):
        t = k * dt
        expected = step_nm * (1.0 - (1.0 + w0 * t) * math.exp(-w0 * t))
        worst = max(worst, abs(obs.step(step_nm, W_E, True) - expected))
    assert worst <= 0.005 * step_nm


@pytest.mark.parametrize("dt", [0.001, 0.01, 0.05, 0.1])
@pytest.mark.parametrize("hz", [0.5, 2.5, 20.0])
def test_stable_for_any_step_up_to_100_ms(dt, hz):
    obs = ClutchTorqueObserver(ObserverParams(bandwidth_hz=hz), J_E, dt)
    c = obs.coeffs
    radius = max(abs(np.linalg.eigvals(np.array([[c.a11, c.a12], [c.a21, c.a22]]))))
    assert radius < 1.0
    obs.step(0.0, W_E, True)
    response = [obs.step(100.0, W_E, True) for _ in range(round(20.0 / dt))]
    # critically damped: no overshoot, settles on the input
    assert max(response) <= 100.0 + 1e-6
    assert response[-1] == pytest.approx(100.0, abs=1e-6)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, 1e9])
def test_holds_on_invalid_speed_and_continues_without_transient(bad):
    dt = 0.01
    params = ObserverParams()
    obs = settled_observer(params, dt, t_e=60.0)
    assert obs.settled and obs.t_ec_hat_nm == pytest.approx(60.0, abs=1e-6)
    for _ in range(3):     # 30 ms gap, shorter than reinit_after_s
        assert obs.step(60.0, bad, True) == pytest.approx(60.0, abs=1e-6)
        assert not obs.settled
    # speed comes back 0.5 rad/s lower (the engine moved during the gap): no jump in T_ec_hat
    back = [obs.step(60.0, W_E - 0.5, True) for _ in range(100)]
    assert max(abs(v - 60.0) for v in back) < 1e-6
    # a short gap is no restart: the estimate is usable again at once
    assert obs.settled


def test_holds_while_measurements_invalid_and_restarts_after_a_long_gap():
    dt = 0.01
    params = ObserverParams()
    obs = settled_observer(params, dt, t_e=60.0)
    for _ in range(round(params.reinit_after_s / dt) + 5):
        assert obs.step(90.0, W_E, False) == pytest.approx(60.0, abs=1e-6)
    # after a long gap T_ec_hat restarts quasi-statically from T_e, then is not settled for settle_s
    assert obs.step(90.0, W_E, True) == pytest.approx(90.0, abs=1e-6)
    ticks_unsettled = 1
    while not obs.settled:
        obs.step(90.0, W_E, True)
        ticks_unsettled += 1
    assert ticks_unsettled == round(params.settle_s / dt)


def test_holds_on_nan_engine_torque():
    obs = settled_observer(ObserverParams(), 0.01, t_e=40.0)
    assert obs.step(math.nan, W_E, True) == pytest.approx(40.0, abs=1e-6)
    assert obs.step(-1e12, W_E, True) == pytest.approx(40.0, abs=1e-6)


def test_model_filter_is_the_observers_engine_torque_channel():
    """ObserverFilter(u) equals the observer fed T_e = u at a constant speed (same discretization)."""
    dt = 0.01
    obs = settled_observer(ObserverParams(), dt, t_e=0.0, w_e=0.0)
    filt = ObserverFilter(obs.coeffs)
    filt.reset(0.0)
    rng = np.random.default_rng(1)
    for u in rng.normal(scale=30.0, size=300):
        assert filt.step(u) == pytest.approx(obs.step(u, 0.0, True), abs=1e-9)

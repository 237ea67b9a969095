"""The fused clutch torque estimator (core/fused.py): its gains, its response, what it estimates."""

from __future__ import annotations

import math

import numpy as np
import pytest

from clutchd.core.fused import (MODE_NEUTRAL, MODE_OPEN, MODE_RUNNING, N_MODES, FusedEstimator, FusedModel,
                                FusedParams, FusedResponse, estimated_states, prior_covariance)
from clutchd.core.observer import ClutchTorqueObserver, ObserverParams

J_E, J_M, DT_S = 0.18, 0.07, 0.01
IDLE_RAD_S = 800.0 * math.pi / 30.0
RPM = math.pi / 30.0


def estimator(params: FusedParams = FusedParams()) -> FusedEstimator:
    return FusedEstimator(FusedModel(params, J_E, J_M, DT_S), reinit_after_s=0.05, settle_s=0.0,
                          speed_abs_max_rad_s=1500.0, torque_abs_max_nm=2000.0)


def test_the_doubling_solves_the_filter_riccati_equation_as_scipy_does():
    scipy_linalg = pytest.importorskip("scipy.linalg")
    rng = np.random.default_rng(3)
    a = np.eye(3) + 0.01 * rng.normal(size=(3, 3))
    c = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    q = np.diag([1e-4, 2e-4, 1e-2])
    r = np.diag([1e-3, 4e-3])
    p = prior_covariance(a, c, q, r)
    # the filter DARE is the control DARE of (A^T, C^T)
    assert np.allclose(p, scipy_linalg.solve_discrete_are(a.T, c.T, q, r), rtol=1e-8, atol=1e-12)
    residual = a @ p @ a.T - a @ p @ c.T @ np.linalg.inv(c @ p @ c.T + r) @ c @ p @ a.T + q - p
    assert np.max(np.abs(residual)) <= 1e-10 * np.max(np.abs(p))


def test_held_states_get_no_gain():
    model = FusedModel(FusedParams(), J_E, J_M, DT_S)
    for key in range(N_MODES):
        states = estimated_states(bool(key & MODE_OPEN), bool(key & MODE_NEUTRAL), bool(key & MODE_RUNNING))
        gain = model.gains[key]
        for state, row in enumerate(gain.k):
            assert (state in states) or row == (0.0, 0.0, 0.0), (key, state, row)
        assert gain.uses_drag == bool(key & MODE_OPEN)
        # only the open clutch uses the drag pseudo-measurement
        assert all(row[2] == 0.0 for row in gain.k) or gain.uses_drag


@pytest.mark.parametrize("neutral, motor", [(False, False), (False, True), (True, True)])
def test_the_response_filter_is_the_estimators_own_response(neutral, motor):
    """On a noiseless plant driven by T_ec alone, T_ec_hat is FusedResponse[T_ec] to round-off:
    what the adapters put their model through is what the estimate went through."""
    est = estimator()
    w_e, w_m = IDLE_RAD_S, 0.0
    est.step(0.0, 0.0, w_e, w_m, 0.0, False, neutral, True)
    response = FusedResponse(est)
    t_prev, worst = 0.0, 0.0
    for k in range(1500):
        torque = min(k * DT_S / 1.5, 1.0) * 60.0 if k < 500 else 30.0
        t_hat = est.step(0.0, 0.0 if motor else math.nan, w_e, w_m if motor else math.nan, 0.0, False, neutral,
                         True)
        worst = max(worst, abs(t_hat - response.step(t_prev)))
        # the plant over the tick, T_ec held (ZOH is exact for these integrators)
        w_e -= torque / J_E * DT_S
        w_m += torque / J_M * DT_S
        t_prev = torque
    assert worst <= 1e-9


def neutral_idle_slip(est: FusedEstimator, seconds: float, engine_error_nm: float, motor_error_nm: float,
                      seed: int = 1) -> tuple[list[float], list[float]]:
    """Idle slip in neutral (the motor held near 0 rpm by its speed loop), engagements to 60 Nm every
    20 s, white speed noise and a 2 Nm engine torque noise: (fused errors, paper errors) in slip."""
    rng = np.random.default_rng(seed)
    paper = ClutchTorqueObserver(ObserverParams(), J_E, DT_S)
    w_e, w_m = IDLE_RAD_S, 0.0
    fused_err, paper_err = [], []
    for k in range(round(seconds / DT_S)):
        phase = (k * DT_S) % 20.0
        request = (0.0 if phase < 5.0 else 60.0 * min((phase - 5.0) / 1.5, 1.0) if phase < 9.5
                   else max(60.0 - (phase - 9.5) * 60.0, 0.0))
        drag = 0.005 * (w_e - w_m)
        t_ec = request + drag
        t_e = t_ec + 5.0 * (IDLE_RAD_S - w_e)            # the idle speed governor
        t_m = -t_ec - 20.0 * w_m                           # the motor's speed loop
        w_e += (t_e - t_ec + rng.normal(0.0, 2.0)) / J_E * DT_S
        w_m += (t_ec + t_m) / J_M * DT_S
        z_e = w_e + rng.normal(0.0, 2.0 * RPM)
        z_m = w_m + rng.normal(0.0, 0.5 * RPM)
        open_request = phase < 4.5 or phase > 11.0
        # what the ECUs report: T_e_nom off by the engine error, MotTorque by the motor's
        u_e, t_m_reported = t_e - engine_error_nm, t_m - motor_error_nm
        fused = est.step(u_e, t_m_reported, z_e, z_m, 0.005 * (z_e - z_m), open_request, True, True)
        observed = paper.step(u_e, z_e, True)
        if request > 5.0:
            fused_err.append(fused - t_ec)
            paper_err.append(observed - t_ec)
    return fused_err, paper_err


def rms(x) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


@pytest.mark.parametrize("engine_error_nm, motor_error_nm", [(3.0, 0.8), (-2.0, -1.0)])
def test_neutral_idle_slip_the_motor_side_carries_the_estimate(engine_error_nm, motor_error_nm):
    """Both ECU errors are learned while the clutch is open (T_ec pinned by the drag) and the
    motor side carries T_ec while slipping: under 1 Nm RMS where the paper's engine-side observer,
    which cannot see the engine ECU's error, is off by it and its lag."""
    est = estimator()
    fused_err, paper_err = neutral_idle_slip(est, 120.0, engine_error_nm, motor_error_nm)
    assert rms(fused_err) <= 1.0
    assert rms(paper_err) >= 2.0 * rms(fused_err)
    # d_e = true T_e - l T_e_nom = +engine error; d_m = true T_m - reported = +motor error
    assert est.d_e == pytest.approx(engine_error_nm, abs=0.3)
    assert est.d_m == pytest.approx(motor_error_nm, abs=0.1)


def test_invalid_or_non_finite_inputs_hold_the_estimate():
    est = estimator()
    for _ in range(100):
        est.step(20.0, 0.0, IDLE_RAD_S, 0.0, 0.0, False, False, True)
    held = est.t_ec
    for bad in (math.nan, math.inf, -math.inf, 1e9):
        assert est.step(bad, 0.0, IDLE_RAD_S, 0.0, 0.0, False, False, True) == held
        assert est.step(20.0, 0.0, bad, 0.0, 0.0, False, False, True) == held
        assert est.step(20.0, 0.0, IDLE_RAD_S, 0.0, bad, False, False, True) == held
    assert est.step(20.0, 0.0, IDLE_RAD_S, 0.0, 0.0, False, False, False) == held
    assert not est.settled
    # a missing motor side is not a gap: the engine side goes on alone, finite
    for _ in range(100):
        out = est.step(20.0, math.nan, IDLE_RAD_S, math.nan, 0.0, False, True, True)
    assert math.isfinite(out) and not est.motor_ok
    assert out == pytest.approx(20.0, abs=0.5)      # engine at constant speed: T_ec = T_e

"""calibrate's pieces against known truth: synthetic noise, clutchd's own actuator model, bad logs."""

from __future__ import annotations

import math

import numpy as np
import pytest

from clutchd import cli
from clutchd.calibrate.actuator import ActuatorFit
from clutchd.calibrate.noise import signal_noise
from clutchd.calibrate.reading import Series
from clutchd.core.tptm import ActuatorModel

DT_S = 0.01


def _series(noise: np.ndarray, step: float) -> Series:
    """A moving signal (slow sine and ramp, in the unit of the noise) plus noise, quantized to ``step``."""
    t = np.arange(len(noise)) * DT_S
    x = 800.0 + 40.0 * np.sin(2 * math.pi * 0.2 * t) + 3.0 * t + noise
    return Series(t, np.round(x / step) * step, step)


@pytest.mark.parametrize("kind, sigma, step", [("white", 2.0, 0.25), ("angle", 2.0, 0.25), ("white", 0.5, 0.5),
                                               ("angle", 1.0, 0.25)])
def test_noise_sigma_and_kind_of_synthetic_signals(kind, sigma, step):
    rng = np.random.default_rng(7)
    n = 20000
    if kind == "white":
        noise = rng.normal(0.0, sigma, n)
    else:   # an angle sensor's: u_k - u_k-1, u ~ N(0, sigma^2/2) (sim/sensors.py's AngleSpeedNoise)
        u = rng.normal(0.0, sigma / math.sqrt(2.0), n + 1)
        noise = u[1:] - u[:-1]
    res = signal_noise(_series(noise, step), 1.0, True)
    assert res["kind"] == kind
    assert res["sigma"] == pytest.approx(sigma, rel=0.05)
    assert res["rho"] == pytest.approx(0.0 if kind == "white" else -0.5, abs=0.06)
    # the stated uncertainty covers the error (3 sigma)
    assert abs(res["sigma"] - sigma) < 3.0 * res["sigma_sd"] + 0.01 * sigma


def test_the_crank_ripple_is_fitted_on_the_crank_angle_and_left_out_of_the_noise():
    rng = np.random.default_rng(3)
    n = 30000
    t = np.arange(n) * DT_S
    w_true = (800.0 + 100.0 * np.sin(2 * math.pi * 0.05 * t)) * 2 * math.pi / 60   # rad/s
    theta = np.cumsum(w_true) * DT_S
    torque = 20.0 + 20.0 * np.sin(2 * math.pi * 0.01 * t)
    ripple_rpm = (3.0 + 0.02 * torque) * np.sin(2.0 * theta)
    rpm = w_true * 60 / (2 * math.pi) + ripple_rpm + rng.normal(0.0, 2.0, n)
    step = 0.25
    speed = Series(t, np.round(rpm / step) * step * 2 * math.pi / 60, step * 2 * math.pi / 60)
    res = signal_noise(speed, 60 / (2 * math.pi), True, speed, Series(t, torque, 0.1))
    assert res["sigma"] == pytest.approx(2.0, rel=0.05) and res["kind"] == "white"
    assert res["ripple_rpm"] == pytest.approx(3.0, rel=0.1)
    assert res["ripple_per_nm"] == pytest.approx(0.02, rel=0.25)


def test_the_fit_predicts_what_clutchds_actuator_model_computes():
    """ActuatorFit's prediction is core.tptm.ActuatorModel's output less h/2 (the measured pressure)."""
    dt = 0.001
    delay_s, lag_s, play_bar = 0.017, 0.05, 0.15
    t_cmd = np.arange(0.0, 6.0, 0.01)
    p_t = np.clip(np.where(t_cmd < 0.5, 0.0, np.minimum((t_cmd - 0.5) * 2.0, 2.5)), 0.0, None)
    p_t[t_cmd > 3.0] = np.maximum(2.5 - (t_cmd[t_cmd > 3.0] - 3.0) * 1.5, 1.0)   # falling branch
    p_t[t_cmd > 5.0] = 1.6                                                        # re-apply
    t_grid = np.arange(0.0, 6.0, dt)
    model = ActuatorModel(delay_s, lag_s, (-20.0, 110.0), (play_bar, play_bar), dt)
    cmd_on_grid = p_t[np.searchsorted(t_cmd, t_grid, side="right") - 1]
    out = np.array([model.step(float(p)) for p in cmd_on_grid]) - 0.5 * play_bar
    t_meas = np.arange(1.0, 6.0, 0.01) + 0.0055
    fit = ActuatorFit(t_cmd, p_t, t_meas, np.zeros(len(t_meas)))
    fit._p0_bar = -0.5 * play_bar   # start where ActuatorModel starts: released, p_v + h/2 = 0
    fit._valve_cache.clear()
    predicted = fit.predict(delay_s, lag_s, play_bar)
    expected = np.interp(t_meas, t_grid + dt, out)
    assert np.max(np.abs(predicted - np.maximum(expected, 0.0))) < 2e-3


def test_a_garbage_log_is_one_clear_line_and_exit_1(tmp_path, capsys):
    garbage = tmp_path / "garbage.log"
    garbage.write_bytes(bytes(range(256)) * 40)
    assert cli.main(["calibrate", str(garbage), "--out", str(tmp_path / "out")]) == 1
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert f"{garbage}: not a CAN log" in err
    missing = tmp_path / "missing.log"
    assert cli.main(["calibrate", str(missing), "--out", str(tmp_path / "out")]) == 1
    assert f"{missing}: cannot open" in capsys.readouterr().err


def test_a_bad_base_config_exits_2_naming_file_and_line(tmp_path, capsys):
    bad = tmp_path / "vehicle.yaml"
    bad.write_text("control:\n  tptm:\n    alpha_max: 30.0\n")
    assert cli.main(["calibrate", "x.log", "--config", str(bad)]) == 2
    assert f"{bad}:3: control.tptm.alpha_max" in capsys.readouterr().err

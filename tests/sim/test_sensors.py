"""Measured signals: speed noise kinds, the crank ripple on EngSpeed, the MCU's torque offset."""

from __future__ import annotations

import math
import random
from importlib import resources

import cantools
import numpy as np
import pytest

from clutchd.sim.ecus import VirtualVehicle, Wire
from clutchd.sim.scenario import load_scenario, scenario_with
from clutchd.sim.sensors import CrankRipple, speed_noise
from clutchd.sim.standin import run_open_loop

DBC = cantools.database.load_file(str(resources.files("clutchd") / "data" / "clutchd.dbc"))
RPM_PER_RAD_S = 30.0 / math.pi
IDLE_RPM = 800.0
SETTLED_S = 5.0          # the idle controller has settled from the initial state by then


def lag1(x: np.ndarray) -> float:
    x = x - x.mean()
    return float(np.dot(x[:-1], x[1:]) / np.dot(x, x))


def idle_frames(duration_s: float, **changes) -> tuple[VirtualVehicle, list]:
    """The idle-slip vehicle with no engagements (engine idling, motor at rest), with frames."""
    sc = scenario_with(load_scenario("idle-slip"), **{"idle_slip.blocks": {}, "duration_s": duration_s, **changes})
    vv = VirtualVehicle(sc, Wire.from_dbc())
    frames: list = []
    run_open_loop(vv, duration_s, frames=frames)
    return vv, frames


def signal(frames: list, message: str, name: str, after_s: float = SETTLED_S) -> tuple[np.ndarray, np.ndarray]:
    """(timestamps, values) of one signal in the frames sent after ``after_s``."""
    msg = DBC.get_message_by_name(message)
    rows = [(ts, msg.decode(data)[name]) for fid, data, ts in frames if fid == msg.frame_id and ts > after_s]
    t, v = np.array(rows).T
    return t, v


@pytest.mark.parametrize("kind, rho", [("angle", -0.5), ("white", 0.0)])
def test_speed_noise_kinds_have_their_lag1_autocorrelation(kind, rho):
    ecu_rng = random.Random(5)
    noise = speed_noise(kind, 2.0, ecu_rng, "5:test:white")
    x = np.array([noise.draw() for _ in range(50_000)])
    assert np.std(x) == pytest.approx(2.0, rel=0.02)
    assert lag1(x) == pytest.approx(rho, abs=0.05)


def test_white_speed_noise_leaves_the_ecu_rng_alone():
    ecu_rng = random.Random(5)
    state = ecu_rng.getstate()
    noise = speed_noise("white", 2.0, ecu_rng, "5:test:white")
    for _ in range(100):
        noise.draw()
    assert ecu_rng.getstate() == state


@pytest.fixture(scope="module")
def noise_runs():
    """EngSpeed and MotSpeed of an idling vehicle (ripple off): 2 rpm of noise, angle or white."""
    runs = {}
    for kind in ("angle", "white"):
        _, frames = idle_frames(85.0, **{"sensors.eng_speed_rpm": 2.0, "sensors.mot_speed_rpm": 2.0,
                                         "sensors.eng_speed_noise": kind, "sensors.mot_speed_noise": kind})
        runs[kind] = frames
    return runs


@pytest.mark.parametrize("kind, rho", [("angle", -0.5), ("white", 0.0)])
@pytest.mark.parametrize("message, name", [("EMS_1", "EngSpeed"), ("MCU_1", "MotSpeed")])
def test_speed_frames_carry_the_chosen_noise(noise_runs, kind, rho, message, name):
    _, v = signal(noise_runs[kind], message, name)
    assert len(v) > 7500                     # ~8000 samples: sd of the estimate ~0.011
    assert np.std(v) == pytest.approx(2.0, rel=0.05)
    assert lag1(v) == pytest.approx(rho, abs=0.05)


def test_crank_ripple_at_idle_has_its_amplitude_at_twice_the_crank_frequency():
    vv, frames = idle_frames(30.0, **{"sensors.eng_speed_rpm": 0.0, "sensors.crank_ripple_rpm": 3.0})
    w_e = np.frombuffer(vv.truth["eng_speed_rad_s"])[int(SETTLED_S * 100):]
    assert np.ptp(w_e) * RPM_PER_RAD_S < 0.01          # the true speed is flat: what moves is the ripple
    t, v = signal(frames, "EMS_1", "EngSpeed")
    ripple = v - w_e.mean() * RPM_PER_RAD_S
    # a sine of amplitude A sampled at many phases: rms A/sqrt(2)
    assert math.sqrt(2.0) * np.std(ripple) == pytest.approx(3.0, rel=0.2)
    assert np.max(np.abs(ripple)) == pytest.approx(3.0, abs=0.25)      # 0.25 rpm: EngSpeed's resolution
    # the spectrum's peak: 2 firings per revolution, 2 x 800/60 = 26.7 Hz (below the 50 Hz Nyquist)
    spectrum = np.abs(np.fft.rfft(ripple * np.hanning(len(ripple))))
    freqs = np.fft.rfftfreq(len(ripple), d=float(np.median(np.diff(t))))
    assert freqs[np.argmax(spectrum)] == pytest.approx(2.0 * IDLE_RPM / 60.0, abs=0.2)


def test_no_crank_ripple_by_default():
    vv, frames = idle_frames(15.0, **{"sensors.eng_speed_rpm": 0.0})
    _, v = signal(frames, "EMS_1", "EngSpeed")
    assert np.ptp(v) <= 0.25                             # one quantization step at most


def test_crank_ripple_grows_with_net_torque_and_stops_without_firing():
    w = IDLE_RPM / RPM_PER_RAD_S
    for torque_nm, amplitude in ((-20.0, 3.0), (0.0, 3.0), (50.0, 4.0), (100.0, 5.0)):
        ripple = CrankRipple(3.0, 0.02, 2.0, w)
        samples = [ripple.sample(k * 0.001, w, torque_nm, True) for k in range(1, 2000)]
        assert max(map(abs, samples)) == pytest.approx(amplitude, rel=1e-3)
    ripple = CrankRipple(3.0, 0.02, 2.0, w)
    assert all(ripple.sample(k * 0.01, w, 50.0, False) == 0.0 for k in range(1, 100))


def test_mot_torque_carries_the_offset_and_its_drift_from_an_rng_of_its_own():
    base = {"sensors.mot_torque_offset_nm": 1.5}
    _, frames = idle_frames(45.0, **base)
    _, torque = signal(frames, "MCU_1", "MotTorque")
    assert torque.mean() == pytest.approx(1.5, abs=0.03)      # motor at rest: the offset alone
    _, drifting = idle_frames(45.0, **base, **{"sensors.mot_torque_offset_drift_nm": 0.5,
                                              "sensors.mot_torque_offset_period_s": 40.0})
    t, torque = signal(drifting, "MCU_1", "MotTorque")
    phase = 2.0 * math.pi * t / 40.0
    # least squares: torque = o + a sin(2 pi t/P) + b cos(2 pi t/P), drift amplitude sqrt(a^2 + b^2)
    (o, a, b), *_ = np.linalg.lstsq(np.column_stack([np.ones_like(t), np.sin(phase), np.cos(phase)]),
                                    torque, rcond=None)
    assert o == pytest.approx(1.5, abs=0.03)
    assert math.hypot(a, b) == pytest.approx(0.5, abs=0.03)
    # the speed noise of the same ECU is untouched by the offset's draws
    assert np.array_equal(signal(frames, "MCU_1", "MotSpeed")[1], signal(drifting, "MCU_1", "MotSpeed")[1])

"""Engine net torque compensation (netorque.py) against a synthetic parallel hybrid.

The synthetic vehicle below integrates the driveline *forward* (1 ms Euler steps, stick-slip
engine clutch, slipping-clutch gear shifts, compliant output shaft, road load) and shares no
code or formula with the estimator, which works *backward* from 10 ms bus-like samples.

One 12 s cycle, gear 3 and 4 alternating (a shift opens every cycle after the first):

    0.0-0.5   shift (GearActual 15, ShiftActive 1), EV mode, engine idling
    1.5-2.65  engagement: piston fills to the touch point (5.5 mm) in 0.15 s, then presses
              the pack to 8 mm; the engine ramps 0 -> 100 Nm and is dragged up to the motor
              speed by the slipping clutch, then locks
    3.5-7.5   HEV, engine load point shift 100 -> 140 Nm (period 2 sees this)
    9.0-9.95  disengagement: engine 140 -> 0 Nm while the piston retracts
    10-12     EV, engine back to idle

The hybrid controller takes only 70 % of the engine torque off the motor, so the output
shaft torque changes too. The ECU's nominal torque is the true torque times c, so the
torque constant to learn is l = 1/c.
"""

from __future__ import annotations

import math
import json
from dataclasses import replace
from functools import lru_cache

import numpy as np
import pytest

from clutchd.core.controller import ControllerParams
from clutchd.core.learned import LearnedState
from clutchd.core.netorque import (
    DISCARD_REASONS,
    DrivelineParams,
    FilteredSignal,
    KINDS,
    NetTorqueEstimator,
    NetTorqueParams,
    PeriodRecord,
)
from clutchd.core.types import MODE_REQ_LOCK, MODE_REQ_OPEN, MODE_REQ_SLIP, TickInputs

RPM = 2.0 * math.pi / 60.0
G_M_S2 = 9.81
DT_S = 0.01
PLANT_STEP_S = 0.001

# ---- the synthetic vehicle's truth (DESIGN.md numbers) ----
J_E_KGM2 = 0.18
J_MC_KGM2 = 0.07 + 0.05
GEAR_RATIOS = (4.212, 2.637, 1.800, 1.386, 1.000, 0.772)
FINAL_DRIVE = 3.195
K_O_NM_PER_RAD = 12000.0
B_O_NM_S_PER_RAD = 60.0
R_W_M = 0.317
MASS_KG = 1650.0
J_V_KGM2 = MASS_KG * R_W_M ** 2 + 3.0          # vehicle + wheels, at the wheel
K_RR, RHO_KG_M3, C_D, AREA_M2 = 0.010, 1.2, 0.29, 2.2
TOUCH_MM = 5.5
CAPACITY_NM_PER_MM = 100.0                     # clutch torque capacity past the touch point
W_IDLE_RAD_S = 800.0 * RPM
K_IDLE_NM_S_PER_RAD = 2.0                      # engine idle speed controller (P)
IDLE_TORQUE_NM = (-30.0, 60.0)
W_CRUISE_RAD_S = 48.0                          # wheel speed, about 55 km/h
K_DRIVER_NM_S_PER_RAD = 150.0                  # driver speed controller, at the wheel
SPLIT = 0.7                                    # share of engine torque taken off the motor
SYNC_TAU_S = 0.08                              # motor speed synchronization during a shift
CYCLE_S = 12.0
SHIFT_LOCK_S = 0.4                             # oncoming gear locks
SHIFT_FLAG_S = 0.5                             # TCU reports the shift until here
N_CYCLES = 10                                  # 20 period-1 periods, 10 period-2 periods

# Synthetic piston geometry: the period-1 window ends 0.5 mm past the touch point, while
# the engine is still slipping hard, so the inertia terms of N7 decide the result.
PARAMS_P1 = NetTorqueParams(periods=("period1",), L1_mm=0.5, L2_mm=6.0)
PARAMS_P2 = NetTorqueParams(periods=("period2",))
DRIVELINE = DrivelineParams()


def _ramp(x: float, x0: float, x1: float, y0: float, y1: float) -> float:
    if x <= x0:
        return y0
    if x >= x1:
        return y1
    return y0 + (y1 - y0) * (x - x0) / (x1 - x0)


def _piston_mm(tau: float) -> float:
    if tau < 1.65:
        return _ramp(tau, 1.5, 1.65, 0.0, TOUCH_MM)
    if tau < 9.0:
        return _ramp(tau, 1.65, 2.65, TOUCH_MM, 8.0)
    if tau < 9.8:
        return _ramp(tau, 9.0, 9.8, 8.0, TOUCH_MM)
    return _ramp(tau, 9.8, 9.95, TOUCH_MM, 0.0)


def _engine_nm(tau: float, w_e: float) -> float:
    """True engine net torque: torque mode from engagement to disengagement, else idle."""
    if not 1.5 <= tau < 10.0:
        lo, hi = IDLE_TORQUE_NM
        return min(max(K_IDLE_NM_S_PER_RAD * (W_IDLE_RAD_S - w_e), lo), hi)
    if tau < 3.5:
        return _ramp(tau, 1.55, 2.15, 0.0, 100.0)
    if tau < 9.0:
        return _ramp(tau, 3.5, 7.5, 100.0, 140.0)
    return _ramp(tau, 9.0, 9.8, 140.0, 0.0)


def _road_nm(w_w: float) -> float:
    v = w_w * R_W_M
    return R_W_M * (K_RR * MASS_KG * G_M_S2 + 0.5 * RHO_KG_M3 * C_D * AREA_M2 * v * v)


@lru_cache(maxsize=None)
def simulate(c: float, n_cycles: int = N_CYCLES) -> dict[str, np.ndarray]:
    """True signals sampled every DT_S; T_e_nom = c * true engine torque."""
    sub = round(DT_S / PLANT_STEP_S)
    h = DT_S / sub
    gears = [3 if n % 2 == 0 else 4 for n in range(n_cycles)]
    w_w = W_CRUISE_RAD_S
    w_m = W_CRUISE_RAD_S * GEAR_RATIOS[gears[0] - 1] * FINAL_DRIVE
    w_e = W_IDLE_RAD_S
    theta = _road_nm(W_CRUISE_RAD_S) / K_O_NM_PER_RAD      # shaft twist at the wheel
    locked, slip_dir, was_shifting, t_held = False, -1.0, False, 0.0
    names = ("t", "w_e", "w_m", "w_w", "T_m", "T_e_nom", "gear", "shift", "d_a", "acc_e")
    rows: list[tuple[float, ...]] = []
    for k in range(int(round(n_cycles * CYCLE_S / DT_S))):
        for s in range(sub):
            t = (k * sub + s) * h
            n = min(int(t // CYCLE_S), n_cycles - 1)
            tau = t - n * CYCLE_S
            gear = gears[n]
            shifting = n > 0 and gears[n - 1] != gear and tau < SHIFT_LOCK_S
            i_tf = GEAR_RATIOS[gear - 1] * FINAL_DRIVE
            d_a = _piston_mm(tau)
            cap = CAPACITY_NM_PER_MM * max(0.0, d_a - TOUCH_MM)
            T_e = _engine_nm(tau, w_e)
            T_drv = (_road_nm(w_w) + K_DRIVER_NM_S_PER_RAD * (W_CRUISE_RAD_S - w_w)) / i_tf
            if shifting:
                # oncoming clutch slips with the torque held from before the shift; the motor
                # synchronizes; the transmission output is a massless node on the shaft
                if not was_shifting:
                    t_held = T_drv
                T_m = t_held + J_MC_KGM2 * (w_w * i_tf - w_m) / SYNC_TAU_S
                T_o = t_held * i_tf
                acc_e = T_e / J_E_KGM2                     # engine clutch open
                acc_m = (T_m - t_held) / J_MC_KGM2
                twist_rate = (T_o - K_O_NM_PER_RAD * theta) / B_O_NM_S_PER_RAD
            else:
                T_o = B_O_NM_S_PER_RAD * (w_m / i_tf - w_w) + K_O_NM_PER_RAD * theta
                if locked:
                    T_m = T_drv - SPLIT * T_e
                    acc_e = acc_m = (T_e + T_m - T_o / i_tf) / (J_E_KGM2 + J_MC_KGM2)
                    T_ec = T_e - J_E_KGM2 * acc_e
                    if abs(T_ec) > cap:
                        locked, slip_dir = False, math.copysign(1.0, T_ec)
                else:
                    T_ec = cap * slip_dir
                    T_m = T_drv - SPLIT * T_ec
                    acc_e = (T_e - T_ec) / J_E_KGM2
                    acc_m = (T_ec + T_m - T_o / i_tf) / J_MC_KGM2
            was_shifting = shifting
            if s == 0:
                flag = n > 0 and gears[n - 1] != gear and tau < SHIFT_FLAG_S
                rows.append((t, w_e, w_m, w_w, T_m, c * T_e, 15.0 if flag else float(gear),
                             1.0 if flag else 0.0, d_a, acc_e))
            w_e_new = w_e + h * acc_e
            w_m_new = w_m + h * acc_m
            w_w_new = w_w + h * (T_o - _road_nm(w_w)) / J_V_KGM2
            if shifting:
                theta += h * twist_rate
            else:
                theta += 0.5 * h * ((w_m + w_m_new) / i_tf - w_w - w_w_new)
                if not locked and (w_e_new - w_m_new) * slip_dir <= 0.0:
                    # slip crossed zero: stick if the clutch can carry the locked torque
                    acc = (T_e + T_drv - SPLIT * T_e - T_o / i_tf) / (J_E_KGM2 + J_MC_KGM2)
                    if cap > 0.0 and abs(T_e - J_E_KGM2 * acc) <= cap:
                        locked = True
                        w_e_new = w_m_new = ((J_E_KGM2 * w_e_new + J_MC_KGM2 * w_m_new)
                                             / (J_E_KGM2 + J_MC_KGM2))
                    else:
                        slip_dir = -slip_dir
            w_e, w_m, w_w = w_e_new, w_m_new, w_w_new
    cols = np.array(rows).T
    return {name: cols[i] for i, name in enumerate(names)}


def measure(true: dict[str, np.ndarray], noise_rad_s: float = 0.0, wheel_noise_rad_s: float = 0.0,
            wheel_bias_rad_s: float = 0.0, seed: int = 0,
            trans_in_noise_rad_s: float | None = None) -> dict[str, list[float]]:
    """Bus view of the truth: noise (the transmission input sensor's own, if given), wheel
    speed bias, bus.md resolutions."""
    rng = np.random.default_rng(seed)
    n = len(true["t"])
    w_t_noise = noise_rad_s if trans_in_noise_rad_s is None else trans_in_noise_rad_s

    def quant(x: np.ndarray, lsb: float) -> list[float]:
        return (np.round(x / lsb) * lsb).tolist()

    return {
        "t": true["t"].tolist(),
        "w_e": quant(true["w_e"] + noise_rad_s * rng.standard_normal(n), 0.25 * RPM),
        "w_m": quant(true["w_m"] + noise_rad_s * rng.standard_normal(n), 0.5 * RPM),
        "w_t": quant(true["w_m"] + w_t_noise * rng.standard_normal(n), 0.25 * RPM),
        "w_w": quant(true["w_w"] + wheel_bias_rad_s + wheel_noise_rad_s * rng.standard_normal(n),
                     0.05 * RPM),
        "T_m": quant(true["T_m"], 0.1),
        "T_e_nom": quant(true["T_e_nom"], 0.1),
        "gear": true["gear"].tolist(),
        "shift": true["shift"].tolist(),
        "d_a": quant(true["d_a"], 0.001),
    }


def run(params: NetTorqueParams, bus: dict[str, list[float]], faults=None, l_hat: float = 1.0):
    """Feed every tick; return the estimator and (record, l_hat, l_avg) per closed period.

    ``faults``: optional ``{tick: callable(inp)}`` applied after the tick's sample is set.
    """
    est = NetTorqueEstimator(params, DRIVELINE, DT_S, l_hat=l_hat)
    inp = TickInputs()
    history: list[tuple[PeriodRecord, float, float]] = []
    last = None
    keys = ("t", "w_e", "w_m", "w_t", "w_w", "T_m", "T_e_nom", "gear", "shift", "d_a")
    for k, (t, w_e, w_m, w_t, w_w, T_m, T_e, gear, shift, d_a) in enumerate(
            zip(*(bus[key] for key in keys))):
        inp.t_s = t
        inp.eng_speed_rad_s = w_e
        inp.mot_speed_rad_s = w_m
        inp.trans_in_speed_rad_s = w_t
        inp.wheel_speed_rad_s = w_w
        inp.mot_torque_nm = T_m
        inp.eng_torque_nom_nm = T_e
        inp.gear = gear
        inp.shift_active = shift
        inp.piston_pos_mm = d_a
        inp.measurements_valid = True
        if faults and k in faults:
            faults[k](inp)
        est.step(inp)
        if est.last_period is not last:
            last = est.last_period
            history.append((last, est.l_hat, est.l_avg))
    return est, history


# ------------------------------------------------------------------ the filter

def test_filtered_signal_is_the_exact_zoh_of_the_double_pole():
    from scipy.signal import cont2discrete

    w0 = 2.0 * math.pi * 5.0
    A = np.array([[0.0, 1.0], [-w0 * w0, -2.0 * w0]])
    B = np.array([[0.0], [w0 * w0]])
    Ad, Bd, *_ = cont2discrete((A, B, np.eye(2), np.zeros((2, 1))), DT_S, method="zoh")
    f = FilteredSignal(w0, DT_S)
    x = np.zeros(2)
    rng = np.random.default_rng(3)
    for u in rng.standard_normal(200):
        f.update(float(u))
        x = Ad @ x + Bd[:, 0] * u
        assert f.y == pytest.approx(x[0], abs=1e-12)
        assert f.v == pytest.approx(x[1], abs=1e-9)


def test_slope_of_speed_equals_mid_tick_torque_exactly():
    """J (w_k - w_{k-1})/dt = (T_k + T_{k-1})/2 survives the filter (why mid-tick)."""
    w0 = 2.0 * math.pi * 5.0
    J = 0.18
    fw, fT = FilteredSignal(w0, DT_S), FilteredSignal(w0, DT_S)
    fw.reset(0.0)
    fT.reset(0.0)
    # a torque that ramps, holds, then drops: w is its exact trapezoid integral
    T = [min(4000.0 * k * DT_S, 150.0) if k < 60 else 20.0 for k in range(120)]
    w = 0.0
    worst_state = 0.0
    for k in range(1, 120):
        w += DT_S * 0.5 * (T[k] + T[k - 1]) / J
        fw.update(w)
        fT.update(T[k])
        assert J * fw.slope == pytest.approx(fT.mid, abs=1e-9)
        worst_state = max(worst_state, abs(J * fw.v - fT.y))
    # the derivative *state* sampled at ticks does not satisfy the identity (> 1 Nm off)
    assert worst_state > 1.0


# ------------------------------------------------------------------ convergence

@pytest.mark.parametrize("c", [0.7, 1.0, 1.5])
def test_l_hat_converges_to_inverse_of_c_within_20_periods(c):
    true = simulate(c)
    est, history = run(PARAMS_P1, measure(true))
    l_true = 1.0 / c
    accepted = [(r, lh, la) for r, lh, la in history if r.accepted]
    assert len(accepted) == len(history) == 20          # clean data: nothing discarded
    # each period's backward change alone (N7, N10, N11 corrected) measures 1/c to 1.5 %
    for r, _, _ in accepted:
        assert abs(abs(r.dT_e_back_nm / r.dT_e_nom_nm) / l_true - 1.0) < 0.015
    errors = [abs(lh - l_true) for _, lh, _ in accepted]
    # first period after which l_hat stays within 0.03 of 1/c
    settled = next(i for i in range(len(errors)) if max(errors[i:]) < 0.03) + 1
    assert settled <= 20
    assert errors[-1] < 0.03
    assert abs(est.l_avg - l_true) < 0.03
    assert est.n_periods == 20
    # the engagement windows end with the engine slipping hard: the inertia terms are large,
    # so the printed sign of N11 would put dT_e_back off by far more than the tolerance
    t = true["t"]
    for r, _, _ in accepted:
        if r.dT_e_nom_nm > 0.0:
            k1 = int(round(r.t_end_s / DT_S))
            assert t[k1] == pytest.approx(r.t_end_s)
            assert true["w_m"][k1] - true["w_e"][k1] > 50.0
            assert J_E_KGM2 * true["acc_e"][k1] > 0.5 * abs(r.dT_e_nom_nm / c)


def test_period1_holds_under_noise_and_shaft_drift_while_period2_drifts():
    """The paper's finding (N Figs. 8-9): short, large changes survive the integral drift."""
    # speed noise ~1 LSB rms plus a 1 mrad/s wheel speed bias: the shaft integral of N10
    # gains a spurious 12 Nm/s at the wheel
    bus = measure(simulate(1.0), noise_rad_s=0.02, wheel_noise_rad_s=0.005,
                  wheel_bias_rad_s=0.001, seed=7)
    est1, hist1 = run(PARAMS_P1, bus)
    est2, hist2 = run(PARAMS_P2, bus)
    dev1 = [abs(lh - 1.0) for r, lh, _ in hist1 if r.accepted]
    dev2 = [abs(lh - 1.0) for r, lh, _ in hist2 if r.accepted]
    assert len(dev1) == 20 and len(dev2) >= 8
    assert max(dev1) < 0.05
    assert abs(est1.l_avg - 1.0) < 0.02
    # period 2 (6 s, 40 Nm) integrates the bias ~17x longer for a smaller change: it drifts
    assert dev2[-1] > 0.15
    assert dev2[-1] > dev2[0]
    print(f"\nperiod1 max |l_hat-1| = {max(dev1):.3f}, l_avg err = {abs(est1.l_avg - 1):.3f}; "
          f"period2 final |l_hat-1| = {dev2[-1]:.3f}")


def test_a_noisy_transmission_input_sensor_is_outweighed_by_the_motor_resolver():
    """w_t = w_m with the transmission clutch locked: N10 on their inverse-variance mean
    (``w_m_weight``) where the speed noise is white."""
    # white speed noise, the Hall sensor twice as noisy as the resolver (sigma_t = 0.3,
    # sigma_m = 0.15 rad/s, a rough road): k_m = 0.8 is their inverse-variance weight
    sigma_t, sigma_m = 0.3, 0.15
    k_m = sigma_t ** 2 / (sigma_t ** 2 + sigma_m ** 2)
    assert PARAMS_P1.w_m_weight == 0.0             # the default: N10 as printed (module doc)
    bus = measure(simulate(1.0), noise_rad_s=sigma_m, trans_in_noise_rad_s=sigma_t, seed=11)

    def period_errors(w_m_weight: float) -> np.ndarray:
        _, hist = run(replace(PARAMS_P1, w_m_weight=w_m_weight), bus)
        return np.array([abs(r.dT_e_back_nm / r.dT_e_nom_nm) - 1.0 for r, _, _ in hist if r.accepted])

    printed, fused, motor = period_errors(0.0), period_errors(k_m), period_errors(1.0)
    rms = lambda e: float(np.sqrt(np.mean(e * e)))  # noqa: E731
    print(f"\nper-period |l_k - l| rms: w_t alone {rms(printed):.3f}, "
          f"k_m = {k_m} {rms(fused):.3f}, w_m alone {rms(motor):.3f}")
    assert printed.size == fused.size == motor.size == 20
    # the shaft-angle random walk of sigma_t: several % of each change; the mean's noise is
    # sqrt(0.2^2 sigma_t^2 + 0.8^2 sigma_m^2) = 0.45 sigma_t
    assert rms(printed) > 0.05
    assert rms(fused) < 0.6 * rms(printed)
    # k_m = 1 reads w_m only: w_t may then carry anything finite, in range and without jumps
    wild = dict(bus, w_t=[w + 10.0 * math.sin(k) for k, w in enumerate(bus["w_t"])])
    _, h_clean = run(replace(PARAMS_P1, w_m_weight=1.0), bus)
    _, h_wild = run(replace(PARAMS_P1, w_m_weight=1.0), wild)
    assert [r for r, _, _ in h_clean] == [r for r, _, _ in h_wild]


def test_both_periods_together_feed_one_torque_constant():
    params = NetTorqueParams(periods=("period1", "period2"), L1_mm=0.5, L2_mm=6.0)
    est, history = run(params, measure(simulate(0.7)))
    kinds = [r.kind for r, _, _ in history if r.accepted]
    assert kinds.count("period1") == 20 and kinds.count("period2") == 10
    assert est.n_periods == 30
    assert abs(est.l_hat - 1.0 / 0.7) < 0.03


def test_period1_without_rectification_is_unbiased_where_the_speed_noise_is_white():
    """N15 as printed rectifies (|dT_e_back|): with white noise on the transmission input
    speed, N10's twist integral random-walks, and on small torque changes the rectified l_k
    is biased upward; the signed form is not (module doc). The engine takes over 16.7 Nm from
    the motor and gives it back (dT_e_nom 25 Nm at c = 1.5): no true change of the torque at
    the wheel, only the white noise in dT_e_back. The outlier gate and the average's horizon
    are out of the way (and l_min lowered) so that every period counts the same."""
    c, dT_true_nm, sigma_w_t = 1.5, 25.0 / 1.5, 0.8
    l_true = 1.0 / c
    params = replace(PARAMS_P1, l_min=0.1, outlier_min_periods=100000, avg_periods=100000)
    est = NetTorqueEstimator(params, DRIVELINE, DT_S)
    inp = _steady_inputs()
    w_t0 = inp.trans_in_speed_rad_s
    rng = np.random.default_rng(21)

    def hold(seconds: float) -> None:
        for _ in range(int(round(seconds / DT_S))):
            inp.t_s += DT_S
            inp.trans_in_speed_rad_s = w_t0 + sigma_w_t * rng.standard_normal()
            est.step(inp)

    hold(1.0)
    records = []
    for i in range(800):
        inp.piston_pos_mm = 3.0
        hold(0.2)
        sign = 1.0 if i % 2 == 0 else -1.0
        inp.eng_torque_nom_nm += sign * c * dT_true_nm
        inp.mot_torque_nm -= sign * dT_true_nm
        hold(0.3)
        inp.piston_pos_mm = 8.0
        hold(0.3)
        records.append(est.last_period)
    assert len({id(r) for r in records}) == len(records) == est.n_periods + est.n_discarded["period1"]["implausible"]
    dT_nom = np.array([r.dT_e_nom_nm for r in records])
    dT_back = np.array([r.dT_e_back_nm for r in records])
    assert np.allclose(np.abs(dT_nom), c * dT_true_nm, rtol=1e-3)
    noise = dT_back - l_true * dT_nom
    assert 15.0 < np.std(noise) < 30.0                    # the 20-30 Nm per second
    accepted = np.array([r.accepted for r in records])
    assert accepted.mean() > 0.95                         # the symmetric gate at 2.5 sigma
    # signed: N15 with eps = sign(dT_e_nom) dT_e_back - l |dT_e_nom|, mean 0 at l
    l_signed = dT_back / dT_nom
    bound = 0.05
    assert abs(np.mean(l_signed[accepted]) - l_true) < bound
    assert abs(est.l_avg - l_true) < bound
    # the printed form on the same samples: |dT_e_back| / |dT_e_nom| ...
    l_rectified = np.abs(dT_back) / np.abs(dT_nom)
    bias_rectified = np.mean(l_rectified) - l_true
    # ... and its other half, discarding the periods of opposite sign
    bias_truncated = np.mean(l_signed[dT_back * dT_nom > 0.0]) - l_true
    print(f"\nl = {l_true:.3f}, dT_e_back noise sd {np.std(noise):.1f} Nm on {c * dT_true_nm:.0f} Nm: signed "
          f"l_avg {est.l_avg - l_true:+.3f}; rectified {bias_rectified:+.3f}, opposite signs discarded "
          f"{bias_truncated:+.3f}")
    assert bias_rectified > 3 * bound and bias_truncated > 3 * bound


# ------------------------------------------------------------------ bad data

def _nan(field):
    return lambda inp: setattr(inp, field, math.nan)


def _set(field, value):
    return lambda inp: setattr(inp, field, value)


def _add(field, value):
    return lambda inp: setattr(inp, field, getattr(inp, field) + value)


FAULTS = (   # (name, tick fault, ticks it lasts, expected reason)
    ("engine speed missing", _nan("eng_speed_rad_s"), 3, "invalid_data"),
    ("frames stale", _set("measurements_valid", False), 5, "invalid_data"),
    ("wheel speed inf", _set("wheel_speed_rad_s", math.inf), 1, "invalid_data"),
    ("nominal torque missing", _nan("eng_torque_nom_nm"), 2, "invalid_data"),
    ("speed garbage", _set("trans_in_speed_rad_s", 1e5), 1, "invalid_data"),
    ("wheel speed jump 40 rad/s", _add("wheel_speed_rad_s", 40.0), 1, "invalid_data"),
    ("piston position missing", _nan("piston_pos_mm"), 2, "invalid_data"),
    ("wheel spike 10 rad/s", _add("wheel_speed_rad_s", 10.0), 1, "implausible"),
    ("between gears", _set("gear", 15.0), 2, "shift"),
    ("shift flag", _set("shift_active", 1.0), 2, "shift"),
    ("neutral", _set("gear", 0.0), 2, "no_gear"),
    ("other gear", _set("gear", 5.0), 2, "gear_change"),
)


def test_bad_data_inside_a_period_never_moves_l_hat():
    bus = measure(simulate(0.7))
    clean, clean_hist = run(PARAMS_P1, bus)
    windows = [(r.t_start_s, r.t_end_s) for r, _, _ in clean_hist]
    n_clean = 8                                            # periods left clean
    faults = {}
    for (t0, t1), (_, fault, ticks, _) in zip(windows[n_clean:], FAULTS):
        k_mid = int(round(0.5 * (t0 + t1) / DT_S))
        for k in range(k_mid, k_mid + ticks):
            faults[k] = fault
    assert len(windows) - n_clean == len(FAULTS)
    est, hist = run(PARAMS_P1, bus, faults)

    l_before = hist[n_clean - 1][1]
    avg_before = hist[n_clean - 1][2]
    for (r, lh, la), (name, _, _, reason) in zip(hist[n_clean:], FAULTS):
        assert not r.accepted, name
        assert r.reason == reason, name
        assert lh == l_before and la == avg_before, name   # bit for bit
    assert len(hist) == len(clean_hist)                    # one record per window, no splits
    assert est.n_periods == n_clean
    expected = {reason: 0 for reason in DISCARD_REASONS}
    for *_, reason in FAULTS:
        expected[reason] += 1
    assert est.n_discarded == {"period1": expected}
    # the same windows, clean, do move l_hat: the faults were what stopped them
    assert clean.n_periods == n_clean + len(FAULTS)
    assert clean.l_hat != l_before


def _scale_nominal(factor: float):
    return lambda inp: setattr(inp, "eng_torque_nom_nm", factor * inp.eng_torque_nom_nm)


def _around(windows, first: int, last: int, fault) -> dict:
    """``fault`` on every tick from 0.5 s before period ``first`` to 0.5 s after ``last``."""
    k0 = int(round((windows[first][0] - 0.5) / DT_S))
    k1 = int(round((windows[last][1] + 0.5) / DT_S))
    return {k: fault for k in range(k0, k1)}


WHEEL_OFFSET_RAD_S = 0.06   # a wheel speed sensor offset (0.1 %): finite, in range, no jump


def test_a_period_far_from_the_running_average_is_discarded_as_an_outlier():
    """A wheel speed offset over one disengagement: the shaft integral (N10) gains
    k_o * offset * duration, l_k about 2 l, inside the ratio gate but beyond outlier_rel."""
    bus = measure(simulate(1.0))
    clean, clean_hist = run(PARAMS_P1, bus)
    windows = [(r.t_start_s, r.t_end_s) for r, _, _ in clean_hist]
    n = PARAMS_P1.outlier_min_periods + 1
    assert clean_hist[n][0].accepted and clean_hist[n][0].dT_e_nom_nm < 0.0
    fault = _add("wheel_speed_rad_s", WHEEL_OFFSET_RAD_S)
    est, hist = run(PARAMS_P1, bus, _around(windows, n, n, fault))
    r, lh, la = hist[n]
    l_k = abs(r.dT_e_back_nm / r.dT_e_nom_nm)
    assert (1.0 + PARAMS_P1.outlier_rel) * la < l_k < la + PARAMS_P1.l_gate_width
    assert r.reason == "outlier" and not r.accepted
    assert (lh, la) == hist[n - 1][1:]                        # bit for bit
    assert est.n_discarded["period1"]["outlier"] == 1 and est.n_periods == len(windows) - 1
    # before the average is established the gate is open: the same fault is learned from
    k = n - 8
    early, early_hist = run(PARAMS_P1, bus, _around(windows, k, k, fault))
    assert early_hist[k][0].accepted and early.n_discarded["period1"]["outlier"] == 0


def test_the_outlier_gate_cannot_lock_out_a_changed_torque_constant():
    """The ECU's scale changes for good (l 1 -> 1.67, beyond a gate of 0.5): after
    outlier_max_in_row outliers the estimator learns again; with an endless run allowed it
    never would."""
    params = replace(PARAMS_P1, outlier_rel=0.5)
    bus = measure(simulate(1.0))
    _, clean_hist = run(params, bus)
    windows = [(r.t_start_s, r.t_end_s) for r, _, _ in clean_hist]
    n0 = params.outlier_min_periods
    faults = _around(windows, n0, len(windows) - 1, _scale_nominal(0.6))
    est, hist = run(params, bus, faults)
    reasons = [r.reason for r, _, _ in hist[n0:]]
    n_out = params.outlier_max_in_row
    assert reasons[:n_out] == ["outlier"] * n_out
    assert reasons[n_out:] == ["accepted"] * (len(windows) - n0 - n_out)
    assert hist[-1][2] > hist[n0 + n_out - 1][2] + 0.05      # l_avg moves towards 1/0.6
    assert abs(est.l_hat - 1.0 / 0.6) < abs(hist[n0 - 1][1] - 1.0 / 0.6) / 2
    locked, _ = run(replace(params, outlier_max_in_row=100000), bus, faults)
    assert locked.n_discarded["period1"]["outlier"] == len(windows) - n0
    assert locked.l_avg == hist[n0 - 1][2]


def _steady_inputs(gear: int = 3, T_e_nom: float = 50.0, d_a: float = 0.0) -> TickInputs:
    """A cruising vehicle whose shaft neither twists nor relaxes."""
    i_tf = GEAR_RATIOS[gear - 1] * FINAL_DRIVE
    return TickInputs(t_s=0.0, eng_speed_rad_s=W_CRUISE_RAD_S * i_tf, eng_torque_nom_nm=T_e_nom,
                      mot_speed_rad_s=W_CRUISE_RAD_S * i_tf, mot_torque_nm=10.0,
                      trans_in_speed_rad_s=W_CRUISE_RAD_S * i_tf, gear=float(gear),
                      shift_active=0.0, wheel_speed_rad_s=W_CRUISE_RAD_S, piston_pos_mm=d_a,
                      measurements_valid=True)


def _advance(est: NetTorqueEstimator, inp: TickInputs, seconds: float) -> None:
    for _ in range(int(round(seconds / DT_S))):
        inp.t_s += DT_S
        est.step(inp)


def test_constant_torque_period_is_discarded_as_small_change():
    est = NetTorqueEstimator(PARAMS_P1, DRIVELINE, DT_S, l_hat=1.2)
    inp = _steady_inputs()
    _advance(est, inp, 1.0)
    inp.piston_pos_mm = 3.0
    _advance(est, inp, 0.5)
    inp.piston_pos_mm = 8.0
    _advance(est, inp, 0.1)
    assert est.n_discarded["period1"]["small_change"] == 1
    assert est.last_period.reason == "small_change"
    assert est.last_period.dT_e_nom_nm == pytest.approx(0.0, abs=1e-9)
    assert est.l_hat == 1.2 and est.n_periods == 0


@pytest.mark.parametrize("standstill", [True, False])
def test_period_1_at_standstill_is_discarded(standstill):
    """The engine takes over 40 Nm from the motor while the piston is in the window: learned
    from when driving, discarded at standstill (the brakes hold the shaft, the wheel speed
    sensors read 0) however consistent the numbers look."""
    est = NetTorqueEstimator(PARAMS_P1, DRIVELINE, DT_S)
    inp = _steady_inputs()
    if standstill:
        inp.mot_speed_rad_s = inp.trans_in_speed_rad_s = inp.wheel_speed_rad_s = 0.0
    _advance(est, inp, 1.0)
    inp.piston_pos_mm = 3.0
    _advance(est, inp, 0.2)
    inp.eng_torque_nom_nm += 40.0
    inp.mot_torque_nm -= 40.0
    _advance(est, inp, 0.5)
    inp.piston_pos_mm = 8.0
    _advance(est, inp, 0.1)
    assert est.last_period.reason == ("standstill" if standstill else "accepted")
    if not standstill:
        assert est.last_period.dT_e_back_nm == pytest.approx(40.0, rel=0.01)
    assert est.n_discarded["period1"]["standstill"] == (1 if standstill else 0)
    assert est.n_periods == (0 if standstill else 1)


def test_stuck_piston_gives_one_too_long_period_and_waits_for_the_window_to_end():
    est = NetTorqueEstimator(PARAMS_P1, DRIVELINE, DT_S)
    inp = _steady_inputs()
    _advance(est, inp, 1.0)
    inp.piston_pos_mm = 3.0
    _advance(est, inp, 3.0 * PARAMS_P1.period1_max_s)
    assert est.n_discarded["period1"]["too_long"] == 1
    assert not est.active                      # cut, and no new period while still inside
    rec = est.last_period
    assert rec.t_end_s - rec.t_start_s == pytest.approx(PARAMS_P1.period1_max_s, abs=2 * DT_S)
    inp.piston_pos_mm = 0.0
    _advance(est, inp, 0.1)
    inp.piston_pos_mm = 3.0
    _advance(est, inp, 0.1)
    assert est.active                          # the next window opens a new period


def test_period_right_after_missing_data_is_unsettled():
    est = NetTorqueEstimator(PARAMS_P1, DRIVELINE, DT_S)
    inp = _steady_inputs()
    _advance(est, inp, 1.0)
    inp.measurements_valid = False
    _advance(est, inp, 0.1)
    inp.measurements_valid = True
    _advance(est, inp, 0.5 * PARAMS_P1.filter_settle_s)
    inp.piston_pos_mm = 3.0
    _advance(est, inp, 0.5)
    inp.piston_pos_mm = 8.0
    _advance(est, inp, 0.1)
    assert est.last_period.reason == "unsettled"
    assert est.n_discarded["period1"]["unsettled"] == 1


# ------------------------------------------------------------------ open-clutch windows
# A synthetic engine with the clutch open, integrated at 1 ms, sampled every 10 ms: J_e dw_e =
# T_e - b_d (w_e - w_m); T_e = T_ind - T_f(w_e) (friction of a 1.6 l engine), T_ind following its
# request with 80 ms; a speed PI in the ECU. Each 12 s cycle: locked to the motor at 250 rad/s
# (1 s), released: fuel cut, the engine runs down until the idle controller catches it at 104
# rad/s and holds idle (84 rad/s), at 5 s it is sped up to 15 rad/s above the motor (the run-up of
# a start's synchronisation), slips and locks. The ECU reports T_e_nom = c (T_e - offset), and it
# reaches the tick WIN_LAG_S older than the speeds (the parser moves speeds to the tick,
# bus/dbcmap.py); white speed noise, 0.1 Nm torque resolution. l = 1/c, the map's offset b =
# WIN_OFFSET_NM.

W_MOTOR_RAD_S = 250.0
W_IDLE_RAD_S_WIN = 84.0
ENGINE_FRICTION = (12.35, 0.0175, 5.8e-5)     # T_f = f0 + f1 w + f2 w^2, Nm (w in rad/s)
EMS_KP_NM_S_RAD, EMS_KI_NM_RAD, TORQUE_LAG_S = 2.0, 10.0, 0.08
DRAG_NM_S_RAD = 0.005
WIN_CYCLE_S = 12.0
WIN_CYCLES = 4
WIN_OFFSET_NM = 4.0
WIN_LAG_S = 0.005
PARAMS_WIN = NetTorqueParams(periods=("windows",))


def _friction_nm(w: float) -> float:
    f0, f1, f2 = ENGINE_FRICTION
    return f0 + w * (f1 + f2 * w)


@lru_cache(maxsize=None)
def simulate_open_clutch(c: float, n_cycles: int = WIN_CYCLES, seed: int = 0,
                         noise_rad_s: float = 0.2) -> dict[str, np.ndarray]:
    """Bus view of the synthetic engine (block comment above)."""
    rng = np.random.default_rng(seed)
    sub = round(DT_S / PLANT_STEP_S)
    w_e, T_ind, integrator = W_MOTOR_RAD_S, 40.0 + _friction_nm(W_MOTOR_RAD_S), 0.0
    state, mode, setpoint, synced_s = "locked", MODE_REQ_LOCK, W_IDLE_RAD_S_WIN, 0.0
    rows = []
    for k in range(int(round(n_cycles * WIN_CYCLE_S / DT_S))):
        tau = (k * DT_S) % WIN_CYCLE_S
        # hybrid controller and engine ECU, every 10 ms
        if tau < 1.0:
            state, mode = "locked", MODE_REQ_LOCK
        elif state == "locked" and tau < 2.0:
            state, mode = "fuel cut", MODE_REQ_OPEN
        elif state == "fuel cut" and w_e < W_IDLE_RAD_S_WIN + 20.0:
            state, setpoint, integrator = "idle", w_e, 0.0
        elif state == "idle" and tau >= 5.0:
            state = "sync"
        elif state == "sync":
            target = W_MOTOR_RAD_S + 15.0
            setpoint = min(setpoint + 150.0 * DT_S, target)
            synced_s = synced_s + DT_S if abs(w_e - target) < 2.0 else 0.0
            if synced_s > 0.2:
                state, mode = "slip", MODE_REQ_SLIP
        elif state == "slip" and abs(w_e - W_MOTOR_RAD_S) < 1.0:
            state, mode = "locked", MODE_REQ_LOCK
        if state in ("idle", "sync"):
            err = setpoint - w_e
            integrator += EMS_KI_NM_RAD * err * DT_S
            T_req = EMS_KP_NM_S_RAD * err + integrator + _friction_nm(w_e)
        elif state == "fuel cut":
            T_req = 0.0
        else:
            T_req = 40.0 + _friction_nm(w_e)
        T_req = min(max(T_req, 0.0), 200.0)
        rows.append((k * DT_S, w_e + noise_rad_s * rng.standard_normal(),
                     W_MOTOR_RAD_S + 0.5 * noise_rad_s * rng.standard_normal(),
                     T_ind - _friction_nm(w_e), mode, 0.0 if mode == MODE_REQ_OPEN else 7.0))
        for _ in range(sub):
            T_ind += (T_req - T_ind) * PLANT_STEP_S / TORQUE_LAG_S
            if state == "locked":
                w_e = W_MOTOR_RAD_S
            else:
                slip = w_e - W_MOTOR_RAD_S
                T_ec = DRAG_NM_S_RAD * slip + (40.0 * math.copysign(1.0, slip) if state == "slip" else 0.0)
                w_e += PLANT_STEP_S * (T_ind - _friction_nm(w_e) - T_ec) / J_E_KGM2
    t, w_e_s, w_m_s, T_e, mode_s, d_a = np.array(rows).T
    T_e_late = np.interp(t - WIN_LAG_S, t, T_e)
    return {"t": t, "w_e": w_e_s, "w_m": w_m_s, "T_e_nom": np.round(c * (T_e_late - WIN_OFFSET_NM), 1),
            "mode": mode_s, "d_a": d_a}


def run_windows(params: NetTorqueParams, bus: dict[str, np.ndarray], est: NetTorqueEstimator | None = None,
                ticks: range | None = None, gear: float = 3.0):
    """Feed a synthetic engine's ticks (all, or ``ticks``) in ``gear``; the estimator and every
    closed window."""
    est = est or NetTorqueEstimator(params, DRIVELINE, DT_S, drag_nm_s_rad=DRAG_NM_S_RAD)
    inp = TickInputs(gear=gear, shift_active=0.0, wheel_speed_rad_s=40.0 if gear else 0.0, mot_torque_nm=0.0,
                     measurements_valid=True, request_valid=True)
    records, last = [], est.last_window
    for k in range(len(bus["t"])) if ticks is None else ticks:
        inp.t_s = bus["t"][k]
        inp.eng_speed_rad_s = bus["w_e"][k]
        inp.mot_speed_rad_s = inp.trans_in_speed_rad_s = bus["w_m"][k]
        inp.eng_torque_nom_nm = bus["T_e_nom"][k]
        inp.clutch_mode_req = bus["mode"][k]
        inp.piston_pos_mm = bus["d_a"][k]
        inp.piston_press_bar = bus["p_bar"][k] if "p_bar" in bus else math.nan
        if "T_m" in bus:
            inp.mot_torque_nm = bus["T_m"][k]
        est.step(inp)
        if est.last_window is not last:
            last = est.last_window
            records.append(last)
    return est, records


@pytest.mark.parametrize("c", [0.7, 1.5])
def test_open_clutch_windows_learn_l_and_their_intercept_absorbs_the_offset(c):
    est, records = run_windows(PARAMS_WIN, simulate_open_clutch(c))
    l_true = 1.0 / c
    # per cycle two windows: the fuel-cut run-down with the idle catch (cut at win_max_s), and
    # idle with the run-up to the motor; nothing discarded
    assert [r.reason for r in records] == ["accepted"] * 2 * WIN_CYCLES
    assert est.n_windows == est.n_accepted["windows"] == 2 * WIN_CYCLES
    for r in records:
        assert abs(r.l - l_true) < 0.01
        assert r.offset_nm == pytest.approx(WIN_OFFSET_NM, abs=0.1)
        assert r.lag_s == pytest.approx(WIN_LAG_S, abs=0.002)
        assert r.spread_nm > 5.0 * c
    assert abs(est.l_win - l_true) < 0.01
    # windows alone: the observer's l is theirs
    assert est.torque_constant == est.l_win
    print(f"\nc={c}: l_win c {est.l_win * c:.4f}, offsets {min(r.offset_nm for r in records):.2f}.."
          f"{max(r.offset_nm for r in records):.2f} Nm, lags {min(r.lag_s for r in records) * 1e3:.1f}.."
          f"{max(r.lag_s for r in records) * 1e3:.1f} ms")


def test_with_the_piston_position_missing_the_measured_pressure_tells_the_clutch_open():
    bus = simulate_open_clutch(0.7)
    _, by_position = run_windows(PARAMS_WIN, bus)
    no_position = dict(bus, d_a=np.full_like(bus["d_a"], np.nan))
    pressure = np.where(bus["mode"] == MODE_REQ_OPEN, 0.1, 6.0)
    _, by_pressure = run_windows(PARAMS_WIN, dict(no_position, p_bar=pressure))
    assert by_pressure == by_position and len(by_position) == 2 * WIN_CYCLES
    # neither known: the clutch might be closed, no window
    est, none = run_windows(PARAMS_WIN, no_position)
    assert none == [] and est.info_win == 0.0


def _open_idle(est: NetTorqueEstimator, seconds: float, T_e_nom: float = 10.0) -> None:
    """Clutch open, the engine idling on a constant nominal torque (speed noise only)."""
    inp = TickInputs(t_s=0.0, eng_speed_rad_s=W_IDLE_RAD_S_WIN, mot_speed_rad_s=W_MOTOR_RAD_S,
                     trans_in_speed_rad_s=W_MOTOR_RAD_S, eng_torque_nom_nm=T_e_nom, mot_torque_nm=0.0,
                     gear=3.0, shift_active=0.0, wheel_speed_rad_s=40.0, piston_pos_mm=0.0,
                     clutch_mode_req=MODE_REQ_OPEN, measurements_valid=True, request_valid=True)
    rng = np.random.default_rng(4)
    for _ in range(int(round(seconds / DT_S))):
        inp.eng_speed_rad_s = W_IDLE_RAD_S_WIN + 0.2 * rng.standard_normal()
        est.step(inp)
    inp.clutch_mode_req = MODE_REQ_SLIP
    est.step(inp)


def test_windows_without_spread_or_samples_are_discarded_and_counted():
    est = NetTorqueEstimator(PARAMS_WIN, DRIVELINE, DT_S, drag_nm_s_rad=DRAG_NM_S_RAD)
    _open_idle(est, 2.0)
    assert est.last_window.reason == "no_spread" and est.last_window.spread_nm < 0.01
    # open for less than filter_settle_s + win_min_samples ticks
    _open_idle(est, PARAMS_WIN.filter_settle_s + 0.5 * PARAMS_WIN.win_min_samples * DT_S)
    assert est.last_window.reason == "few_samples"
    assert est.n_discarded == {"windows": {"few_samples": 1, "no_spread": 1, "implausible": 0}}
    assert est.n_accepted == {"windows": 0}
    assert (est.l_win, est.info_win, est.n_windows, est.torque_constant) == (1.0, 0.0, 0, 1.0)


def test_a_restart_with_the_persisted_state_continues_the_windows_estimate():
    """Stopped between two cycles, the learned (l_win, info_win, n_windows) saved and loaded
    (learned.py) and a new estimator started from them: the same estimate as without the stop."""
    bus = simulate_open_clutch(0.7)
    k_stop = int(round(2 * WIN_CYCLE_S / DT_S))            # clutch locked: no window open
    whole, _ = run_windows(PARAMS_WIN, bus)
    before, _ = run_windows(PARAMS_WIN, bus, ticks=range(k_stop))
    cparams = ControllerParams(netorque=PARAMS_WIN)
    saved = replace(LearnedState.nominal(cparams), l_win=before.l_win, info_win=before.info_win,
                    n_windows=before.n_windows)
    state, problem = LearnedState.from_dict(json.loads(json.dumps(saved.to_dict())), cparams)
    assert problem is None
    restarted = NetTorqueEstimator(PARAMS_WIN, DRIVELINE, DT_S, l_win=state.l_win, info_win=state.info_win,
                                   n_windows=state.n_windows, drag_nm_s_rad=DRAG_NM_S_RAD)
    after, _ = run_windows(PARAMS_WIN, bus, est=restarted, ticks=range(k_stop, len(bus["t"])))
    assert after.n_windows == whole.n_windows == 2 * WIN_CYCLES
    assert after.l_win == pytest.approx(whole.l_win, abs=1e-12)
    assert after.info_win == pytest.approx(whole.info_win, rel=1e-12)
    # started from nominal instead, the second half alone: half the information
    fresh, _ = run_windows(PARAMS_WIN, bus, ticks=range(k_stop, len(bus["t"])))
    assert fresh.info_win < 0.6 * whole.info_win


# ------------------------------------------------------------------ neutral windows
# Idle slip in neutral: the transmission clutch open, the motor held at W_MOTOR_NEUTRAL by the
# hybrid controller's PI, the engine at idle by the ECU's; every 8 s cycle the clutch's torque
# ramps up to 60 Nm over 1.5 s, holds 1 s and ramps down (slipping throughout: w_e > w_m), then
# opens for 4 s. J_e dw_e = T_e - T_ec, J_m dw_m = T_ec + T_m; the ECU reports c (T_e - offset)
# WIN_LAG_S late, the MCU g T_m + NEUTRAL_MCU_OFFSET_NM; white speed noise.
W_MOTOR_NEUTRAL_RAD_S = 40.0
NEUTRAL_CYCLE_S = 8.0
NEUTRAL_CYCLES = 4
NEUTRAL_MCU_OFFSET_NM = 1.0
MCU_KP_NM_S_RAD, MCU_KI_NM_RAD, MCU_LAG_S = 4.0, 110.0, 0.005
PARAMS_NEUTRAL = NetTorqueParams(periods=("neutral",))


def _clutch_nm(tau: float) -> float:
    return 60.0 * min(tau / 1.5, 1.0, max(0.0, (4.0 - tau) / 1.5))


@lru_cache(maxsize=None)
def simulate_neutral(c: float, mcu_gain: float = 1.0, seed: int = 0, noise_rad_s: float = 0.2) -> dict[str, np.ndarray]:
    """Bus view of idle slip in neutral (block comment above)."""
    rng = np.random.default_rng(seed)
    sub = round(DT_S / PLANT_STEP_S)
    w_e, w_m = W_IDLE_RAD_S_WIN, W_MOTOR_NEUTRAL_RAD_S
    T_ind, T_m, int_e, int_m = _friction_nm(w_e), 0.0, 0.0, 0.0
    rows = []
    for k in range(int(round(NEUTRAL_CYCLES * NEUTRAL_CYCLE_S / DT_S))):
        tau = (k * DT_S) % NEUTRAL_CYCLE_S
        mode = MODE_REQ_SLIP if tau < 4.0 else MODE_REQ_OPEN
        # engine ECU and hybrid controller, every 10 ms: speed PIs
        err_e = W_IDLE_RAD_S_WIN - w_e
        int_e += EMS_KI_NM_RAD * err_e * DT_S
        T_req = min(max(EMS_KP_NM_S_RAD * err_e + int_e + _friction_nm(w_e), 0.0), 200.0)
        err_m = W_MOTOR_NEUTRAL_RAD_S - w_m
        int_m += MCU_KI_NM_RAD * err_m * DT_S
        T_m_req = MCU_KP_NM_S_RAD * err_m + int_m
        rows.append((k * DT_S, w_e + noise_rad_s * rng.standard_normal(),
                     w_m + 0.5 * noise_rad_s * rng.standard_normal(), T_ind - _friction_nm(w_e),
                     mcu_gain * T_m + NEUTRAL_MCU_OFFSET_NM, mode))
        T_ec = _clutch_nm(tau) if mode == MODE_REQ_SLIP else DRAG_NM_S_RAD * (w_e - w_m)
        for _ in range(sub):
            T_ind += (T_req - T_ind) * PLANT_STEP_S / TORQUE_LAG_S
            T_m += (T_m_req - T_m) * PLANT_STEP_S / MCU_LAG_S
            w_e += PLANT_STEP_S * (T_ind - _friction_nm(w_e) - T_ec) / J_E_KGM2
            w_m += PLANT_STEP_S * (T_ec + T_m) / DRIVELINE.J_m_kgm2
    t, w_e_s, w_m_s, T_e, T_m_s, mode_s = np.array(rows).T
    T_e_late = np.interp(t - WIN_LAG_S, t, T_e)
    return {"t": t, "w_e": w_e_s, "w_m": w_m_s, "T_e_nom": np.round(c * (T_e_late - WIN_OFFSET_NM), 1),
            "T_m": np.round(T_m_s, 1), "mode": mode_s, "d_a": np.where(mode_s == MODE_REQ_OPEN, 0.0, 7.0)}


def run_neutral(params: NetTorqueParams, bus: dict[str, np.ndarray]):
    """Feed the neutral idle slip's ticks; the estimator and every closed window."""
    return run_windows(params, bus, gear=0.0)


@pytest.mark.parametrize("c", [0.7, 1.5])
def test_neutral_windows_learn_l_where_the_vehicle_stands(c):
    est, records = run_neutral(PARAMS_NEUTRAL, simulate_neutral(c))
    l_true = 1.0 / c
    # per engagement two windows (4 s slipping, cut at win_max_s into 3 s + 1 s); the clutch's
    # torque cancels: every fitted l within 1 %; on the full windows (rise, hold and fall) the
    # intercept is the map's offset less the MCU's, the lag the ECU's (the short ones, a ramp
    # down alone, leave lag and intercept nearly collinear: a wider error, a smaller weight)
    accepted = [r for r in records if r.accepted]
    assert {r.kind for r in records} == {"neutral"}
    assert len(accepted) >= NEUTRAL_CYCLES and est.n_windows == len(accepted) == est.n_accepted["neutral"]
    full = [r for r in accepted if r.n_samples == round(PARAMS_NEUTRAL.win_max_s / DT_S)]
    assert len(full) == NEUTRAL_CYCLES
    for r in accepted:
        assert abs(r.l - l_true) < 0.01 * l_true
    for r in full:
        assert r.offset_nm == pytest.approx(WIN_OFFSET_NM - NEUTRAL_MCU_OFFSET_NM, abs=0.3)
        assert r.lag_s == pytest.approx(WIN_LAG_S, abs=0.003)
        assert r.l_sd <= min(s.l_sd for s in accepted if s not in full)
    assert abs(est.l_win - l_true) < 0.005 * l_true
    print(f"\nc={c}: l_win c {est.l_win * c:.4f} from {len(accepted)} windows, offsets "
          f"{min(r.offset_nm for r in accepted):.2f}..{max(r.offset_nm for r in accepted):.2f} Nm")


def test_an_mcu_gain_error_moves_the_neutral_l_by_about_as_much():
    est, _ = run_neutral(PARAMS_NEUTRAL, simulate_neutral(1.0, mcu_gain=1.02))
    assert est.l_win == pytest.approx(1.02, abs=0.006)


def test_neutral_and_open_clutch_windows_never_take_the_same_tick():
    """The open phases in neutral belong to the windows' kind (engine alone), the slipping ones
    to the neutral kind: both configured, each engagement still gives the neutral windows it
    gave alone, and the open phases' idle (no spread) nothing."""
    bus = simulate_neutral(1.5)
    both, records = run_neutral(NetTorqueParams(periods=("windows", "neutral")), bus)
    alone, neutral_only = run_neutral(PARAMS_NEUTRAL, bus)
    assert [r for r in records if r.kind == "neutral"] == neutral_only
    open_windows = [r for r in records if r.kind == "windows"]
    assert len(open_windows) >= NEUTRAL_CYCLES and {r.reason for r in open_windows} == {"no_spread"}
    assert both.l_win == alone.l_win


# ------------------------------------------------------------------ interface

def test_observer_gets_the_configured_value_and_compensated_torque():
    inp = _steady_inputs(T_e_nom=80.0)
    for uses, expected in (("averaged", 0.9), ("instantaneous", 1.3)):
        est = NetTorqueEstimator(NetTorqueParams(observer_uses=uses), DRIVELINE, DT_S,
                                 l_hat=1.3, l_avg=0.9, n_periods=5)
        assert est.step(inp) == expected
        assert est.est_eng_torque_nm == pytest.approx(expected * 80.0)
    inp.eng_torque_nom_nm = math.nan
    assert est.step(inp) == 1.3
    assert math.isnan(est.est_eng_torque_nm)


def test_the_torque_constant_weighs_the_kinds_by_their_information():
    info_w = 3000.0
    kw = {"l_avg": 1.2, "n_periods": 50, "l_win": 1.4, "info_win": info_w}
    p = NetTorqueParams()                                  # period 1 and windows
    both = NetTorqueEstimator(p, DRIVELINE, DT_S, **kw)
    # the periods' l_avg is a mean of avg_periods periods, each scattering by period_l_sd_rel
    info_p = p.avg_periods / (p.period_l_sd_rel * 1.2) ** 2
    assert both.info_periods == pytest.approx(info_p)
    assert both.torque_constant == pytest.approx((info_p * 1.2 + info_w * 1.4) / (info_p + info_w))
    assert both.step(_steady_inputs()) == both.torque_constant
    # l_hat: the normalized gradient is worth (2 - mu)/mu periods
    inst = NetTorqueEstimator(replace(p, observer_uses="instantaneous"), DRIVELINE, DT_S, l_hat=1.1, **kw)
    assert inst.info_periods == pytest.approx((2.0 - p.mu) / p.mu / (p.period_l_sd_rel * 1.1) ** 2)
    # a kind that does not run has no say, whatever was restored
    assert NetTorqueEstimator(PARAMS_P1, DRIVELINE, DT_S, **kw).torque_constant == 1.2
    assert NetTorqueEstimator(PARAMS_WIN, DRIVELINE, DT_S, **kw).torque_constant == 1.4
    # nothing learned by either: the periods' (restored or nominal) value
    assert NetTorqueEstimator(p, DRIVELINE, DT_S, l_avg=1.2, l_win=1.4).torque_constant == 1.2


def test_restored_values_are_projected_onto_bounds():
    p = NetTorqueParams()
    est = NetTorqueEstimator(p, DRIVELINE, DT_S, l_hat=9.0, l_avg=math.nan, n_periods=-4, l_win=0.0,
                             info_win=-1.0, n_windows=2.5)
    assert est.l_hat == p.l_max
    assert est.l_avg == 1.0
    assert est.n_periods == 0
    assert (est.l_win, est.info_win, est.n_windows) == (p.l_min, 0.0, 0)
    assert NetTorqueEstimator(p, DRIVELINE, DT_S, l_hat=0.01).l_hat == p.l_min
    assert NetTorqueEstimator(p, DRIVELINE, DT_S, info_win=1e300).info_win == p.win_info_max
    assert NetTorqueEstimator(p, DRIVELINE, DT_S, info_win=math.nan).info_win == 0.0


@pytest.mark.parametrize("kwargs", [
    {"mu": 0.0}, {"mu": 2.0}, {"L1_mm": 5.0, "L2_mm": 5.0}, {"l_min": 1.5, "l_max": 1.2},
    {"p2_gear_hold_min_s": 8.0, "p2_gear_hold_max_s": 2.0}, {"periods": ("period3",)},
    {"periods": ("period1", "period1")}, {"l_gate_width": 1.0},
    {"observer_uses": "median"},
])
def test_inconsistent_params_are_rejected(kwargs):
    with pytest.raises(ValueError):
        NetTorqueParams(**kwargs)


def test_step_never_raises_on_any_input():
    est = NetTorqueEstimator(NetTorqueParams(periods=KINDS), DRIVELINE, DT_S)
    inp = TickInputs()
    values = (math.nan, math.inf, -math.inf, 0.0, -1.0, 1e300, 15.0, 3.0, 2.5)
    rng = np.random.default_rng(5)
    fields = ("eng_speed_rad_s", "eng_torque_nom_nm", "mot_speed_rad_s", "mot_torque_nm",
              "trans_in_speed_rad_s", "gear", "shift_active", "wheel_speed_rad_s", "piston_pos_mm",
              "piston_press_bar", "clutch_mode_req")
    p = est.params
    for k in range(3000):
        for f in fields:
            setattr(inp, f, values[rng.integers(len(values))])
        inp.measurements_valid = bool(k % 3)
        inp.request_valid = bool(k % 2)
        inp.t_s = k * DT_S
        l = est.step(inp)
        assert math.isfinite(l) and p.l_min <= l <= p.l_max
        assert p.l_min <= est.l_hat <= p.l_max and p.l_min <= est.l_win <= p.l_max
        assert 0.0 <= est.info_win <= p.win_info_max

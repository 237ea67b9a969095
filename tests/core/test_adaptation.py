"""TPTM adaptation (W17-W36) on synthetic engagements from the truth T = alpha f(p - beta).

The truth (clutch_synth.py) is generated with its own code: true map, actuator dead
time + lag, engine inertia under an idle controller; the core's observer then sees
only the sampled engine torque (with 2 Nm noise) and the quantized engine speed.
"""

import math
from dataclasses import replace

import numpy as np
import pytest
from clutch_synth import PROFILE_A, PROFILE_B, EngineClutchRig, Pipeline, ramp_profile, run_engagements

from clutchd.core.slip import SlipParams
from clutchd.core.tptm import ActuatorModel, OpenClutchZero, RlsParams, TptmParams

TPTM = TptmParams()
TORQUE_NOISE_NM = 2.0
CASES = [(0.8, -0.3), (1.0, 0.0), (1.25, 0.25)]


def errors(estimate: tuple[float, float], truth: tuple[float, float]) -> tuple[float, float]:
    """(relative alpha error, absolute beta error in bar)."""
    return abs(estimate[0] / truth[0] - 1.0), abs(estimate[1] - truth[1])


@pytest.mark.parametrize("profile_name", ["A", "B"])
@pytest.mark.parametrize("truth", CASES)
def test_both_methods_converge_within_10_engagements(truth, profile_name):
    profile = PROFILE_A if profile_name == "A" else PROFILE_B
    results = run_engagements(Pipeline.build(TPTM), [truth] * 10, [profile] * 10, seed=11,
                              torque_noise_nm=TORQUE_NOISE_NM)
    last = results[-1]
    for method in ("independent", "rls"):
        alpha_err, beta_err = errors(getattr(last, method), truth)
        assert alpha_err <= 0.02, (method, getattr(last, method))
        assert beta_err <= 0.03, (method, getattr(last, method))


def test_both_methods_track_a_linear_drift_over_60_engagements():
    """Heating: friction up, touch point down; alpha 0.9 -> 1.2, beta +0.2 -> -0.2 bar, alternating ramps."""
    n = 60
    truths = [(0.9 + 0.3 * k / (n - 1), 0.2 - 0.4 * k / (n - 1)) for k in range(n)]
    profiles = [PROFILE_A if k % 2 else PROFILE_B for k in range(n)]
    results = run_engagements(Pipeline.build(TPTM), truths, profiles, seed=5, torque_noise_nm=TORQUE_NOISE_NM)
    for k, result in enumerate(results[9:], start=10):
        for method in ("independent", "rls"):
            alpha_err, beta_err = errors(getattr(result, method), result.truth)
            assert alpha_err <= 0.04, (k, method, getattr(result, method), result.truth)
            assert beta_err <= 0.05, (k, method, getattr(result, method), result.truth)


def test_independent_method_does_not_depend_on_the_ramp_profile():
    """Same clutch, engagements that cover different pressures: the same alpha and beta."""
    truth = (1.1, -0.15)
    found = {}
    for name, profile in (("A", PROFILE_A), ("B", PROFILE_B)):
        results = run_engagements(Pipeline.build(TPTM), [truth] * 10, [profile] * 10, seed=3,
                                  torque_noise_nm=TORQUE_NOISE_NM)
        found[name] = results[-1].independent
        alpha_err, beta_err = errors(found[name], truth)
        assert alpha_err <= 0.02 and beta_err <= 0.03, (name, found[name])
    # the band's line is fitted per engagement: over seeds 3-10 |beta_A - beta_B| <= 0.023 bar
    assert abs(found["A"][0] / found["B"][0] - 1.0) <= 0.02
    assert abs(found["A"][1] - found["B"][1]) <= 0.03


def test_fast_rls_does_not_diverge_over_1000_engagements_with_noise_and_outliers():
    """5 Nm white noise on T_ec_hat and 1 % outliers of +-60 Nm, short engagements.

    Stated bound: from the 6th engagement on, at every tick, |alpha_hat - alpha| <= 0.1 and
    |beta_hat - beta| <= 0.15 bar; P stays within its bounds and positive definite.
    """
    rls = RlsParams(r_nm2=25.0, q_alpha_per_s=8e-5, q_beta_bar2_per_s=3.2e-4)   # tuned fast, R = noise^2
    params = TptmParams(rls=rls)
    short = ramp_profile(0.8, 3.0, 0.3, 0.1)[:-40] + [0.0] * 25
    truth = (1.15, -0.2)
    n = 1000
    results = run_engagements(Pipeline.build(params), [truth] * n, [short] * n, seed=2, estimate_noise_nm=5.0,
                              outlier_prob=0.01, outlier_nm=60.0)
    alpha_err, beta_err = errors(results[4].rls, truth)
    assert alpha_err <= 0.05 and beta_err <= 0.06, results[4].rls     # converged within 5 engagements
    for k, result in enumerate(results[5:], start=6):
        assert result.rls_worst_error[0] <= 0.1 and result.rls_worst_error[1] <= 0.15, (k, result)
        p11, p12, p22 = result.rls_p
        assert rls.p_alpha_min <= p11 <= rls.p_alpha_max and rls.p_beta_min_bar2 <= p22 <= rls.p_beta_max_bar2
        assert p11 * p22 - p12 * p12 > 0.0


@pytest.mark.parametrize("truth", [(2.2, 1.1), (0.45, -1.1)])
def test_estimates_never_leave_their_bounds(truth):
    """A clutch beyond the configured bounds: the estimates stop at the bounds."""
    results = run_engagements(Pipeline.build(TPTM), [truth] * 15, [PROFILE_B] * 15, seed=1,
                              torque_noise_nm=TORQUE_NOISE_NM)
    for result in results:
        for alpha, beta in (result.independent, result.rls):
            assert TPTM.alpha_min <= alpha <= TPTM.alpha_max
            assert TPTM.beta_min_bar <= beta <= TPTM.beta_max_bar
    alpha_bound = TPTM.alpha_max if truth[0] > 1.0 else TPTM.alpha_min
    assert results[-1].independent[0] == pytest.approx(alpha_bound, abs=0.01)


def test_no_data_no_change():
    """Engagements without slip give no data: the estimates stay nominal."""
    pipeline = Pipeline.build(TPTM, slip=SlipParams(c3_rad_s=1000.0))     # the slip never exceeds c3
    results = run_engagements(pipeline, [(0.8, -0.3)] * 3, [PROFILE_A] * 3, seed=0, torque_noise_nm=2.0)
    assert results[-1].independent == (1.0, 0.0) and results[-1].rls == (1.0, 0.0)
    assert pipeline.detector.count == 0


def test_innovation_is_kept_for_inspection():
    pipeline = Pipeline.build(TPTM)
    run_engagements(pipeline, [(1.2, 0.1)], [PROFILE_A], seed=0, torque_noise_nm=2.0)
    rls = pipeline.adaptation.rls
    assert math.isfinite(rls.innovation_nm) and rls.s_nm2 > TPTM.rls.r_nm2


def test_both_methods_learn_the_rising_branch_chain_through_the_valve_play():
    """A valve with 0.15 bar of play; each hold creeps down by 0.1 bar (inside the play), then a release.

    The learned beta is the shift of the whole target -> torque chain on the rising branch
    (method.md 3): the touch point plus half the play. The creep (the valve does not move)
    and the release (falling branch, h more pressure) are aligned by the adapters' play model.
    """
    play_bar = 0.15
    params = TptmParams(actuator_play_bar=(play_bar, play_bar))
    creep = [3.0 - 0.1 * (k + 1) / 100 for k in range(100)]
    release = [2.9 * (1.0 - (k + 1) / 30) for k in range(30)]
    profile = [0.8 + 2.2 * (k + 1) / 80 for k in range(80)] + creep + release + [0.0] * 40
    touch_point_shift = (1.1, 0.05)
    chain = (touch_point_shift[0], touch_point_shift[1] + play_bar / 2)
    results = run_engagements(Pipeline.build(params), [touch_point_shift] * 12, [profile] * 12, seed=7,
                              torque_noise_nm=TORQUE_NOISE_NM, rig=EngineClutchRig(play_bar=play_bar))
    for method in ("independent", "rls"):
        alpha_err, beta_err = errors(getattr(results[-1], method), chain)
        assert alpha_err <= 0.02 and beta_err <= 0.03, (method, getattr(results[-1], method), chain)


def test_actuator_model_play_rising_inside_falling_and_oil_temperature():
    """A[p_t]: settled rising branch = the command; a dip inside the play moves nothing; falling = command + h."""
    model = ActuatorModel(0.02, 0.06, (20.0, 80.0), (0.2, 0.1), 0.01)
    settle = 200

    def hold(p_t_bar: float, oil_temp_degc: float = 50.0) -> float:
        for _ in range(settle):
            out = model.step(p_t_bar, oil_temp_degc)
        return out

    assert hold(3.0) == pytest.approx(3.0, abs=1e-9)            # rising: beta carries the plant's h/2
    assert hold(2.95) == pytest.approx(3.0, abs=1e-9)           # 0.05 bar down: inside h = 0.15 bar at 50 degC
    assert hold(2.0) == pytest.approx(2.0 + 0.15, abs=1e-9)     # falling branch: h above the command
    assert hold(2.0, math.nan) == pytest.approx(2.15, abs=1e-9)  # no temperature: the last width is kept
    hold(3.0, 80.0)
    assert hold(2.0, 80.0) == pytest.approx(2.0 + 0.1, abs=1e-9)  # warm oil, narrower play


def test_samples_that_contradict_physics_are_rejected_not_learned():
    """+-400 Nm spikes on T_ec_hat in 20 % of the ticks: beyond any capacity the bounds allow, or
    against the slip. Rejected, they leave both methods where the clean run puts them. With the
    checks disabled the eps clip (independent) and the innovation clip (RLS) are all that is left:
    RLS's 3-sigma clip copes, the independent method's map is pulled off the truth by more than
    its convergence tolerance (2 %, 0.03 bar) in both alpha and beta."""
    truth, n = (1.1, 0.15), 8

    def run(params: TptmParams, outlier_nm: float):
        pipeline = Pipeline.build(params)
        # the same seed and outlier_prob draw the same random numbers: outlier_nm = 0 is the clean run
        last = run_engagements(pipeline, [truth] * n, [PROFILE_A] * n, seed=5, torque_noise_nm=TORQUE_NOISE_NM,
                               outlier_prob=0.2, outlier_nm=outlier_nm)[-1]
        return last, pipeline.adaptation.implausible

    clean, rejected_clean = run(TPTM, 0.0)
    spiked, rejected = run(TPTM, 400.0)
    learned, _ = run(TptmParams(reverse_torque_max_nm=1e6, capacity_margin_nm=1e6), 400.0)
    assert rejected_clean == 0 and rejected > 100
    for method in ("independent", "rls"):
        (a0, b0), (a1, b1) = getattr(clean, method), getattr(spiked, method)
        assert abs(a1 / a0 - 1.0) <= 0.005 and abs(b1 - b0) <= 0.005, (method, (a0, b0), (a1, b1))
    alpha_err, beta_err = errors(learned.independent, truth)
    assert alpha_err > 0.02 and beta_err > 0.03, (clean.independent, learned.independent)


@pytest.mark.parametrize("direction", [1, -1])
def test_the_maps_zero_follows_a_drifting_offset_through_an_engagement(direction):
    """An engine torque offset drifting at 0.1 Nm/s (the EMS's +-1 Nm over a minute), read with
    0.3 Nm noise over 15 s released, then 6 s of engagement it cannot be read in: the zero
    extrapolated by its rate ends within 0.15 Nm of the offset, the held zero (no trend) 0.6 Nm
    off. It stops following its rate zero_trend_horizon_s after its last released tick, and a
    sample of the other slip direction keeps its torque."""
    dt_s, rate_nm_s = 0.01, 0.1
    rng = np.random.default_rng(5)
    misses = {}
    for trend_s in (TPTM.zero_trend_time_constant_s, 0.0):
        zero = OpenClutchZero(replace(TPTM, zero_trend_time_constant_s=trend_s), dt_s)
        released_ticks, engaged_ticks = round(15.0 / dt_s), round(6.0 / dt_s)
        for k in range(released_ticks + engaged_ticks):
            offset_nm = 1.0 + rate_nm_s * k * dt_s
            zero.step(k < released_ticks, direction * offset_nm + rng.normal(0.0, 0.3), direction)
        misses[trend_s] = zero.correct(direction * (offset_nm + 20.0), direction) - direction * 20.0
        assert zero.correct(5.0, -direction) == 5.0
    assert abs(misses[TPTM.zero_trend_time_constant_s]) <= 0.15, misses
    assert abs(misses[0.0]) >= 0.5, misses
    zero = OpenClutchZero(TPTM, dt_s)
    for k in range(round(60.0 / dt_s)):
        zero.step(k * dt_s < 15.0, 1.0 + rate_nm_s * k * dt_s, 1)
    # held (2.5 Nm), followed to the end (7 Nm, clipped at 5) or stopped at the horizon (3.5 Nm),
    # its rate forgotten (the next release starts from a level, not from a stale trend)
    assert zero.zero_nm == pytest.approx(1.0 + rate_nm_s * (15.0 + TPTM.zero_trend_horizon_s), abs=0.1)
    assert zero.rate_nm_s == 0.0


def test_the_maps_zero_does_not_wind_up_on_its_bound():
    """An engine ECU reading 50 Nm too much for 10 minutes with the clutch released (a broken
    map): the zero sits on its bound, and once the reading is 1 Nm again the zero is back
    within 0.05 Nm of it after 20 s (wound up, its rate would pin it to the bound for hours)."""
    dt_s = 0.01
    zero = OpenClutchZero(TPTM, dt_s)
    for _ in range(round(600.0 / dt_s)):
        zero.step(True, 50.0, 1)
    assert zero.zero_nm == TPTM.zero_max_nm
    for _ in range(round(20.0 / dt_s)):
        zero.step(True, 1.0, 1)
    assert zero.zero_nm == pytest.approx(1.0, abs=0.05)

"""Virtual HIL: clutchd closed loop with the virtual vehicle, through the bus, on simulated time.

Each run is the real daemon (``Service``) and the virtual vehicle exchanging
encoded, E2E-protected frames over an in-process python-can bus; the
assertions compare clutchd's figures with the plant's ground truth.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from clutchd import config as config_mod
from clutchd import hil, metrics
from clutchd.sim.scenario import load_scenario, scenario_with

pytestmark = pytest.mark.slow

# Acceptance figures (issue: virtual ECU plant and HIL tests).
ESTIMATE_RMS_MAX_NM = 4.0
TRACK_CONVERGED_MAX_NM = 3.0
TRACK_IMPROVEMENT_MIN = 0.60
ALPHA_REL_TOL = 0.03
BETA_TOL_BAR = 0.05
L_TOL = 0.05


def _cfg(method: str = "independent"):
    cfg = config_mod.load()
    return replace(cfg, control=replace(cfg.control, tptm=replace(cfg.control.tptm, method=method)))


@pytest.fixture(scope="module", params=["independent", "rls"])
def idle_long(request):
    r = hil.closed_loop(load_scenario("idle-slip-long"), _cfg(request.param))
    return request.param, r, metrics.align(r)


def test_idle_slip_estimate_rms_error(idle_long):
    method, _, a = idle_long
    rms = metrics.estimate_rms_nm(a)
    print(f"\n[{method}] clutch torque estimate RMS error during slip: {rms:.2f} Nm (paper 6.5278)")
    assert rms <= ESTIMATE_RMS_MAX_NM


def test_idle_slip_tracking_converged(idle_long):
    """Each adapter's own engagements 1-3 -> 30-32, printed beside Table I (issue 19: issue 5's
    60 % is asserted against the nominal map, below, not against these 1-3: RLS learns inside
    the first ramp); asserted: the converged bound."""
    method, _, a = idle_long
    assert metrics.engagements(a) >= 60
    start = metrics.tracking_rms_nm(a, range(1, 4))
    converged = metrics.tracking_rms_nm(a, range(30, 33))
    print(f"\n[{method}] tracking RMS: engagements 1-3 {start:.2f} Nm, 30-32 {converged:.2f} Nm "
          f"(paper 10.2108 / 3.745)")
    assert converged <= TRACK_CONVERGED_MAX_NM


@pytest.fixture(scope="module")
def idle_long_unlearned():
    """The same run with nothing learned: the nominal map throughout (TptmParams.learn false)."""
    cfg = _cfg()
    cfg = replace(cfg, control=replace(cfg.control, tptm=replace(cfg.control.tptm, learn=False)))
    return metrics.align(hil.closed_loop(load_scenario("idle-slip-long"), cfg))


def test_idle_slip_learning_tracks_60_percent_better_than_the_nominal_map(idle_long, idle_long_unlearned):
    """Issue 5's 60 %, as issue 19 reads it, for both adapters: engagements 30-32 learned against
    the same engagements 1-3 with the nominal starting values kept: what the learning buys,
    whatever the adapter's speed. The nominal map never gets within the converged goal on this
    clutch."""
    method, _, a = idle_long
    unlearned = metrics.tracking_rms_nm(idle_long_unlearned, range(1, 4))
    unlearned_late = metrics.tracking_rms_nm(idle_long_unlearned, range(30, 33))
    converged = metrics.tracking_rms_nm(a, range(30, 33))
    print(f"\n[{method}] tracking RMS: engagements 1-3 with nothing learned {unlearned:.2f} Nm "
          f"(30-32 {unlearned_late:.2f} Nm), 30-32 learned {converged:.2f} Nm: "
          f"{1.0 - converged / unlearned:.0%} better, goal >= {TRACK_IMPROVEMENT_MIN:.0%} "
          f"(paper 10.2108 / 3.745)")
    assert converged <= (1.0 - TRACK_IMPROVEMENT_MIN) * unlearned
    assert unlearned_late > TRACK_CONVERGED_MAX_NM


def test_idle_slip_learned_values_match_the_truth_after_10_engagements(idle_long):
    method, _, a = idle_long
    worst_a = worst_b = 0.0
    for n in range(10, metrics.engagements(a) + 1):
        da, db = metrics.learned_error(a, metrics.closed_tick(a, n))
        worst_a, worst_b = max(worst_a, abs(da)), max(worst_b, abs(db))
    print(f"\n[{method}] after engagement 10: worst |alpha error| {worst_a:.2%}, |beta error| {worst_b:.3f} bar")
    assert worst_a <= ALPHA_REL_TOL
    assert worst_b <= BETA_TOL_BAR


@pytest.fixture(scope="module")
def drives():
    out = {}
    for c in (0.7, 1.0, 1.5):
        r = hil.closed_loop(scenario_with(load_scenario("drive"), **{"engine_ecu.torque_factor": c}), _cfg())
        out[c] = metrics.align(r)
    return out


# On this scenario's seed l = 1.453 / 1.005 / 0.680 for c = 0.7 / 1.0 / 1.5; over its seeds 0-9
# (`python benchmarks/drive_seeds.py`) within 0.05 of 1/c on every one, worst +0.041 / +0.017 /
# +0.014, the accepted periods' l_k c averaging 1.006 / 1.005 / 1.016.
@pytest.mark.parametrize("c", [0.7, 1.0, 1.5])
def test_drive_torque_constant_converges_to_one_over_c(drives, c):
    a = drives[c]
    assert metrics.engagements(a) >= 20
    print(f"\ndrive c={c}: l_hat {a.l_hat[-1]:.3f} (truth {1 / c:.3f})")
    assert abs(a.l_hat[-1] - 1.0 / c) <= L_TOL


def test_drive_compensation_fixes_the_observer(drives):
    """With c = 0.7 the estimate, once l_hat has converged, is as good as with a correct ECU."""
    a07, a10 = drives[0.7], drives[1.0]
    converged = np.flatnonzero(np.abs(a07.l_hat - 1 / 0.7) <= L_TOL)
    assert converged.size, "l_hat never came within L_TOL of 1/0.7"
    t_conv = a07.t_s[converged[0]]
    rms07 = metrics.estimate_rms_nm(a07, t_from_s=t_conv)
    rms10 = metrics.estimate_rms_nm(a10, t_from_s=t_conv)
    print(f"\nestimate RMS after {t_conv:.0f} s: c=0.7 {rms07:.2f} Nm, c=1.0 {rms10:.2f} Nm")
    assert rms07 <= 1.2 * rms10


def test_restart_with_saved_learned_values_keeps_the_tracking(tmp_path):
    sc = scenario_with(load_scenario("idle-slip-long"), duration_s=900.0)
    cfg = _cfg()
    base = metrics.align(hil.closed_loop(sc, cfg))
    # restart the daemon just after engagement 33 ended
    restart_s = float(base.t_s[metrics.end_of_engagement(base, 33)]) + 1.0
    after = range(34, 37)
    converged = metrics.tracking_rms_nm(base, after)
    kept = metrics.align(hil.closed_loop(sc, cfg, state_path=tmp_path / "kept.json", restart_at_s=restart_s))
    rms_kept = metrics.tracking_rms_nm(kept, after)
    assert (tmp_path / "kept.json").exists()
    print(f"\ntracking RMS over engagements 34-36: uninterrupted {converged:.2f} Nm, "
          f"restarted with saved values {rms_kept:.2f} Nm")
    assert rms_kept <= 1.10 * converged
    assert len(kept.t_s) == len(base.t_s)  # one tick per 10 ms across the restart

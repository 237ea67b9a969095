"""Closed loop on drawn vehicles of the harder virtual vehicle (idle-slip-hard: neutral, white
speed noise, crank ripple, backlash, the MCU's torque offset; each seed another vehicle).

The fastest seeds of benchmarks/vehicles.py, the first burst of engagements of each: the fused
estimate within the issue's bound and well under the paper observer's on the same run, and the
learned map good enough to track.
"""

from __future__ import annotations

from dataclasses import replace

import pytest

from clutchd import config as config_mod
from clutchd import hil, metrics
from clutchd.core.netorque import NEUTRAL
from clutchd.sim.scenario import load_scenario, scenario_with

pytestmark = pytest.mark.slow

DURATION_S = 300.0               # the first burst: 14 engagements
FUSED_RMS_MAX_NM = 1.0           # issue 15: median over vehicles <= 1.0 Nm
TRACK_LAST_MAX_NM = 1.0
ALPHA_REL_TOL = 0.03
BETA_TOL_BAR = 0.05
ANGLE_NOISE = {f"sensors.{s}_speed_noise": "angle" for s in ("eng", "mot", "trans_in", "wheel")}


@pytest.mark.parametrize("noise, seed, changes", [("white", 3, {}), ("white", 4, {}), ("angle", 5, ANGLE_NOISE)])
def test_drawn_vehicle_fused_estimate_and_learning(noise, seed, changes):
    sc = scenario_with(load_scenario("idle-slip-hard"), duration_s=DURATION_S, seed=seed, **changes)
    result = hil.closed_loop(sc, config_mod.Config())
    a = metrics.align(result)
    n = metrics.engagements(a)
    fused = metrics.estimate_rms_nm(a, estimate="est_fused_nm")
    paper = metrics.estimate_rms_nm(a, estimate="est_paper_nm")
    track = metrics.tracking_rms_nm(a, range(n - 2, n + 1))
    alpha, beta = metrics.learned_error(a, metrics.closed_tick(a, n))
    print(f"\nidle-slip-hard seed {seed}, {noise} speed noise: estimate RMS fused {fused:.2f} Nm, "
          f"paper {paper:.2f} Nm; tracking last 3 {track:.2f} Nm; after engagement {n}: "
          f"alpha {alpha:+.2%}, beta {beta:+.3f} bar")
    assert n >= 12
    assert fused <= FUSED_RMS_MAX_NM
    assert fused <= 0.5 * paper
    assert track <= TRACK_LAST_MAX_NM
    assert abs(alpha) <= ALPHA_REL_TOL and abs(beta) <= BETA_TOL_BAR


def tracking_windows(a) -> list[float]:
    """Tracking RMS over each window of three engagements: 1-3, 4-6, ..."""
    n = metrics.engagements(a)
    return [metrics.tracking_rms_nm(a, range(k, k + 3)) for k in range(1, n - 1, 3)]


def run(seed: int, c: float, method: str = "fused", learn: bool = True, neutral_windows: bool = True):
    sc = scenario_with(load_scenario("idle-slip-hard"), duration_s=DURATION_S, seed=seed,
                       **{"engine_ecu.torque_factor": c})
    cfg = config_mod.Config()
    ctl = cfg.control
    periods = tuple(k for k in ctl.netorque.periods if neutral_windows or k != NEUTRAL)
    cfg = replace(cfg, control=replace(ctl, observer=replace(ctl.observer, method=method),
                                       tptm=replace(ctl.tptm, learn=learn),
                                       netorque=replace(ctl.netorque, periods=periods)))
    services = []
    a = metrics.align(hil.closed_loop(sc, cfg, on_service=services.append))
    return a, services[-1].controller.crosscheck


@pytest.fixture(scope="module")
def nominal_windows():
    """The nominal map's tracking (nothing learned: the feedforward does not use the engine torque)."""
    return tracking_windows(run(1, 1.0, learn=False)[0])


@pytest.mark.parametrize("c", [1.5, 0.7])
def test_a_wrong_engine_torque_map_never_makes_learning_worse_than_the_nominal_map(c, nominal_windows):
    """Issue 20, the fastest seed of benchmarks/wrong_map.py: with the engine ECU's torque c times
    the truth, the torque constant is learned at idle from the neutral windows (within the
    issue's 3 % of 1/c by the end of the first burst) and the fused estimate leans on the motor
    side: no window of three engagements tracks worse than the nominal map. With the paper's
    engine-side observer in use and no neutral windows, l cannot be learned here: the
    cross-check alone holds the learning it would have done on the wrong estimate, and the
    tracking stays within 10 % of the nominal map's in every window."""
    a, _ = run(1, c)
    fused = tracking_windows(a)
    l_c = a.l_hat[-1] * c
    print(f"\nc = {c}: tracking by three engagements, nothing learned {[round(x, 2) for x in nominal_windows]}, "
          f"clutchd {[round(x, 2) for x in fused]} (l c {l_c:.4f})", end="")
    assert abs(l_c - 1.0) <= 0.03
    assert all(x <= y for x, y in zip(fused, nominal_windows))
    assert max(fused[1:]) <= TRACK_LAST_MAX_NM
    a, crosscheck = run(1, c, method="paper", neutral_windows=False)
    paper = tracking_windows(a)
    print(f", paper observer with the cross-check alone {[round(x, 2) for x in paper]} "
          f"({crosscheck.episodes} episode(s), l c {a.l_hat[-1] * c:.4f})")
    assert crosscheck.episodes >= 1 and crosscheck.disagree
    assert all(x <= 1.1 * y for x, y in zip(paper, nominal_windows))

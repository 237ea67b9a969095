"""Closed loop on drawn vehicles of the harder virtual vehicle (idle-slip-hard: neutral, white
speed noise, crank ripple, backlash, the MCU's torque offset; each seed another vehicle).

The fastest seeds of benchmarks/vehicles.py, the first burst of engagements of each: the fused
estimate within the issue's bound and well under the paper observer's on the same run, and the
learned map good enough to track.
"""

from __future__ import annotations

import pytest

from clutchd import config as config_mod
from clutchd import hil, metrics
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

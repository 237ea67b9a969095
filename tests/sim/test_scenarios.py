"""Shipped scenarios: loading, validation, and what a full run of each does (stand-in control)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from clutchd.configload import ConfigError
from clutchd.sim.ecus import VirtualVehicle
from clutchd.sim.scenario import Scenario, builtin_scenarios, load_scenario, scenario_with
from clutchd.sim.standin import run_open_loop

RPM_PER_RAD_S = 30.0 / math.pi


def run(scenario: Scenario) -> dict[str, np.ndarray]:
    vv = VirtualVehicle(scenario)
    run_open_loop(vv, scenario.duration_s)
    return {name: np.frombuffer(col) for name, col in vv.truth.columns().items()}


def engagement_windows(tr) -> list[np.ndarray]:
    """Index arrays of the ticks of each engagement (by the truth's engagement index)."""
    idx = tr["engagement_index"]
    engaged = tr["engaged"] > 0.5
    return [np.flatnonzero(engaged & (idx == k)) for k in range(1, int(idx[-1]) + 1)]


def test_shipped_scenarios_load():
    assert builtin_scenarios() == ["drive", "idle-slip", "idle-slip-long", "idle-slip-short"]
    sc = {name: load_scenario(name) for name in builtin_scenarios()}
    assert sc["idle-slip"].kind == "idle-slip" and sc["drive"].kind == "drive"
    assert sum(b.count for b in sc["idle-slip"].idle_slip.blocks.values()) == 10
    assert sum(b.count for b in sc["idle-slip-long"].idle_slip.blocks.values()) == 60


def test_bad_scenario_names_key_and_line(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("name: x\nplant:\n  clutch:\n    friction_gain_ref: 9.0\n")
    with pytest.raises(ConfigError, match=r"bad.yaml:4: plant.clutch.friction_gain_ref: 9.0 .* above"):
        load_scenario(str(path))
    path.write_text("name: x\nidle_slip:\n  blocks:\n    b: {interval_s: 3.0}\n")
    with pytest.raises(ConfigError, match="shorter than interval_s"):
        load_scenario(str(path))
    path.write_text("kind: idle-slip\nplant:\n  initial: {engine_running: false}\n")
    with pytest.raises(ConfigError, match="engine running"):
        load_scenario(str(path))


@pytest.fixture(scope="module")
def idle_slip():
    return run(load_scenario("idle-slip"))


def test_idle_slip_engages_ten_times_with_the_vehicle_held(idle_slip):
    tr = idle_slip
    windows = engagement_windows(tr)
    assert len(windows) == 10 and tr["disengagement_index"][-1] == 10
    assert np.all(tr["wheel_speed_rad_s"] == 0.0)
    assert np.max(np.abs(tr["mot_speed_rad_s"])) < 4.0          # shaft wind-up only (< 40 rpm)
    assert np.all(tr["locked"] == 0.0)
    for w in windows:
        assert np.min(tr["slip_rad_s"][w]) > 700 / RPM_PER_RAD_S   # slipping at idle speed
        assert np.max(tr["clutch_torque_nm"][w]) > 20.0         # the smallest request is 30 Nm
    # the idle controller brings the engine back to 800 rpm between engagements
    starts = np.flatnonzero(np.diff(tr["clutch_mode_req"]) == 1.0)
    assert len(starts) == 10
    before = starts[1:] - 100          # 1 s before each next engagement is requested
    assert np.all(np.abs(tr["eng_speed_rad_s"][before] * RPM_PER_RAD_S - 800.0) < 5.0)


def test_idle_slip_heats_the_pack_tptm_shifts_left_and_steepens(idle_slip):
    tr = idle_slip
    start = slice(0, 100)
    ends = [w[-1] for w in engagement_windows(tr)]
    # the touch point follows the oil (slow): a few hundredths of a bar over this run
    assert tr["beta_bar"][ends[-1]] < tr["beta_bar"][start].mean() - 0.03
    assert tr["alpha"][ends[-1]] > tr["alpha"][start].mean() + 0.03
    assert 0.8 <= tr["alpha"].min() and tr["alpha"].max() <= 1.3
    assert -0.4 <= tr["beta_bar"].min() and tr["beta_bar"].max() <= 0.3
    # beta is the chain's shift: touch point + half the play
    assert np.allclose(tr["beta_bar"] - tr["beta_touch_bar"], tr["play_bar"] / 2)


def test_idle_slip_long_drifts_further_over_sixty_engagements():
    tr = run(load_scenario("idle-slip-long"))
    assert tr["engagement_index"][-1] == 60
    first = slice(0, 100)
    assert tr["beta_bar"].min() < tr["beta_bar"][first].mean() - 0.2
    assert tr["alpha"].max() > tr["alpha"][first].mean() + 0.12
    assert 0.8 <= tr["alpha"].min() and tr["alpha"].max() <= 1.3
    assert -0.4 <= tr["beta_bar"].min() and tr["beta_bar"].max() <= 0.3


@pytest.fixture(scope="module")
def drive():
    sc = scenario_with(load_scenario("drive"), **{"engine_ecu.torque_factor": 0.7})
    return sc, run(sc)


def test_drive_has_twenty_engagements_and_disengagements(drive):
    sc, tr = drive
    assert tr["engagement_index"][-1] >= 20 and tr["disengagement_index"][-1] >= 20
    locks = np.flatnonzero(np.diff(tr["locked"]) == 1.0)
    assert len(locks) >= 20
    # each EV->HEV engagement slips first (engine above motor speed), then locks
    for i in locks:
        w = slice(max(i - 150, 0), i)
        assert np.max(tr["slip_rad_s"][w]) > 5.0
    # locked HEV driving: the engine runs at the motor speed, above idle
    hev = tr["locked"] == 1.0
    assert hev.mean() > 0.2
    assert np.all(tr["eng_speed_rad_s"][hev] * RPM_PER_RAD_S > 700.0)


def test_drive_engine_torque_changes_while_the_clutch_engages_and_disengages(drive):
    """The N paper's application period 1: large, monotone engine torque changes while
    the engine clutch engages (slip) and disengages (torque hand-back, clutch in torque control)."""
    sc, tr = drive
    mode, te = tr["clutch_mode_req"], tr["eng_torque_nm"]
    slip_runs = np.flatnonzero(np.diff((mode == 1.0).astype(int)))
    changes = [te[b] - te[a + 1] for a, b in zip(slip_runs[::2], slip_runs[1::2])]
    rises = [d for d in changes if d > 0]
    falls = [d for d in changes if d < 0]
    assert len(rises) >= 20 and len(falls) >= 20
    assert min(rises) > 10.0 and max(falls) < -25.0


def test_drive_shifts_gears_and_follows_the_cycle(drive):
    sc, tr = drive
    gear = tr["gear"]
    assert set(np.unique(gear)) == {1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 15.0}
    shifts = np.sum(np.diff((gear == 15.0).astype(int)) == 1)
    assert shifts >= 40
    assert np.all(tr["shift_active"][gear == 15.0] == 1.0)
    v = tr["vehicle_speed_kph"]
    cycle = sc.drive.cycle_s
    t = tr["t_s"]
    for k in range(int(sc.duration_s // cycle)):
        stop = (t > k * cycle + 3.0) & (t < k * cycle + 6.0)
        cruise = (t > k * cycle + 40.0) & (t < k * cycle + 43.0)    # ev_cruise at 55 km/h
        assert np.all(v[stop] < 1.0)
        assert np.all(np.abs(v[cruise] - 55.0) < 3.0)
    assert 65.0 < v.max() < 75.0


def test_drive_truth_torque_constant_is_one_over_c(drive):
    sc, tr = drive
    assert np.all(tr["torque_constant"] == pytest.approx(1 / 0.7))
    running = tr["eng_torque_nm"] > 20.0
    slope, _ = np.polyfit(tr["eng_torque_nm"][running], tr["eng_torque_nom_nm"][running], 1)
    assert slope == pytest.approx(0.7, abs=0.03)

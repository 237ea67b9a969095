"""Shipped scenarios: loading, validation, and what a full run of each does (stand-in control)."""

from __future__ import annotations

import math

from importlib import resources

import cantools
import numpy as np
import pytest

from clutchd.configload import ConfigError
from clutchd.sim.ecus import VirtualVehicle, Wire
from clutchd.sim.scenario import Scenario, builtin_scenarios, load_scenario, scenario_with
from clutchd.sim.standin import run_open_loop

RPM_PER_RAD_S = 30.0 / math.pi
DBC = cantools.database.load_file(str(resources.files("clutchd") / "data" / "clutchd.dbc"))


def truth_of(vv: VirtualVehicle) -> dict[str, np.ndarray]:
    return {name: np.frombuffer(col) for name, col in vv.truth.columns().items()}


def run(scenario: Scenario) -> dict[str, np.ndarray]:
    vv = VirtualVehicle(scenario)
    run_open_loop(vv, scenario.duration_s)
    return truth_of(vv)


def engagement_windows(tr) -> list[np.ndarray]:
    """Index arrays of the ticks of each engagement (by the truth's engagement index)."""
    idx = tr["engagement_index"]
    engaged = tr["engaged"] > 0.5
    return [np.flatnonzero(engaged & (idx == k)) for k in range(1, int(idx[-1]) + 1)]


def test_shipped_scenarios_load():
    assert builtin_scenarios() == ["drive", "drive-hard", "idle-slip", "idle-slip-hard", "idle-slip-long",
                                   "idle-slip-short"]
    sc = {name: load_scenario(name) for name in builtin_scenarios()}
    assert sc["idle-slip"].kind == "idle-slip" and sc["drive"].kind == "drive"
    assert sum(b.count for b in sc["idle-slip"].idle_slip.blocks.values()) == 10
    assert sum(b.count for b in sc["idle-slip-long"].idle_slip.blocks.values()) == 60
    # the hard ones: the same programmes as idle-slip-long and drive, on harder vehicles
    hard, long = sc["idle-slip-hard"], sc["idle-slip-long"]
    assert hard.idle_slip.blocks == long.idle_slip.blocks and hard.duration_s == long.duration_s
    assert hard.idle_slip.neutral and not long.idle_slip.neutral
    assert sc["drive-hard"].drive == sc["drive"].drive and sc["drive-hard"].duration_s == sc["drive"].duration_s
    for name in ("idle-slip-hard", "drive-hard"):
        s = sc[name].sensors
        assert {s.eng_speed_noise, s.mot_speed_noise, s.trans_in_speed_noise, s.wheel_speed_noise} == {"white"}
        assert (s.crank_ripple_rpm, s.crank_ripple_rpm_per_nm) == (3.0, 0.02)
        assert sc[name].plant.vehicle.backlash_rad == pytest.approx(math.radians(0.5), rel=1e-3)
        assert sc[name].variation == sc["idle-slip-hard"].variation
    # every harder feature is off in the shipped easy ones
    for name in ("idle-slip", "idle-slip-long", "idle-slip-short", "drive"):
        s = sc[name].sensors
        assert {s.eng_speed_noise, s.mot_speed_noise, s.trans_in_speed_noise, s.wheel_speed_noise} == {"angle"}
        assert s.crank_ripple_rpm == s.crank_ripple_rpm_per_nm == s.mot_torque_offset_nm == 0.0
        assert s.mot_torque_offset_drift_nm == 0.0 and sc[name].plant.vehicle.backlash_rad == 0.0
        assert not sc[name].idle_slip.neutral and sc[name].variation == type(sc[name].variation)()


@pytest.mark.parametrize("text, message", [
    ("name: x\nplant:\n  clutch:\n    friction_gain_ref: 9.0\n",
     r"bad.yaml:4: plant.clutch.friction_gain_ref: 9.0 .* above"),
    ("name: x\nidle_slip:\n  blocks:\n    b: {interval_s: 3.0}\n", "shorter than interval_s"),
    ("kind: idle-slip\nplant:\n  initial: {engine_running: false}\n", "engine running"),
    ("name: x\nvariation:\n  friction_rel: 0.08\n  shaft_rel: 0.9\n", r"bad.yaml:4: variation.shaft_rel: 0.9 .* above"),
    ("name: x\nvariation:\n  stiffness_rel: 0.1\n", r"bad.yaml:3: variation.stiffness_rel: unknown key"),
    ("name: x\nsensors:\n  eng_speed_noise: pink\n", r"sensors.eng_speed_noise: 'pink' is not one of 'angle', 'white'"),
    ("name: x\nsensors:\n  crank_ripple_rpm: -1.0\n", r"sensors.crank_ripple_rpm: -1.0 rpm is below the minimum"),
    ("name: x\nplant:\n  vehicle: {backlash_rad: 0.5}\n", r"plant.vehicle.backlash_rad: 0.5 rad is above"),
    ("name: x\nidle_slip: {neutral: 1}\n", r"idle_slip.neutral: expected true or false"),
])
def test_bad_scenario_names_key_and_line(tmp_path, text, message):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=message):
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


@pytest.fixture(scope="module")
def neutral():
    """idle-slip-hard up to the hold of its third engagement (60 s + 1.5 s ramp), with frames."""
    sc = scenario_with(load_scenario("idle-slip-hard"), duration_s=62.5)
    vv = VirtualVehicle(sc, Wire.from_dbc())
    frames: list = []
    run_open_loop(vv, sc.duration_s, frames=frames)
    return vv, frames


def test_neutral_idle_slip_reports_neutral_and_holds_the_motor(neutral):
    vv, frames = neutral
    tcu = DBC.get_message_by_name("TCU_1")
    gears = [tcu.decode(data, decode_choices=False)["GearActual"] for fid, data, _ in frames
             if fid == tcu.frame_id]
    assert len(gears) > 6000 and set(gears) == {0}
    tr = truth_of(vv)
    assert np.all(tr["gear"] == 0.0) and np.all(tr["locked"] == 0.0)
    assert np.all(tr["trans_in_speed_rad_s"] == 0.0) and np.all(tr["wheel_speed_rad_s"] == 0.0)
    windows = engagement_windows(tr)
    assert len(windows) == 3
    for w in windows:
        assert np.max(tr["clutch_torque_nm"][w]) > 20.0       # the motor really works against the clutch
    assert_motor_held(tr)


def assert_motor_held(tr) -> None:
    """Neutral: the HCU holds the motor at 0 rpm against the clutch within a few rpm; most where
    the request turns (the actuator lags it) and where the clutch lets go (its torque collapses
    within the actuator's lag, faster than the PI can follow)."""
    rpm = np.abs(tr["mot_speed_rad_s"]) * RPM_PER_RAD_S
    assert np.percentile(rpm, 99) < 5.0
    assert np.max(rpm[tr["clutch_torque_req_nm"] > 0.0]) < 12.0
    assert rpm.max() < 25.0


def test_neutral_motor_obeys_its_clutch_and_itself(neutral):
    """J_m dw_m = T_ec + T_m to numerical precision, step by step, in a slipping hold."""
    vv, _ = neutral
    plant = vv.plant
    assert plant.clutch_torque_nm > 30.0 and not plant.tc_locked and plant.tc_capacity_nm == 0.0
    for _ in range(300):
        w_m0 = plant.w_m
        plant.advance(1)
        assert plant.trans_clutch_torque_nm == 0.0
        assert plant.J_m * (plant.w_m - w_m0) / plant.dt_s == pytest.approx(
            plant.clutch_torque_nm + plant.motor_torque_nm, rel=1e-9, abs=1e-9)


def test_idle_slip_hard_runs_sixty_engagements_on_its_drawn_vehicle():
    sc = load_scenario("idle-slip-hard")
    vv = VirtualVehicle(sc)
    run_open_loop(vv, sc.duration_s)
    tr = truth_of(vv)
    assert len(tr["t_s"]) == 150_001
    assert all(np.all(np.isfinite(col)) for col in tr.values())
    windows = engagement_windows(tr)
    assert len(windows) == 60 and tr["disengagement_index"][-1] == 60
    for w in windows:
        assert np.min(tr["slip_rad_s"][w]) > 700 / RPM_PER_RAD_S   # slipping at idle speed
        assert np.max(tr["clutch_torque_nm"][w]) > 20.0
    starts = np.flatnonzero(np.diff(tr["clutch_mode_req"]) == 1.0)
    assert np.all(np.abs(tr["eng_speed_rad_s"][starts[1:] - 100] * RPM_PER_RAD_S - 800.0) < 5.0)
    assert_motor_held(tr)
    assert np.all(tr["gear"] == 0.0)
    # the truth is the drawn vehicle's: alpha starts at its friction gain (40 degC = reference)
    drawn = vv.describe()
    assert drawn["plant.clutch.friction_gain_ref"] != sc.plant.clutch.friction_gain_ref
    assert tr["alpha"][0] == pytest.approx(drawn["plant.clutch.friction_gain_ref"], rel=1e-9)
    # and it drifts as idle-slip-long's does: TPTM left and steeper over the bursts
    first = slice(0, 100)
    assert tr["beta_bar"].min() < tr["beta_bar"][first].mean() - 0.2
    assert tr["alpha"].max() > tr["alpha"][first].mean() + 0.12


def test_drive_hard_runs_its_cycle_on_its_drawn_vehicle():
    sc = load_scenario("drive-hard")
    vv = VirtualVehicle(sc)
    run_open_loop(vv, sc.duration_s)
    tr = truth_of(vv)
    assert all(np.all(np.isfinite(col)) for col in tr.values())
    assert tr["engagement_index"][-1] >= 20 and tr["disengagement_index"][-1] >= 20
    assert np.sum(np.diff(tr["locked"]) == 1.0) >= 20
    hev = tr["locked"] == 1.0
    assert hev.mean() > 0.2
    assert np.all(tr["eng_speed_rad_s"][hev] * RPM_PER_RAD_S > 700.0)
    assert set(np.unique(tr["gear"])) == {1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 15.0}
    assert 65.0 < tr["vehicle_speed_kph"].max() < 75.0
    assert vv.describe()["plant.vehicle.shaft_stiffness_nm_rad"] != sc.plant.vehicle.shaft_stiffness_nm_rad

"""Restbus: frame timing, E2E, quantization, CCU_1 handling, determinism."""

from __future__ import annotations

import math
import random
from collections import defaultdict
from importlib import resources

import cantools
import numpy as np
import pytest

from clutchd.bus.codec import FrameCodec
from clutchd.bus.e2e import E2E_COUNTER_JUMP, E2E_OK, NO_COUNTER, Protection
from clutchd.sim.ecus import TxFrame, VirtualVehicle, Wire
from clutchd.sim.scenario import load_scenario, scenario_with
from clutchd.sim.sensors import AngleSpeedNoise
from clutchd.sim.standin import NominalFeedforward, run_open_loop

DBC = cantools.database.load_file(str(resources.files("clutchd") / "data" / "clutchd.dbc"))
RPM_PER_RAD_S = 30.0 / math.pi
ECU_FRAMES = ("EMS_1", "MCU_1", "TCU_1", "ESC_1", "ECA_1", "HCU_1")


def ccu1_sender() -> TxFrame:
    msg = DBC.get_message_by_name("CCU_1")
    return TxFrame(FrameCodec(msg, ("TargetPistonPress", "TargetSolCurrent", "CtrlMode")),
                   Protection.from_message(msg), msg.frame_id)


def run_closed(vv: VirtualVehicle, t_end_s: float, sender: TxFrame | None = None):
    """Stand-in commands sent as real CCU_1 frames; returns every frame the vehicle sent."""
    sender = sender or ccu1_sender()
    standin = NominalFeedforward()
    frames = []
    k = round(vv.t_s / 0.01)
    while k * 0.01 < t_end_s - 1e-9:
        k += 1
        t = k * 0.01
        vv.step_to(t)
        frames.extend(vv.frames_due())
        p_t = standin.pressure_bar(vv.cmd.clutch_torque_req_nm, vv.cmd.clutch_mode_req)
        vv.on_frame(t + 0.0002, sender.frame_id, sender.build((p_t, 0.0, 1.0)))
    return frames


@pytest.fixture(scope="module")
def idle_run():
    sc = scenario_with(load_scenario("idle-slip"), **{"restbus.loss_probability": 0.02, "duration_s": 40.0})
    vv = VirtualVehicle(sc, Wire.from_dbc())
    frames = run_closed(vv, 40.0)
    return vv, frames


def test_every_ecu_sends_every_10_ms_with_jitter(idle_run):
    vv, frames = idle_run
    step_s = vv.plant.dt_s
    by_id = defaultdict(list)
    for fid, data, ts in frames:
        by_id[fid].append(ts)
    assert sorted(by_id) == sorted(DBC.get_message_by_name(n).frame_id for n in ECU_FRAMES)
    for fid, stamps in by_id.items():
        gaps = np.diff(stamps)
        # 4000 tasks in 40 s, ~2 % lost; a gap is one period +- jitter, or a multiple when lost;
        # a task runs at the plant step at or after its clock's instant, so where the clock's
        # error has added up to a step a gap is one step shorter or longer
        assert 3850 < len(stamps) < 3990
        periods = np.round(gaps / 0.01)
        assert set(periods) <= {1.0, 2.0, 3.0, 4.0, 5.0}
        off_grid = gaps - periods * 0.01
        steps = np.round(off_grid / step_s)
        assert set(steps) <= {-1.0, 0.0, 1.0} and np.sum(steps != 0) <= 8
        assert np.all(np.abs(off_grid - steps * step_s) < 0.5e-3)
        single = gaps[periods == 1.0]
        assert abs(single.mean() - 0.01) < 1e-6           # clock errors are tens of ppm
        jitter = (off_grid - steps * step_s)[periods == 1.0]
        assert 1e-4 < jitter.max() - jitter.min() < 0.9e-3  # bounded by the 0.4 ms delay
    assert [ts for _, _, ts in frames] == sorted(ts for _, _, ts in frames)
    assert vv.counters["frames_lost"] > 300


def test_frames_carry_valid_e2e_and_counters_skip_lost_frames(idle_run):
    vv, frames = idle_run
    checkers = {DBC.get_message_by_name(n).frame_id: Protection.from_message(DBC.get_message_by_name(n))
                for n in ECU_FRAMES}
    last = {fid: NO_COUNTER for fid in checkers}
    results = defaultdict(int)
    missing = 0
    for fid, data, _ in frames:
        msg = DBC.get_message_by_frame_id(fid)
        decoded = msg.decode(data)
        counter, crc = decoded[f"{msg.name}_Counter"], decoded[f"{msg.name}_CRC"]
        results[checkers[fid].check(data, counter, crc, last[fid])] += 1
        if last[fid] != NO_COUNTER:
            missing += (counter - last[fid] - 1) % 16
        last[fid] = counter
    assert results[E2E_OK] + results[E2E_COUNTER_JUMP] == len(frames)
    assert results[E2E_COUNTER_JUMP] > 300
    # every lost frame is one counter value the receiver never saw (losses at the very
    # start or end of the run leave no trace)
    assert vv.counters["frames_lost"] - 12 <= missing <= vv.counters["frames_lost"]


def test_signals_are_quantized_and_track_the_truth(idle_run):
    vv, frames = idle_run
    truth = vv.truth
    t_truth = np.frombuffer(truth["t_s"])
    ems = DBC.get_message_by_name("EMS_1")
    eca = DBC.get_message_by_name("ECA_1")
    esc = DBC.get_message_by_name("ESC_1")
    speed_err, press = [], []
    for fid, data, ts in frames:
        if fid == ems.frame_id:
            d = ems.decode(data)
            assert (d["EngSpeed"] / 0.25) == round(d["EngSpeed"] / 0.25)
            i = np.searchsorted(t_truth, ts) - 1
            speed_err.append(d["EngSpeed"] - truth["eng_speed_rad_s"][i] * RPM_PER_RAD_S)
        elif fid == eca.frame_id:
            d = eca.decode(data)
            assert d["OilTemp"] == round(d["OilTemp"])
            press.append(d["PistonPress"])
        elif fid == esc.frame_id:
            assert esc.decode(data)["WheelSpeed"] == 0.0      # braked: below the sensor's dropout
    # noise sigma 2 rpm + sampling within the 10 ms tick: bounded, centred
    assert abs(np.mean(speed_err)) < 1.0 and np.std(speed_err) < 6.0
    assert max(press) > 2.0 and all(abs(p * 100 - round(p * 100)) < 1e-6 for p in press)


def test_engine_torque_report_is_c_times_true_plus_a_small_map_error():
    sc = scenario_with(load_scenario("idle-slip"), **{"engine_ecu.torque_factor": 0.7, "duration_s": 30.0})
    vv = VirtualVehicle(sc)
    run_open_loop(vv, 30.0)
    true = np.frombuffer(vv.truth["eng_torque_nm"])
    nom = np.frombuffer(vv.truth["eng_torque_nom_nm"])
    loaded = true > 5.0
    assert loaded.sum() > 100
    # torque changes are reported c times too large/small (what the N paper's l = 1/c undoes)
    slope, offset = np.polyfit(true[loaded], nom[loaded], 1)
    assert slope == pytest.approx(0.7, abs=0.7 * sc.engine_ecu.map_error_rel + 0.01)
    assert abs(offset) < sc.engine_ecu.map_error_abs_nm + 0.5
    assert vv.truth["torque_constant"][-1] == pytest.approx(1 / 0.7)


def test_ccu1_after_dead_time_bad_crc_and_repeats_dropped_timeout_opens():
    vv = VirtualVehicle(scenario_with(load_scenario("idle-slip"), **{"duration_s": 5.0}), Wire.from_dbc())
    sender = ccu1_sender()
    act = vv.plant.actuator
    vv.step_to(1.0)
    frame = sender.build((2.5, 0.0, 1.0))
    vv.on_frame(1.0, sender.frame_id, frame)
    vv.step_to(1.0 + act.params.dead_time_s - 0.002)
    assert act.p_cmd_bar == 0.0
    vv.step_to(1.0 + act.params.dead_time_s + 0.002)
    assert act.p_cmd_bar == pytest.approx(2.5)
    vv.on_frame(1.03, sender.frame_id, frame)                       # same counter again
    corrupt = bytes([frame[0] ^ 0x01]) + frame[1:]
    vv.on_frame(1.04, sender.frame_id, corrupt)                     # CRC no longer matches
    vv.on_frame(1.05, sender.frame_id, frame[:7])                   # wrong length
    vv.on_frame(1.06, 0x210, bytes(8))                              # CCU_2: not for the actuator
    assert (vv.counters["cmd_counter_repeats"], vv.counters["cmd_crc_errors"],
            vv.counters["cmd_bad_length"], vv.counters["other_frames"], vv.counters["cmd_frames"]) == (1, 1, 1, 1, 1)
    # no valid command since 1.0 s: after the timeout the actuator ECU targets 0 bar
    timeout = act.params.command_timeout_s
    vv.step_to(1.0 + timeout - 0.011)
    assert act.p_cmd_bar == pytest.approx(2.5)
    vv.step_to(1.0 + timeout + 0.011 + act.params.dead_time_s)
    assert act.p_cmd_bar == 0.0 and vv.counters["cmd_timeouts"] == 1


def test_runs_are_deterministic_per_seed():
    base = scenario_with(load_scenario("idle-slip"), **{"duration_s": 25.0})

    def frames(scenario):
        return run_closed(VirtualVehicle(scenario, Wire.from_dbc()), 25.0)

    first, again = frames(base), frames(base)
    other = frames(scenario_with(base, seed=base.seed + 1))
    assert first == again
    assert first != other


def test_speed_noise_is_an_angle_sensors():
    """Each sample's noise has the configured sigma, but its sum (the angle the sensor
    measured) carries only the two end errors: an integral of the speed does not random-walk."""
    sigma, n = 2.0, 100_000
    noise = AngleSpeedNoise(random.Random(7), sigma)
    x = np.array([noise.draw() for _ in range(n)])
    assert np.std(x) == pytest.approx(sigma, rel=0.02)
    assert np.corrcoef(x[:-1], x[1:])[0, 1] == pytest.approx(-0.5, abs=0.02)
    # partial sums u_k - u_0: over k, the end error's sd sigma/sqrt(2), not sigma sqrt(k)
    sums = np.cumsum(x)
    assert np.std(sums) == pytest.approx(sigma / math.sqrt(2.0), rel=0.05)
    assert np.max(np.abs(sums)) < 6.0 * sigma

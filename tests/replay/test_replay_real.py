"""Replay of a real vehicle's log (2017 RAV4, shared/data/real): field DBCs, partial inputs."""

from __future__ import annotations

import bisect
import contextlib
import io
import json
import math

import can
import cantools
import pytest

from replay_helpers import RAV4_LOG, REAL, REPO, read_csv, run_cli
from clutchd import config as config_mod
from clutchd.core.controller import ControllerParams

MAPPED_IDS = {0x1C4, 0x2C1, 0xAA, 0x3BC}     # ENGINE_RPM, GAS_PEDAL, WHEEL_SPEEDS, GEAR_PACKET
RPM_TO_RAD_S = 2 * math.pi / 60
ENGINE_RPM_TIMEOUT_US = 250_000            # mapping.frames.ENGINE_RPM.timeout_s of the config


@pytest.fixture(scope="module")
def replayed(rav4_config, tmp_path_factory):
    out = tmp_path_factory.mktemp("rav4-out")
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = run_cli(RAV4_LOG, "--config", rav4_config, "--channel", "can0", "--out", out)
    summary = json.loads((out / "rav4-2017-example1.summary.json").read_text())
    return code, read_csv(out / "rav4-2017-example1.csv"), summary, err.getvalue()


def test_replay_of_can0_runs_to_the_end(replayed):
    code, rows, summary, _ = replayed
    assert code == 0 and not summary["interrupted"]
    assert summary["log"]["bad_records"] == 0 and summary["log"]["other_channel"] == 69234
    assert len(rows) == summary["ticks"] == 6000            # 60 s of log, 10 ms ticks
    assert summary["frames_received"] == {"ENGINE_RPM": 2547, "GAS_PEDAL": 1890, "GEAR_PACKET": 66,
                                          "WHEEL_SPEEDS": 4974}


def test_engine_speed_is_cantools_decode_sampled_at_the_ticks(replayed):
    _, rows, summary, _ = replayed
    db = cantools.database.load_file(str(REAL / "_toyota_2017.dbc"), strict=False)
    origin = None
    times_us, speeds = [], []
    for msg in can.LogReader(str(RAV4_LOG)):
        if msg.channel != "can0" or msg.arbitration_id not in MAPPED_IDS:
            continue
        origin = msg.timestamp if origin is None else origin
        if msg.arbitration_id == 0x1C4:
            times_us.append(round((msg.timestamp - origin) * 1e6))
            speeds.append(db.decode_message(0x1C4, msg.data)["RPM"] * RPM_TO_RAD_S)
    assert summary["log_start_s"] == origin
    compared = 0
    for row in rows:
        tick_us = round(float(row["t"]) * 1e6)
        i = bisect.bisect_left(times_us, tick_us) - 1     # the latest frame before the tick
        if i < 0 or tick_us - times_us[i] > ENGINE_RPM_TIMEOUT_US:
            assert row["eng_speed"] == ""
            continue
        assert float(row["eng_speed"]) == pytest.approx(speeds[i], rel=1e-9)
        compared += 1
    assert compared >= 5990


def test_the_inputs_the_log_lacks_are_reported_once(replayed):
    _, rows, summary, err = replayed
    lacking = ("mot_speed", "mot_torque", "trans_in_speed", "shift_active", "piston_pos", "piston_press",
               "oil_temp", "clutch_torque_req", "clutch_mode_req")
    assert err.count("inputs not mapped") == 1 and all(name in err for name in lacking)
    assert summary["missing_inputs"]["unmapped"] == list(lacking)
    assert all(row[name] == "" for row in rows for name in lacking)
    assert all(row["slip_engaged"] == "" for row in rows)     # needs the motor speed


def test_clutch_torque_estimate_is_the_engines_load_torque(replayed):
    _, rows, _, _ = replayed
    est = [float(r["est_clutch_torque"]) for r in rows if r["est_clutch_torque"] != ""]
    torque = [float(r["eng_torque_nom"]) for r in rows if r["eng_torque_nom"] != ""]
    speed = [(float(r["t"]), float(r["eng_speed"])) for r in rows if r["eng_speed"] != ""]
    assert len(est) >= 0.99 * len(rows) and all(math.isfinite(x) for x in est)
    # T_ec = T_e - J_e dw_e/dt, low-passed by the observer: within T_e's range widened by
    # J_e x the largest engine acceleration of the log (over 0.1 s)
    j_e = ControllerParams().driveline.J_e_kgm2
    accel = max(abs(w1 - w0) / (t1 - t0) for (t0, w0), (t1, w1) in zip(speed, speed[10:]))
    margin = j_e * accel
    assert min(torque) - margin <= min(est) and max(est) <= max(torque) + margin
    assert max(est) - min(est) > 100.0            # it follows the engine through the drive


def test_the_example_field_config_of_the_repo_compiles():
    if not RAV4_LOG.is_file():
        pytest.skip(f"the real log is not here: {RAV4_LOG}")
    cfg = config_mod.load(REPO / "config" / "field-rav4-example.yaml")
    plan, _ = config_mod.compile(cfg)
    assert {f.name for f in plan.rx_frames} == {"ENGINE_RPM", "GAS_PEDAL", "WHEEL_SPEEDS", "GEAR_PACKET"}
    wheel = next(r for r in plan.inputs if r.name == "wheel_speed")
    assert len(wheel.sources) == 2
    assert wheel.factor == pytest.approx(1 / 3.6 / cfg.mapping.wheel_radius_m)   # km/h -> rad/s

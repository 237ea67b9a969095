"""clutchd calibrate on drawn virtual vehicles: the identified values against each vehicle's truth.

The vehicles and the comparison are benchmarks/calibrate.py's (its goals: dead time 5 ms,
lag 10 %, play 0.02 bar, drag 20 %, touch point 0.05 bar, noise sigmas 10 % and the kind),
on shorter logs: one idle-slip-hard log (150 s, 7 engagements) and one drive-hard log
(130 s, two cycles) of the same vehicle, recorded closed loop with clutchd. Seed 2 has
white speed noise, seed 1 an angle sensor's. Then the command itself on the same logs,
and on logs it can only partly use.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest
import yaml

from clutchd import cli
from clutchd import config as config_mod
from clutchd.calibrate.identify import identify
from clutchd.calibrate.reading import read_log

# Each seed records ~280 s of closed loop before its first test (10 s on an idle machine, 20 s on a
# busy one); the identification then takes 6-12 s, the command (which also replays the logs for
# the torque constant) 8-22 s: that one is marked slow, and so is the second seed.

REPO = Path(__file__).resolve().parents[2]
IDLE_S, DRIVE_S = 150.0, 130.0


def _bench():
    spec = importlib.util.spec_from_file_location("calibrate_bench", REPO / "benchmarks" / "calibrate.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("calibrate_bench", module)
    spec.loader.exec_module(module)
    return module


bench = _bench()


@pytest.fixture(scope="module", params=[2, pytest.param(1, marks=pytest.mark.slow)], ids=["seed2-white", "seed1-angle"])
def vehicle(request, tmp_path_factory):
    seed = request.param
    work = tmp_path_factory.mktemp(f"vehicle{seed}")
    idle, drive = bench.scenarios(seed, IDLE_S, DRIVE_S)
    logs = [bench.record(idle, work / f"idle-{seed}.log"), bench.record(drive, work / f"drive-{seed}.log")]
    return {"seed": seed, "logs": logs, "idle": idle, "drive": drive, "work": work}


def test_identified_values_are_within_the_goals_of_the_drawn_truth(vehicle):
    cfg = config_mod.load()
    calibration = identify([read_log(p, cfg) for p in vehicle["logs"]], cfg, torque_constant=False)
    kind = "angle" if vehicle["seed"] % 2 else "white"
    rows = bench.rows_for(calibration, bench.truth_of(vehicle["idle"]), bench.truth_of(vehicle["drive"]), kind)
    bench.print_table({"seed": vehicle["seed"], "kind": kind, "rows": rows})
    missed = [r["quantity"] for r in rows if not r["ok"]]
    assert not missed, missed
    # every value identified says how sure it is
    for e in calibration.estimates:
        if e.identified:
            assert e.sigma == e.sigma and e.sigma >= 0.0 and e.n > 0, e


@pytest.mark.slow
def test_the_command_writes_an_overlay_that_loads_and_a_report(vehicle, tmp_path, capsys):
    out = tmp_path / "cal"
    assert cli.main(["calibrate", *map(str, vehicle["logs"]), "--out", str(out)]) == 0
    overlay = yaml.safe_load((out / "calibration.yaml").read_text())
    tptm = overlay["control"]["tptm"]
    truth = vehicle["idle"]
    drawn = bench.truth_of(truth)["describe"]
    assert abs(tptm["actuator_delay_s"] - drawn["plant.actuator.dead_time_s"]) < 0.005
    cfg = config_mod.load([config_mod.default_config_path(), out / "calibration.yaml"])
    assert cfg.control.tptm.actuator_lag_s == tptm["actuator_lag_s"]
    report = (out / "calibration.md").read_text()
    assert "actuator dead time" in report and "## Not identified" in report
    assert "control.tptm.actuator_delay_s" in report
    # a first torque constant from the open-clutch windows: the engine ECU reports c T_e, c = 1
    # (within its map's 2 % error): l = 1/c
    row = next(line for line in report.splitlines() if line.startswith("| torque constant l"))
    l_est = float(row.split("|")[2].split()[0])
    assert abs(l_est - 1.0 / truth.engine_ecu.torque_factor) < 0.1, row


def _without_frame(src: Path, dst: Path, frame_id: str) -> Path:
    """The candump log less one frame's lines (a vehicle without that sensor)."""
    with open(src) as fin, open(dst, "w") as fout:
        fout.writelines(line for line in fin if f" {frame_id}#" not in line)
    return dst


def _head(src: Path, dst: Path, seconds: float) -> Path:
    with open(src) as fin, open(dst, "w") as fout:
        t0 = None
        for line in fin:
            t = float(line[1:line.index(")")])
            t0 = t if t0 is None else t0
            if t - t0 > seconds:
                break
            fout.write(line)
    return dst


def test_logs_it_can_only_partly_use_give_what_could_be_identified_and_why_not(vehicle, tmp_path):
    if vehicle["seed"] != 2:
        pytest.skip("one vehicle is enough")
    idle = vehicle["logs"][0]
    no_eca = _without_frame(idle, tmp_path / "no-piston.log", "140")     # no ECA_1: no pressure, position
    before_slip = _head(idle, tmp_path / "no-slip.log", 18.0)             # before the first engagement
    out = tmp_path / "cal"
    assert cli.main(["calibrate", str(no_eca), str(before_slip), "--out", str(out)]) == 0
    overlay = yaml.safe_load((out / "calibration.yaml").read_text())
    tptm = overlay["control"].get("tptm", {})
    assert "actuator_delay_s" not in tptm and "pressure_bar" not in tptm    # not identified
    assert overlay["control"]["observer"]["fused"]["eng_speed_sigma_rpm"] > 0  # the noise is
    report = (out / "calibration.md").read_text()
    missing = report.split("## Not identified", 1)[1]
    assert "no measured piston pressure" in missing
    assert "applications of the clutch" in missing
    assert "no piston position and pressure" in missing or "off its rest" in missing


@pytest.mark.slow
def test_an_asc_log_gives_what_its_candump_gives(vehicle, tmp_path):
    """The formats replay reads are calibrate's too: the same frames as ASC (gzipped), the same values."""
    if vehicle["seed"] != 2:
        pytest.skip("one vehicle is enough")
    import gzip

    import can

    idle = vehicle["logs"][0]
    asc = tmp_path / "idle.asc"
    with can.ASCWriter(str(asc)) as writer:
        for msg in can.CanutilsLogReader(str(idle)):
            writer.on_message_received(msg)
    packed = tmp_path / "idle.asc.gz"
    packed.write_bytes(gzip.compress(asc.read_bytes()))
    cfg = config_mod.load()
    a = identify([read_log(idle, cfg)], cfg, torque_constant=False)
    b = identify([read_log(packed, cfg)], cfg, torque_constant=False)
    assert read_log(packed, cfg).format == "asc+gzip"
    for name in ("actuator dead time", "actuator lag", "eng_speed noise sigma", "touch point at temp_ref_degc"):
        assert b.get(name).value == pytest.approx(a.get(name).value, rel=1e-3, abs=1e-4), name

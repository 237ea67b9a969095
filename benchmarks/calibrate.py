"""``clutchd calibrate`` against the truth of drawn virtual vehicles (issue 16).

Each seed is another vehicle of the sim's ``variation`` (dead time, lag, play, touch
point, inertias, friction, MCU offset drawn per seed). Per vehicle two logs are recorded
closed loop with clutchd on the shipped config (``hil.closed_loop``, candump): one of
``idle-slip-hard`` (neutral, 40 degC oil) and one of ``drive-hard`` (in gear, 70 degC
oil), both shortened (``--idle-s``, ``--drive-s``); odd seeds have angle-sensor speed
noise, even seeds white (the scenarios' own), so that the kind is tested both ways.
Both logs go through ``read_log`` + ``identify`` (what ``clutchd calibrate`` runs), and
each value is compared with the drawn vehicle's truth (one vehicle: drive-hard with
idle-slip-hard's clutch, drawn alike) (``VirtualVehicle.describe()`` and
the drawn scenario's sensors and clutch):

    dead time          within 5 ms          plant.actuator.dead_time_s
    lag                within 10 %          plant.actuator.lag_time_constant_s
    play (per log)     within 0.02 bar      plant.actuator.play_width_bar at the log's oil temperature
    drag               within 20 %          plant.clutch.drag_nm_s_rad
    touch (per log)    within 0.05 bar      plant.clutch.kiss_ref_bar + kiss_per_k_oil_bar (theta_oil - temp_ref)
    touch at 40 degC   within 0.05 bar      plant.clutch.kiss_ref_bar (the logs' values referred to temp_ref_degc)
    noise sigmas       within 10 %, kind    sensors.<signal> and sensors.<speed>_noise
    crank ripple       within 10 %          sensors.crank_ripple_rpm

Run: python benchmarks/calibrate.py [--seeds 1-10] [--idle-s 300] [--drive-s 200] [--jobs 2]
     [--work DIR [--reuse]]   (recording is most of the time: about 70 s of CPU per vehicle)
Prints one table per vehicle (truth, estimate, error, goal, ok) and a summary; exit 1 on
any miss (a value not identified is a miss).
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

SPEEDS = ("eng", "mot", "trans_in", "wheel")
NOISE_SIGNALS = {"eng_speed": "eng_speed_rpm", "mot_speed": "mot_speed_rpm", "trans_in_speed": "trans_in_speed_rpm",
                 "wheel_speed": "wheel_speed_rpm", "mot_torque": "mot_torque_nm"}
GOALS = {"dead time": ("abs", 0.005), "lag": ("rel", 0.10), "play": ("abs", 0.02), "drag": ("rel", 0.20),
         "touch": ("abs", 0.05), "sigma": ("rel", 0.10), "ripple": ("rel", 0.10)}


def scenarios(seed: int, idle_s: float, drive_s: float):
    """The two scenarios of vehicle ``seed`` (module docstring)."""
    from clutchd.sim.scenario import load_scenario, scenario_with

    kind = "angle" if seed % 2 else "white"
    noise = {f"sensors.{s}_speed_noise": kind for s in SPEEDS}
    idle = scenario_with(load_scenario("idle-slip-hard"), duration_s=idle_s, seed=seed, **noise)
    # the same vehicle in both logs: drive-hard with idle-slip-hard's clutch (the draws are the same per seed)
    clutch = {f"plant.clutch.{k}": getattr(idle.plant.clutch, k) for k in ("kiss_ref_bar", "friction_gain_ref")}
    drive = scenario_with(load_scenario("drive-hard"), duration_s=drive_s, seed=seed, **noise, **clutch)
    return idle, drive


def record(scenario, path: Path) -> Path:
    """A closed-loop run of clutchd (shipped config) on ``scenario``, its bus as a candump log."""
    from clutchd import config as config_mod
    from clutchd import hil

    recorder = hil.CandumpRecorder(path, "can0")
    try:
        hil.closed_loop(scenario, config_mod.Config(), record=recorder)
    finally:
        recorder.close()
    return path


def truth_of(scenario) -> dict:
    """The drawn vehicle's truth: ``VirtualVehicle.describe()`` plus the drawn scenario's sensors
    and clutch (not drawn per seed, but the vehicle's)."""
    from clutchd import config as config_mod
    from clutchd.sim.ecus import VirtualVehicle, Wire
    from clutchd.sim.variation import draw_vehicle

    described = VirtualVehicle(scenario, Wire.from_dbc(config_mod.resolve_dbc_paths(config_mod.Config()))).describe()
    drawn = draw_vehicle(scenario)
    return {"describe": described, "sensors": drawn.sensors, "clutch": drawn.plant.clutch,
            "play_temp_degc": drawn.plant.actuator.play_temp_degc}


def _interp(x: float, xs, ys) -> float:
    import numpy as np

    return float(np.interp(x, xs, ys))


def rows_for(calibration, truth_idle: dict, truth_drive: dict, kind: str) -> list[dict]:
    """(quantity, truth, estimate, error, goal, ok) rows of one vehicle."""
    d = truth_idle["describe"]
    rows = []

    def add(name: str, goal: str, true: float, est, unit: str) -> None:
        how, bound = GOALS[goal]
        if est is None or not math.isfinite(est):
            rows.append({"quantity": name, "truth": true, "estimate": None, "error": None, "unit": unit,
                         "goal": f"{'+-' if how == 'abs' else ''}{bound * (100 if how == 'rel' else 1):g}"
                                 f"{' %' if how == 'rel' else ' ' + unit}", "ok": False})
            return
        err = est - true
        ok = abs(err) <= bound * (abs(true) if how == "rel" else 1.0)
        rows.append({"quantity": name, "truth": true, "estimate": est,
                     "error": (100.0 * err / true) if how == "rel" else err, "unit": unit,
                     "goal": f"{bound * 100:g} %" if how == "rel" else f"{bound:g} {unit}", "ok": ok,
                     "rel": how == "rel"})

    def value(name: str):
        e = calibration.get(name)
        return e.value if e is not None and e.identified else None

    add("dead time (s)", "dead time", d["plant.actuator.dead_time_s"], value("actuator dead time"), "s")
    add("lag (s)", "lag", d["plant.actuator.lag_time_constant_s"], value("actuator lag"), "s")
    play = calibration.get("actuator play (mean of the logs)")
    by_temp = play.detail.get("by_oil_degc", []) if play is not None and play.identified else []
    for label, truth in (("idle", truth_idle), ("drive", truth_drive)):
        # the fit of this log: the per-log entries are in log order, the idle log first
        entry = next((p for p in by_temp if (label == "idle") == (p[0] < 55.0)), None)
        widths = truth["describe"]["plant.actuator.play_width_bar"]
        if entry is None:
            add(f"play, {label} log (bar)", "play", math.nan, None, "bar")
        else:
            add(f"play at {entry[0]:.0f} degC (bar)", "play", _interp(entry[0], truth["play_temp_degc"], widths),
                entry[1], "bar")
    clutch = truth_idle["clutch"]
    drag = calibration.get("pack drag")
    add("drag (Nm s/rad)", "drag", clutch.drag_nm_s_rad, drag.value if drag is not None else None, "Nm s/rad")
    touches = [e for e in calibration.estimates if e.name.startswith("touch point at ") and "log" in e.detail]
    for e in touches:   # each log's that could be identified (the report says why not for the others)
        theta = e.detail["oil_degc"]
        true = max(d["plant.clutch.kiss_ref_bar"] + clutch.kiss_per_k_oil_bar * (theta - clutch.temp_ref_degc),
                   clutch.kiss_min_bar)
        add(f"touch point at {theta:.0f} degC (bar)", "touch", true, e.value, "bar")
    add(f"touch point at {clutch.temp_ref_degc:.0f} degC ref (bar)", "touch", d["plant.clutch.kiss_ref_bar"],
        value("touch point at temp_ref_degc"), "bar")
    sensors = truth_idle["sensors"]
    for name, field in NOISE_SIGNALS.items():
        e = calibration.get(f"{name} noise sigma")
        add(f"{name} sigma ({e.unit if e else ''})", "sigma", getattr(sensors, field),
            e.value if e is not None and e.identified else None, e.unit if e else "")
        if name.endswith("_speed"):
            true_kind = getattr(sensors, f"{name.removesuffix('_speed')}_speed_noise")
            got = e.detail.get("kind") if e is not None and e.identified else None
            rows.append({"quantity": f"{name} noise kind", "truth": true_kind, "estimate": got, "error": None,
                         "unit": "", "goal": "same", "ok": got == true_kind})
    add("crank ripple at idle (rpm)", "ripple", sensors.crank_ripple_rpm, value("eng_speed crank ripple at idle"),
        "rpm")
    return rows


def vehicle(seed: int, idle_s: float, drive_s: float, work: Path, reuse: bool = False) -> dict:
    """Record both logs of vehicle ``seed`` (``reuse``: the ones already in ``work``), calibrate
    from them, compare with its truth."""
    from clutchd import config as config_mod
    from clutchd.calibrate.identify import identify
    from clutchd.calibrate.reading import read_log

    idle, drive = scenarios(seed, idle_s, drive_s)
    logs = [work / f"idle-{seed}.log", work / f"drive-{seed}.log"]
    for scenario, path in zip((idle, drive), logs):
        if not (reuse and path.is_file()):
            record(scenario, path)
    cfg = config_mod.load()
    calibration = identify([read_log(p, cfg) for p in logs], cfg, torque_constant=False)
    kind = "angle" if seed % 2 else "white"
    return {"seed": seed, "kind": kind, "rows": rows_for(calibration, truth_of(idle), truth_of(drive), kind)}


def _cell(x) -> str:
    if x is None:
        return "-"
    if isinstance(x, float):
        return f"{x:.4g}"
    return str(x)


def print_table(result: dict) -> None:
    print(f"\nvehicle {result['seed']} ({result['kind']} speed noise)")
    print(f"  {'quantity':34s} {'truth':>10s} {'estimate':>10s} {'error':>10s} {'goal':>12s}  ok")
    for r in result["rows"]:
        err = r["error"]
        err_s = "-" if err is None else (f"{err:+.1f} %" if r.get("rel") else f"{err:+.4f}")
        print(f"  {r['quantity']:34s} {_cell(r['truth']):>10s} {_cell(r['estimate']):>10s} {err_s:>10s} "
              f"{r['goal']:>12s}  {'yes' if r['ok'] else 'MISS'}")


def parse_seeds(spec: str) -> list[int]:
    out = []
    for part in spec.split(","):
        lo, _, hi = part.partition("-")
        out += list(range(int(lo), int(hi or lo) + 1))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", default="1-10", help="vehicles, e.g. 1-10 or 3,4 (default: %(default)s)")
    ap.add_argument("--idle-s", type=float, default=300.0, help="idle-slip-hard log length (default: %(default)s)")
    ap.add_argument("--drive-s", type=float, default=200.0, help="drive-hard log length (default: %(default)s)")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--work", help="keep the logs here (default: a temporary folder)")
    ap.add_argument("--reuse", action="store_true", help="use the logs already in --work (same seeds and lengths)")
    args = ap.parse_args(argv)
    seeds = parse_seeds(args.seeds)
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(args.work or tmp)
        work.mkdir(parents=True, exist_ok=True)
        with ProcessPoolExecutor(max_workers=max(args.jobs, 1)) as pool:
            results = list(pool.map(vehicle, seeds, [args.idle_s] * len(seeds), [args.drive_s] * len(seeds),
                                    [work] * len(seeds), [args.reuse] * len(seeds)))
    misses = 0
    for result in results:
        print_table(result)
        misses += sum(not r["ok"] for r in result["rows"])
    by_quantity: dict[str, list[bool]] = {}
    for result in results:
        for r in result["rows"]:
            key = r["quantity"].split(" at ")[0].split(",")[0].split(" (")[0]
            by_quantity.setdefault(key, []).append(r["ok"])
    print(f"\nsummary over {len(results)} vehicles (idle {args.idle_s:g} s + drive {args.drive_s:g} s each):")
    for key, oks in by_quantity.items():
        print(f"  {key:30s} {sum(oks)}/{len(oks)} within the goal")
    print(f"{misses} misses")
    return 1 if misses else 0


if __name__ == "__main__":
    sys.exit(main())

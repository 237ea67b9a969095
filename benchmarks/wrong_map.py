"""A wrong engine torque map on drawn vehicles (issue 20): closed loop, idle slip in neutral.

Each seed of ``idle-slip-hard`` is another vehicle (``variation``), the engine ECU reporting its
torque c times the truth (c = 0.7, 1.0, 1.5). Per vehicle, on a simulated clock:

    nominal         nothing learned (the nominal map; the feedforward does not use the engine
                    torque, so one run serves every c)
    clutchd         the defaults: the fused estimate, the torque constant learned from neutral
                    windows (netorque.py), the cross-check
    cross-check     the paper's engine-side observer in use and no neutral windows: l cannot be
                    learned at idle, the cross-check alone keeps the wrong estimate from the map

The episodes of the cross-check (``disagree``) and of the outcome guard (guard.py) are counted.
Figures: tracking RMS (the true clutch torque against the request during the holds,
metrics.tracking_rms_nm) over engagements 30-32, the worst ratio of clutchd's to the nominal map's over every window of
three consecutive engagements, and l c - 1 once engagement 20 has closed.

Run: python benchmarks/wrong_map.py [--seeds N] [--jobs J] [--noise white|angle]
(``--noise angle``: the same vehicles with angle-sensor speed noise instead of the scenario's white.)
Goals (issue 20): clutchd: tracking 30-32 <= 1.0 Nm, no window worse than nominal (ratio <= 1),
|l c - 1| <= 3 % after 20 engagements, on every vehicle and c; cross-check alone (c = 0.7, 1.5):
no window worse than 1.1 x nominal. Exits 1 on a miss.
"""

from __future__ import annotations

import argparse
import sys
from concurrent.futures import ProcessPoolExecutor

DURATION_S = 900.0            # idle-slip-hard's first two bursts: 36 engagements
CS = (0.7, 1.0, 1.5)
CROSSCHECK_CS = (0.7, 1.5)
TRACK_GOAL_NM = 1.0
L_AFTER = 20
L_GOAL_REL = 0.03
CROSSCHECK_RATIO_GOAL = 1.1
LAST = range(30, 33)


ANGLE = {f"sensors.{s}_speed_noise": "angle" for s in ("eng", "mot", "trans_in", "wheel")}


def run(seed: int, c: float, case: str, noise: str = "white") -> dict:
    from dataclasses import replace

    from clutchd import config as config_mod
    from clutchd import hil, metrics
    from clutchd.core.netorque import NEUTRAL
    from clutchd.sim.scenario import load_scenario, scenario_with

    sc = scenario_with(load_scenario("idle-slip-hard"), duration_s=DURATION_S, seed=seed,
                       **{"engine_ecu.torque_factor": c}, **(ANGLE if noise == "angle" else {}))
    cfg = config_mod.Config()
    ctl = cfg.control
    if case == "nominal":
        ctl = replace(ctl, tptm=replace(ctl.tptm, learn=False))
    elif case == "cross-check":
        ctl = replace(ctl, observer=replace(ctl.observer, method="paper"),
                      netorque=replace(ctl.netorque, periods=tuple(k for k in ctl.netorque.periods if k != NEUTRAL)))
    services = []
    a = metrics.align(hil.closed_loop(sc, replace(cfg, control=ctl), on_service=services.append))
    n = metrics.engagements(a)
    return {"seed": seed, "c": c, "case": case, "n": n,
            "windows": [metrics.tracking_rms_nm(a, range(k, k + 3)) for k in range(1, n - 1)],
            "last": metrics.tracking_rms_nm(a, LAST) if n >= LAST[-1] else float("nan"),
            "l_c": a.l_hat[metrics.closed_tick(a, L_AFTER)] * c if n >= L_AFTER else float("nan"),
            "episodes": services[-1].controller.crosscheck.episodes,
            "guard": services[-1].controller.adaptation.guard.episodes}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--noise", choices=("white", "angle"), default="white", help="speed noise of every speed")
    args = ap.parse_args()
    seeds = range(1, args.seeds + 1)
    runs = ([(s, 1.0, "nominal") for s in seeds] + [(s, c, "clutchd") for s in seeds for c in CS]
            + [(s, c, "cross-check") for s in seeds for c in CROSSCHECK_CS])
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        figs = list(pool.map(run, *zip(*runs), [args.noise] * len(runs)))
    nominal = {f["seed"]: f for f in figs if f["case"] == "nominal"}
    print(f"idle-slip-hard, {DURATION_S:.0f} s, {args.noise} speed noise, {args.seeds} drawn vehicles; tracking "
          f"RMS (Nm) over engagements {LAST[0]}-{LAST[-1]}, worst ratio to the nominal map over every window of "
          f"three, l c after engagement {L_AFTER}")
    print(f"{'case':<12} {'c':>4} {'seed':>4} {'30-32':>6} {'nominal':>7} {'ratio':>6} {'l c':>7} {'disagree':>8} "
          f"{'guard':>5}")
    missed = []
    for f in figs:
        if f["case"] == "nominal":
            continue
        nom = nominal[f["seed"]]
        ratio = max(x / y for x, y in zip(f["windows"], nom["windows"]))
        f["ratio"] = ratio
        print(f"{f['case']:<12} {f['c']:4.1f} {f['seed']:>4} {f['last']:6.2f} {nom['last']:7.2f} {ratio:6.2f} "
              f"{f['l_c']:7.4f} {f['episodes']:>8} {f['guard']:>5}")
        if f["case"] == "clutchd":
            checks = ((f["last"] <= TRACK_GOAL_NM, "tracking 30-32"), (ratio <= 1.0, "a window worse than nominal"),
                      (abs(f["l_c"] - 1.0) <= L_GOAL_REL, "l"))
        else:
            checks = ((ratio <= CROSSCHECK_RATIO_GOAL, "a window worse than 1.1 x nominal"),)
        missed += [f"{f['case']} c={f['c']} seed {f['seed']}: {what}" for ok, what in checks if not ok]
    print()
    clutchd = [f for f in figs if f["case"] == "clutchd"]
    cross = [f for f in figs if f["case"] == "cross-check"]
    rows = [("clutchd: tracking 30-32, worst (Nm)", max(f["last"] for f in clutchd), f"<= {TRACK_GOAL_NM}"),
            ("clutchd: window / nominal, worst", max(f["ratio"] for f in clutchd), "<= 1.0"),
            ("clutchd: |l c - 1| after 20, worst", max(abs(f["l_c"] - 1.0) for f in clutchd), f"<= {L_GOAL_REL}"),
            ("cross-check alone: window / nominal, worst", max(f["ratio"] for f in cross),
             f"<= {CROSSCHECK_RATIO_GOAL}")]
    print(f"{'figure':<44} {'measured':>9} {'goal':>8}")
    for name, value, goal in rows:
        print(f"{name:<44} {value:9.4f} {goal:>8}")
    for m in missed:
        print("MISSED", m)
    return 1 if missed else 0


if __name__ == "__main__":
    sys.exit(main())

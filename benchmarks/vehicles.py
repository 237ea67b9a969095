"""The clutch torque estimates over drawn vehicles: the harder virtual vehicle, closed loop.

Each seed of ``idle-slip-hard`` is another vehicle (``variation``: inertias, shaft, actuator,
touch point, friction, the MCU's torque offset), in neutral, with crank ripple and backlash.
Three sensor cases, each over the same seeds:

    white          white speed noise on every speed, the MCU's offset on (the scenario as shipped)
    angle          the same vehicles with angle-sensor speed noise
    white + gain   white noise, offset, and the MCU's torque gain error (+-2 %) as well

Per run, with the fused estimate in use (``control.observer.method`` default) and the paper's
observer computed beside it in the same run: the estimate RMS during slip of both, the tracking
over the last three engagements, and the learned alpha / beta against the truth after
engagement 10 (worst over the rest of the run).

Then ``drive-hard`` (600 s on the same drawn vehicles, in gear: engine starts while driving)
at c = 1.0: both estimates' RMS during slip and while locked, and the learned alpha / beta at
the end of the drive.

Run: python benchmarks/vehicles.py [--seeds N] [--duration S] [--jobs J]
Goals (issue 15): fused RMS <= 1.0 Nm median and <= 1.5 Nm worst (white, angle); with the gain
error <= 1.5 Nm median and never worse than the paper observer on the same vehicle; drive:
alpha within 3 % and beta within 0.05 bar at the end, every vehicle (the estimates reported).
"""

from __future__ import annotations

import argparse
import statistics
import sys
from concurrent.futures import ProcessPoolExecutor

CASES = {
    "white": {},
    "angle": {f"sensors.{s}_speed_noise": "angle" for s in ("eng", "mot", "trans_in", "wheel")},
    "white + gain": {"variation.mot_torque_gain_rel": 0.02},
}
MEDIAN_GOAL_NM = {"white": 1.0, "angle": 1.0, "white + gain": 1.5}
WORST_GOAL_NM = {"white": 1.5, "angle": 1.5}
AFTER_ENGAGEMENT = 10
DRIVE_S = 600.0
ALPHA_GOAL, BETA_GOAL_BAR = 0.03, 0.05


def run(case: str, seed: int, duration_s: float) -> dict:
    from clutchd import config as config_mod
    from clutchd import hil, metrics
    from clutchd.sim.scenario import load_scenario, scenario_with

    sc = scenario_with(load_scenario("idle-slip-hard"), duration_s=duration_s, seed=seed, **CASES[case])
    a = metrics.align(hil.closed_loop(sc, config_mod.Config()))
    n = metrics.engagements(a)
    fig = {"case": case, "seed": seed, "engagements": n,
           "fused": metrics.estimate_rms_nm(a, estimate="est_fused_nm"),
           "paper": metrics.estimate_rms_nm(a, estimate="est_paper_nm"),
           "track": metrics.tracking_rms_nm(a, range(n - 2, n + 1)) if n >= 3 else float("nan")}
    # read once clutchd has closed each engagement, as the HIL tests do
    errors = [metrics.learned_error(a, metrics.closed_tick(a, k)) for k in range(AFTER_ENGAGEMENT, n + 1)]
    if errors:
        fig["alpha"] = max(abs(e[0]) for e in errors)
        fig["beta"] = max(abs(e[1]) for e in errors)
    return fig


def drive(seed: int) -> dict:
    from clutchd import config as config_mod
    from clutchd import hil, metrics
    from clutchd.sim.scenario import load_scenario, scenario_with

    sc = scenario_with(load_scenario("drive-hard"), duration_s=DRIVE_S, seed=seed)
    a = metrics.align(hil.closed_loop(sc, config_mod.Config()))
    alpha, beta = metrics.learned_error(a, len(a.t_s) - 1)
    return {"seed": seed, "alpha": alpha, "beta": beta,
            **{f"{name}_{phase}": metrics.estimate_rms_nm(a, estimate=f"est_{name}_nm", locked=phase == "lock")
               for name in ("fused", "paper") for phase in ("slip", "lock")}}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--duration", type=float, default=1500.0, help="seconds of idle-slip-hard per vehicle")
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args()
    runs = [(case, seed) for case in CASES for seed in range(1, args.seeds + 1)]
    seeds = range(1, args.seeds + 1)
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        figs = list(pool.map(run, *zip(*runs), [args.duration] * len(runs)))
        drives = list(pool.map(drive, seeds))
    print(f"idle-slip-hard, {args.duration:.0f} s, {args.seeds} drawn vehicles per case; estimate RMS during "
          f"slip (Nm), tracking over the last three engagements (Nm), worst |alpha| / |beta| error after "
          f"engagement {AFTER_ENGAGEMENT}")
    print(f"{'case':<13} {'seed':>4} {'fused':>6} {'paper':>6} {'track':>6} {'alpha':>7} {'beta':>7}")
    for f in figs:
        print(f"{f['case']:<13} {f['seed']:>4} {f['fused']:6.2f} {f['paper']:6.2f} {f['track']:6.2f} "
              f"{100 * f.get('alpha', float('nan')):6.2f}% {f.get('beta', float('nan')):7.3f}")
    print()
    missed = 0
    print(f"{'figure':<52} {'measured':>9} {'goal':>9}")
    for case in CASES:
        fused = [f["fused"] for f in figs if f["case"] == case]
        paper = [f["paper"] for f in figs if f["case"] == case]
        rows = [(f"{case}: fused RMS, median (paper {statistics.median(paper):.2f})", statistics.median(fused),
                 MEDIAN_GOAL_NM[case])]
        if case in WORST_GOAL_NM:
            rows.append((f"{case}: fused RMS, worst (paper {max(paper):.2f})", max(fused), WORST_GOAL_NM[case]))
        else:
            rows.append((f"{case}: fused - paper on the same vehicle, worst", max(x - y for x, y in zip(fused, paper)),
                         0.0))
        for name, value, goal in rows:
            ok = value <= goal
            missed += not ok
            print(f"{name:<52} {value:9.2f} {'<= ' + format(goal, '.1f'):>9}  {'ok' if ok else 'MISSED'}")
    print()
    print(f"drive-hard, {DRIVE_S:.0f} s, c = 1.0: estimate RMS (Nm) during slip / while locked, "
          f"learned values at the end")
    print(f"{'seed':>4} {'fused slip':>10} {'paper slip':>10} {'fused lock':>10} {'paper lock':>10} "
          f"{'alpha':>7} {'beta':>7}")
    for d in drives:
        print(f"{d['seed']:>4} {d['fused_slip']:10.2f} {d['paper_slip']:10.2f} {d['fused_lock']:10.2f} "
              f"{d['paper_lock']:10.2f} {100 * d['alpha']:+6.2f}% {d['beta']:+7.3f}")
    worst_alpha, worst_beta = max(abs(d["alpha"]) for d in drives), max(abs(d["beta"]) for d in drives)
    for name, value, goal in (("drive: worst |alpha error| at the end", worst_alpha, ALPHA_GOAL),
                              ("drive: worst |beta error| at the end, bar", worst_beta, BETA_GOAL_BAR)):
        ok = value <= goal
        missed += not ok
        print(f"{name:<52} {value:9.3f} {'<= ' + format(goal, '.2f'):>9}  {'ok' if ok else 'MISSED'}")
    return 1 if missed else 0


if __name__ == "__main__":
    sys.exit(main())

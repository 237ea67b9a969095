"""The torque constant on the drive scenario over its seeds: combined, period 1 alone, windows alone.

    python benchmarks/drive_seeds.py [--seeds 10] [--first 0] [--duration 600] [--scenario drive]
                                     [--config FILE]

The HIL test (tests/hil/test_closed_loop.py) runs the scenario's own seed; this runs the same
closed loop (virtual vehicle and daemon through the bus, simulated clock) for c = 0.7, 1.0, 1.5
on each of ``--seeds`` seeds (vehicle N of the scenario: the noise, frame timing and map error
draws change, and the vehicle itself where the scenario draws one, the programme does not), for
``--duration`` seconds (default 600; 0: the scenario's own). Per run, at the end of the drive,
against 1/c with the goal beside each:

    combined   the torque constant the observer uses (netorque: the kinds' estimates weighted
               by their information)
    period 1   the periods' own estimate (l_periods: period 1's with the shipped ``periods``)
    windows    the open-clutch windows' own estimate (l_win)

Each kind learns from its own data through its own gates; only the combination mixes them, and
the closed loop (the observer runs on the combined l, and shapes the engagements period 1 learns
from), so a kind's figure is close to, not the same as, a run with that kind alone (``--config``
a file with ``control.netorque.periods: [period1]``). A kind not configured shows "off". Beside
them: how many periods / windows were accepted and their own torque constants l_k c, l_j c
(1 = unbiased) with their spread. Goal: combined within 0.02 of 1/c on every seed (issue 15).
About 15 s per run on this machine.
"""

from __future__ import annotations

import argparse
import logging
import sys

import numpy as np

from clutchd import config as config_mod
from clutchd import hil
from clutchd.core.netorque import PERIOD1, PERIOD2, WINDOWS
from clutchd.sim.scenario import load_scenario, scenario_with

TORQUE_FACTORS = (0.7, 1.0, 1.5)
L_TOL = 0.02
FIGURES = ("combined", "period 1", "windows")


class RecordLog:
    """Tick hook: every period and window the daemon's net-torque estimator closes."""

    def __init__(self, service) -> None:
        self.service = service
        self.periods = []
        self.windows = []

    def __call__(self, t_s, inp, out) -> None:
        net = self.service.controller.netorque
        for record, log in ((net.last_period, self.periods), (net.last_window, self.windows)):
            if record is not None and (not log or record is not log[-1]):
                log.append(record)


def run(seed: int, c: float, cfg, scenario_name: str, duration_s: float | None) -> dict:
    """The three figures of one closed-loop drive, and the accepted records' own l times c."""
    logs = []

    def on_service(service) -> None:
        log = RecordLog(service)
        logs.append(log)
        service.tick_hooks.append(log)

    scenario = scenario_with(load_scenario(scenario_name), **{"engine_ecu.torque_factor": c, "seed": seed})
    result = hil.closed_loop(scenario, cfg, duration_s=duration_s, on_service=on_service)
    net = result.service.controller.netorque
    kinds = cfg.control.netorque.periods
    periods = [p for log in logs for p in log.periods if p.accepted]
    windows = [w for log in logs for w in log.windows if w.accepted]
    return {
        "combined": result.service.controller.out.torque_constant,
        "period 1": net.l_periods if PERIOD1 in kinds or PERIOD2 in kinds else None,
        "windows": net.l_win if WINDOWS in kinds else None,
        "l_k c": c * np.array([p.dT_e_back_nm / p.dT_e_nom_nm for p in periods]),
        "l_j c": c * np.array([w.l for w in windows]),
    }


def _spread(values: np.ndarray) -> str:
    return f"{np.mean(values):.3f} sd {np.std(values):.3f}" if values.size else "-"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--first", type=int, default=0, help="first seed (default 0)")
    ap.add_argument("--duration", type=float, default=600.0, help="seconds of drive (0: the scenario's own)")
    ap.add_argument("--scenario", default="drive", help="a drive scenario (default drive)")
    ap.add_argument("--config", help="clutchd config file (default: the embedded one)")
    args = ap.parse_args()
    cfg = config_mod.load(args.config)
    logging.basicConfig(level=logging.CRITICAL)
    duration_s = args.duration if args.duration > 0.0 else None
    within = {(c, f): 0 for c in TORQUE_FACTORS for f in FIGURES}
    errors = {(c, f): [] for c in TORQUE_FACTORS for f in FIGURES}
    print(f"{args.scenario}, {args.duration:g} s; goal |l - 1/c| <= {L_TOL}")
    for seed in range(args.first, args.first + args.seeds):
        for c in TORQUE_FACTORS:
            r = run(seed, c, cfg, args.scenario, duration_s)
            cells = []
            for f in FIGURES:
                if r[f] is None:
                    cells.append(f"{f} off")
                    continue
                err = r[f] - 1.0 / c
                ok = abs(err) <= L_TOL
                within[c, f] += ok
                errors[c, f].append(err)
                cells.append(f"{f} {r[f]:.3f} ({err:+.3f} {'ok' if ok else 'MISS'})")
            print(f"seed {seed:2d} c={c} (1/c {1 / c:.3f}): " + " | ".join(cells)
                  + f" || {r['l_k c'].size} periods l_k c {_spread(r['l_k c'])}, "
                  f"{r['l_j c'].size} windows l_j c {_spread(r['l_j c'])}", flush=True)
    for c in TORQUE_FACTORS:
        print(f"c={c}: within {L_TOL} of 1/c on " + ", ".join(
            f"{f} {within[c, f]}/{args.seeds} (worst {max(errors[c, f], key=abs):+.3f})"
            for f in FIGURES if errors[c, f]) + " (goal: combined on all)")
    return 0 if all(within[c, "combined"] == args.seeds for c in TORQUE_FACTORS) else 1


if __name__ == "__main__":
    sys.exit(main())

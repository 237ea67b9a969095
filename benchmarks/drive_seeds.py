"""The torque constant on the drive scenario over its seeds: how robust is l within 0.05 of 1/c?

    python benchmarks/drive_seeds.py [--seeds 10] [--first 0] [--config FILE]

The HIL test (tests/hil/test_closed_loop.py) runs the scenario's own seed; this runs the same
closed loop (virtual vehicle and daemon through the bus, simulated clock) for c = 0.7, 1.0, 1.5
on each of ``--seeds`` seeds: the noise, frame timing and map error draws change, the
programme does not. Per run: the observer's torque constant at the end against 1/c, and the
accepted periods' own l_k c (1 = unbiased; its spread is the per-period scatter).
Goal: within 0.05 of 1/c on every seed (issue 4). About 13 s per run on this machine.
"""

from __future__ import annotations

import argparse
import logging
import sys

import numpy as np

from clutchd import config as config_mod
from clutchd import hil
from clutchd.sim.scenario import load_scenario, scenario_with

TORQUE_FACTORS = (0.7, 1.0, 1.5)
L_TOL = 0.05


class PeriodLog:
    """Tick hook: every period the daemon's net-torque estimator closes."""

    def __init__(self, service) -> None:
        self.service = service
        self.periods = []

    def __call__(self, t_s, inp, out) -> None:
        last = self.service.controller.netorque.last_period
        if last is not None and (not self.periods or last is not self.periods[-1]):
            self.periods.append(last)


def run(seed: int, c: float, cfg) -> tuple[float, np.ndarray]:
    """(final torque constant, l_k c of every accepted period) of one closed-loop drive."""
    logs = []

    def on_service(service) -> None:
        log = PeriodLog(service)
        logs.append(log)
        service.tick_hooks.append(log)

    scenario = scenario_with(load_scenario("drive"), **{"engine_ecu.torque_factor": c, "seed": seed})
    result = hil.closed_loop(scenario, cfg, on_service=on_service)
    accepted = [p for log in logs for p in log.periods if p.accepted]
    l_k = np.array([abs(p.dT_e_back_nm) / abs(p.dT_e_nom_nm) for p in accepted])
    return result.service.controller.out.torque_constant, l_k * c


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--first", type=int, default=0, help="first seed (default 0)")
    ap.add_argument("--config", help="clutchd config file (default: the embedded one)")
    args = ap.parse_args()
    cfg = config_mod.load(args.config)
    logging.basicConfig(level=logging.CRITICAL)
    within = {c: 0 for c in TORQUE_FACTORS}
    bias = {c: [] for c in TORQUE_FACTORS}
    for seed in range(args.first, args.first + args.seeds):
        cells = []
        for c in TORQUE_FACTORS:
            l_end, lkc = run(seed, c, cfg)
            err = l_end - 1.0 / c
            within[c] += abs(err) <= L_TOL
            bias[c].append(float(np.mean(lkc)))
            cells.append(f"c={c}: l {l_end:.3f} ({err:+.3f}), {lkc.size} periods, l_k c {np.mean(lkc):.3f} "
                         f"sd {np.std(lkc):.3f}")
        print(f"seed {seed:2d}: " + " | ".join(cells), flush=True)
    for c in TORQUE_FACTORS:
        print(f"c={c}: l within {L_TOL} of 1/c on {within[c]} of {args.seeds} seeds (goal: all); "
              f"mean l_k c over the seeds {np.mean(bias[c]):.3f} (1 = unbiased)")
    return 0 if all(n == args.seeds for n in within.values()) else 1


if __name__ == "__main__":
    sys.exit(main())

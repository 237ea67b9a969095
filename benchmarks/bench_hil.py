"""Simulated seconds per wall second on idle-slip: the plant alone and plant + daemon closed loop.

    python benchmarks/bench_hil.py [--seconds 300] [--repeat 3]

The closed loop is the demo's and the HIL tests' path: the virtual vehicle and the
real daemon on a simulated clock, frames over clutchd's in-process loopback bus.
The same closed loop over python-can's ``virtual`` bus is measured in the same run,
which is why the loopback bus exists. Goal: >= 50x real time for plant + daemon.
"""

from __future__ import annotations

import argparse
import sys
import time

from clutchd import hil
from clutchd.sim.ecus import VirtualVehicle
from clutchd.sim.scenario import load_scenario, scenario_with
from clutchd.sim.standin import run_open_loop


def plant_alone(sc) -> float:
    vv = VirtualVehicle(sc)
    t0 = time.perf_counter()
    run_open_loop(vv, sc.duration_s)
    return sc.duration_s / (time.perf_counter() - t0)


def closed(sc, interface: str) -> tuple[float, float]:
    """(simulated s per wall s, per CPU s of this process) of one closed-loop run."""
    t0, c0 = time.perf_counter(), time.process_time()
    hil.closed_loop(sc, bus_interface=interface)
    return sc.duration_s / (time.perf_counter() - t0), sc.duration_s / (time.process_time() - c0)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=300.0)
    ap.add_argument("--repeat", type=int, default=3, help="closed-loop runs per bus, alternating; best counts")
    args = ap.parse_args()
    sc = scenario_with(load_scenario("idle-slip"), duration_s=args.seconds)
    alone = plant_alone(sc)
    runs: dict[str, list[tuple[float, float]]] = {"clutchd_loopback": [], "virtual": []}
    for _ in range(max(1, args.repeat)):
        for interface, results in runs.items():
            results.append(closed(sc, interface))
    loop, virtual = (max(r[0] for r in runs[i]) for i in runs)
    loop_cpu = max(r[1] for r in runs["clutchd_loopback"])
    each = " ".join(f"{r[0]:.0f}" for r in runs["clutchd_loopback"])
    print(f"idle-slip, {args.seconds:.0f} s simulated; closed loop best of {len(runs['virtual'])} "
          f"(on a shared machine one run says more about the load than about the code)")
    print(f"  plant alone (open-loop stand-in, no frames)  {alone:7.0f}x real time")
    print(f"  plant + daemon, loopback bus                 {loop:7.0f}x real time   goal >= 50x: "
          f"{'met' if loop >= 50 else 'NOT met'}   (runs: {each}x; per CPU second of the process "
          f"{loop_cpu:.0f}x)")
    print(f"  plant + daemon, python-can virtual bus       {virtual:7.0f}x real time   "
          f"(loopback is {loop / virtual:.2f}x faster)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Cost of one complete control tick of the functional core, in microseconds.

One ``Controller.step`` = validity, net torque, observer, slip detection, both
TPTM adapters (independent and RLS run every tick), feedforward, outputs. The
inputs are a repeating slip engagement (engine at idle, motor at rest, torque
request ramping up and down) so the adaptation paths are exercised, not skipped.
Measured with each clutch torque estimate in use (``control.observer.method``:
paper, fused; both are computed every tick, the used one also drives the adapters'
alignment filters), alternately, in one run.

Run: python benchmarks/bench_tick.py [ticks]
Goal: median <= 30 us, p99 <= 60 us, with either estimate.
"""

from __future__ import annotations

import gc
import math
import statistics
import sys
import time

from clutchd.core.controller import Controller, ControllerParams
from clutchd.core.observer import ObserverParams
from clutchd.core.types import MODE_REQ_OPEN, MODE_REQ_SLIP, TickInputs

GOAL_MEDIAN_US = 30.0
GOAL_P99_US = 60.0
DT_S = 0.01
IDLE_RAD_S = 800.0 * 2.0 * math.pi / 60.0
CYCLE_TICKS = 200           # 2 s: 1.4 s slip engagement, 0.6 s open


def make_inputs(k: int, inp: TickInputs) -> None:
    """A plausible engagement cycle; not physics, just values that exercise every branch."""
    phase = k % CYCLE_TICKS
    engaged = phase < 140
    request_nm = 60.0 * math.sin(math.pi * phase / 140.0) if engaged else 0.0
    inp.t_s = k * DT_S
    inp.eng_speed_rad_s = IDLE_RAD_S - 0.1 * request_nm
    inp.mot_speed_rad_s = 0.0
    inp.eng_torque_nom_nm = request_nm + 2.0 * math.sin(0.7 * k)
    inp.mot_torque_nm = -request_nm      # the motor's speed loop holds it against the clutch
    inp.trans_in_speed_rad_s = 0.0
    inp.gear = 1.0
    inp.shift_active = 0.0
    inp.wheel_speed_rad_s = 0.0
    inp.piston_pos_mm = 5.5 if engaged else 0.0
    inp.clutch_torque_req_nm = request_nm
    inp.clutch_mode_req = MODE_REQ_SLIP if engaged else MODE_REQ_OPEN
    inp.measurements_valid = True
    inp.request_valid = True


def measure(method: str, ticks: int) -> tuple[list[float], int, int]:
    """(sorted tick durations in us, engagements detected, ticks adapting) with ``method`` in use."""
    controller = Controller(ControllerParams(observer=ObserverParams(method=method)), DT_S)
    inputs = [TickInputs() for _ in range(CYCLE_TICKS)]
    for k, inp in enumerate(inputs):
        make_inputs(k, inp)
    for k in range(2 * CYCLE_TICKS):        # warm-up: caches, first engagements
        controller.step(inputs[k % CYCLE_TICKS])
    durations_us = []
    adapting = 0
    clock = time.perf_counter_ns
    step = controller.step
    gc.disable()
    try:
        for k in range(ticks):
            inp = inputs[k % CYCLE_TICKS]
            t0 = clock()
            out = step(inp)
            durations_us.append((clock() - t0) / 1000.0)
            adapting += out.adapt_active
    finally:
        gc.enable()
    durations_us.sort()
    return durations_us, controller.detector.count, adapting


def main(ticks: int = 20000) -> int:
    missed = 0
    for method in ("paper", "fused"):
        durations_us, engagements, adapting = measure(method, ticks)
        median = statistics.median(durations_us)
        p99 = durations_us[int(0.99 * (len(durations_us) - 1))]
        print(f"clutchd core tick, observer.method {method}, {ticks} ticks ({engagements} engagements detected, "
              f"adaptation active on {100.0 * adapting / ticks:.0f} % of ticks):")
        verdict = "ok" if median <= GOAL_MEDIAN_US else "MISSED"
        missed += median > GOAL_MEDIAN_US
        print(f"  median {median:6.1f} us   goal <= {GOAL_MEDIAN_US:.0f} us   {verdict}")
        verdict = "ok" if p99 <= GOAL_P99_US else "MISSED"
        missed += p99 > GOAL_P99_US
        print(f"  p99    {p99:6.1f} us   goal <= {GOAL_P99_US:.0f} us   {verdict}")
        print(f"  max    {durations_us[-1]:6.1f} us")
    return 1 if missed else 0


if __name__ == "__main__":
    sys.exit(main(int(sys.argv[1]) if len(sys.argv) > 1 else 20000))

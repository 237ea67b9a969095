"""Per-frame cost of InputParser.update and OutputPacker.pack_fast on clutchd's DBC.

Goal: parser.update <= 5 us/frame (the receive path must stay a small share of
the 10 ms tick even on a busy production bus). Prints the median of several
timeit repeats, the bare loop subtracted. Run: python benchmarks/bench_parser.py
"""

from __future__ import annotations

import pathlib
import statistics
import timeit

from clutchd.bus.codec import load_database
from clutchd.bus.dbcmap import MappingConfig, compile_plan
from clutchd.bus.packer import OutputPacker
from clutchd.bus.parser import InputParser
from clutchd.core.types import TickInputs, TickOutputs

DBC = pathlib.Path(__file__).resolve().parents[1] / "dbc" / "clutchd.dbc"
GOAL_UPDATE_US = 5.0
N = 20000
REPEATS = 7


def main() -> None:
    db, _ = load_database([str(DBC)], strict=True)
    plan = compile_plan(db, MappingConfig())
    parser = InputParser(plan)
    # one protected frame per received ID and counter value, values inside each range
    stream = []
    for counter in range(16):
        for frame in plan.rx_frames:
            values = [min(max(1.0, lo), hi) for lo, hi in frame.codec.ranges]
            stream.append((frame.key, frame.protection.protect(frame.codec.encode(values), counter)))
    n_stream = len(stream)

    def run_update() -> None:
        update = parser.update
        t = 0.0
        for i in range(N):
            key, data = stream[i % n_stream]
            update(t, key, data)
            t += 1e-3

    def run_loop_only() -> None:
        t = 0.0
        for i in range(N):
            key, data = stream[i % n_stream]
            t += 1e-3

    update_s = statistics.median(timeit.repeat(run_update, number=1, repeat=REPEATS))
    loop_s = statistics.median(timeit.repeat(run_loop_only, number=1, repeat=REPEATS))
    update_us = (update_s - loop_s) / N * 1e6
    counters = parser.counters()
    assert sum(v for k, v in counters.items() if k.endswith(("crc_error", "counter_repeat"))) == 0

    inp = TickInputs()
    snap_s = statistics.median(timeit.repeat(lambda: parser.snapshot(1.0, inp), number=N // 10,
                                             repeat=REPEATS)) / (N // 10)

    packer = OutputPacker(plan)
    out = TickOutputs(target_pressure_bar=3.2, target_current_ma=400.0, est_clutch_torque_nm=55.0)
    n_fast = len(packer.pack_fast(out))
    pack_s = statistics.median(timeit.repeat(lambda: packer.pack_fast(out), number=N // 10,
                                             repeat=REPEATS)) / (N // 10)

    print(f"parser.update     {update_us:6.2f} us/frame   (goal <= {GOAL_UPDATE_US} us) "
          f"{'OK' if update_us <= GOAL_UPDATE_US else 'MISSED'}")
    print(f"parser.snapshot   {snap_s * 1e6:6.2f} us/tick    ({len(plan.inputs)} inputs)")
    print(f"packer.pack_fast  {pack_s * 1e6 / n_fast:6.2f} us/frame   ({n_fast} frames per call, "
          f"{pack_s * 1e6:.2f} us/call)")


if __name__ == "__main__":
    main()

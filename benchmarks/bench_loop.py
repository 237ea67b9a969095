"""Tick timing of the daemon at 100 Hz while it receives 600 frames/s, timerfd vs asyncio.sleep.

Runs the real ``Service`` on python-can's virtual bus twice in the same run:
with the timerfd-woken monotonic clock (clutchd's default) and with plain
``asyncio.sleep`` scheduling; then the same timerfd schedule with no work at
all, the floor this machine's scheduler sets. A sender thread plays the six input frames at
100 Hz. Reported: tick lateness median / p99 / max, skipped ticks, and the CPU
of the daemon (process CPU minus the sender thread's own), in % of one core.

    python benchmarks/bench_loop.py [--seconds 60]

Goal: p99 lateness <= 0.25 ms and the loop under 5 % of one core.
"""

from __future__ import annotations

import argparse
import asyncio
import sys
import threading
import time
from pathlib import Path

import can

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from ecu_helpers import Ecu  # noqa: E402

from clutchd import config as config_mod  # noqa: E402
from clutchd.bus.codec import load_database  # noqa: E402
from clutchd.clock import MonotonicClock  # noqa: E402
from clutchd.loopstats import LoopStats  # noqa: E402
from clutchd.service import Service  # noqa: E402

PERIOD_S = 0.01
P99_GOAL_MS, CPU_GOAL_PCT = 0.25, 5.0
FRAMES = {
    "EMS_1": {"EngSpeed": 800.0, "EngTorqueNom": 40.0},
    "MCU_1": {"MotSpeed": 0.0},
    "TCU_1": {"GearActual": 0},
    "ESC_1": {"WheelSpeed": 0.0},
    "ECA_1": {"PistonPos": 6.0, "OilTemp": 60},
    "HCU_1": {"ClutchTorqueReq": 40.0, "ClutchModeReq": 1},
}


def sender(channel: str, db, stop: threading.Event, cpu: list[float]) -> None:
    bus = can.Bus(interface="virtual", channel=channel)
    ecu = Ecu(db)
    frames = [(name, values) for name, values in FRAMES.items()]
    t0 = time.monotonic()
    k = 0
    while not stop.is_set():
        k += 1
        delay = t0 + k * 0.01 - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        for name, values in frames:
            bus.send(ecu.message(name, values))
    cpu.append(time.thread_time())
    bus.shutdown()


def measure(precise: bool, seconds: float) -> dict:
    cfg = config_mod.load()
    plan, _ = config_mod.compile(cfg)
    db = load_database(config_mod.resolve_dbc_paths(cfg))[0]
    channel = f"bench-loop-{precise}"
    bus = can.Bus(interface="virtual", channel=channel)
    clock = MonotonicClock(use_timerfd=precise)
    service = Service(cfg, plan, bus, clock)
    stop, sender_cpu = threading.Event(), []
    th = threading.Thread(target=sender, args=(channel, db, stop, sender_cpu), daemon=True)

    async def main():
        asyncio.get_running_loop().call_later(seconds, service.request_stop)
        await service.run()

    th.start()
    time.sleep(0.5)  # the sender runs before the loop starts counting
    cpu0, wall0 = time.process_time(), time.monotonic()
    asyncio.run(main())
    cpu1, wall1 = time.process_time(), time.monotonic()
    stop.set()
    th.join()
    bus.shutdown()
    clock.close()
    s = service.stats.summary()
    received = service.receiver.received
    daemon_cpu = (cpu1 - cpu0) - sender_cpu[0]
    return {**s, "cpu_pct": 100.0 * daemon_cpu / (wall1 - wall0), "frames_per_s": received / (wall1 - wall0)}


def floor(seconds: float) -> dict:
    """The same timerfd schedule with nothing to do: what this machine delivers to an idle loop."""
    clock = MonotonicClock()
    n = round(seconds / PERIOD_S)
    stats = LoopStats(n)

    async def loop():
        t0, k = clock.now(), 1
        while k <= n:
            scheduled = t0 + k * PERIOD_S
            await clock.sleep_until(scheduled)
            lateness = clock.now() - scheduled
            skipped = int(lateness // PERIOD_S)       # as the service: skip, never catch up
            stats.record(lateness - skipped * PERIOD_S, skipped)
            k += skipped + 1

    cpu0, wall0 = time.process_time(), time.monotonic()
    asyncio.run(loop())
    cpu1, wall1 = time.process_time(), time.monotonic()
    clock.close()
    return {**stats.summary(), "cpu_pct": 100.0 * (cpu1 - cpu0) / (wall1 - wall0), "frames_per_s": 0.0}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    args = ap.parse_args()
    rows = [("timerfd (clutchd)", measure(True, args.seconds)),
            ("asyncio.sleep", measure(False, args.seconds)),
            ("idle timerfd loop", floor(args.seconds))]
    print(f"tick lateness at 100 Hz over {args.seconds:.0f} s, receiving ~600 frames/s")
    print(f"{'scheduler':<20}{'median ms':>10}{'p99 ms':>9}{'max ms':>9}{'skipped':>9}{'CPU %':>8}{'rx/s':>8}")
    for name, r in rows:
        print(f"{name:<20}{r['median_ms']:>10.3f}{r['p99_ms']:>9.3f}{r['max_ms']:>9.3f}{r['skipped']:>9d}"
              f"{r['cpu_pct']:>8.2f}{r['frames_per_s']:>8.0f}")
    clutchd, idle = rows[0][1], rows[2][1]
    ok = clutchd["p99_ms"] <= P99_GOAL_MS and clutchd["cpu_pct"] < CPU_GOAL_PCT
    print(f"goal: p99 <= {P99_GOAL_MS} ms and CPU < {CPU_GOAL_PCT:g} % of one core -> "
          f"{'met' if ok else 'NOT met'}; p99 ratio asyncio.sleep/timerfd = "
          f"{rows[1][1]['p99_ms'] / max(clutchd['p99_ms'], 1e-9):.1f}x, "
          f"clutchd/idle loop = {clutchd['p99_ms'] / max(idle['p99_ms'], 1e-9):.1f}x")
    if idle["p99_ms"] > P99_GOAL_MS:
        print(f"note: this machine wakes even an idle loop with p99 {idle['p99_ms']:.2f} ms: "
              f"the lateness goal cannot be measured here")
    return 0


if __name__ == "__main__":
    sys.exit(main())

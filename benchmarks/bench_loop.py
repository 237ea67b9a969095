"""Tick timing of the daemon at 100 Hz while it receives 600 frames/s, timerfd vs asyncio.sleep.

Runs the real ``Service`` on python-can's virtual bus twice in the same run:
with the timerfd-woken monotonic clock (clutchd's default) and with plain
``asyncio.sleep`` scheduling; then the same timerfd schedule with no work at
all, the floor this machine's scheduler sets. A sender thread plays the six input frames at
100 Hz. Reported: tick lateness median / p99 / max, skipped ticks, and the CPU
of the daemon (process CPU minus the sender thread's own), in % of one core.

    python benchmarks/bench_loop.py [--seconds 60]

Goals (issue 2, as issue 19 sets them), every one from this one run: clutchd's p99 lateness
within 1.25x the idle timerfd loop's p99 (the third row) and at least 5x better than the same
schedule on ``asyncio.sleep``, at <= 5 % of one core. The absolute p99 <= 0.25 ms is judged only
where the idle loop itself wakes within 0.25 ms: on a machine whose idle wake-ups are late it
cannot be seen. Exit status 1 if a goal judged here is missed.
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
IDLE_RATIO_MAX, SLEEP_RATIO_MIN = 1.25, 5.0   # clutchd / idle loop p99, asyncio.sleep / clutchd p99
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
    clutchd, sleep, idle = (r for _, r in rows)
    measurable = idle["p99_ms"] <= P99_GOAL_MS   # else even an idle loop wakes later than the goal
    goals = [  # (figure, measured, goal, met; None: not judged on this machine)
        ("p99 clutchd / idle timerfd loop", f"{ratio(clutchd, idle):.2f}x", f"<= {IDLE_RATIO_MAX:g}x",
         ratio(clutchd, idle) <= IDLE_RATIO_MAX),
        ("p99 asyncio.sleep / clutchd", f"{ratio(sleep, clutchd):.2f}x", f">= {SLEEP_RATIO_MIN:g}x",
         ratio(sleep, clutchd) >= SLEEP_RATIO_MIN),
        ("CPU clutchd, % of one core", f"{clutchd['cpu_pct']:.2f}", f"<= {CPU_GOAL_PCT:g}",
         clutchd["cpu_pct"] <= CPU_GOAL_PCT),
        ("p99 clutchd, ms", f"{clutchd['p99_ms']:.3f}", f"<= {P99_GOAL_MS:g}",
         clutchd["p99_ms"] <= P99_GOAL_MS if measurable else None),
    ]
    print(f"{'figure':<34}{'measured':>10}{'goal':>10}")
    for name, measured, goal, ok in goals:
        verdict = ("met" if ok else "NOT met") if ok is not None else (
            f"cannot be measured here: this machine wakes even the idle timerfd loop with p99 "
            f"{idle['p99_ms']:.3f} ms (> {P99_GOAL_MS:g} ms)")
        print(f"{name:<34}{measured:>10}{goal:>10}  {verdict}")
    return 1 if any(ok is False for *_, ok in goals) else 0


def ratio(a: dict, b: dict) -> float:
    """p99 lateness of a over b."""
    return a["p99_ms"] / max(b["p99_ms"], 1e-9)


if __name__ == "__main__":
    sys.exit(main())

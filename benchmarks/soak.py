"""Soak: hours of simulated time, clutchd against the virtual vehicle with random bus faults.

Runs the closed loop of ``hil`` (the real ``Service`` and ``hil.run_vehicle`` on a
``SimClock``, as ``hil.closed_loop`` does, but without its per-tick log, which
grows by design and would hide a leak) over the shipped scenarios (idle slip
engagements, the drive cycle) back to back, each scenario's learned values
carried to its next run like an ECU's (each scenario is its own vehicle, with
its own clutch), with faults of every kind of ``clutchd.bus.faulty`` (interface
down, bus-off, ENOBUFS, recv raising, bus object dying) injected at random
instants into clutchd's bus. Prints, and checks against its goal:

  * every fault recovered from (the link's fault episodes all end "up"), every
    tick run and every command finite and within the gate's limits;
  * the learned values (alpha, beta, l) within their bounds at every tick;
  * no unbounded queue: clutchd's receive queue and the bus-off TX queue stay
    small, the in-process bus never overruns;
  * no memory growth, as slopes per simulated hour: tracemalloc over
    ``TRACE_WINDOW_S`` of every ``TRACE_EVERY_RUNS``-th drive run (tracing everything
    all the time makes the loop 8x slower), counting what clutchd's own modules
    allocated since the window began and still hold. That rises at first, as the
    daemon's long-lived state is replaced by new objects (a few kB), then levels off;
    a leak keeps rising: the slope is fitted over the window's second half. And,
    between runs (the vehicle's truth log, which grows by design, freed, and the free heap
    handed back: ``release_free_heap``), the RSS, the number of Python objects and of
    small-object blocks (``sys.getallocatedblocks``).

    python benchmarks/soak.py              # 1 h simulated (a few minutes)
    python benchmarks/soak.py --hours 24   # the full soak
"""

from __future__ import annotations

import argparse
import ctypes
import gc
import logging
import math
import os
import random
import sys
import time
import tracemalloc
from collections import Counter

import numpy as np

import asyncio
import itertools

from clutchd import config as config_mod
from clutchd import hil
from clutchd.bus import faulty
from clutchd.bus.loopback import LoopbackBus
from clutchd.clock import SimClock
from clutchd.service import Service
from clutchd.sim.ecus import VirtualVehicle, Wire
from clutchd.sim.scenario import load_scenario

SCENARIOS = ("idle-slip", "drive")
FAULT_MEAN_INTERVAL_S = 30.0          # faults arrive as a Poisson process
FAULT_MIN_S, FAULT_MAX_S = 0.02, 3.0  # durations log-uniform in between
QUIET_EDGE_S = 20.0                   # no fault this close to a run's start or end
TRACE_EVERY_RUNS = 3                  # tracemalloc in every this many-th drive run (the longest),
TRACE_START_S = 60.0                  # ... from this simulated time in the run
TRACE_WINDOW_S = 600.0                # ... for this long,
TRACE_SAMPLE_S = 50.0                 # ... sampled this often
DAEMON_MODULES = ("*/clutchd/service.py", "*/clutchd/pipeline.py", "*/clutchd/loopstats.py",
                  "*/clutchd/persist.py", "*/clutchd/bus/*", "*/clutchd/core/*")
# goals
DAEMON_SLOPE_MAX_KB_H = 25.0          # clutchd's own retained allocations (the RSS is ~60 MB)
BLOCKS_SLOPE_MAX_H = 5000.0           # small-object memory blocks between runs (~64 B each)
RSS_SLOPE_MAX_KB_H = 1024.0           # RSS between runs, over the second half of the soak
OBJECTS_SLOPE_MAX_H = 1000.0          # Python objects between runs
# clutchd drains its receive queue every tick; while a failing bus waits to be closed
# (reopen_after_s) it may fill for that long: the goal is twice that many frames
RX_QUEUE_GOAL_PERIODS = 2.0
PAGE_BYTES = os.sysconf("SC_PAGE_SIZE")


def rss_kb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * PAGE_BYTES / 1024


def _malloc_trim():
    """glibc's malloc_trim, or None where the C library has none."""
    try:
        return ctypes.CDLL(None).malloc_trim
    except (OSError, AttributeError):
        return None


MALLOC_TRIM = _malloc_trim()


def release_free_heap() -> None:
    """Hand the allocator's free pages back to the system before the RSS is sampled, so that
    it shows what is live: the freed truth log of a run and tracemalloc's tables would stay
    in it as a high-water mark (every RSS step of a 24 h soak came right after a traced run)."""
    gc.collect()
    if MALLOC_TRIM is not None:
        MALLOC_TRIM(0)


def daemon_kb() -> float:
    """kB that clutchd's own modules allocated since tracing started and still hold."""
    gc.collect()
    snap = tracemalloc.take_snapshot().filter_traces(
        [tracemalloc.Filter(True, pattern) for pattern in DAEMON_MODULES])
    return sum(s.size for s in snap.statistics("filename")) / 1024


class TraceWindow:
    """tracemalloc over one run from ``TRACE_START_S`` for ``TRACE_WINDOW_S``: the slope of
    clutchd's retained allocations over the window's second half (module doc)."""

    def __init__(self) -> None:
        self.samples: list[tuple[float, float]] = []
        self._next_s = TRACE_START_S

    def at(self, t_s: float) -> None:
        if t_s < self._next_s or self._next_s > TRACE_START_S + TRACE_WINDOW_S:
            return
        if not self.samples:
            tracemalloc.start()
            self.samples.append((t_s, 0.0))
        else:
            self.samples.append((t_s, daemon_kb()))
        self._next_s += TRACE_SAMPLE_S
        if self._next_s > TRACE_START_S + TRACE_WINDOW_S:
            tracemalloc.stop()

    def slope_kb_h(self) -> float:
        second_half = [(t, kb) for t, kb in self.samples if t >= TRACE_START_S + TRACE_WINDOW_S / 2]
        return slope_per_hour([t / 3600.0 for t, _ in second_half], [kb for _, kb in second_half])

    def stop(self) -> None:
        if tracemalloc.is_tracing():
            tracemalloc.stop()


def fault_schedule(rng: random.Random, duration_s: float) -> list[tuple[str, float, float]]:
    windows, t = [], QUIET_EDGE_S
    while True:
        t += rng.expovariate(1.0 / FAULT_MEAN_INTERVAL_S)
        length = math.exp(rng.uniform(math.log(FAULT_MIN_S), math.log(FAULT_MAX_S)))
        if t + length > duration_s - QUIET_EDGE_S:
            return windows
        windows.append((rng.choice(faulty.FAULT_KINDS), t, t + length))
        t += length


def slope_per_hour(hours: list[float], values: list[float]) -> float:
    if len(hours) < 3:
        return math.nan
    return float(np.polyfit(hours, values, 1)[0])


class Watch:
    """Every tick of one run: the command and the learned values in bounds, the queues' sizes."""

    def __init__(self, cfg, injector: faulty.FaultInjector, trace: TraceWindow | None) -> None:
        self.cfg, self.injector, self.trace = cfg, injector, trace
        self.ticks = 0
        self.problems: list[str] = []
        self.extremes = {name: [math.inf, -math.inf] for name in ("alpha", "beta", "l")}
        self.max_rx_queue = self.max_tx_queue = 0

    def __call__(self, t_s: float, inp, out) -> None:
        self.ticks += 1
        c = self.cfg.control
        gate, tp, net = c.gate, c.tptm, c.netorque
        p = out.target_pressure_bar
        if not (math.isfinite(p) and gate.p_min_bar <= p <= gate.p_max_bar):
            self.problems.append(f"t={t_s:.2f}: command {p} outside the gate")
        for name, value, lo, hi in (("alpha", out.slope_gain, tp.alpha_min, tp.alpha_max),
                                    ("beta", out.parallel_shift_bar, tp.beta_min_bar, tp.beta_max_bar),
                                    ("l", out.torque_constant, net.l_min, net.l_max)):
            ext = self.extremes[name]
            ext[0], ext[1] = min(ext[0], value), max(ext[1], value)
            if not lo <= value <= hi:
                self.problems.append(f"t={t_s:.2f}: {name} {value} outside [{lo}, {hi}]")
        for bus in list(self.injector.buses):
            # the loopback bus's receive deque (python-can has no API for a queue's length)
            self.max_rx_queue = max(self.max_rx_queue, len(getattr(bus.inner, "_queue", ())))
            self.max_tx_queue = max(self.max_tx_queue, bus.queued_frames)
        if self.trace is not None:
            self.trace.at(t_s)


_channels = itertools.count()


def run_once(cfg, plan, scenario, learned, schedule, duration_s: float, watch_factory):
    """The vehicle and clutchd on one SimClock, clutchd's bus a FaultyBus running ``schedule``."""
    clock = SimClock()
    channel = f"soak-{next(_channels)}"
    injector = faulty.FaultInjector(clock.now, schedule)
    daemon_bus = faulty.FaultyBus(channel, injector=injector, preserve_timestamps=True)
    vehicle_bus = LoopbackBus(channel)
    vehicle = VirtualVehicle(scenario, Wire.from_dbc(config_mod.resolve_dbc_paths(cfg)))
    service = Service(cfg, plan, daemon_bus, clock, learned=learned, rx_mode="poll")
    watch = watch_factory(injector)
    service.tick_hooks.append(watch)

    async def vehicle_side():
        try:
            await hil.run_vehicle(vehicle, vehicle_bus, clock, duration_s, None, cfg.loop.period_s)
        finally:
            service.request_stop()

    try:
        asyncio.run(clock.run_participants(vehicle_side(), service.run()))
    finally:
        daemon_bus.shutdown()
        vehicle_bus.shutdown()
    overruns = sum(getattr(b.inner, "overruns", 0) for b in injector.buses) + vehicle_bus.overruns
    return service, injector, watch, overruns


def rx_queue_goal(cfg, plan) -> int:
    """Frames clutchd's receive queue may hold (``RX_QUEUE_GOAL_PERIODS``)."""
    frames_per_s = sum(1.0 / f.cycle_time_s for f in plan.rx_frames)
    return round(RX_QUEUE_GOAL_PERIODS * frames_per_s * cfg.supervision.reopen_after_s)


def run_problems(cfg, duration_s: float, service, injector, watch) -> list[str]:
    """What went wrong in one run: missing ticks, a command or learned value out of bounds,
    a fault episode not recovered from, stale frames sent after a bus-off."""
    problems = []
    n_expected = round(duration_s / cfg.loop.period_s)
    if abs(watch.ticks - n_expected) > 2:
        problems.append(f"{watch.ticks} ticks, expected {n_expected}")
    problems += watch.problems[:3]
    learned = service.controller.learned_state()
    if learned.problem(cfg.control) is not None:
        problems.append(learned.problem(cfg.control))
    link = service.link
    if link.faults != link.recoveries or link.state != "up":
        problems.append(f"{link.faults} fault episodes, {link.recoveries} recovered, link {link.state}")
    if injector.effects["tx_released_stale"]:
        problems.append(f"{injector.effects['tx_released_stale']} stale frames sent at a bus-off restart")
    return problems


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hours", type=float, default=1.0, help="simulated hours (default 1)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--verbose", action="store_true", help="show clutchd's log lines for each fault")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING if args.verbose else logging.CRITICAL,
                        format="clutchd: %(levelname)s: %(message)s")

    cfg = config_mod.load()
    plan, _ = config_mod.compile(cfg)
    t_bounds, l_bounds = cfg.control.tptm, cfg.control.netorque
    queue_goal = rx_queue_goal(cfg, plan)
    scenarios = [load_scenario(name) for name in SCENARIOS]
    rng = random.Random(args.seed)
    slopes_kb_h: list[float] = []
    drive_runs = 0
    wall0 = time.monotonic()
    sim_s, run_no = 0.0, 0
    memory: dict[str, object] = {}          # per scenario (vehicle): its learned values
    injected, link_totals = Counter(), Counter()
    problems: list[str] = []
    between_h, between_rss_kb, between_objects, between_blocks = [], [], [], []
    extremes = {name: [math.inf, -math.inf] for name in ("alpha", "beta", "l")}
    max_rx_queue = max_tx_queue = overruns = 0

    while sim_s < args.hours * 3600.0 - 1e-6:
        scenario = scenarios[run_no % len(scenarios)]
        duration_s = min(scenario.duration_s, max(args.hours * 3600.0 - sim_s, 2 * QUIET_EDGE_S + 1.0))
        schedule = fault_schedule(rng, duration_s)
        trace = None
        if scenario.name == "drive" and duration_s >= TRACE_START_S + TRACE_WINDOW_S:
            trace = TraceWindow() if drive_runs % TRACE_EVERY_RUNS == 0 else None
            drive_runs += 1
        service, injector, watch, run_overruns = run_once(
            cfg, plan, scenario, memory.get(scenario.name), schedule, duration_s,
            lambda inj: Watch(cfg, inj, trace))
        if trace is not None:
            trace.stop()
            slopes_kb_h.append(trace.slope_kb_h())
        link = service.link
        problems += [f"run {run_no}: {p}" for p in run_problems(cfg, duration_s, service, injector, watch)]
        learned = memory[scenario.name] = service.controller.learned_state()
        for name in extremes:
            extremes[name] = [min(extremes[name][0], watch.extremes[name][0]),
                              max(extremes[name][1], watch.extremes[name][1])]
        max_rx_queue = max(max_rx_queue, watch.max_rx_queue)
        max_tx_queue = max(max_tx_queue, watch.max_tx_queue)
        overruns += run_overruns
        injected.update(injector.injected)
        link_totals.update(link.counters())
        sim_s += duration_s
        run_no += 1
        print(f"  run {run_no:3d} {scenario.name:10s} {duration_s:6.0f} s  faults {sum(injector.injected.values()):3d}"
              f"  episodes {link.faults:3d} recovered {link.recoveries:3d}  alpha {learned.alpha:.3f} "
              f"beta {learned.beta_bar:+.3f} l {learned.l_hat:.3f}  [{time.monotonic() - wall0:5.0f} s]",
              flush=True)
        del service, injector, watch, link
        release_free_heap()
        between_h.append(sim_s / 3600.0)
        between_rss_kb.append(rss_kb())
        between_objects.append(len(gc.get_objects()))
        between_blocks.append(sys.getallocatedblocks())

    wall_s = time.monotonic() - wall0
    hours = sim_s / 3600.0
    daemon_slope = float(np.median(slopes_kb_h)) if slopes_kb_h else math.nan
    # the RSS fills the caches over the first runs: its slope over the second half of the runs
    half = len(between_rss_kb) // 2
    rss_slope = slope_per_hour(between_h[half:], between_rss_kb[half:])
    # the first two runs (one of each scenario) fill the caches
    objects_slope = slope_per_hour(between_h[2:], between_objects[2:])
    blocks_slope = slope_per_hour(between_h[2:], between_blocks[2:])
    print(f"soak: {hours:.2f} h simulated in {wall_s:.0f} s wall ({sim_s / wall_s:.0f}x real time), "
          f"{run_no} runs of {', '.join(SCENARIOS)}")
    print(f"  faults injected: {sum(injected.values())} ({', '.join(f'{k}={v}' for k, v in sorted(injected.items()))})")
    print("  link: " + ", ".join(f"{k}={link_totals[k]}" for k in (
        "faults", "recoveries", "send_errors", "recv_errors", "error_frames", "bus_off", "closes",
        "reopens", "open_failed", "tx_suppressed")))
    print(f"  learned values over every tick: alpha {extremes['alpha'][0]:.3f}..{extremes['alpha'][1]:.3f} "
          f"[{t_bounds.alpha_min}, {t_bounds.alpha_max}], beta {extremes['beta'][0]:+.3f}..{extremes['beta'][1]:+.3f} "
          f"[{t_bounds.beta_min_bar}, {t_bounds.beta_max_bar}] bar, l {extremes['l'][0]:.3f}..{extremes['l'][1]:.3f} "
          f"[{l_bounds.l_min}, {l_bounds.l_max}]")
    print(f"  queues: clutchd's receive queue max {max_rx_queue} frames (goal <= {queue_goal}), "
          f"bus-off TX queue max {max_tx_queue} (frames sent stale: 0 is checked), overruns {overruns} (goal 0)")
    slopes = ", ".join(f"{v:+.1f}" for v in slopes_kb_h)
    print(f"  memory slope, clutchd's modules (tracemalloc, {len(slopes_kb_h)} windows of "
          f"{TRACE_WINDOW_S:g} s): median {daemon_slope:+.1f} kB/h [{slopes}] (goal <= {DAEMON_SLOPE_MAX_KB_H:g})")
    print(f"  RSS between runs: {', '.join(f'{v / 1024:.1f}' for v in between_rss_kb)} MB; slope over the "
          f"second half {rss_slope:+.1f} kB/h (goal <= {RSS_SLOPE_MAX_KB_H:g})")
    print(f"  Python objects between runs: {', '.join(str(n) for n in between_objects)}; slope "
          f"{objects_slope:+.0f} /h (goal <= {OBJECTS_SLOPE_MAX_H:g})")
    print(f"  small-object blocks between runs: {', '.join(str(n) for n in between_blocks)}; slope "
          f"{blocks_slope:+.0f} /h (goal <= {BLOCKS_SLOPE_MAX_H:g})")
    if max_rx_queue > queue_goal or overruns:
        problems.append("a queue grew")
    if not daemon_slope <= DAEMON_SLOPE_MAX_KB_H:
        problems.append("clutchd's memory grows within the runs")
    if rss_slope > RSS_SLOPE_MAX_KB_H or objects_slope > OBJECTS_SLOPE_MAX_H or blocks_slope > BLOCKS_SLOPE_MAX_H:
        problems.append("the process grows between runs")
    for p in problems:
        print(f"  FAIL: {p}")
    print("soak: " + ("OK" if not problems else f"{len(problems)} problems"))
    return 0 if not problems else 1


if __name__ == "__main__":
    sys.exit(main())

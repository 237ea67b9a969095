"""Replay throughput: one hour of clutchd's bus through the full live code path.

Generates (into a temporary folder) a candump -l log of every clutchd input
frame at its 10 ms period plus CCU_1 (7 frames per 10 ms, 2.52 million lines
per hour; ``tests/replay/logsynth.py``), then in the same run:

  replay      ``clutchd replay``'s per-log function: read, parse, E2E, control
              core, output gate, applied pressure (CCU_1), CSV    goal >= 300x real time
              (helpers "auto", then once the other choice: reading + parser and CSV
              formatting in processes beside the control core, which pay only with
              a free core; CPU times of the replay's process and of its helpers are
              printed, the wall time depends on the load)
  bare loop   python-can's reader + cantools' decode_message of every frame,
              nothing else                                         goal: replay no slower
  readers     python-can's CanutilsLogReader alone, clutchd's candump reader alone
  breakdown   where replay's time goes, per component and the process it runs in
              with helpers, measured in one process on the first
              ``--breakdown-minutes`` with timing wrappers (their own cost subtracted)
  real log    frames per second replayed on shared/data/real's RAV4 log (if present)

Replay and bare loop run alternately ``--repeat`` times and the best of each is
compared (on a shared machine a single run says more about the load than about
the code; the CPU time of replay's own process is printed beside the wall time).

Run: python benchmarks/bench_replay.py [--minutes 60] [--breakdown-minutes 10] [--repeat 3]
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

import can
import cantools

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "replay"))   # the log generator shared with the tests

from logsynth import DBC, synth_log  # noqa: E402

from clutchd import config as config_mod  # noqa: E402
from clutchd import logio, replay  # noqa: E402

GOAL_X_REAL_TIME = 300.0
# replay's processes with helpers (replay.stages._replay_in_stages, CsvSink)
FRONTEND, CONTROL, WRITER = "frontend process", "control (replay's own)", "CSV writer"
REAL_DIR = (ROOT / ".." / "shared" / "data" / "real").resolve()


def timed(label: str, fn, *args):
    t0 = time.perf_counter()
    result = fn(*args)
    return time.perf_counter() - t0, result


def _children_cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def bare_loop(path: Path) -> int:
    db = cantools.database.load_file(str(DBC))
    n = 0
    for msg in can.LogReader(str(path)):
        db.decode_message(msg.arbitration_id, msg.data)
        n += 1
    return n


def python_can_reader(path: Path) -> int:
    return sum(1 for _ in can.LogReader(str(path)))


def clutchd_reader(path: Path, keys) -> int:
    report = logio.ReadReport(str(path))
    return sum(len(b) for b in logio.read_log(path, keys, None, report))


class Meter:
    """Wraps a bound method, accumulating its wall time.

    ``inner_s``: per call, the part of the wrapper's own cost inside the measured
    interval (subtracted from ``total_s``); ``outer_s``: its whole cost per call
    (what a metered run is slower by), both calibrated on a no-op."""

    inner_s = 0.0
    outer_s = 0.0

    def __init__(self, fn):
        self.fn, self.total_s, self.calls = fn, 0.0, 0

    def __call__(self, *args):
        t0 = time.perf_counter()
        result = self.fn(*args)
        self.total_s += time.perf_counter() - t0
        self.calls += 1
        return result

    def net_s(self) -> float:
        return self.total_s - self.calls * Meter.inner_s

    @classmethod
    def calibrate(cls, n: int = 300_000) -> None:
        def noop(*args):
            return None

        meter = cls(noop)
        t0 = time.perf_counter()
        for _ in range(n):
            noop(1, 2)
        t1 = time.perf_counter()
        for _ in range(n):
            meter(1, 2)
        t2 = time.perf_counter()
        direct_s = (t1 - t0) / n
        cls.outer_s = max((t2 - t1) / n - direct_s, 0.0)
        cls.inner_s = max(meter.total_s / n - direct_s, 0.0)


class _Proxy:
    """An object whose listed methods are metered (slotted classes cannot be patched)."""

    def __init__(self, target, **meters):
        self._target = target
        for name, meter in meters.items():
            setattr(self, name, meter)

    def __getattr__(self, name):
        return getattr(self._target, name)


def breakdown(path: Path, cfg, plan) -> None:
    """Time per component: net times of the metered calls; replay's own loop is what remains
    of the run once those and the wrappers' calibrated cost are taken out."""
    tap = replay.applied_pressure_tap(cfg, plan)
    keys = replay.used_keys(plan, tap)
    report = logio.ReadReport(str(path))
    t_read, batches = timed("read", lambda: list(logio.read_log(path, keys, None, report)))
    frames = sum(len(b) for b in batches)

    def run(meter: bool):
        tap_ = replay.applied_pressure_tap(cfg, plan)
        sink = replay.CsvSink(os.devnull)          # formatted in this process, to be measured
        replayer = replay.Replayer(cfg, plan, None, tap_, sink)
        meters = {}
        if meter:
            pipeline = replayer.pipeline
            meters = {"update": Meter(pipeline.parser.update), "snapshot": Meter(pipeline.parser.snapshot),
                      "step": Meter(pipeline.controller.step), "gate": Meter(pipeline.gate.apply),
                      "csv": Meter(sink.flush)}
            pipeline.parser = _Proxy(pipeline.parser, update=meters["update"], snapshot=meters["snapshot"])
            pipeline.controller = _Proxy(pipeline.controller, step=meters["step"])
            pipeline.gate = _Proxy(pipeline.gate, apply=meters["gate"])
            sink.flush = meters["csv"]
        t0 = time.perf_counter()
        for batch in batches:
            replayer.feed(batch)
        replayer.finish()
        sink.close()
        return time.perf_counter() - t0, replayer.ticks, meters

    Meter.calibrate()
    t_metered, ticks, m = run(True)
    nets = {k: v.net_s() for k, v in m.items()}
    wrappers_s = sum(v.calls for v in m.values()) * Meter.outer_s
    # (label, seconds, count, unit, the process it runs in with helpers: replay's stages)
    rows = [
        ("read + parse the log (logio)", t_read, frames, "frame", FRONTEND),
        ("parser.update (decode, E2E, bucket)", nets["update"], frames, "frame", FRONTEND),
        ("parser.snapshot (+ applied pressure)", nets["snapshot"], ticks, "tick", FRONTEND),
        ("replay's own loop (timeline, dispatch)", t_metered - wrappers_s - sum(nets.values()), frames, "frame",
         FRONTEND),
        ("controller.step (core)", nets["step"], ticks, "tick", CONTROL),
        ("gate.apply", nets["gate"], ticks, "tick", CONTROL),
        ("CSV formatting", nets["csv"], ticks, "tick", WRITER),
    ]
    seconds_of_log = ticks * cfg.loop.period_s
    print(f"\nbreakdown over {seconds_of_log:.0f} s of log ({frames} frames, {ticks} ticks), in one process, "
          f"extrapolated to one hour:")
    per_stage: dict[str, float] = {}
    for label, seconds, n, unit, stage in rows:
        per_hour = seconds * 3600.0 / seconds_of_log
        per_stage[stage] = per_stage.get(stage, 0.0) + per_hour
        print(f"  {label:40s} {seconds / n * 1e6:6.2f} us/{unit:5s} {per_hour:6.2f} s/h   [{stage}]")
    print(f"  {'total, one process (helpers never)':40s} {'':15s} {sum(per_stage.values()):6.2f} s/h")
    print(f"  with helpers, per process (beside each other on free cores: the largest bounds the wall "
          f"time, goal <= {3600 / GOAL_X_REAL_TIME:.0f} s/h; sending the ticks over not included):")
    for stage, per_hour in per_stage.items():
        print(f"    {stage:38s} {'':15s} {per_hour:6.2f} s/h")


def replay_run(log: Path, out_dir: Path, cfg, plan, helpers: str) -> tuple[float, float, float, bool]:
    """One replay of ``log``: (wall s, CPU s of this process, CPU s of its helpers, helpers used)."""
    options = replay.Options(out_dir=out_dir, helpers=helpers)
    c0, k0 = time.process_time(), _children_cpu_s()
    t, result = timed("replay", replay.replay_log, log, cfg, plan, None, options, "hour")
    return t, time.process_time() - c0, _children_cpu_s() - k0, result.summary["helper_processes"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=60.0, help="length of the generated log")
    ap.add_argument("--breakdown-minutes", type=float, default=10.0)
    ap.add_argument("--repeat", type=int, default=3,
                    help="replay and bare loop alternately this many times; the best of each is compared")
    ap.add_argument("--skip-bare", action="store_true", help="skip the python-can + cantools loops")
    args = ap.parse_args()
    cfg = config_mod.load()
    plan, _ = config_mod.compile(cfg)
    duration_s = args.minutes * 60.0
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "hour.log"
        out_dir = Path(tmp) / "out"
        t_gen, lines = timed("generate", synth_log, log, duration_s)
        print(f"generated {lines} frames ({duration_s:.0f} s of log, {log.stat().st_size / 1e6:.0f} MB) "
              f"in {t_gen:.1f} s; replay (helpers auto) and the bare loop alternately, {args.repeat}x:")
        runs, bares = [], []
        for _ in range(max(args.repeat, 1)):
            runs.append(replay_run(log, out_dir, cfg, plan, "auto"))
            if not args.skip_bare:
                c0 = time.process_time()
                t_bare, n = timed("bare", bare_loop, log)
                bares.append((t_bare, time.process_time() - c0))
        print("  replay wall s: " + " ".join(f"{r[0]:.2f}" for r in runs)
              + ("   bare loop wall s: " + " ".join(f"{b[0]:.2f}" for b in bares) if bares else ""))
        t_replay, _, kids, auto_used = min(runs)
        x = duration_s / t_replay
        label = f"replay, helpers auto ({'with' if auto_used else 'no'} helper processes), best"
        print(f"{label:54s} {t_replay:6.2f} s  {x:5.0f}x real time  {lines / t_replay / 1e3:5.0f} kframes/s  "
              f"CPU: replay {min(r[1] for r in runs):5.2f} s, helpers {kids:5.2f} s   "
              f"(goal >= {GOAL_X_REAL_TIME:.0f}x = {duration_s / GOAL_X_REAL_TIME:.1f} s: "
              f"{'OK' if x >= GOAL_X_REAL_TIME else 'MISSED'})")
        other = "never" if auto_used else "always"
        t, cpu, kids, used = replay_run(log, out_dir, cfg, plan, other)
        label = f"replay, helpers {other} ({'with' if used else 'no'} helper processes), once"
        print(f"{label:54s} {t:6.2f} s  {duration_s / t:5.0f}x real time  {lines / t / 1e3:5.0f} kframes/s  "
              f"CPU: replay {cpu:5.2f} s, helpers {kids:5.2f} s")
        if bares:
            t_bare, cpu_bare = min(bares)
            cpu_replay = min(r[1] for r in runs)
            print(f"bare python-can + cantools, best {t_bare:6.2f} s  {duration_s / t_bare:6.0f}x real time  "
                  f"CPU {cpu_bare:5.2f} s  (goal: replay no slower: "
                  f"{'OK' if t_replay <= t_bare else 'MISSED'}, replay at {t_bare / t_replay:.2f}x its speed; "
                  f"CPU of replay's process {cpu_replay / cpu_bare:.2f}x the bare loop's)")
        keys = replay.used_keys(plan, replay.applied_pressure_tap(cfg, plan))
        t_ours, n = timed("ours", clutchd_reader, log, keys)
        print(f"clutchd candump reader     {t_ours:6.2f} s  {t_ours / n * 1e6:5.2f} us/frame")
        if not args.skip_bare:
            t_pc, n = timed("python-can", python_can_reader, log)
            print(f"python-can reader alone    {t_pc:6.2f} s  {t_pc / n * 1e6:5.2f} us/frame")
        part = Path(tmp) / "part.log"
        synth_log(part, args.breakdown_minutes * 60.0)
        breakdown(part, cfg, plan)
    real_log = REAL_DIR / "rav4-2017-example1.log"
    if real_log.is_file():
        field = config_mod.load(ROOT / "config" / "field-rav4-example.yaml")
        field_plan, _ = config_mod.compile(field)
        with tempfile.TemporaryDirectory() as tmp:
            options = replay.Options(out_dir=Path(tmp), channel="can0")
            t_real, result = min((timed("real", replay.replay_log, real_log, field, field_plan, None, options,
                                        "rav4") for _ in range(max(args.repeat, 1))), key=lambda r: r[0])
        records = result.summary["log"]["records"]
        print(f"\nreal log (RAV4, can0 of 2 channels), best of {max(args.repeat, 1)}: {records} frames in "
              f"{t_real:.2f} s = {records / t_real / 1e3:.0f} kframes/s, "
              f"{result.summary['duration_s'] / t_real:.0f}x real time")
    else:
        print(f"\nreal log: not found at {real_log}")


if __name__ == "__main__":
    main()

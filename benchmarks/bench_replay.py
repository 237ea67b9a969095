"""Replay throughput: one hour of clutchd's bus through the full live code path, old and new frontend.

Generates (into a temporary folder) a candump -l log of every clutchd input
frame at its 10 ms period plus CCU_1 (7 frames per 10 ms, 2.52 million lines
per hour; ``tests/replay/logsynth.py``), then in the same run:

  old vs new  ``clutchd replay``'s per-log function (read, parse, E2E, control core,
              output gate, applied pressure (CCU_1), CSV) with the per-frame frontend
              (``frontend="per-frame"``: Replayer.feed, InputParser.update/snapshot per
              frame and tick) and with the batch frontend (the default: replay/batch.py,
              numpy over chunks of frames), alternately ``--repeat`` times, helpers
              "auto"; the best of each as x real time, their ratio, and the issue-18 goal
              of >= 500x real time for the new one. The goal is judged (exit 1 on a miss)
              only when the machine had the replay's cores free during the runs (idle
              CPUs sampled before each run, >= ``replay.stages.HELPERS_MIN_IDLE_CORES`` on
              average); on a busy machine the wall time measures the others' load and the
              verdict says so. New costing no less CPU than old (all its processes) is
              judged always (exit 1): CPU time measures the work, hardly the load; new
              slower than old in wall time only on a free machine. Then the new one once
              with the other helpers choice (with helper processes where auto chose none).
  bare loop   python-can's reader + cantools' decode_message of every frame,
              nothing else                                         goal: replay no slower
  readers     python-can's CanutilsLogReader alone, clutchd's candump reader alone
  breakdown   where replay's time goes, per component and the process it runs in
              with helpers, measured in one process on the first
              ``--breakdown-minutes``: the per-frame path with timing wrappers (their own
              cost subtracted), and the batch path's parts (read, batch frontend,
              control core + gate, CSV formatting) each run alone
  real log    frames per second replayed on shared/data/real's RAV4 log (if present),
              old and new frontend

CPU times of the replay's process and of its helpers are printed beside the
wall times (on a shared machine a single run says more about the load than
about the code).

Run: python benchmarks/bench_replay.py [--minutes 60] [--breakdown-minutes 10] [--repeat 3] [--skip-bare]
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
from clutchd.replay.batch import BatchFeeder  # noqa: E402

GOAL_X_REAL_TIME = 500.0      # issue 18, the batch frontend (the per-frame one's was 300x)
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


def replay_run(log: Path, out_dir: Path, cfg, plan, helpers: str,
               frontend: str = "batch") -> tuple[float, float, float, bool, float]:
    """One replay of ``log``: (wall s, CPU s of this process, CPU s of its helpers, helpers used,
    idle CPUs just before it)."""
    idle = replay.idle_cores()
    options = replay.Options(out_dir=out_dir, helpers=helpers, frontend=frontend)
    c0, k0 = time.process_time(), _children_cpu_s()
    t, result = timed("replay", replay.replay_log, log, cfg, plan, None, options, "hour")
    return (t, time.process_time() - c0, _children_cpu_s() - k0, result.summary["helper_processes"],
            idle if idle is not None else float("nan"))


def batch_breakdown(path: Path, cfg, plan) -> None:
    """The batch path's parts, each run alone in this process: read, batch frontend (ticks
    kept), control core + gate (on those ticks, no CSV), CSV formatting (of their rows)."""
    tap = replay.applied_pressure_tap(cfg, plan)
    keys = replay.used_keys(plan, tap)
    report = logio.ReadReport(str(path))
    t_read, batches = timed("read", lambda: list(logio.read_log(path, keys, None, report)))
    ticks: list = []
    front = replay.Replayer(cfg, plan, None, tap, None,
                            forward=lambda t_s, inp: ticks.append(replay.timeline.pack_inputs(inp)))
    feeder = BatchFeeder(front, ticks.extend)

    def frontend() -> None:
        for batch in batches:
            feeder.feed(batch)
        feeder.finish()

    t_front, _ = timed("batch", frontend)
    control = replay.Replayer(cfg, plan, None, tap, None)
    t_control, _ = timed("control", control.control_batch, ticks)
    rows: list = []
    with_rows = replay.Replayer(cfg, plan, None, tap, None, on_tick=lambda t_s, inp, out: rows.append(
        replay.csvsink.csv_row(t_s, out, inp, inp.applied_target_pressure_bar
                               if inp.applied_target_pressure_bar == inp.applied_target_pressure_bar
                               else out.target_pressure_bar)))
    with_rows.control_batch(ticks)
    t_csv, _ = timed("csv", replay.format_rows, rows)
    seconds_of_log = len(ticks) * cfg.loop.period_s
    frames = sum(len(b) for b in batches)
    print(f"\nbatch path over {seconds_of_log:.0f} s of log ({frames} frames, {len(ticks)} ticks; "
          f"{feeder.frames_per_frame} frames fed frame by frame), each part alone, extrapolated to one hour:")
    per_stage: dict[str, float] = {}
    for label, seconds, n, unit, stage in (
            ("read + parse the log (logio)", t_read, frames, "frame", FRONTEND),
            ("batch frontend (decode..sample, ticks)", t_front, frames, "frame", FRONTEND),
            ("control_batch (core + gate, no CSV)", t_control, len(ticks), "tick", CONTROL),
            ("CSV formatting", t_csv, len(ticks), "tick", WRITER)):
        per_hour = seconds * 3600.0 / seconds_of_log
        per_stage[stage] = per_stage.get(stage, 0.0) + per_hour
        print(f"  {label:40s} {seconds / n * 1e6:6.2f} us/{unit:5s} {per_hour:6.2f} s/h   [{stage}]")
    print(f"  {'total, one process (helpers never)':40s} {'':15s} {sum(per_stage.values()):6.2f} s/h")
    print(f"  with helpers the largest bounds the wall time (goal <= {3600 / GOAL_X_REAL_TIME:.1f} s/h; "
          f"sending the ticks over not included): "
          + ", ".join(f"{stage} {v:.2f} s/h" for stage, v in per_stage.items()))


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
    failures: list[str] = []
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "hour.log"
        out_dir = Path(tmp) / "out"
        t_gen, lines = timed("generate", synth_log, log, duration_s)
        print(f"generated {lines} frames ({duration_s:.0f} s of log, {log.stat().st_size / 1e6:.0f} MB) "
              f"in {t_gen:.1f} s; old (per-frame) and new (batch) frontend alternately, helpers auto, "
              f"{args.repeat}x" + ("" if args.skip_bare else ", with the bare loop") + ":")
        runs: dict[str, list] = {"per-frame": [], "batch": []}
        bares = []
        for _ in range(max(args.repeat, 1)):
            for frontend in runs:
                runs[frontend].append(replay_run(log, out_dir, cfg, plan, "auto", frontend))
            if not args.skip_bare:
                c0 = time.process_time()
                t_bare, n = timed("bare", bare_loop, log)
                bares.append((t_bare, time.process_time() - c0))
        best = {}
        for frontend, label in (("per-frame", "old: per-frame frontend"), ("batch", "new: batch frontend")):
            print(f"  {label} wall s: " + " ".join(f"{r[0]:.2f}" for r in runs[frontend])
                  + "   idle CPUs before each: " + " ".join(f"{r[4]:.1f}" for r in runs[frontend]))
            t, cpu, kids, used, _ = best[frontend] = min(runs[frontend])
            print(f"  {label + ', best':34s} {t:6.2f} s  {duration_s / t:5.0f}x real time  "
                  f"{lines / t / 1e3:5.0f} kframes/s  CPU: replay {cpu:5.2f} s, helpers {kids:5.2f} s "
                  f"({'with' if used else 'no'} helper processes)")
        x_old, x_new = duration_s / best["per-frame"][0], duration_s / best["batch"][0]
        cpu_old = best["per-frame"][1] + best["per-frame"][2]
        cpu_new = best["batch"][1] + best["batch"][2]
        idle = [r[4] for rs in runs.values() for r in rs]
        mean_idle = sum(idle) / len(idle)
        judged = mean_idle >= replay.stages.HELPERS_MIN_IDLE_CORES
        busy = (f"not judged: the machine was busy (on average {mean_idle:.1f} idle CPUs of {os.cpu_count()} "
                f"before the runs, < {replay.stages.HELPERS_MIN_IDLE_CORES})")
        print(f"ratio new/old: {x_new / x_old:.2f}x the speed (wall, best of each"
              + ("" if judged else f"; {busy}") + f"), {cpu_old / cpu_new:.2f}x less CPU (all processes: "
              f"{duration_s / cpu_old:.0f} -> {duration_s / cpu_new:.0f} s of log per CPU second)")
        met = x_new >= GOAL_X_REAL_TIME
        verdict = ("OK" if met else "MISSED") if judged or met else f"MISSED, {busy}"
        print(f"goal >= {GOAL_X_REAL_TIME:.0f}x real time (new): {x_new:.0f}x: {verdict}")
        # the work done is judged always (CPU time hardly depends on the others' load); the wall
        # time only on a machine with the replay's cores free
        if cpu_new >= cpu_old:
            failures.append(f"the batch frontend costs no less CPU than the per-frame one "
                            f"({cpu_new:.2f} s >= {cpu_old:.2f} s)")
        if judged and x_new < x_old:
            failures.append(f"the batch frontend is slower than the per-frame one ({x_new:.0f}x < {x_old:.0f}x)")
        if judged and not met:
            failures.append(f"{x_new:.0f}x real time < the goal of {GOAL_X_REAL_TIME:.0f}x on a machine with "
                            f"{mean_idle:.1f} idle CPUs")
        t_replay = best["batch"][0]
        other = "never" if best["batch"][3] else "always"
        t, cpu, kids, used, idle_now = replay_run(log, out_dir, cfg, plan, other, "batch")
        print(f"  new, helpers {other} ({'with' if used else 'no'} helper processes), once: {t:6.2f} s  "
              f"{duration_s / t:5.0f}x real time  CPU: replay {cpu:5.2f} s, helpers {kids:5.2f} s  "
              f"(idle CPUs before: {idle_now:.1f})")
        if bares:
            t_bare, cpu_bare = min(bares)
            print(f"bare python-can + cantools, best {t_bare:6.2f} s  {duration_s / t_bare:6.0f}x real time  "
                  f"CPU {cpu_bare:5.2f} s  (goal: replay no slower: "
                  f"{'OK' if t_replay <= t_bare else 'MISSED'}, replay (new) at {t_bare / t_replay:.2f}x its speed)")
        keys = replay.used_keys(plan, replay.applied_pressure_tap(cfg, plan))
        t_ours, n = timed("ours", clutchd_reader, log, keys)
        print(f"clutchd candump reader     {t_ours:6.2f} s  {t_ours / n * 1e6:5.2f} us/frame")
        if not args.skip_bare:
            t_pc, n = timed("python-can", python_can_reader, log)
            print(f"python-can reader alone    {t_pc:6.2f} s  {t_pc / n * 1e6:5.2f} us/frame")
        part = Path(tmp) / "part.log"
        synth_log(part, args.breakdown_minutes * 60.0)
        breakdown(part, cfg, plan)
        batch_breakdown(part, cfg, plan)
    real_log = REAL_DIR / "rav4-2017-example1.log"
    if real_log.is_file():
        field = config_mod.load(ROOT / "config" / "field-rav4-example.yaml")
        field_plan, _ = config_mod.compile(field)
        with tempfile.TemporaryDirectory() as tmp:
            for frontend in ("per-frame", "batch"):
                options = replay.Options(out_dir=Path(tmp), channel="can0", frontend=frontend)
                t_real, result = min((timed("real", replay.replay_log, real_log, field, field_plan, None, options,
                                            "rav4") for _ in range(max(args.repeat, 1))), key=lambda r: r[0])
                records = result.summary["log"]["records"]
                print(f"\nreal log (RAV4, can0 of 2 channels), {frontend} frontend, best of "
                      f"{max(args.repeat, 1)}: {records} frames in {t_real:.2f} s = "
                      f"{records / t_real / 1e3:.0f} kframes/s, {result.summary['duration_s'] / t_real:.0f}x real time")
    else:
        print(f"\nreal log: not found at {real_log}")
    for failure in failures:
        print(f"FAILED: {failure}")
    sys.exit(1 if failures else 0)


if __name__ == "__main__":
    main()

"""Replay throughput: one hour of clutchd's bus through the full live code path.

Generates (into a temporary folder) a candump -l log of every clutchd input
frame at its 10 ms period plus CCU_1 (7 frames per 10 ms, 2.52 million lines
per hour; ``tests/replay/logsynth.py``), then in the same run:

  replay      ``clutchd replay``'s per-log function: read, parse, E2E, control
              core, output gate, applied-pressure tap, CSV        goal >= 300x real time
  bare loop   python-can's reader + cantools' decode_message of every frame,
              nothing else                                         goal: replay no slower
  readers     python-can's CanutilsLogReader alone, clutchd's candump reader alone
  breakdown   where replay's time goes, per component, measured on the first
              ``--breakdown-minutes`` with timing wrappers (their own cost subtracted)
  real log    frames per second replayed on shared/data/real's RAV4 log (if present)

Run: python benchmarks/bench_replay.py [--minutes 60] [--breakdown-minutes 10]
"""

from __future__ import annotations

import argparse
import io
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
REAL_DIR = (ROOT / ".." / "shared" / "data" / "real").resolve()


def timed(label: str, fn, *args):
    t0 = time.perf_counter()
    result = fn(*args)
    return time.perf_counter() - t0, result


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
    """Wraps a bound method, accumulating its wall time; ``overhead_s`` is the wrapper's own cost."""

    overhead_s = 0.0

    def __init__(self, fn):
        self.fn, self.total_s, self.calls = fn, 0.0, 0

    def __call__(self, *args):
        t0 = time.perf_counter()
        result = self.fn(*args)
        self.total_s += time.perf_counter() - t0
        self.calls += 1
        return result

    def net_s(self) -> float:
        return self.total_s - self.calls * Meter.overhead_s

    @classmethod
    def calibrate(cls, n: int = 200_000) -> None:
        meter = cls(lambda *a: None)
        for _ in range(n):
            meter(1, 2)
        bare = time.perf_counter()
        f = meter.fn
        for _ in range(n):
            f(1, 2)
        bare = time.perf_counter() - bare
        cls.overhead_s = (meter.total_s - bare) / n if meter.total_s > bare else 0.0
        cls.overhead_s = max(cls.overhead_s, 0.0)


class _Proxy:
    """An object whose listed methods are metered (slotted classes cannot be patched)."""

    def __init__(self, target, **meters):
        self._target = target
        for name, meter in meters.items():
            setattr(self, name, meter)

    def __getattr__(self, name):
        return getattr(self._target, name)


def breakdown(path: Path, cfg, plan) -> None:
    tap = replay.applied_pressure_tap(cfg, plan)
    keys = replay.used_keys(plan, tap)
    report = logio.ReadReport(str(path))
    t_read, batches = timed("read", lambda: list(logio.read_log(path, keys, None, report)))
    frames = sum(len(b) for b in batches)
    Meter.calibrate()
    replayer = replay.Replayer(cfg, plan, None, tap, io.StringIO())
    pipeline = replayer.pipeline
    update = Meter(pipeline.parser.update)
    snapshot = Meter(pipeline.parser.snapshot)
    step = Meter(pipeline.controller.step)
    gate = Meter(pipeline.gate.apply)
    tap_value = Meter(tap.value)
    tick = Meter(replayer._tick)
    pipeline.parser = _Proxy(pipeline.parser, update=update, snapshot=snapshot)
    pipeline.controller = _Proxy(pipeline.controller, step=step)
    pipeline.gate = _Proxy(pipeline.gate, apply=gate)
    tap.value = tap_value
    replayer._tick = tick
    t0 = time.perf_counter()
    for batch in batches:
        replayer.feed(batch)
    replayer.finish()
    t_total = time.perf_counter() - t0
    ticks = replayer.ticks
    inner = step.net_s() + snapshot.net_s() + gate.net_s() + tap_value.net_s()
    rows = [
        ("read + parse the log (logio)", t_read, frames, "frame"),
        ("parser.update (decode, E2E, bucket)", update.net_s(), frames, "frame"),
        ("feed loop (timeline, dispatch)", t_total - tick.total_s - update.total_s, frames, "frame"),
        ("parser.snapshot", snapshot.net_s(), ticks, "tick"),
        ("controller.step (core)", step.net_s(), ticks, "tick"),
        ("gate.apply", gate.net_s(), ticks, "tick"),
        ("applied-pressure tap snapshot", tap_value.net_s(), ticks, "tick"),
        ("tick rest: CSV row, spans", tick.net_s() - inner - 4 * ticks * Meter.overhead_s, ticks, "tick"),
    ]
    seconds_of_log = ticks * cfg.loop.period_s
    print(f"\nbreakdown over {seconds_of_log:.0f} s of log ({frames} frames, {ticks} ticks), "
          f"extrapolated to one hour:")
    total_h = 0.0
    for label, seconds, n, unit in rows:
        per_hour = seconds * 3600.0 / seconds_of_log
        total_h += per_hour
        print(f"  {label:38s} {seconds / n * 1e6:6.2f} us/{unit:5s} {per_hour:6.2f} s/h")
    print(f"  {'total':38s} {'':15s} {total_h:6.2f} s/h   (goal <= {3600 / GOAL_X_REAL_TIME:.0f} s/h)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=60.0, help="length of the generated log")
    ap.add_argument("--breakdown-minutes", type=float, default=10.0)
    ap.add_argument("--skip-bare", action="store_true", help="skip the python-can + cantools loops")
    args = ap.parse_args()
    cfg = config_mod.load()
    plan, _ = config_mod.compile(cfg)
    duration_s = args.minutes * 60.0
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "hour.log"
        t_gen, lines = timed("generate", synth_log, log, duration_s)
        print(f"generated {lines} frames ({duration_s:.0f} s of log, {log.stat().st_size / 1e6:.0f} MB) "
              f"in {t_gen:.1f} s")
        options = replay.Options(out_dir=Path(tmp) / "out")
        t_replay, result = timed("replay", replay.replay_log, log, cfg, plan, None, options, "hour")
        x = duration_s / t_replay
        print(f"replay (full core + CSV)   {t_replay:6.2f} s  {x:6.0f}x real time  "
              f"{lines / t_replay / 1e3:6.0f} kframes/s  (goal >= {GOAL_X_REAL_TIME:.0f}x: "
              f"{'OK' if x >= GOAL_X_REAL_TIME else 'MISSED'})")
        keys = replay.used_keys(plan, replay.applied_pressure_tap(cfg, plan))
        t_ours, n = timed("ours", clutchd_reader, log, keys)
        print(f"clutchd candump reader     {t_ours:6.2f} s  {t_ours / n * 1e6:5.2f} us/frame")
        if not args.skip_bare:
            t_pc, n = timed("python-can", python_can_reader, log)
            print(f"python-can reader alone    {t_pc:6.2f} s  {t_pc / n * 1e6:5.2f} us/frame")
            t_bare, n = timed("bare", bare_loop, log)
            print(f"bare python-can + cantools {t_bare:6.2f} s  {duration_s / t_bare:6.0f}x real time  "
                  f"(replay {'no slower: OK' if t_replay <= t_bare else 'SLOWER: MISSED'}, "
                  f"{t_bare / t_replay:.2f}x)")
        part = Path(tmp) / "part.log"
        synth_log(part, args.breakdown_minutes * 60.0)
        breakdown(part, cfg, plan)
    real_log = REAL_DIR / "rav4-2017-example1.log"
    if real_log.is_file():
        field = config_mod.load(ROOT / "config" / "field-rav4-example.yaml")
        field_plan, _ = config_mod.compile(field)
        with tempfile.TemporaryDirectory() as tmp:
            options = replay.Options(out_dir=Path(tmp), channel="can0")
            t_real, result = timed("real", replay.replay_log, real_log, field, field_plan, None, options, "rav4")
        records = result.summary["log"]["records"]
        print(f"\nreal log (RAV4, can0 of 2 channels): {records} frames in {t_real:.2f} s = "
              f"{records / t_real / 1e3:.0f} kframes/s, {result.summary['duration_s'] / t_real:.0f}x real time")
    else:
        print(f"\nreal log: not found at {real_log}")


if __name__ == "__main__":
    main()

"""One log file replayed into its outputs: in this process, or in stages beside helper processes.

Outputs per log in ``--out``: ``<log>.csv`` (one row per tick, SI units + bar,
``CSV_COLUMNS``; empty fields: ``csvsink``), ``<log>.summary.json`` (also
printed, shorter), and with ``--plot`` ``<log>.png``.

Processes. On a long log with a core to spare (``use_helpers``) the tick's two
halves run in two processes (``_replay_in_stages``): a forked child reads the
log and runs the timeline and the parser (``Pipeline.sample``), this process
runs the control core and the gate (``Pipeline.control``) on the inputs the
child sampled, sent over in batches, and a third formats the CSV
(``CsvSink``). The same ticks in the same order: the same CSV, byte for byte.

Frontend. By default the frames are decoded, checked and sampled over numpy
arrays a chunk at a time (``batch.BatchFeeder``), in this process or in the
frontend child; ``Options.frontend="per-frame"`` (``--frontend per-frame``)
feeds them one by one to ``Replayer.feed`` as before. Both give the same ticks,
CSV and summary (``tests/replay/test_replay_batch.py``); the control core is the
same ``Pipeline.control`` either way.
"""

from __future__ import annotations

import contextlib
import json
import multiprocessing
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, TextIO

from clutchd import logio
from clutchd.bus.dbcmap import Plan
from clutchd.config import Config
from clutchd.core.learned import LearnedState
from clutchd.replay.batch import STAGED_CHUNK_FRAMES, BatchFeeder
from clutchd.replay.csvsink import CSV_UNITS, CsvSink
from clutchd.replay.summary import LogResult, missing_inputs, plot_csv
from clutchd.replay.timeline import (DEFAULT_MAX_GAP_S, AppliedPressureTap, Replayer, applied_pressure_tap,
                                     pack_inputs, used_keys)

TICKS_PER_BATCH = 4096         # ticks per message from the frontend process (replay_log with helpers)
FORK = "fork"                  # the start method the frontend process needs (it inherits the plan)
PIPE_BYTES = 1 << 20           # pipe buffer from the frontend process (Linux's default maximum)
PROGRESS_INTERVAL_S = 0.1
# below this (~4 min of log) the helper processes and use_helpers' CPU sample cost more than they save
PARALLEL_MIN_BYTES = 8 << 20
IDLE_SAMPLE_S = 0.2            # how long use_helpers watches the CPUs
HELPERS_MIN_IDLE_CORES = 1.5   # idle CPUs that make room for the replay and its helpers


@dataclass
class Options:
    out_dir: Path
    channel: str | None = None
    max_gap_s: float = DEFAULT_MAX_GAP_S
    plot: bool = False
    engine: logio.Engine = "auto"
    progress: bool = False
    log_command: bool = True       # the log's CCU_1 is the applied pressure (False: --own-command)
    # read the log and run the parser, and format the CSV, in processes beside the control
    # core ("Processes" in the module doc): "auto" = for logs of PARALLEL_MIN_BYTES or more
    # while a core is free (use_helpers)
    helpers: Literal["auto", "always", "never"] = "auto"
    # the frontend (timeline, decode, E2E, validity, sampling): "batch" over numpy arrays a chunk
    # of frames at a time (``batch.BatchFeeder``), or "per-frame" (``Replayer.feed``); the same
    # ticks, CSV and summary either way
    frontend: Literal["batch", "per-frame"] = "batch"


class Progress:
    """A one-line progress bar on a terminal (stderr), throttled; nothing when not a TTY."""

    WIDTH = 30

    def __init__(self, label: str, enabled: bool, stream: TextIO = sys.stderr) -> None:
        self.label = label
        self.enabled = enabled
        self.stream = stream
        self._t0 = time.monotonic()
        self._last = 0.0

    def update(self, done: int, total: int, log_s: float) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if now - self._last < PROGRESS_INTERVAL_S:
            return
        self._last = now
        frac = min(done / total, 1.0) if total else 0.0
        filled = int(frac * self.WIDTH)
        speed = log_s / (now - self._t0) if now > self._t0 else 0.0
        self.stream.write(f"\r{self.label} [{'#' * filled}{'.' * (self.WIDTH - filled)}] {frac:4.0%} "
                          f"{log_s:8.1f} s of log {speed:6.0f}x ")
        self.stream.flush()

    def close(self) -> None:
        if self.enabled and self._last:
            self.stream.write("\r" + " " * (len(self.label) + self.WIDTH + 40) + "\r")
            self.stream.flush()


def idle_cores(sample_s: float = IDLE_SAMPLE_S) -> float | None:
    """How many CPUs sat idle over the next ``sample_s`` (Linux ``/proc/stat``), None where
    that cannot be read. Measured, not the load average: that one lags by a minute and
    counts the replay itself once it has run for a while."""
    def idle_and_total() -> tuple[int, int]:
        with open("/proc/stat", "rb") as f:
            # cpu  user nice system idle iowait irq softirq steal ... (all CPUs, clock ticks)
            ticks = [int(v) for v in f.readline().split()[1:9]]
        return ticks[3] + ticks[4], sum(ticks)
    try:
        idle_0, total_0 = idle_and_total()
        time.sleep(sample_s)
        idle_1, total_1 = idle_and_total()
    except (OSError, ValueError, IndexError):
        return None
    if total_1 <= total_0:
        return None
    return (idle_1 - idle_0) / (total_1 - total_0) * (os.cpu_count() or 1)


def use_helpers(path: str | Path) -> bool:
    """A long log on a machine with a core to spare beside the replay's own: the reading
    and parsing, and the CSV formatting, then run beside the control core (the replay
    1.5x faster on two idle cores). On a busy machine the helpers would only compete
    with it."""
    if logio.file_size(path) < PARALLEL_MIN_BYTES:
        return False
    free = idle_cores()
    if free is None:
        try:
            free = len(os.sched_getaffinity(0)) - os.getloadavg()[0]
        except (AttributeError, OSError):
            return False
    return free >= HELPERS_MIN_IDLE_CORES


def replay_log(path: str | Path, cfg: Config, plan: Plan, learned: LearnedState | None, options: Options,
               out_name: str) -> LogResult:
    """Replay one log file into ``options.out_dir/<out_name>.csv`` + ``.summary.json`` (+ ``.png``)."""
    t0 = time.perf_counter()
    tap = applied_pressure_tap(cfg, plan) if options.log_command else None
    report = logio.ReadReport(str(path))
    options.out_dir.mkdir(parents=True, exist_ok=True)
    csv_path = options.out_dir / f"{out_name}.csv"
    progress = Progress(Path(path).name, options.progress)
    interrupted = False
    frontend = None
    # the stages need the plan in the child as it is here: forked, not pickled
    parallel = FORK in multiprocessing.get_all_start_methods() and (
        options.helpers == "always" or (options.helpers == "auto" and use_helpers(path)))
    csv = CsvSink(csv_path, in_child=parallel)
    try:
        replayer = Replayer(cfg, plan, learned, tap, csv, max_gap_s=options.max_gap_s)
        try:
            if parallel:
                frontend, interrupted = _replay_in_stages(path, cfg, plan, tap, options, replayer, report,
                                                          progress)
            else:
                feeder = _feeder(replayer, replayer.control_batch, options)
                with _ctrl_c_between_batches(options.frontend == "batch") as interrupts:
                    try:
                        for batch in logio.read_log(path, used_keys(plan, tap), options.channel, report,
                                                    options.engine):
                            feeder.feed(batch)
                            progress.update(report.bytes_read, report.bytes_total, replayer.last_tick_s)
                            if interrupts:
                                break
                    except KeyboardInterrupt:
                        interrupted = True
                    interrupted = interrupted or bool(interrupts)
                    feeder.finish(interrupted)
        finally:
            progress.close()
    finally:
        csv.close()
    wall_s = time.perf_counter() - t0
    summary = replayer.summary(frontend)
    summary["log"] = report.to_dict()
    summary["csv"] = str(csv_path)
    summary["columns"] = CSV_UNITS
    summary["wall_s"] = round(wall_s, 3)
    summary["speed_x_real_time"] = round(summary["duration_s"] / wall_s, 1) if wall_s > 0 else None
    summary["interrupted"] = interrupted
    summary["helper_processes"] = parallel
    summary["missing_inputs"] = missing_inputs(plan, summary)
    summary["applied_pressure_source"] = (
        f"log ({tap.name})" if tap is not None and summary["applied_pressure_frames"] else
        "clutchd's own command" + ("" if options.log_command else " (--own-command)"))
    if options.plot and not interrupted and summary["ticks"]:
        summary["plot"] = plot_csv(csv_path, options.out_dir / f"{out_name}.png", Path(path).name)
    with open(options.out_dir / f"{out_name}.summary.json", "w", encoding="utf-8") as f:
        json.dump(summary, f, indent=1, allow_nan=False, default=str)
        f.write("\n")
    return LogResult(str(path), summary, replayer.pipeline.learned_state(), interrupted, channel=options.channel,
                     replayed=not report.unreadable and summary["ticks"] > 0)


@contextlib.contextmanager
def _ctrl_c_between_batches(defer: bool) -> Iterator[list[int]]:
    """With ``defer`` (and in the main thread), a first Ctrl-C only lands in the list yielded,
    for the reading loop to stop at its next batch: a chunk of the batch frontend runs its
    ticks whole, so that the CSV and the summary end at the same tick. A second Ctrl-C
    interrupts at once."""
    interrupts: list[int] = []
    if not defer or threading.current_thread() is not threading.main_thread():
        yield interrupts
        return

    def first_then_raise(signum: int, _: Any) -> None:
        if interrupts:
            raise KeyboardInterrupt
        interrupts.append(signum)

    previous = signal.signal(signal.SIGINT, first_then_raise)
    try:
        yield interrupts
    finally:
        signal.signal(signal.SIGINT, previous if previous is not None else signal.SIG_DFL)


def _feeder(replayer: Replayer, emit: Callable[[list[tuple[Any, ...]]], None],
            options: Options, chunk_frames: int | None = None) -> Replayer | BatchFeeder:
    """What takes the frames of ``replayer``: a ``BatchFeeder`` (``emit`` gets its ticks,
    ``chunk_frames`` at a time) or, with ``frontend="per-frame"``, the Replayer itself."""
    return BatchFeeder(replayer, emit, chunk_frames) if options.frontend == "batch" else replayer


def _replay_in_stages(path: str | Path, cfg: Config, plan: Plan, tap: AppliedPressureTap | None,
                      options: Options, control: Replayer, report: logio.ReadReport,
                      progress: Progress) -> tuple[dict[str, Any] | None, bool]:
    """``replay_log``'s two halves in two processes: a forked child reads the log and runs
    the frontend (timeline, parser, validity: ``Replayer`` with ``forward``), ``control``
    here runs the core, the gate and the CSV rows on the ticks it sampled, batch by batch.
    The same ticks in the same order as one process: the same CSV, byte for byte.

    Returns (the frontend summary as of the last batch run here, interrupted). Ctrl-C
    stops at a batch boundary, so that summary and the CSV end at the same tick."""
    context = multiprocessing.get_context(FORK)
    receiver, sender = context.Pipe(duplex=False)
    _widen_pipe(sender.fileno())
    child = context.Process(target=_frontend_child, args=(sender, path, cfg, plan, tap, options), daemon=True)
    child.start()
    sender.close()
    interrupts: list[int] = []
    in_main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGINT, lambda signum, _: interrupts.append(signum)) if in_main else None
    frontend = None
    done = False
    try:
        while not interrupts:
            try:
                kind, ticks, front, state = receiver.recv()
            except EOFError:   # the child died without a word
                report.ended_early = report.ended_early or "the replay's reading process stopped unexpectedly"
                break
            report.copy_from(state)
            if kind == "failed":
                raise RuntimeError(f"the replay's reading process failed: {ticks}")
            control.control_batch(ticks)
            frontend = front
            progress.update(report.bytes_read, report.bytes_total, front["last_tick_s"])
            done = kind == "done"
            if done:
                break
    finally:
        if in_main:
            signal.signal(signal.SIGINT, previous if previous is not None else signal.SIG_DFL)
        receiver.close()
        child.join(timeout=1.0)
        if child.is_alive():
            child.terminate()
            child.join()
    return frontend, bool(interrupts) and not done


def _widen_pipe(fd: int) -> None:
    """Let a whole batch sit in the pipe (Linux: F_SETPIPE_SZ), so that the child is not
    woken once per 64 KiB while the parent reads; elsewhere the default size works too."""
    try:
        import fcntl
        fcntl.fcntl(fd, getattr(fcntl, "F_SETPIPE_SZ", 1031), PIPE_BYTES)
    except (ImportError, OSError):
        pass


def _frontend_child(sender: Any, path: str | Path, cfg: Config, plan: Plan, tap: AppliedPressureTap | None,
                    options: Options) -> None:
    """The frontend half of ``_replay_in_stages``: sends ("ticks" | "done", packed ticks,
    frontend summary, read report) every TICKS_PER_BATCH ticks and at the end."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)   # Ctrl-C is the parent's: it stops reading
    report = logio.ReadReport(str(path))
    ticks: list[tuple[Any, ...]] = []
    append = ticks.append
    frontend = Replayer(cfg, plan, None, tap, None, max_gap_s=options.max_gap_s,
                        forward=lambda t_s, inp: append(pack_inputs(inp)))
    feeder = _feeder(frontend, ticks.extend, options, STAGED_CHUNK_FRAMES)
    try:
        for batch in logio.read_log(path, used_keys(plan, tap), options.channel, report, options.engine):
            feeder.feed(batch)
            if len(ticks) >= TICKS_PER_BATCH:
                sender.send(("ticks", ticks, frontend.frontend_summary(), report))
                ticks.clear()
        feeder.finish()
        sender.send(("done", ticks, frontend.frontend_summary(), report))
    except BrokenPipeError:
        pass                                        # the parent stopped reading (Ctrl-C)
    except Exception as exc:  # noqa: BLE001 - a bug here must end the parent's loop with its message
        try:
            sender.send(("failed", f"{type(exc).__name__}: {exc}", None, report))
        except OSError:
            pass                                    # the parent is gone too
    finally:
        sender.close()

"""The ``clutchd replay`` command: its arguments, and its logs as one vehicle history or independent.

Several logs in one call are one vehicle history by default: each log is one
run of the daemon, starting from the learned values the previous one ended with
(``--independent``: each from the same start, in parallel processes).
"""

from __future__ import annotations

import argparse
import concurrent.futures
import sys
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from clutchd import config as config_mod
from clutchd import logio, persist
from clutchd.config import Config
from clutchd.configload import ConfigError
from clutchd.core.learned import LearnedState
from clutchd.replay.csvsink import OUTPUT_NEEDS
from clutchd.replay.stages import Options, replay_log
from clutchd.replay.summary import LogResult, print_summary
from clutchd.replay.timeline import DEFAULT_MAX_GAP_S

EXIT_OK, EXIT_RUNTIME, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130

HELP = """\
Replay CAN logs (candump -l .log, .asc, .blf, each also .gz) through clutchd's
live code path (parser -> controller -> output gate) on the log's own timeline,
as fast as the CPU allows. Writes per log <out>/<log>.csv (one row per tick,
SI units and bar; empty = not known), <log>.summary.json (also printed).

Open loop: the clutch in the log was driven by whatever target pressure was on
the bus. If the log holds clutchd's CCU_1 frames (the mapped target_pressure
output), their target pressure is the one the adapters learn from
(applied_pressure); clutchd's own command is computed and written beside it
(target_pressure). Without CCU_1, or with --own-command, clutchd's own
command is used. Once CCU_1 has been seen, where it is stale nothing is learned
(the actuator acted on its timeout), as live when clutchd's sends fail.

Learned values start nominal or from --state; several logs are one vehicle
history (each a daemon run starting from the values the previous one ended
with) unless --independent. Inputs the log lacks stay empty in the CSV, and so
do the estimates that need them; both are said once.
"""


def add_subparser(subparsers: Any) -> argparse.ArgumentParser:
    p = subparsers.add_parser("replay", help="replay CAN logs through clutchd (open loop), to CSV",
                              description=HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("logs", nargs="+", metavar="LOG", help="candump -l .log, .asc or .blf (or .gz of one)")
    p.add_argument("--config", metavar="FILE", action="append",
                   help="YAML config; repeat to merge several in order, later keys win (default: the embedded one)")
    p.add_argument("--out", metavar="DIR", default="clutchd-replay", help="output folder (default: %(default)s)")
    p.add_argument("--plot", action="store_true", help="also write <log>.png (needs the 'plot' extra: matplotlib)")
    p.add_argument("--state", metavar="FILE", help="start from these learned values (default: nominal)")
    p.add_argument("--save-state", metavar="FILE", help="write the learned values at the end of the history")
    p.add_argument("--independent", action="store_true",
                   help="replay each log separately from the same start, in parallel processes")
    p.add_argument("--channel", metavar="CH",
                   help="only frames of this channel: candump name (can0); in ASC/BLF can0 is channel 0")
    p.add_argument("--own-command", action="store_true",
                   help="ignore the log's CCU_1: learn from clutchd's own command (a log of clutchd itself)")
    p.add_argument("--frontend", choices=("batch", "per-frame"), default="batch",
                   help="decode, check and sample the frames over numpy arrays a chunk at a time (batch), or "
                        "frame by frame as live (per-frame); the same CSV and summary (default: %(default)s)")
    p.add_argument("--max-gap", type=float, default=DEFAULT_MAX_GAP_S, metavar="S",
                   help="a jump in time larger than this is a gap or a corrupt timestamp (default: %(default)s)")
    p.add_argument("--jobs", type=int, default=0, metavar="N",
                   help="processes for --independent (default: one per CPU)")
    p.set_defaults(func=run)
    return p


def _say(message: str) -> None:
    print(f"clutchd replay: {message}", file=sys.stderr)


def load_state(cfg: Config, path: Path) -> tuple[LearnedState | None, str | None]:
    """Learned values from ``path`` (read-only: a rejected file is reported, not moved)."""
    data, reason = persist.load_json(path)
    if data is None:
        return None, reason or f"{path}: not found"
    state, reason = LearnedState.from_dict(data, cfg.control)
    return (None, f"{path}: {reason}") if reason else (state, None)


def out_names(logs: Sequence[str]) -> list[str]:
    """Output base names: the log names without suffixes, numbered where two collide."""
    names = [logio.default_out_name(p) for p in logs]
    return [f"{i + 1:02d}-{n}" if names.count(n) > 1 else n for i, n in enumerate(names)]


def run(args: argparse.Namespace) -> int:
    try:
        cfg = config_mod.load(args.config)
        plan, problems = config_mod.compile(cfg)
    except ConfigError as exc:
        _say(str(exc))
        return EXIT_USAGE
    if args.independent and args.save_state:
        _say("--save-state needs one history; with --independent each log's final values are in its summary")
        return EXIT_USAGE
    if not args.max_gap > 0:
        _say("--max-gap must be > 0")
        return EXIT_USAGE
    for p in problems:
        _say(f"DBC: {p}")
    learned = None
    if args.state:
        learned, reason = load_state(cfg, Path(args.state))
        if reason:
            _say(f"learned values: {reason}; starting from nominal")
    if plan.unmapped_inputs:
        unmapped = set(plan.unmapped_inputs)
        outs = [f"{o} (needs {', '.join(sorted(unmapped & set(ins)))})"
                for o, ins in OUTPUT_NEEDS.items() if unmapped & set(ins)]
        _say(f"inputs not mapped, empty in the CSV: {', '.join(plan.unmapped_inputs)}"
             + (f"; estimates left empty: {', '.join(outs)}" if outs else ""))
    options = Options(out_dir=Path(args.out), channel=args.channel, max_gap_s=args.max_gap, plot=args.plot,
                      progress=sys.stderr.isatty(), log_command=not args.own_command,
                      frontend=getattr(args, "frontend", "batch"))
    names = out_names(args.logs)
    if args.plot:
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            _say("--plot needs matplotlib: pip install 'clutchd[plot]' (CSV and summary are still written)")
            options.plot = False
    if args.independent and len(args.logs) > 1:
        results, interrupted = _run_independent(args, options, names, learned)
    else:
        results, interrupted = [], False
        for path, name in zip(args.logs, names):
            try:
                result = replay_log(path, cfg, plan, learned, options, name)
            except OSError as exc:    # the output cannot be written (the log's problems are reported)
                _say(f"{path}: cannot write the results to {options.out_dir}: {exc}")
                return EXIT_RUNTIME
            results.append(result)
            print_summary(result)
            learned = result.learned
            if result.interrupted:
                interrupted = True
                break
    if args.save_state and results:
        persist.save_atomic(Path(args.save_state), results[-1].learned.to_dict())
        _say(f"learned values written to {args.save_state}")
    if interrupted:
        _say("interrupted: what was replayed so far is written")
        return EXIT_INTERRUPTED
    return EXIT_OK if all(r.replayed for r in results) else EXIT_RUNTIME


def _replay_one(config_path: str | None, log_path: str, name: str, options: Options,
                learned: dict[str, Any] | None) -> LogResult:
    """Worker of --independent: compiles the config itself (nothing unpicklable crosses)."""
    cfg = config_mod.load(config_path)
    plan, _ = config_mod.compile(cfg)
    state = LearnedState.from_dict(learned, cfg.control)[0] if learned is not None else None
    try:
        return replay_log(log_path, cfg, plan, state, options, name)
    except OSError as exc:    # the output cannot be written
        return LogResult(log_path, {"error": f"cannot write the results to {options.out_dir}: {exc}"},
                         state or LearnedState.nominal(cfg.control), replayed=False)


def _run_independent(args: argparse.Namespace, options: Options, names: list[str],
                     learned: LearnedState | None) -> tuple[list[LogResult], bool]:
    """Each log in a process of its own, all from ``learned``; (results in log order, interrupted)."""
    # the pool already uses the cores: no reading/formatting processes beside each replay
    options = replace(options, progress=False, helpers="never")
    state = learned.to_dict() if learned is not None else None
    results: dict[str, LogResult] = {}
    interrupted = False
    with concurrent.futures.ProcessPoolExecutor(max_workers=args.jobs or None) as pool:
        futures = {pool.submit(_replay_one, args.config, path, name, options, state): name
                   for path, name in zip(args.logs, names)}
        try:
            for future in concurrent.futures.as_completed(futures):
                result = future.result()
                results[futures[future]] = result
                print_summary(result)
        except KeyboardInterrupt:   # the workers got it too and keep what they wrote
            interrupted = True
            for future in futures:
                future.cancel()
    ordered = [results[n] for n in names if n in results]
    return ordered, interrupted or any(r.interrupted for r in ordered)

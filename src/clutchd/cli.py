"""Command line: one small function per subcommand (cantools style).

Exit codes: 0 ok, 2 bad usage or configuration, 1 runtime failure.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import sys
import time
from pathlib import Path

import yaml

from clutchd import __version__
from clutchd import config as config_mod
from clutchd.configload import ConfigError

log = logging.getLogger("clutchd")

EXIT_OK, EXIT_RUNTIME, EXIT_USAGE = 0, 1, 2
CONFIG_HELP = ("YAML config; repeat to merge several in order, later keys win, e.g. --config vehicle.yaml "
               "--config calibration.yaml (default: the embedded virtual-vehicle config)")


def parse_bus(spec: str) -> dict:
    """``INTERFACE:CHANNEL`` (e.g. ``socketcan:vcan0``, ``virtual:demo``) -> can.Bus kwargs."""
    interface, sep, channel = spec.partition(":")
    if not sep or not interface or not channel:
        raise argparse.ArgumentTypeError(f"--bus {spec!r}: expected INTERFACE:CHANNEL, e.g. socketcan:vcan0")
    return {"interface": interface, "channel": channel}


def _load_config(args) -> config_mod.Config:
    cfg = config_mod.load(args.config)
    bus = getattr(args, "bus", None)
    if bus is not None:
        cfg = config_mod.with_can(cfg, bus)
    return cfg


# -- clutchd run ------------------------------------------------------------------------------
def cmd_run(args) -> int:
    from clutchd.bus.transport import open_bus
    from clutchd.clock import MonotonicClock
    from clutchd.sdnotify import SdNotify
    from clutchd.service import Service, load_learned

    cfg = _load_config(args)
    plan, problems = config_mod.compile(cfg)
    for p in problems:
        log.warning("DBC: %s", p)
    state_path = Path(args.state) if args.state else (Path(cfg.state.path) if cfg.state.path else None)
    try:
        learned, reason = load_learned(cfg, state_path)
    except PermissionError as exc:
        print(f"clutchd: {exc}", file=sys.stderr)
        return EXIT_USAGE
    if reason:
        log.warning("learned values: %s; starting from nominal", reason)
    from clutchd.bus.parser import InputParser

    try:
        bus = open_bus(cfg.can, InputParser(plan, cfg.validity).filters())
    except Exception as exc:  # python-can raises driver-specific types
        print(f"clutchd: cannot open CAN bus {cfg.can}: {exc}", file=sys.stderr)
        return EXIT_RUNTIME
    from clutchd.diag.shell import prepare as prepare_diag

    try:
        diag = prepare_diag(cfg, state_path)     # fault memory, UDS server's bus (diag/shell.py)
    except PermissionError as exc:
        bus.shutdown()
        print(f"clutchd: {exc}", file=sys.stderr)
        return EXIT_USAGE
    clock = MonotonicClock()
    service = Service(cfg, plan, bus, clock, state_path=state_path, learned=learned, notify=SdNotify(), **diag)
    try:
        code = asyncio.run(_run_for(service, args.duration))
    finally:
        bus.shutdown()
        if diag.get("diag_bus") is not None:
            diag["diag_bus"].shutdown()
        clock.close()
    log.info("stopped: %s", service.status_line())
    return code


async def _run_for(service, duration_s: float | None) -> int:
    if duration_s is not None:
        asyncio.get_running_loop().call_later(duration_s, service.request_stop)
    return await service.run()


# -- clutchd check-config ---------------------------------------------------------------------
def cmd_check_config(args) -> int:
    files = list(args.file) + list(args.config)
    if not files:
        print("clutchd check-config: give at least one FILE (or --config FILE)", file=sys.stderr)
        return EXIT_USAGE
    cfg = config_mod.load(files)
    _, problems = config_mod.compile(cfg)
    for p in problems:
        print(f"warning: DBC: {p}", file=sys.stderr)
    print(yaml.safe_dump(config_mod.effective(cfg), sort_keys=False), end="")
    print(f"{' + '.join(files)}: OK", file=sys.stderr)
    return EXIT_OK


# -- clutchd sim ------------------------------------------------------------------------------
def cmd_sim(args) -> int:
    from clutchd import hil
    from clutchd.clock import MonotonicClock
    from clutchd.sim.ecus import VirtualVehicle, Wire
    from clutchd.sim.scenario import load_scenario, scenario_with

    scenario = load_scenario(args.scenario)
    if args.torque_factor is not None:
        scenario = scenario_with(scenario, **{"engine_ecu.torque_factor": args.torque_factor})
    cfg = _load_config(args)
    import can

    try:
        bus = can.Bus(**cfg.can)
    except Exception as exc:
        print(f"clutchd sim: cannot open CAN bus {cfg.can}: {exc}", file=sys.stderr)
        return EXIT_RUNTIME
    vehicle = VirtualVehicle(scenario, Wire.from_dbc(config_mod.resolve_dbc_paths(cfg)))
    clock = MonotonicClock()
    # candump logs carry Unix time; the loop runs on the monotonic clock
    unix_offset_s = time.time() - time.monotonic()
    writer = (hil.CandumpRecorder(args.record, str(cfg.can.get("channel", "can0")),
                                  unix_offset_s) if args.record else None)
    start_s: list[float] = []

    async def play() -> None:
        # run_vehicle takes its own start time right after this, with no await between
        start_s.append(clock.now())
        await hil.run_vehicle(vehicle, bus, clock, args.duration, writer)

    try:
        asyncio.run(play())
    except KeyboardInterrupt:
        pass
    finally:
        bus.shutdown()
        clock.close()
        if writer:
            writer.close()
        if args.truth and start_s:
            _write_truth(args.truth, vehicle.truth, start_s[0] + unix_offset_s)
    print(f"clutchd sim: {scenario.name}: {vehicle.t_s:.1f} s simulated, {vehicle.counters}")
    return EXIT_OK


def _write_truth(path: str, truth, start_s: float) -> None:
    """The vehicle's truth log as CSV (``TRUTH_FIELDS``), ``t_s`` as Unix time like ``--record``."""
    import numpy as np

    from clutchd.sim.truth import TRUTH_FIELDS

    table = np.frombuffer(truth.data).reshape(-1, len(TRUTH_FIELDS)).copy()
    table[:, 0] += start_s
    np.savetxt(path, table, delimiter=",", header=",".join(TRUTH_FIELDS), comments="",
               fmt=["%.6f"] + ["%.10g"] * (len(TRUTH_FIELDS) - 1))


# -- clutchd demo -----------------------------------------------------------------------------
def cmd_demo(args) -> int:
    from clutchd import demo

    return demo.main(args)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="clutchd",
        description="Sensorless adaptive slip-engagement controller for a hybrid's wet engine clutch. "
                    "Start with `clutchd demo` (virtual vehicle, no hardware).")
    p.add_argument("--version", action="version", version=f"clutchd {__version__}")
    p.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)

    r = sub.add_parser("run", help="run the controller on a CAN bus (the daemon)",
                       description="Run clutchd on the bus in the config's `can:` section (or --bus). "
                                   "Stops cleanly on SIGTERM/SIGINT, saving the learned values.")
    r.add_argument("--config", metavar="FILE", action="append", help=CONFIG_HELP)
    r.add_argument("--state", metavar="FILE", help="learned-values file (default: state.path of the config)")
    r.add_argument("--bus", type=parse_bus, metavar="IFACE:CHANNEL", help="override can: (e.g. socketcan:vcan0)")
    r.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    r.set_defaults(func=cmd_run)

    c = sub.add_parser("check-config", help="validate config files (merged in order) and print the effective config")
    c.add_argument("file", metavar="FILE", nargs="*", help="YAML config files, merged in order (later keys win)")
    c.add_argument("--config", metavar="FILE", action="append", default=[], help="one more, after the FILEs")
    c.set_defaults(func=cmd_check_config)

    d = sub.add_parser("demo", help="clutchd against the virtual vehicle, in-process, faster than real time",
                       description="Runs the papers' experiments on the virtual vehicle through the real "
                                   "encode -> bus -> decode path and prints the papers' figures next to clutchd's.")
    d.add_argument("--config", metavar="FILE", help="YAML config (default: embedded)")
    d.add_argument("--out", metavar="DIR", default="clutchd-demo", help="where CSV/PNG go (default: %(default)s)")
    d.add_argument("--quick", action="store_true", help="shorter experiments (a smoke run)")
    d.add_argument("--jobs", type=int, default=2, help="experiments run in parallel processes (default: 2)")
    d.set_defaults(func=cmd_demo)

    s = sub.add_parser("sim", help="run the virtual vehicle alone on a bus, in real time",
                       description="Plays every ECU clutchd talks to on the bus, reacting to CCU_1, against a "
                                   "separately running `clutchd run`.")
    s.add_argument("--scenario", default="idle-slip", help="built-in name (idle-slip, idle-slip-long, drive) or a YAML file")
    s.add_argument("--bus", type=parse_bus, metavar="IFACE:CHANNEL", help="e.g. socketcan:vcan0")
    s.add_argument("--config", metavar="FILE", help="config whose can:/dbc: sections are used")
    s.add_argument("--record", metavar="FILE.log", help="write a candump -l log of the plant's and clutchd's frames")
    s.add_argument("--truth", metavar="FILE.csv",
                   help="write the plant's ground truth every 10 ms as CSV (columns: sim.truth.TRUTH_FIELDS, "
                        "t_s in Unix time on the clock of --record's stamps)")
    s.add_argument("--torque-factor", type=float, metavar="C", help="engine ECU reports c x true torque")
    s.add_argument("--duration", type=float, metavar="S", help="stop after S simulated seconds")
    s.set_defaults(func=cmd_sim)

    from clutchd import replay

    replay.add_subparser(sub)
    from clutchd import calibrate

    calibrate.add_subparser(sub)
    from clutchd.fleet import cli as fleet_cli   # imports dask only when run

    fleet_cli.add_subparser(sub)
    from clutchd.diag import tester as diag_tester   # imports udsoncan only when run

    diag_tester.add_subparser(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level, format="clutchd: %(levelname)s: %(message)s")
    try:
        return args.func(args)
    except ConfigError as exc:
        print(f"clutchd: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        return 130

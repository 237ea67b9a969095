"""The ``clutchd fleet`` command: a fleet's logs on a Dask cluster, one report of their clutches."""

from __future__ import annotations

import argparse
import logging
import os
import sys
import tempfile
from pathlib import Path
from typing import Any

EXIT_OK, EXIT_RUNTIME, EXIT_USAGE = 0, 1, 2
CONNECT_TIMEOUT = "30s"        # to the --scheduler

HELP = """\
Replay a fleet's logs: every vehicle one chain (its logs in order, the learned
values carried from one log to the next, as `clutchd replay LOG1 LOG2 ...`),
vehicles in parallel on a Dask cluster: a LocalCluster of --workers processes,
or the cluster of --scheduler. SOURCE is a manifest (YAML/JSON: vehicles with
id, config, logs) or a folder VEHICLE/*.log (logs in name order); local paths
or any fsspec URL (s3://, gs://, ...); a config given as a URL may name only
the DBC files shipped with clutchd (dbc.files: [pkg:NAME]).

Writes in --out: engagements/ and logs/ (Parquet datasets, partitioned by
vehicle), fleet-report.md (flagged vehicles with rule and evidence, learned
values, failed logs) and its PNGs (with the 'plot' extra). A log that fails is
reported and its vehicle goes on from the last good state; a vehicle whose task
fails (its config, its worker lost on every retry) has each log reported failed,
and the rest of the fleet completes. Exit 1 if any failed, or if the scheduler
cannot be reached or --out cannot be written.
"""


def add_subparser(subparsers: Any) -> argparse.ArgumentParser:
    p = subparsers.add_parser("fleet", help="replay a fleet's logs on Dask, report the clutches",
                              description=HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("source", metavar="SOURCE", help="manifest (.yaml/.yml/.json) or folder VEHICLE/*.log")
    p.add_argument("--out", metavar="DIR", required=True, help="output folder")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--scheduler", metavar="ADDRESS", help="an existing Dask scheduler (tcp://host:8786)")
    where.add_argument("--workers", type=int, metavar="N", help="LocalCluster processes (default: one per CPU)")
    p.add_argument("--config", metavar="FILE", help="clutchd config of vehicles without their own "
                                                    "(default: the embedded virtual-vehicle config)")
    p.add_argument("--rules", metavar="FILE", help="YAML thresholds of the report's rules (fleet.rules)")
    p.add_argument("--own-command", action="store_true", help="as clutchd replay --own-command")
    p.add_argument("--max-gap", type=float, default=5.0, metavar="S", help="as clutchd replay --max-gap")
    p.set_defaults(func=run)
    return p


def _say(message: str) -> None:
    print(f"clutchd fleet: {message}", file=sys.stderr)


def load_configs(paths: set[str | None]) -> dict[str | None, Any]:
    """Each distinct config (a URL fetched first); raises ConfigError / SourceError.

    A config given as a URL is read from a temporary copy, so it may name only DBC files
    shipped in the package (``pkg:NAME``): a path relative to the URL's folder would be
    looked up in that temporary folder (and on every worker), so it is refused here."""
    from clutchd import config as config_mod
    from clutchd.fleet.source import SourceError, is_url

    configs: dict[str | None, Any] = {}
    for path in sorted(paths, key=lambda p: p or ""):
        if path is None or not is_url(path):
            if path is not None and not Path(path).is_file():
                raise SourceError(f"{path}: config not found")
            cfg = config_mod.load(path)
            config_mod.compile(cfg)       # a broken DBC or mapping fails here, not in every task
        else:
            cfg = _load_url_config(path)
        configs[path] = cfg
    return configs


def _load_url_config(url: str) -> Any:
    """The config at ``url``, loaded and compiled from a temporary copy; errors name the URL."""
    from dataclasses import replace

    import fsspec

    from clutchd import config as config_mod
    from clutchd.configload import ConfigError, compose_file, node_at, where
    from clutchd.fleet.source import SourceError

    with tempfile.TemporaryDirectory() as tmp:
        local = Path(tmp) / Path(url.rsplit("/", 1)[-1])
        try:
            with fsspec.open(url, "rb") as src:
                local.write_bytes(src.read())
        except (OSError, ValueError, ImportError) as exc:
            raise SourceError(f"{url}: cannot read the config: {exc}") from None
        try:
            cfg = config_mod.load(local)
            for i, name in enumerate(cfg.dbc.files):
                if not name.startswith(config_mod.PKG_PREFIX):
                    line = where(node_at(compose_file(local), ("dbc", "files")), url)[1]
                    raise ConfigError(url, line, f"dbc.files[{i}]",
                                      f"{name!r}: a config given as a URL can name only DBC files shipped "
                                      f"in the package ({config_mod.PKG_PREFIX}NAME); copy the config and "
                                      f"its DBC files to a local folder")
            config_mod.compile(cfg)       # a broken DBC or mapping fails here, not in every task
        except ConfigError as exc:
            if exc.source != str(local):
                raise
            raise ConfigError(url, exc.line, exc.key, exc.message) from None
    # the temporary copy is gone: the config is named by its URL (in messages, on the workers)
    return replace(cfg, source=url, sources=(url,))


def run(args: argparse.Namespace) -> int:
    try:
        import distributed  # noqa: F401
        import fsspec  # noqa: F401
        import pyarrow  # noqa: F401
    except ImportError as exc:
        _say(f"needs the 'fleet' extra ({exc.name} is missing): pip install 'clutchd[fleet]'")
        return EXIT_USAGE
    from clutchd.configload import ConfigError
    from clutchd.fleet.chain import VehicleJob
    from clutchd.fleet.rules import load_rules
    from clutchd.fleet.run import run_fleet, wall_clock, write_outputs
    from clutchd.fleet.source import SourceError, load_source

    t0 = wall_clock()
    if not args.max_gap > 0:
        _say("--max-gap must be > 0")
        return EXIT_USAGE
    if args.workers is not None and args.workers < 1:
        _say("--workers must be >= 1")
        return EXIT_USAGE
    try:
        rules = load_rules(args.rules)
        vehicles = load_source(args.source)
        configs = load_configs({v.config or args.config for v in vehicles})
    except (ConfigError, SourceError) as exc:
        _say(str(exc))
        return EXIT_USAGE
    jobs = [VehicleJob(v.vehicle_id, v.logs, configs[v.config or args.config], max_gap_s=args.max_gap,
                       log_command=not args.own_command) for v in vehicles]
    n_logs = sum(len(j.logs) for j in jobs)
    # the scheduler's and nannies' INFO lines (clutchd logs at INFO) would bury the progress
    logging.getLogger("distributed").setLevel(max(logging.WARNING, logging.getLogger().level))
    _say(f"{len(jobs)} vehicles, {n_logs} logs from {args.source}")
    try:
        with _Cluster(args) as client:
            results = run_fleet(client, jobs, progress=sys.stderr.isatty())
    except (OSError, ValueError) as exc:   # no scheduler there (or a bad address), a connection timed out or lost
        where = f"the scheduler at {args.scheduler}" if args.scheduler else "the local cluster"
        _say(f"{where}: {type(exc).__name__}: {exc}")
        return EXIT_RUNTIME
    out = Path(args.out)
    try:
        flags, sums = write_outputs(out, results, rules, wall_clock() - t0)
    except OSError as exc:
        _say(f"cannot write to {out}: {exc}")
        return EXIT_RUNTIME
    for o in (o for r in results for o in r.failures):
        _say(f"vehicle {o.vehicle_id}: log {o.log} failed: {o.reason}")
    for f in flags:
        print(f"FLAGGED {f.vehicle_id} [{f.rule}]: {f.evidence}")
    print(f"report: {out / 'fleet-report.md'}")
    print(sums.line())
    return EXIT_OK if sums.failures == 0 else EXIT_RUNTIME


class _Cluster:
    """A Client on --scheduler, or on a LocalCluster started here and closed after."""

    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.cluster = None
        self.client = None

    def __enter__(self) -> Any:
        from distributed import Client, LocalCluster

        if self.args.scheduler:
            self.client = Client(self.args.scheduler, timeout=CONNECT_TIMEOUT)
        else:
            n = self.args.workers or len(os.sched_getaffinity(0))
            # processes, one thread each: the replay is pure Python (one core per chain)
            self.cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                        dashboard_address=None, silence_logs=40)
            self.client = Client(self.cluster)
        return self.client

    def __exit__(self, *exc: Any) -> None:
        if self.client is not None:
            self.client.close()
        if self.cluster is not None:
            self.cluster.close()

"""The ``clutchd calibrate`` command: logs in, ``DIR/calibration.yaml`` and ``DIR/calibration.md`` out.

The imperative shell around ``identify.identify``: it loads the base config (several
``--config`` merged, as ``run`` and ``replay`` do), reads each log through replay's
reading and decoding (``reading.read_log``), writes the overlay (only what was
identified, under the config's own keys) to a temporary file beside it, checks that the
base config (the embedded default without --config) plus the overlay loads, and only then
renames it to calibration.yaml (an overlay that does not load is never left there); then
the report, as atomically (and PNGs with the plot extra). A log it cannot use is one line
on stderr and a line in the report, never a traceback; with no usable log at all the
exit code is 1.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path
from typing import Any

import yaml

from clutchd import config as config_mod
from clutchd.calibrate import report
from clutchd.calibrate.identify import identify
from clutchd.calibrate.reading import LogError, read_log
from clutchd.configload import ConfigError

EXIT_OK, EXIT_RUNTIME, EXIT_USAGE = 0, 1, 2

HELP = """\
Identify a vehicle's parameters from its own logs (candump -l .log, .asc, .blf, each also
.gz), decoded through the config's DBC and mapping as `clutchd replay` decodes them:
sensor noise per speed and torque signal (sigma, white or angle-like, crank ripple), the
actuator (dead time, lag, play; needs CCU_1's target and ECA_1's measured pressure), the
pack's drag (released slip) and touch point (piston position against pressure), and a
first torque constant from open-clutch engine windows (replayed; a learned value: reported).

Writes DIR/calibration.yaml, a config overlay with only what was identified, and
DIR/calibration.md, every value with its uncertainty and the default it replaces, and
what could not be identified and why. Use the overlay after the vehicle's config:
  clutchd run --config vehicle.yaml --config DIR/calibration.yaml
"""


def add_subparser(subparsers: Any) -> argparse.ArgumentParser:
    p = subparsers.add_parser("calibrate", help="a vehicle's config overlay from its own logs",
                              description=HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("logs", nargs="+", metavar="LOG", help="candump -l .log, .asc or .blf (or .gz of one)")
    p.add_argument("--config", metavar="FILE", action="append",
                   help="the vehicle's base config; repeat to merge several (default: the embedded one)")
    p.add_argument("--out", metavar="DIR", default="clutchd-calibration", help="output folder (default: %(default)s)")
    p.add_argument("--channel", metavar="CH", help="only frames of this channel (as replay --channel)")
    p.add_argument("--plot", action="store_true", help="also write PNGs of the fits (needs the 'plot' extra)")
    p.set_defaults(func=run)
    return p


def _say(message: str) -> None:
    print(f"clutchd calibrate: {message}", file=sys.stderr)


def run(args: argparse.Namespace) -> int:
    try:
        cfg = config_mod.load(args.config)
        plan, _ = config_mod.compile(cfg)
    except ConfigError as exc:
        _say(str(exc))
        return EXIT_USAGE
    logs, described = [], []
    for path in args.logs:
        try:
            log = read_log(path, cfg, plan, args.channel)
        except LogError as exc:
            _say(str(exc))
            described.append({"path": path, "error": str(exc).split(": ", 1)[-1]})
            continue
        logs.append(log)
        described.append({"path": path, "format": log.format, "duration_s": log.duration_s})
    if not logs:
        _say("no usable log: nothing to identify")
        return EXIT_RUNTIME
    result = identify(logs, cfg, channel=args.channel)
    out = Path(args.out)
    overlay_path = out / "calibration.yaml"
    try:
        out.mkdir(parents=True, exist_ok=True)
        tree = report.overlay(result.estimates)
        header = "# clutchd calibrate: only what was identified (calibration.md says how sure, and what not)\n"
        # the overlay must load on top of the base config (a failure here is a bug of calibrate);
        # cfg.sources: the --config files, or the embedded default file without --config
        write_overlay(overlay_path, header + (yaml.safe_dump(tree, sort_keys=False) if tree else "{}\n"),
                      list(cfg.sources))
        pngs = report.plots(out, result.actuator_fits, result.touch_fits, result.drag_data) if args.plot else []
        if args.plot and not pngs:
            _say("--plot needs matplotlib: pip install 'clutchd[plot]' (the overlay and report are written)")
        md = report.markdown(result.estimates, cfg, described, list(args.config or []), pngs)
        write_atomic(out / "calibration.md", md)
    except OSError as exc:
        _say(f"cannot write to {out}: {exc}")
        return EXIT_RUNTIME
    except ConfigError as exc:
        _say(f"the overlay does not load on the base config (a bug; {overlay_path} not written): {exc}")
        return EXIT_RUNTIME
    done = [e for e in result.estimates if e.identified]
    print(f"clutchd calibrate: {len(done)} values identified, {len(result.estimates) - len(done)} not "
          f"(see {out / 'calibration.md'}); overlay {overlay_path}")
    for e in done:
        print(f"  {e.name}: {e.value:.5g} +- {e.sigma:.2g} {e.unit}")
    return EXIT_OK


def _temp_beside(path: Path) -> Path:
    """A new empty file in ``path``'s folder (so that ``os.replace`` onto ``path`` is atomic)."""
    fd, name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}-", suffix=f"{path.suffix}.tmp")
    os.close(fd)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(name, 0o666 & ~umask)      # as write_text would create it (mkstemp's is 0600)
    return Path(name)


def write_atomic(path: Path, text: str, check=None) -> None:
    """``text`` to ``path`` whole or not at all: a temporary file beside it, ``check(tmp)`` (if
    given; it raises to refuse), then renamed over it."""
    tmp = _temp_beside(path)
    try:
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        if check is not None:
            check(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_overlay(path: Path, text: str, base_sources: list[str | Path]) -> None:
    """The overlay ``text`` to ``path`` only if ``base_sources`` plus it loads (else ConfigError,
    naming ``path``, and ``path`` untouched): written beside it, checked, then renamed over it."""
    def loads(tmp: Path) -> None:
        try:
            config_mod.load([*base_sources, tmp])
        except ConfigError as exc:
            if exc.source != str(tmp):
                raise
            raise ConfigError(str(path), exc.line, exc.key, exc.message) from None

    write_atomic(path, text, loads)

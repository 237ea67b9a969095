"""Helpers of the replay tests: where the real log is, the CLI, CSV reading, format conversion."""

from __future__ import annotations

import csv
from pathlib import Path

import can

from clutchd import cli

REPO = Path(__file__).resolve().parents[2]
REAL = (REPO / ".." / "shared" / "data" / "real").resolve()
RAV4_LOG = REAL / "rav4-2017-example1.log"
TOYOTA_DBCS = ("_toyota_2017.dbc", "_toyota_adas_standard.dbc", "toyota_new_mc_pt.dbc")


def run_cli(*argv: str | Path) -> int:
    return cli.main(["replay", *map(str, argv)])


def read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def convert(src: Path, dst: Path) -> Path:
    """``src`` rewritten by python-can's own writer for ``dst``'s suffix (as can.logconvert does)."""
    with can.LogReader(str(src)) as reader, can.Logger(str(dst)) as writer:
        for msg in reader:
            writer.on_message_received(msg)
    return dst

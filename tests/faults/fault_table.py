"""Rows of the README's fault table, recorded by the tests from what they measured."""

from __future__ import annotations

from dataclasses import dataclass

# README order
ORDER = ("down", "bus_off", "enobufs", "recv_raise", "recv_raise_notifier", "dead", "other_sender",
         "bad_frames", "request", "late_tick", "sigstop", "kill9_save", "bad_state_file", "soak")


@dataclass
class Row:
    fault: str
    injected: int
    survived: int
    to_fallback: str      # ticks, or a reason why not
    to_recovery: str      # ticks
    counted: str


ROWS: dict[str, Row] = {}


def record(key: str, row: Row) -> None:
    ROWS[key] = row


def ticks(values) -> str:
    """'a..b' (or 'a') of the measured tick counts; '-' if none."""
    values = [v for v in values if v is not None]
    if not values:
        return "-"
    lo, hi = min(values), max(values)
    return f"{lo}" if lo == hi else f"{lo}..{hi}"


def markdown() -> str:
    lines = ["| fault | injected | survived without loss of control | ticks to fallback | "
             "ticks to recovery | counted |",
             "|---|---|---|---|---|---|"]
    for key in sorted(ROWS, key=lambda k: ORDER.index(k) if k in ORDER else len(ORDER)):
        r = ROWS[key]
        lines.append(f"| {r.fault} | {r.injected} | {r.survived}/{r.injected} | {r.to_fallback} | "
                     f"{r.to_recovery} | {r.counted} |")
    return "\n".join(lines)

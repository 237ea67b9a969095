"""A log's mapped inputs as time series at their own frames, decoded exactly as replay decodes them.

The reading is replay's: ``logio.iter_frames`` (candump, ASC, BLF and their ``.gz``), the
frames replay uses (``replay.used_keys``: the mapped inputs' and the CCU_1 frame of
``target_pressure``, ``replay.applied_pressure_tap``), and the live parser
(``bus.parser.InputParser``) over the config's compiled plan, with its E2E, range and
validity rules. Calibration needs each signal at the instant its ECU sampled it, not
sampled and held (or extrapolated) at the control ticks: a tick's sample of a 10 ms frame
repeats or skips frames as the ECU clocks slide, which changes a noise's sigma and its
autocorrelation. So the parser's snapshot is taken at each frame's own timestamp, right
after the frame (a continuous input is then its frame's value, not moved), and only the
inputs that frame carries are kept.

    Series.t_s      s     the frame's timestamp, from the log's first used frame
    Series.value          the input in clutchd's internal unit (rad/s, Nm, bar, mm, degC)
    Series.step           the bus resolution in that unit (the DBC scale x the mapping factor)

A log that cannot be read, or holds none of the mapped frames, raises ``LogError`` with
the file and the reason; bad lines and frames are counted (``LogData.read``) as replay does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from clutchd import config as config_mod
from clutchd import logio
from clutchd import replay
from clutchd.bus.codec import load_database
from clutchd.bus.parser import InputParser
from clutchd.config import Config
from clutchd.core.types import TickInputs

APPLIED = "applied_target_pressure_bar"   # CCU_1's target pressure found in the log


class LogError(ValueError):
    """A log calibration cannot use; ``str()`` names the file and the reason."""


@dataclass(frozen=True)
class Series:
    """One input at the frames that carried it (module docstring: names and units)."""

    t_s: np.ndarray
    value: np.ndarray
    step: float

    def __len__(self) -> int:
        return len(self.t_s)

    def at(self, t_s: np.ndarray) -> np.ndarray:
        """The latest value at or before each of ``t_s`` (NaN before the first frame)."""
        i = np.searchsorted(self.t_s, t_s, side="right") - 1
        out = np.where(i >= 0, self.value[np.clip(i, 0, None)], np.nan) if len(self) else np.full(len(t_s), np.nan)
        return out


@dataclass
class LogData:
    """The usable content of one log: every mapped input that it carries, as a Series."""

    path: str
    format: str
    duration_s: float
    series: dict[str, Series]
    read: dict[str, Any] = field(default_factory=dict)

    def has(self, attr: str, min_frames: int = 2) -> bool:
        s = self.series.get(attr)
        return s is not None and int(np.isfinite(s.value).sum()) >= min_frames


def _steps(cfg: Config, plan: Any, tap: Any) -> dict[str, float]:
    """The bus resolution of each input in its internal unit (DBC scale x mapping factor)."""
    db, _ = load_database(config_mod.resolve_dbc_paths(cfg), cfg.dbc.strict)
    scale = {(m.name, s.name): abs(s.scale) for m in db.messages for s in m.signals}
    full = tap.extend(plan) if tap is not None else plan
    out = {}
    for route in full.inputs:
        frame_idx, value_idx = route.sources[0]
        rx = full.rx_frames[frame_idx]
        out[route.attr] = scale.get((rx.name, rx.codec.names[value_idx]), 0.0) * abs(route.factor)
    return out


def read_log(path: str | Path, cfg: Config, plan: Any = None, channel: str | None = None) -> LogData:
    """Every mapped input of ``path`` at its frames (module docstring); raises LogError."""
    if plan is None:
        plan, _ = config_mod.compile(cfg)
    tap = replay.applied_pressure_tap(cfg, plan)
    full = tap.extend(plan) if tap is not None else plan
    wanted = replay.used_keys(plan, tap)
    frames, report = logio.iter_frames(path, wanted, channel)
    if report.unreadable:
        raise LogError(f"{path}: {report.unreadable}")
    if not frames:
        raise LogError(f"{path}: none of the mapped frames ({', '.join(f.name for f in full.rx_frames)}) "
                       f"is in the log" + (f" on channel {channel}" if channel else ""))
    parser = InputParser(full, cfg.validity)
    by_key: dict[int, list[str]] = {}
    for route in full.inputs:
        for frame_idx, _ in route.sources:
            key = full.rx_frames[frame_idx].key
            by_key.setdefault(key, [])
            if route.attr not in by_key[key]:
                by_key[key].append(route.attr)
    t_cols: dict[str, list[float]] = {a: [] for attrs in by_key.values() for a in attrs}
    v_cols: dict[str, list[float]] = {a: [] for a in t_cols}
    inp = TickInputs()
    t0 = frames[0][0]
    update, snapshot = parser.update, parser.snapshot
    for t_abs, key, data in frames:
        t_s = t_abs - t0
        before = parser.rejected
        update(t_s, key, data)
        attrs = by_key.get(key)
        if not attrs or parser.rejected != before:
            continue
        snapshot(t_s, inp)
        for attr in attrs:
            value = getattr(inp, attr)
            if value == value:
                t_cols[attr].append(t_s)
                v_cols[attr].append(value)
    steps = _steps(cfg, plan, tap)
    series = {a: Series(np.asarray(t_cols[a]), np.asarray(v_cols[a]), steps.get(a, 0.0))
              for a in t_cols if t_cols[a]}
    if not series:
        raise LogError(f"{path}: no frame of the mapped inputs passed the parser's checks "
                       f"(E2E, length, range): {parser.counters()}")
    duration_s = frames[-1][0] - t0
    if not math.isfinite(duration_s) or duration_s <= 0.0:
        raise LogError(f"{path}: its frames span no time")
    return LogData(str(path), report.format or "?", duration_s, series,
                   {"frames": len(frames), **{k: v for k, v in parser.counters().items() if v}})

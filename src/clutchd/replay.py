"""``clutchd replay``: CAN logs -> the live code path on the log's own timeline -> CSV + summary.

Time comes from the log. Frame times become integer microseconds after the
first frame replay uses (every format the readers know stores microseconds),
so the same log as candump, ASC or BLF gives the same ticks and the same CSV.
Fixed-step ticks of ``loop.period_s`` are laid on that timeline from the first
frame to the last; each tick sees, per signal, the latest frame received
before it, through ``Pipeline`` (parser -> controller -> gate), i.e. with the
same freshness, E2E and validity rules as live:

    for each frame, in file order:
        run every tick at or before the frame        Pipeline.step(t_tick)
        feed the frame                               Pipeline.update(t_frame, id, data)
    run the ticks up to and including the last frame

A frame stamped at a tick's very instant is seen by the next tick, as live: the
tick scheduled at t runs once t has passed, on what had arrived by then (and a
command stamped at a tick's instant was computed from that tick's samples).

Open loop. The clutch in the log was driven by whatever target pressure was on
the bus. When the log holds the frame of clutchd's ``target_pressure`` output
(CCU_1), that pressure is the ``p_t`` the adapters learn from
(``TickInputs.applied_target_pressure_bar``): CCU_1 becomes one more received
frame of the Pipeline's parser (same E2E, freshness and validity rules,
``AppliedPressureTap``), taken, like every frame, only at ticks after its
timestamp.
clutchd's own command is computed and written beside it (``target_pressure``);
without CCU_1, clutchd's own command is the one used (``applied_pressure`` then
equals it). Once the log has carried CCU_1, a tick without a fresh valid one is a
command that did not reach the clutch, as live when clutchd's sends fail: the
actuator acted on its own timeout, and nothing is learned then nor for
``control.tptm.command_holdoff_s`` after (the Controller's rule, module doc there).

Timestamps that cannot be right. A frame more than ``max_gap_s`` away from the
timeline is held until the next frame decides: if that one follows it, the log
has a gap (the ticks inside it are skipped, listed in the summary); if not, the
held frame's timestamp is corrupt and it is dropped (counted). Frames older than
the last tick (time going backwards) are fed as they come and counted.

Processes. On a long log with a core to spare (``use_helpers``) the tick's two
halves run in two processes (``_replay_in_stages``): a forked child reads the
log and runs the timeline and the parser (``Pipeline.sample``), this process
runs the control core and the gate (``Pipeline.control``) on the inputs the
child sampled, sent over in batches, and a third formats the CSV
(``CsvSink``). The same ticks in the same order: the same CSV, byte for byte.

Several logs in one call are one vehicle history by default: each log is one
run of the daemon, starting from the learned values the previous one ended with
(``--independent``: each from the same start, in parallel processes).

Outputs per log in ``--out``: ``<log>.csv`` (one row per tick, SI units + bar,
``CSV_COLUMNS``), ``<log>.summary.json`` (also printed, shorter), and with
``--plot`` ``<log>.png``. A value that cannot be known is an empty field, never
"nan": an input the log does not carry (unmapped, never received, stale or
invalid at that tick) and an estimate that needs such an input
(``OUTPUT_NEEDS``), e.g. the slip state without the motor speed.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import math
import multiprocessing
import operator
import os
import pickle
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Literal, TextIO

from clutchd import config as config_mod
from clutchd import logio, persist
from clutchd.bus.codec import EXTENDED_FLAG, load_database
from clutchd.bus.dbcmap import INPUTS, FrameConfig, InputRoute, MappingError, Plan, TxFrame, _rx_frame
from clutchd.bus.parser import ValidityParams
from clutchd.config import Config
from clutchd.configload import ConfigError
from clutchd.core.learned import LearnedState
from clutchd.core.types import NAN, TickInputs, TickOutputs
from clutchd.pipeline import Pipeline

EXIT_OK, EXIT_RUNTIME, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130
US_PER_S = 1_000_000
DEFAULT_MAX_GAP_S = 5.0
MAX_SPANS = 1000               # invalid spans kept per log (all are counted)
MAX_LISTED = 20                # gaps / dropped timestamps listed per log
ROWS_PER_WRITE = 4096
TICKS_PER_BATCH = 4096         # ticks per message from the frontend process (replay_log with helpers)
FORK = "fork"                  # the start method the frontend process needs (it inherits the plan)
PIPE_BYTES = 1 << 20           # pipe buffer from the frontend process (Linux's default maximum)
PROGRESS_INTERVAL_S = 0.1
# below this (~4 min of log) the helper processes and use_helpers' CPU sample cost more than they save
PARALLEL_MIN_BYTES = 8 << 20
IDLE_SAMPLE_S = 0.2            # how long use_helpers watches the CPUs
HELPERS_MIN_IDLE_CORES = 1.5   # idle CPUs that make room for the replay and its helpers
_PENDING = -(1 << 62)          # "next tick" while a far-away frame waits for its successor
APPLIED_OUTPUT = "target_pressure"

# (CSV column, TickOutputs attribute, unit); the first ones in the order issue 6 lists them
OUTPUT_COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("est_clutch_torque", "est_clutch_torque_nm", "Nm"),
    ("est_eng_torque", "est_eng_torque_nm", "Nm"),
    ("slip_engaged", "slip_engaged", "0/1"),
    ("engagement", "engagement_count", "count"),
    ("slope_gain", "slope_gain", "1"),
    ("parallel_shift", "parallel_shift_bar", "bar"),
    ("torque_constant", "torque_constant", "1"),
    ("target_pressure", "target_pressure_bar", "bar"),
)
# after them: applied_pressure, ctrl_mode, inputs_valid, then these and the inputs
EXTRA_OUTPUT_COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("target_current", "target_current_ma", "mA"),
    ("adapt_active", "adapt_active", "0/1"),
    ("periods", "period_count", "count"),
)
# An estimate is empty at a tick where an input it is computed from is missing:
# the observer needs w_e and T_e_nom (W8-W9), the slip state needs w_e - w_m (W14).
OUTPUT_NEEDS: dict[str, tuple[str, ...]] = {
    "est_clutch_torque": ("eng_speed", "eng_torque_nom"),
    "est_eng_torque": ("eng_torque_nom",),
    "slip_engaged": ("eng_speed", "mot_speed"),
}
# never empty, always whole numbers (formatting them as such is faster)
INTEGER_COLUMNS = frozenset(("engagement", "ctrl_mode", "inputs_valid", "adapt_active", "periods",
                             "request_valid"))
_INPUT_UNITS = {"rad_s": "rad/s", "nm": "Nm", "bar": "bar", "mm": "mm", "degc": "degC", "ma": "mA"}


def _input_columns() -> tuple[tuple[str, str, str], ...]:
    """(logical input, TickInputs attribute, unit) of every input, in TickInputs order."""
    out = []
    for name, (attr, _) in INPUTS.items():
        suffix = attr[len(name) + 1:]
        out.append((name, attr, _INPUT_UNITS.get(suffix, "1")))
    return tuple(out)


INPUT_COLUMNS = _input_columns()
CSV_COLUMNS: tuple[str, ...] = (
    ("t",) + tuple(c for c, _, _ in OUTPUT_COLUMNS) + ("applied_pressure", "ctrl_mode", "inputs_valid")
    + tuple(c for c, _, _ in EXTRA_OUTPUT_COLUMNS) + ("request_valid",) + tuple(c for c, _, _ in INPUT_COLUMNS))
# t to the microsecond, whole numbers as such, the rest with 10 significant digits
ROW_FORMAT = "%.6f," + ",".join("%d" if c in INTEGER_COLUMNS else "%.10g" for c in CSV_COLUMNS[1:]) + "\n"
CSV_UNITS: dict[str, str] = {
    "t": "s", **{c: u for c, _, u in OUTPUT_COLUMNS}, "applied_pressure": "bar", "ctrl_mode": "0-3",
    "inputs_valid": "0/1", **{c: u for c, _, u in EXTRA_OUTPUT_COLUMNS}, "request_valid": "0/1",
    **{c: u for c, _, u in INPUT_COLUMNS}}


# ------------------------------------------------------------------ the applied target pressure


class AppliedPressureTap:
    """The target pressure found in the log (CCU_1), read with the live parser's rules.

    The TX frame that carries ``target_pressure`` becomes one more received frame
    of the replay's plan (``extend``), routed into
    ``TickInputs.applied_target_pressure_bar``: the Pipeline's own parser decodes
    it and its snapshot samples it with the same E2E, freshness
    (``mapping.frames.<F>.timeout_s`` or ``validity.timeout_periods`` x its cycle
    time, else x ``loop.period_s``) and leaky bucket as every input. Its counters
    are reported apart (``applied:``), its frame is not one of the mapped inputs.
    """

    def __init__(self, tx: TxFrame, message: Any, frame_cfg: FrameConfig | None,
                 validity: ValidityParams, period_s: float) -> None:
        route = next(r for r in tx.outputs if r.name == APPLIED_OUTPUT)
        names = [tx.codec.names[route.index]]
        # a command is held between frames, never extrapolated
        held = {"extrapolated": (), "extrapolate_max_periods": 0.0}
        try:
            self.rx = _rx_frame(message, names, frame_cfg, **held)
        except MappingError:   # no cycle time in the DBC: clutchd sends it every tick
            frame_cfg = replace(frame_cfg or FrameConfig(), timeout_s=validity.timeout_periods * period_s)
            self.rx = _rx_frame(message, names, frame_cfg, **held)
        # internal = factor * bus + offset, the inverse of the packer's bus = (internal - offset) / factor
        self._factor, self._offset = route.factor, route.offset
        self.key = tx.key
        self.name = tx.name

    def extend(self, plan: Plan) -> Plan:
        """``plan`` with this frame received and routed into the applied target pressure."""
        applied = InputRoute(name="applied_target_pressure", attr="applied_target_pressure_bar",
                             sources=((len(plan.rx_frames), 0),), factor=self._factor, offset=self._offset,
                             required=False, request=False)
        return replace(plan, rx_frames=plan.rx_frames + (self.rx,), inputs=plan.inputs + (applied,))


def applied_pressure_tap(cfg: Config, plan: Plan) -> AppliedPressureTap | None:
    """The tap for the frame of ``target_pressure`` when the mapping sends it, else None."""
    for tx in plan.tx_frames:
        if any(r.name == APPLIED_OUTPUT for r in tx.outputs):
            db, _ = load_database(config_mod.resolve_dbc_paths(cfg), cfg.dbc.strict)
            message = next(m for m in db.messages if m.name == tx.name)
            return AppliedPressureTap(tx, message, cfg.mapping.frames.get(tx.name), cfg.validity,
                                      cfg.loop.period_s)
    return None


# ------------------------------------------------------------------ the CSV


# The summary's keys in the order it is written (Replayer.summary)
SUMMARY_KEYS = ("ticks", "first_tick_s", "last_tick_s", "duration_s", "log_start_s", "engagements", "periods",
                "learned_start", "learned_final", "frames_received", "applied_pressure_frames", "counters",
                "gate", "invalid_spans", "late_frames", "max_late_s", "gaps", "bad_timestamps")

# One tick as the replay hands it over: its CSV_COLUMNS values in that order.
Row = tuple[float | int | bool, ...]


def _row_function() -> Callable[[float, TickOutputs, TickInputs, float], Row]:
    """``row(t_s, out, inp, applied_pressure_bar)``: a tick's CSV_COLUMNS values, generated
    from the column tables as one tuple of attribute reads (a third of the time of
    attrgetters and unpacking, once per tick); the source holds only attribute names of
    TickOutputs / TickInputs."""
    values = (["t_s"] + [f"out.{a}" for _, a, _ in OUTPUT_COLUMNS]
              + ["applied", "out.ctrl_mode", "inp.measurements_valid"]
              + [f"out.{a}" for _, a, _ in EXTRA_OUTPUT_COLUMNS] + ["inp.request_valid"]
              + [f"inp.{a}" for _, a, _ in INPUT_COLUMNS])
    assert len(values) == len(CSV_COLUMNS)
    namespace: dict[str, Any] = {}
    exec(compile(f"def row(t_s, out, inp, applied):\n    return ({', '.join(values)})\n", "<replay row>", "exec"),
         namespace)
    return namespace["row"]


_row = _row_function()


def _input_codec() -> tuple[Callable[[TickInputs], tuple[Any, ...]], Callable[[TickInputs, tuple[Any, ...]], None]]:
    """``pack(inp)``: every TickInputs field in a tuple (``t_s`` first); ``load(inp, values)``:
    back into ``inp``. How a tick's sampled inputs cross from the frontend process to the
    control process (``replay_log`` with helpers); generated as one tuple of attribute reads
    and one unpacking into attributes; the source holds only TickInputs field names."""
    names = [f"inp.{f.name}" for f in fields(TickInputs)]
    assert names[0] == "inp.t_s"
    namespace: dict[str, Any] = {}
    exec(compile(f"def pack(inp):\n    return ({', '.join(names)},)\n"
                 f"def load(inp, values):\n    {', '.join(names)}, = values\n", "<replay inputs>", "exec"),
         namespace)
    return namespace["pack"], namespace["load"]


_pack_inputs, _load_inputs = _input_codec()


def _needs_indices() -> tuple[tuple[int, ...], tuple[tuple[int, tuple[int, ...]], ...]]:
    """Row indices: (every input some estimate needs, ((estimate, its inputs), ...))."""
    column = {name: i for i, name in enumerate(CSV_COLUMNS)}
    needs = tuple((column[o], tuple(column[i] for i in ins)) for o, ins in OUTPUT_NEEDS.items())
    return tuple(sorted({i for _, ins in needs for i in ins})), needs


_NEEDED, _NEEDS = _needs_indices()
# the first once more: itemgetter returns a tuple only for two or more (a repeat changes no NaN test)
_needed_values = operator.itemgetter(*_NEEDED, _NEEDED[0])


def format_rows(rows: Sequence[Row]) -> str:
    """CSV text of ``rows``: an estimate whose inputs are missing (OUTPUT_NEEDS) and every
    NaN become empty fields."""
    lines = []
    append = lines.append
    for row in rows:
        # NaN if a needed input is NaN (or if +inf meets -inf: the check then finds nothing)
        total = sum(_needed_values(row))
        if total != total:
            cells = list(row)
            for o, needed in _NEEDS:
                if any(row[i] != row[i] for i in needed):
                    cells[o] = NAN
            row = tuple(cells)
        append(ROW_FORMAT % row)
    return "".join(lines).replace("nan", "")


class CsvSink:
    """The CSV of one replay: one row per tick, formatted and written ROWS_PER_WRITE at a time.

    ``format_rows`` runs here or, with ``in_child``, in a second process that
    gets the rows pickled: formatting ~30 numbers per tick is a large share of
    what replay adds to the core, and on a long log it then runs beside the
    replay. Both ways write the same bytes.
    """

    def __init__(self, path: str | Path, in_child: bool = False) -> None:
        self._rows: list[Row] = []
        self._file: TextIO | None = None
        self._child = None
        header = ",".join(CSV_COLUMNS) + "\n"
        if in_child:
            context = multiprocessing.get_context(
                "fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn")
            receiver, self._conn = context.Pipe(duplex=False)
            self._child = context.Process(target=_csv_child, args=(receiver, str(path), header), daemon=True)
            self._child.start()
            receiver.close()
        else:
            self._file = open(path, "w", newline="", encoding="ascii")  # noqa: SIM115 - closed in close()
            self._file.write(header)

    def add(self, row: Row) -> None:
        self._rows.append(row)
        if len(self._rows) >= ROWS_PER_WRITE:
            self.flush()

    def flush(self) -> None:
        if not self._rows:
            return
        if self._child is not None:
            try:
                self._conn.send_bytes(pickle.dumps(self._rows, pickle.HIGHEST_PROTOCOL))
            except OSError as exc:     # BrokenPipeError: it could not write and stopped
                raise OSError(f"the CSV writing process stopped ({exc})") from None
        else:
            self._file.write(format_rows(self._rows))
        self._rows = []

    def close(self) -> None:
        self.flush()
        if self._child is not None:
            self._conn.send_bytes(b"")
            self._conn.close()
            self._child.join()
            if self._child.exitcode:
                raise OSError(f"the CSV writing process failed (exit code {self._child.exitcode})")
        else:
            self._file.close()


def _csv_child(receiver: Any, path: str, header: str) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)   # Ctrl-C is the parent's: it sends what it has
    with open(path, "w", newline="", encoding="ascii") as f:
        f.write(header)
        while True:
            try:
                rows = pickle.loads(receiver.recv_bytes())
            except (EOFError, OSError, pickle.UnpicklingError, ValueError):
                break   # the end (b"" does not unpickle), or a send cut short by Ctrl-C
            f.write(format_rows(rows))


# ------------------------------------------------------------------ the replay core


@dataclass
class Spans:
    """Runs of ticks where a flag was False, as [first tick, last tick] in s; the first MAX_SPANS kept."""

    dt_s: float
    spans: list[list[float]] = field(default_factory=list)
    count: int = 0
    total_s: float = 0.0
    _start_s: float | None = None

    def update(self, ok: bool, t_s: float) -> None:
        """The flag changed to ``ok`` at the tick ``t_s``."""
        if ok:
            if self._start_s is not None:
                self._close(t_s - self.dt_s)
        elif self._start_s is None:
            self._start_s = t_s

    def finish(self, last_tick_s: float) -> None:
        if self._start_s is not None:
            self._close(last_tick_s)

    def _close(self, end_s: float) -> None:
        start_s, self._start_s = self._start_s, None
        self.count += 1
        self.total_s += end_s - start_s + self.dt_s     # each tick stands for one period
        if len(self.spans) < MAX_SPANS:
            self.spans.append([round(start_s, 6), round(end_s, 6)])

    def to_dict(self, last_tick_s: float | None = None) -> dict[str, Any]:
        """The spans; one still open is reported closed at ``last_tick_s`` (if given)."""
        if self._start_s is not None and last_tick_s is not None:
            closed = replace(self, spans=list(self.spans))
            closed.finish(last_tick_s)
            return closed.to_dict()
        return {"count": self.count, "total_s": round(self.total_s, 6), "spans": self.spans}


class Replayer:
    """Frames on their own timeline -> Pipeline ticks -> CSV rows (see the module docstring).

    ``feed(frames)`` any number of times with ``(t_s, key, data)`` in file order
    (frames of keys the plan does not use should be filtered out beforehand:
    they would be counted as unknown by the parser but also move the timeline),
    then ``finish()``. ``tick_origin_s``: the time of tick 0 (default: the first
    frame's). ``csv``: where the rows go, or None.
    ``on_tick(t_s, inputs, outputs)`` after every tick (both objects are reused).

    A tick has two halves (``Pipeline.sample`` and ``Pipeline.control``): the frontend
    (timeline, parser, validity spans) and ``control`` (core, gate, CSV row, hook).
    ``forward(t_s, inputs)``, if given, takes each sampled tick instead of ``control``:
    ``replay_log`` with helpers runs the frontend in a process of its own and hands the
    ticks to ``control_batch`` of a second Replayer that never sees a frame.
    """

    def __init__(self, cfg: Config, plan: Plan, learned: LearnedState | None = None,
                 tap: AppliedPressureTap | None = None, csv: CsvSink | None = None,
                 tick_origin_s: float | None = None, max_gap_s: float = DEFAULT_MAX_GAP_S,
                 on_tick: Callable[[float, TickInputs, TickOutputs], None] | None = None,
                 forward: Callable[[float, TickInputs], None] | None = None) -> None:
        self.pipeline = Pipeline(tap.extend(plan) if tap is not None else plan, cfg.validity, cfg.control,
                                 cfg.loop.period_s, learned)
        self.dt_s = cfg.loop.period_s
        self.dt_us = round(cfg.loop.period_s * US_PER_S)
        self.gap_us = round(max_gap_s * US_PER_S)
        self.tap = tap
        self.on_tick = on_tick
        self._csv = csv
        self._emit = forward if forward is not None else self.control
        self._origin_fixed = tick_origin_s is not None
        self.origin_s: float | None = tick_origin_s
        self._next_us = _PENDING     # the first frame waits for the second one (timestamp check)
        self._saved_next_us = 0
        self._pending: tuple[int, float, int, bytes] | None = None
        self._last_us = 0
        self._seen_frame = False
        self.ticks = 0
        self.first_tick_s: float | None = None
        self.last_tick_s = 0.0
        self.late_frames = 0
        self.max_late_s = 0.0
        self.gaps: list[list[float]] = []
        self.n_gaps = 0
        self.bad_timestamps: list[str] = []
        self.n_bad_timestamps = 0
        self.measurements = Spans(self.dt_s)
        self.request = Spans(self.dt_s)
        self._measurements_valid: bool | None = None   # the flags' last values (spans change there)
        self._request_valid: bool | None = None
        start = self.pipeline.learned_state()
        self.start_engagements, self.start_periods = start.engagements, start.n_periods
        self.learned_start = start

    # ---------------------------------------------------------------- frames

    def feed(self, frames: Iterable[logio.Frame]) -> None:
        """Take frames in file order; run the ticks their times pass."""
        update = self.pipeline.parser.update   # what Pipeline.update forwards to, one call less per frame
        origin = self.origin_s
        next_us = self._next_us
        late_us = next_us - self.dt_us
        last_us = self._last_us
        for t_s, key, data in frames:
            if origin is None:
                origin = self.origin_s = t_s
            t_us = round((t_s - origin) * US_PER_S)
            if t_us >= next_us:
                # ticks are due, or a timestamp needs a closer look (rare: once per tick)
                self._next_us = next_us
                t_us = self._advance(t_us, t_s, key, data)
                origin, next_us = self.origin_s, self._next_us
                late_us = next_us - self.dt_us
                if t_us is None:
                    continue
            elif t_us < late_us:
                self._late(t_us, next_us)
            update(t_us / US_PER_S, key, data)
            if t_us > last_us:
                last_us = t_us
        self._next_us = next_us
        self._last_us = max(last_us, self._last_us)

    def _advance(self, t_us: int, t_s: float, key: int, data: bytes) -> int | None:
        """Resolve a held frame, hold this one if it is far away, else run the ticks before it.

        Returns this frame's time (the origin may have moved), or None if it is held.
        """
        if self._pending is not None:
            t_us = self._resolve_pending(t_us, t_s)
        if not self._seen_frame or t_us - self._next_us > self.gap_us:
            # the first frame, or one far after the last: the next frame decides
            self._seen_frame = True
            self._pending = (t_us, t_s, key, data)
            self._saved_next_us = self._next_us
            self._next_us = _PENDING
            return None
        self._run_ticks(t_us)
        return t_us

    def _resolve_pending(self, t_us: int, t_s: float) -> int:
        """Decide about the held frame from its successor at ``t_us``; returns the successor's t_us."""
        p_us, p_s, p_key, p_data = self._pending
        self._pending = None
        self._next_us = self._saved_next_us
        first = self._saved_next_us == _PENDING
        if abs(t_us - p_us) <= self.gap_us:
            # confirmed: the log starts here, or has a gap; ticks resume at the held frame
            if first:
                # tick 0 is at the origin; a fixed origin keeps the ticks before the first frame
                self._next_us = 0 if self._origin_fixed and p_us <= self.gap_us else self._ceil_tick(p_us)
            else:
                self._gap(self._next_us, p_us)
                self._next_us = self._ceil_tick(p_us)
            self._run_ticks(p_us)               # a tick at the held frame's instant comes first
            self._use(p_us, p_key, p_data)
            return t_us
        self.n_bad_timestamps += 1
        if len(self.bad_timestamps) < MAX_LISTED:
            self.bad_timestamps.append(f"frame 0x{p_key & ~EXTENDED_FLAG:X} at {p_s!r} s is "
                                       f"{abs(t_us - p_us) / US_PER_S:.6g} s away from the next one: "
                                       f"timestamp dropped as corrupt")
        if first:
            self._seen_frame = False
            if not self._origin_fixed:
                # the dropped frame set the origin; the successor does now
                self.origin_s = t_s
                return 0
        return t_us

    def _use(self, t_us: int, key: int, data: bytes) -> None:
        self._last_us = max(self._last_us, t_us)
        self.pipeline.update(t_us / US_PER_S, key, data)

    def _ceil_tick(self, t_us: int) -> int:
        """The first tick at or after ``t_us``."""
        return -(-t_us // self.dt_us) * self.dt_us

    def _gap(self, from_us: int, to_us: int) -> None:
        self.n_gaps += 1
        if len(self.gaps) < MAX_LISTED:
            self.gaps.append([from_us / US_PER_S, to_us / US_PER_S])

    def _late(self, t_us: int, next_us: int) -> None:
        self.late_frames += 1
        self.max_late_s = max(self.max_late_s, (next_us - self.dt_us - t_us) / US_PER_S)


    # ---------------------------------------------------------------- ticks

    def _run_ticks(self, until_us: int) -> None:
        """Every tick at or before ``until_us`` (a frame at a tick's instant comes after it)."""
        next_us = self._next_us
        dt_us = self.dt_us
        while next_us <= until_us:
            self._tick(next_us)
            next_us += dt_us
        self._next_us = next_us

    def _tick(self, t_us: int) -> None:
        t_s = t_us / US_PER_S
        inp = self.pipeline.sample(t_s)
        if inp.measurements_valid is not self._measurements_valid:
            self._measurements_valid = inp.measurements_valid
            self.measurements.update(inp.measurements_valid, t_s)
        if inp.request_valid is not self._request_valid:
            self._request_valid = inp.request_valid
            self.request.update(inp.request_valid, t_s)
        if self.first_tick_s is None:
            self.first_tick_s = t_s
        self.last_tick_s = t_s
        self.ticks += 1
        self._emit(t_s, inp)

    def control(self, t_s: float, inp: TickInputs) -> None:
        """The second half of a tick, on the sampled ``inp`` (``pipeline.inputs``)."""
        out = self.pipeline.control()
        applied = inp.applied_target_pressure_bar   # NaN: none in the log (yet), clutchd's own acts
        if self._csv is not None:
            self._csv.add(_row(t_s, out, inp, applied if applied == applied else out.target_pressure_bar))
        if self.on_tick is not None:
            self.on_tick(t_s, inp, out)

    def control_batch(self, ticks: Iterable[tuple[Any, ...]]) -> None:
        """``control`` of ticks sampled elsewhere, each the ``_pack_inputs`` tuple of its inputs."""
        inp = self.pipeline.inputs
        control = self.control
        for values in ticks:
            _load_inputs(inp, values)
            control(values[0], inp)

    def finish(self, interrupted: bool = False) -> None:
        """Run the ticks up to and including the last frame (unless interrupted)."""
        if self._pending is not None:
            if self._saved_next_us == _PENDING:
                # a one-frame log: nothing contradicts its timestamp
                self._resolve_pending(self._pending[0], self._pending[1])
            else:
                # the last frame jumps far away and nothing confirms it
                p_us, p_s, p_key, _ = self._pending
                self._pending = None
                self._next_us = self._saved_next_us
                self.n_bad_timestamps += 1
                if len(self.bad_timestamps) < MAX_LISTED:
                    self.bad_timestamps.append(f"last frame 0x{p_key & ~EXTENDED_FLAG:X} at {p_s!r} s is "
                                               f"{(p_us - self._next_us) / US_PER_S:.6g} s after the "
                                               f"others: timestamp dropped as corrupt")
        if not interrupted and self._seen_frame and self._next_us != _PENDING:
            self._run_ticks(self._last_us)
        end_s = self.last_tick_s
        self.measurements.finish(end_s)
        self.request.finish(end_s)

    # ---------------------------------------------------------------- results

    def summary(self, frontend: dict[str, Any] | None = None) -> dict[str, Any]:
        """Engagements, periods, learned values, counters, spans, timeline problems.

        ``frontend``: the ``frontend_summary`` of the process that sampled the ticks, if
        not this one (this one then holds only the control half's results)."""
        front = frontend if frontend is not None else self.frontend_summary()
        learned = self.pipeline.learned_state()
        control = {
            "engagements": learned.engagements - self.start_engagements,
            "periods": learned.n_periods - self.start_periods,
            "learned_start": self.learned_start.to_dict(),
            "learned_final": learned.to_dict(),
            "gate": {k: v for k, v in self.pipeline.gate.counters.items() if v},
        }
        return {k: control[k] if k in control else front[k] for k in SUMMARY_KEYS}

    def frontend_summary(self) -> dict[str, Any]:
        """The summary's part the frontend knows: ticks, frames, counters, spans, timeline
        (a span still open is reported up to the last tick)."""
        parser = self.pipeline.parser
        all_counters = parser.counters()
        # the applied-pressure frame's own counters apart, as "applied:<FRAME>.<counter>"
        tap_prefix = f"{self.tap.name}." if self.tap is not None else None
        applied = {k: v for k, v in all_counters.items() if tap_prefix is not None and k.startswith(tap_prefix)}
        counters = {k: v for k, v in all_counters.items()
                    if v and not k.endswith(".received") and k not in applied}
        received = {k[: -len(".received")]: v for k, v in all_counters.items()
                    if k.endswith(".received") and k not in applied}
        counters.update({f"applied:{k}": v for k, v in applied.items() if v and not k.endswith(".received")})
        duration_s = (self.last_tick_s - self.first_tick_s) if self.first_tick_s is not None else 0.0
        return {
            "ticks": self.ticks,
            "first_tick_s": self.first_tick_s, "last_tick_s": self.last_tick_s,
            "duration_s": round(duration_s, 6),
            "log_start_s": self.origin_s,
            "frames_received": received,
            "applied_pressure_frames": applied.get(f"{self.tap.name}.received", 0) if self.tap is not None else 0,
            "counters": counters,
            "invalid_spans": {"measurements": self.measurements.to_dict(self.last_tick_s),
                              "request": self.request.to_dict(self.last_tick_s)},
            "late_frames": self.late_frames, "max_late_s": round(self.max_late_s, 6),
            "gaps": {"count": self.n_gaps, "list": self.gaps},
            "bad_timestamps": {"count": self.n_bad_timestamps, "list": self.bad_timestamps},
        }


def replay_frames(frames: Iterable[tuple[float, int, bytes]], cfg: Config, plan: Plan | None = None,
                  learned: LearnedState | None = None, csv_path: str | Path | None = None,
                  on_tick: Callable[[float, TickInputs, TickOutputs], None] | None = None,
                  tick_origin_s: float | None = None, max_gap_s: float = DEFAULT_MAX_GAP_S,
                  log_command: bool = True) -> tuple[Replayer, dict[str, Any]]:
    """Replay ``(t_s, key, data)`` frames (a recording, a log read by ``logio``) through the Pipeline.

    The hook for tests and the demo. Frames of keys the plan does not use are
    counted and dropped (as ``logio`` does), so they do not move the timeline.
    ``log_command=False``: the log's CCU_1 is ignored, the adapters learn from
    clutchd's own command (``--own-command``). Returns the finished ``Replayer``
    (its ``pipeline.learned_state()``) and its summary.

    A closed-loop run of clutchd on the simulated clock (``hil.closed_loop``,
    its frames recorded) is reproduced tick for tick with ``log_command=False``
    (CCU_1 on the bus is clutchd's command rounded to the signal's resolution,
    the run learned from the unrounded one) and ``tick_origin_s`` = the run's
    first tick minus 1 us: there a frame stamped at a tick's instant reaches
    the daemon at the next tick (``tests/replay/test_replay_closed_loop.py``).
    """
    if plan is None:
        plan, _ = config_mod.compile(cfg)
    tap = applied_pressure_tap(cfg, plan) if log_command else None
    wanted = used_keys(plan, tap)
    unknown: dict[int, int] = {}

    def known(batch: Iterable[tuple[float, int, bytes]]) -> Iterator[tuple[float, int, bytes]]:
        for frame in batch:
            if frame[1] in wanted:
                yield frame
            else:
                unknown[frame[1]] = unknown.get(frame[1], 0) + 1

    csv = CsvSink(csv_path) if csv_path is not None else None
    try:
        replayer = Replayer(cfg, plan, learned, tap, csv, tick_origin_s, max_gap_s, on_tick)
        replayer.feed(known(frames))
        replayer.finish()
    finally:
        if csv is not None:
            csv.close()
    summary = replayer.summary()
    summary["unknown_id_frames"] = sum(unknown.values())
    return replayer, summary


def used_keys(plan: Plan, tap: AppliedPressureTap | None) -> frozenset[int]:
    """The frame keys replay feeds: the mapped inputs' frames and the applied-pressure frame."""
    return frozenset([f.key for f in plan.rx_frames] + ([tap.key] if tap is not None else []))


# ------------------------------------------------------------------ one log file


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


@dataclass
class LogResult:
    path: str
    summary: dict[str, Any]
    learned: LearnedState
    interrupted: bool = False
    replayed: bool = True          # the log was readable and gave at least one tick
    channel: str | None = None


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
                try:
                    for batch in logio.read_log(path, used_keys(plan, tap), options.channel, report,
                                                options.engine):
                        replayer.feed(batch)
                        progress.update(report.bytes_read, report.bytes_total, replayer.last_tick_s)
                except KeyboardInterrupt:
                    interrupted = True
                replayer.finish(interrupted)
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
                        forward=lambda t_s, inp: append(_pack_inputs(inp)))
    try:
        for batch in logio.read_log(path, used_keys(plan, tap), options.channel, report, options.engine):
            frontend.feed(batch)
            if len(ticks) >= TICKS_PER_BATCH:
                sender.send(("ticks", ticks, frontend.frontend_summary(), report))
                ticks.clear()
        frontend.finish()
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


def missing_inputs(plan: Plan, summary: dict[str, Any]) -> dict[str, list[str]]:
    """Inputs the CSV leaves empty all through: unmapped, or mapped to a frame never received."""
    received = summary["frames_received"]
    never = []
    for route in plan.inputs:
        frames = {plan.rx_frames[i].name for i, _ in route.sources}
        if any(received.get(name, 0) == 0 for name in frames):
            never.append(route.name)
    missing = set(plan.unmapped_inputs) | set(never)
    outputs = [o for o, ins in OUTPUT_NEEDS.items() if missing & set(ins)]
    return {"unmapped": list(plan.unmapped_inputs), "never_received": never, "outputs_left_empty": outputs}


# ------------------------------------------------------------------ plots


def plot_csv(csv_path: Path, png_path: Path, title: str) -> str:
    """A PNG of a replay CSV (speeds, torques, pressures, learned values); the file, or a hint."""
    try:
        import matplotlib
    except ImportError:
        return "not written: --plot needs matplotlib (pip install 'clutchd[plot]')"
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    wanted = ("t", "eng_speed", "mot_speed", "eng_torque_nom", "est_eng_torque", "est_clutch_torque",
              "clutch_torque_req", "target_pressure", "applied_pressure", "slope_gain", "parallel_shift",
              "torque_constant")
    with open(csv_path, encoding="ascii") as f:
        header = f.readline().rstrip("\n").split(",")
        index = [header.index(c) for c in wanted]
        columns: list[list[float]] = [[] for _ in wanted]
        for line in f:
            fields = line.rstrip("\n").split(",")
            for col, i in zip(columns, index):
                value = fields[i]
                col.append(float(value) if value else math.nan)
    data = {name: np.asarray(col) for name, col in zip(wanted, columns)}
    rpm = 60.0 / (2.0 * math.pi)
    fig, axes = plt.subplots(4, 1, sharex=True, figsize=(11, 10))
    t = data["t"]
    axes[0].plot(t, data["eng_speed"] * rpm, label="engine speed")
    axes[0].plot(t, data["mot_speed"] * rpm, label="motor speed")
    axes[0].set_ylabel("rpm")
    for name, label in (("eng_torque_nom", "engine torque (ECU)"), ("est_eng_torque", "engine torque (l-corrected)"),
                        ("est_clutch_torque", "clutch torque estimate"), ("clutch_torque_req", "request")):
        axes[1].plot(t, data[name], label=label)
    axes[1].set_ylabel("Nm")
    axes[2].plot(t, data["target_pressure"], label="clutchd target")
    axes[2].plot(t, data["applied_pressure"], label="applied (log)", linestyle="--")
    axes[2].set_ylabel("bar")
    axes[3].plot(t, data["slope_gain"], label="alpha")
    axes[3].plot(t, data["parallel_shift"], label="beta [bar]")
    axes[3].plot(t, data["torque_constant"], label="l")
    axes[3].set_xlabel("t [s]")
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper right", fontsize="small")
    axes[0].set_title(f"clutchd replay: {title}")
    fig.tight_layout()
    fig.savefig(png_path, dpi=100)
    plt.close(fig)
    return str(png_path)


# ------------------------------------------------------------------ command line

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
    p.add_argument("--config", metavar="FILE", help="YAML config (default: the embedded virtual-vehicle config)")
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
                      progress=sys.stderr.isatty(), log_command=not args.own_command)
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


def print_summary(result: LogResult) -> None:
    """A few lines per log on stdout; the JSON has everything."""
    s = result.summary
    name = Path(result.path).name
    if "error" in s:
        print(f"{name}: not replayed: {s['error']}")
        return
    log = s["log"]
    if log["unreadable"]:
        print(f"{name}: not replayed: {log['unreadable']}")
        return
    speed = f", {s['speed_x_real_time']:.0f}x real time" if s.get("speed_x_real_time") else ""
    print(f"{name}: {log['format']}, {s['duration_s']:.1f} s of log, {s['ticks']} ticks in {s['wall_s']:.2f} s{speed}"
          + (" (INTERRUPTED)" if result.interrupted else ""))
    print(f"  frames: {log['records']} read, {log['frames']} used, {log['other_channel']} of other channels, "
          f"{log['unknown_id_frames']} of {len(log['unknown_ids'])} IDs not in the mapping, "
          f"{log['bad_records']} bad"
          + (f"; channels {', '.join(log['channels'])} mixed (select one with --channel)"
             if len(log["channels"]) > 1 and log["other_channel"] == 0 else ""))
    if not s["ticks"]:
        print("  nothing to replay: no frame of the mapped IDs"
              + (f" on channel {result.channel}" if result.channel else "")
              + (f" (channels in the log: {', '.join(log['channels'])})" if log["channels"] else ""))
        return
    if log["unknown_ids"]:
        top = list(log["unknown_ids"].items())[:3]
        where = "line" if "blf" not in log["format"] else "at"
        print("  IDs not in the mapping: "
              + ", ".join(f"{k} x{v['frames']} (first {where} {v['first'].rsplit(':', 1)[-1]})" for k, v in top)
              + (f", +{len(log['unknown_ids']) - 3} more in the JSON" if len(log["unknown_ids"]) > 3 else ""))
    for problem in log["problems"][:5]:
        print(f"  bad record: {problem}")
    if log["ended_early"]:
        print(f"  file ends early: {log['path']}: {log['ended_early']}")
    missing = s["missing_inputs"]
    if missing["never_received"]:
        print(f"  inputs mapped but not in this log (empty): {', '.join(missing['never_received'])}")
    if missing["outputs_left_empty"]:
        print(f"  estimates left empty for want of inputs: {', '.join(missing['outputs_left_empty'])}")
    print(f"  applied target pressure: {s['applied_pressure_source']}")
    final = s["learned_final"]
    print(f"  engagements {s['engagements']}, net-torque periods {s['periods']}; learned: alpha {final['alpha']:.4f}, "
          f"beta {final['beta_bar']:+.4f} bar, l {final['l_hat']:.4f}")
    spans = s["invalid_spans"]
    print(f"  inputs invalid {spans['measurements']['total_s']:.2f} s in {spans['measurements']['count']} spans, "
          f"request invalid {spans['request']['total_s']:.2f} s in {spans['request']['count']} spans")
    if s["counters"] or s["gate"]:
        items = list(s["counters"].items()) + [(f"gate.{k}", v) for k, v in s["gate"].items()]
        print("  counters: " + ", ".join(f"{k} {v}" for k, v in items[:12])
              + (f" (+{len(items) - 12} in the JSON)" if len(items) > 12 else ""))
    for what in ("gaps", "bad_timestamps"):
        if s[what]["count"]:
            print(f"  {what.replace('_', ' ')}: {s[what]['count']}")
    if s["late_frames"]:
        print(f"  frames older than the last tick: {s['late_frames']} (up to {s['max_late_s']:.3f} s)")
    if s.get("plot"):
        print(f"  plot: {s['plot']}")
    print(f"  -> {s['csv']}")

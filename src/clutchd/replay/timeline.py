"""The replay core: a log's frames on their own timeline -> Pipeline ticks -> CSV rows.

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
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from clutchd import config as config_mod
from clutchd import logio
from clutchd.bus.codec import EXTENDED_FLAG, load_database
from clutchd.bus.dbcmap import FrameConfig, InputRoute, MappingError, Plan, TxFrame, _rx_frame
from clutchd.bus.parser import ValidityParams
from clutchd.config import Config
from clutchd.core.learned import LearnedState
from clutchd.core.types import TickInputs, TickOutputs
from clutchd.pipeline import Pipeline
from clutchd.replay.csvsink import CsvSink, csv_row

US_PER_S = 1_000_000
DEFAULT_MAX_GAP_S = 5.0
MAX_SPANS = 1000               # invalid spans kept per log (all are counted)
MAX_LISTED = 20                # gaps / dropped timestamps listed per log
_PENDING = -(1 << 62)          # "next tick" while a far-away frame waits for its successor
APPLIED_OUTPUT = "target_pressure"

# The summary's keys in the order it is written (Replayer.summary)
SUMMARY_KEYS = ("ticks", "first_tick_s", "last_tick_s", "duration_s", "log_start_s", "engagements", "periods",
                "netorque", "learned_start", "learned_final", "frames_received", "applied_pressure_frames", "counters",
                "gate", "invalid_spans", "late_frames", "max_late_s", "gaps", "bad_timestamps")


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


# ------------------------------------------------------------------ a tick's inputs between processes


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


pack_inputs, load_inputs = _input_codec()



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
        # the plan the parser runs: the mapped inputs, and the applied pressure's frame if tapped
        self.plan = tap.extend(plan) if tap is not None else plan
        self.pipeline = Pipeline(self.plan, cfg.validity, cfg.control, cfg.loop.period_s, learned)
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
            self._csv.add(csv_row(t_s, out, inp, applied if applied == applied else out.target_pressure_bar))
        if self.on_tick is not None:
            self.on_tick(t_s, inp, out)

    def control_batch(self, ticks: Iterable[tuple[Any, ...]]) -> None:
        """``control`` of ticks sampled elsewhere, each the ``pack_inputs`` tuple of its inputs.

        Without an ``on_tick`` hook, ``control``'s body inlined (the same calls, their
        bound methods looked up once, the rows handed to the CSV at the end): per tick only
        ``Pipeline.control`` and the row are left around the core."""
        inp = self.pipeline.inputs
        if self.on_tick is not None:
            control = self.control
            for values in ticks:
                load_inputs(inp, values)
                control(values[0], inp)
            return
        step = self.pipeline.control
        if self._csv is None:
            for values in ticks:
                load_inputs(inp, values)
                step()
            return
        rows: list[tuple[Any, ...]] = []
        append = rows.append
        for values in ticks:
            load_inputs(inp, values)
            out = step()
            applied = inp.applied_target_pressure_bar   # as in ``control``
            append(csv_row(values[0], out, inp, applied if applied == applied else out.target_pressure_bar))
        self._csv.extend(rows)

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
        net = self.pipeline.controller.netorque
        control = {
            "engagements": learned.engagements - self.start_engagements,
            "periods": learned.n_periods - self.start_periods,
            # per kind of net-torque period (netorque.py): accepted, discarded by reason
            "netorque": {kind: {"accepted": n, "discarded": {r: c for r, c in net.n_discarded[kind].items() if c}}
                         for kind, n in net.n_accepted.items()},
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

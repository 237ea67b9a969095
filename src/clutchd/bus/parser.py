"""Received frames -> latest-value table -> one TickInputs sample per tick (no I/O).

After opendbc's ``CANParser``: ``update`` runs once per received frame and only
decodes the frame and updates that frame's small state (latest values, time,
E2E counter, leaky bucket, counters); ``snapshot`` runs once per control tick
and turns the table into the tick's inputs in SI units, NaN where a frame is
stale or invalid (principle 2: sample at the tick, don't compute on receive).

Per frame, in ``update``:
  wrong DLC                      drop, count ``wrong_dlc``, bad
  CRC mismatch (j1850)           drop, count ``crc_error``, bad
  counter repeats the last one   drop, count ``counter_repeat``, bad
  counter jumps (lost frames)    keep, count ``counter_jump``
  a value outside the DBC range  keep the frame, that value NaN, count
  or non-finite (float signal)   ``out_of_range`` / ``non_finite``, bad
  otherwise                      good
Leaky bucket (opendbc ``MessageState``): a bad frame adds ``bad_frame_weight``
(up to ``bucket_max``), a good one drains ``good_frame_drain``; the frame turns
invalid when the level reaches ``trip_level`` and valid again once it is down
to ``recover_level``. A few scattered bad frames therefore do not flip it, a
run does, and a run of good frames restores it.

In ``snapshot`` a frame is usable when valid and not stale: ``t - t_last <=
timeout`` with timeout = ``mapping.frames.<F>.timeout_s`` or
``timeout_periods`` x GenMsgCycleTime. ``measurements_valid``: every required
measurement input is finite; ``request_valid``: every required request input
(HCU_1) is finite. A continuous input (``mapping.inputs.<name>.extrapolate``;
dbcmap's module doc says when to turn it on) is sampled at the tick instant, not
at its frame's: linearly extrapolated from the two latest frames the ticks saw
(``_sample_at_tick``), so that speeds from ECUs on different phases are sampled
at one instant.

Plausibility of the torque request, in ``snapshot``: a request beyond
``request_torque_abs_max_nm`` is clamped to it (``request_abs``), and its
magnitude may rise by at most ``request_torque_rise_nm_s`` x the time since the
previous sample (``request_rate``); a missing request (NaN) passes as NaN and the
next one starts afresh (the feedforward's own rate limit shapes the pressure).

A frame on one of clutchd's own IDs (``plan.tx_keys``, unless also mapped as an
input) was sent by another node: the transport drops our own echoes. It is
counted (``foreign_sender``) and its time kept (``foreign_t_s``), so that the
shell can stop sending: two controllers on one bus.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable

from clutchd.bus.codec import EXTENDED_FLAG
from clutchd.bus.dbcmap import INPUTS, REQUEST_INPUTS, Plan, RxFrame
from clutchd.bus.e2e import (
    E2E_COUNTER_JUMP,
    E2E_COUNTER_REPEAT,
    E2E_CRC_ERROR,
    NO_COUNTER,
)
from clutchd.params import param, require
from clutchd.core.types import TickInputs

NAN = math.nan
STANDARD_ID_MASK = 0x7FF
# Two frames closer than this many periods (a gateway's burst, a late frame and its
# successor) give no slope: the gain ahead/span stays <= horizon / (this x period).
EXTRAPOLATE_MIN_SPAN_PERIODS = 0.5
EXTENDED_ID_MASK = 0x1FFFFFFF
# the input whose plausibility the parser checks (``_plausible_request``)
REQUEST_ATTR = "clutch_torque_req_nm"


@dataclass(frozen=True)
class ValidityParams:
    """Freshness and leaky-bucket validity of received frames (the ``validity`` section)."""

    timeout_periods: float = param(10.0, 1.0, 1000.0, "periods",
                                   doc="stale after this many GenMsgCycleTime periods")
    bad_frame_weight: int = param(2, 1, 1000, "counts", doc="bucket level added per bad frame")
    good_frame_drain: int = param(1, 1, 1000, "counts", doc="bucket level drained per good frame")
    trip_level: int = param(6, 1, 100000, "counts", doc="frame invalid at or above this level")
    recover_level: int = param(0, 0, 100000, "counts", doc="valid again at or below this level")
    bucket_max: int = param(10, 1, 100000, "counts", doc="the bucket's capacity")
    request_torque_abs_max_nm: float = param(500.0, 0.0, None, "Nm",
                                             doc="a larger |torque request| is clamped to this")
    request_torque_rise_nm_s: float = param(3000.0, 0.0, None, "Nm/s",
                                            doc="fastest rise of |torque request|; faster is limited")

    def __post_init__(self) -> None:
        require(self.recover_level < self.trip_level <= self.bucket_max,
                "validity: need recover_level < trip_level <= bucket_max")


COUNTER_NAMES = ("received", "wrong_dlc", "crc_error", "counter_repeat", "counter_jump",
                 "out_of_range", "non_finite", "invalidated")


class _FrameState:
    """Latest values and health of one received frame."""

    __slots__ = ("frame", "length", "decode", "protection", "counter_index", "crc_index", "checked",
                 "timeout_s", "values", "t_last_s", "last_counter", "bucket", "valid",
                 "extrapolated", "horizon_s", "min_span_s", "sampled", "x_last", "x_prev", "t_seen_s", "t_prev_s",
                 *COUNTER_NAMES)

    def __init__(self, frame: RxFrame, validity: ValidityParams) -> None:
        self.frame = frame
        self.length = frame.codec.length
        self.decode = frame.codec.decode
        self.protection = frame.protection
        self.counter_index = frame.counter_index
        self.crc_index = frame.crc_index
        self.checked = frame.checked
        self.timeout_s = frame.timeout_s or validity.timeout_periods * frame.cycle_time_s
        self.values = [NAN] * len(frame.codec.names)
        self.t_last_s = -math.inf
        self.last_counter = NO_COUNTER
        self.bucket = 0
        self.valid = True
        # sampling at the tick (``_sample_at_tick``): codec indices of the continuous signals,
        # how far they may be extrapolated, the values the tick reads, the last two frames'
        # values of the continuous signals and their times
        self.extrapolated = frame.extrapolated
        self.horizon_s = min(self.timeout_s, frame.extrapolate_max_s)
        self.min_span_s = EXTRAPOLATE_MIN_SPAN_PERIODS * frame.cycle_time_s
        self.sampled = [NAN] * len(frame.codec.names)   # read by the tick only if extrapolated
        self.x_last = [NAN] * len(frame.codec.names)
        self.x_prev = [NAN] * len(frame.codec.names)
        self.t_seen_s = -math.inf
        self.t_prev_s = -math.inf
        for name in COUNTER_NAMES:
            setattr(self, name, 0)


def _fresh(state: _FrameState, t_s: float) -> bool:
    """Not stale: the last accepted frame is at most ``timeout_s`` old (False if never seen)."""
    return t_s - state.t_last_s <= state.timeout_s


def _sample_at_tick(state: _FrameState, t_s: float) -> list[float]:
    """``state.sampled[i]`` for each continuous signal i (``state.extrapolated``): its latest
    value moved to the tick ``t_s``; returns ``state.sampled`` (the tick reads the other
    signals from ``state.values``).

    A new frame is one whose ``t_last_s`` differs from the one seen at the previous tick;
    the frame seen then becomes the previous one (t_0, x_0), the new one (t_1, x_1), and

        x(t) = x_1 + (x_1 - x_0) * min(t - t_1, horizon) / (t_1 - t_0)

    with horizon = ``extrapolate_max_periods`` x GenMsgCycleTime, at most the timeout
    (dbcmap's module doc says why). No slope, the value is held: no previous frame, the
    previous one more than a timeout before the latest or less than
    ``EXTRAPOLATE_MIN_SPAN_PERIODS`` periods (a burst: one quantization step over a
    tiny span would be a huge slope), or its value NaN. A NaN latest
    value stays NaN; a frame stamped after the tick is not moved back.
    """
    values = state.values
    x_last, x_prev = state.x_last, state.x_prev
    sampled = state.sampled
    t_last_s = state.t_last_s
    if t_last_s != state.t_seen_s:
        for i in state.extrapolated:
            x_prev[i] = x_last[i]
            x_last[i] = values[i]
        state.t_prev_s = state.t_seen_s
        state.t_seen_s = t_last_s
    span_s = t_last_s - state.t_prev_s
    ahead_s = t_s - t_last_s
    if ahead_s > state.horizon_s:
        ahead_s = state.horizon_s
    if state.min_span_s <= span_s <= state.timeout_s and span_s > 0.0 and ahead_s > 0.0:
        gain = ahead_s / span_s
        for i in state.extrapolated:
            x_0 = x_prev[i]
            x_1 = x_last[i]
            # x(t) = x_1 + (x_1 - x_0) (t - t_1) / (t_1 - t_0), held without a previous value
            sampled[i] = x_1 + (x_1 - x_0) * gain if x_0 == x_0 else x_1
    else:
        for i in state.extrapolated:
            sampled[i] = values[i]
    return sampled


def _range_failed(state: _FrameState, values: list[float]) -> bool:
    """Set the values outside their DBC range (or non-finite) to NaN, counted; any such?"""
    bad = False
    for i, lo, hi in state.checked:
        value = values[i]
        if not lo <= value <= hi:
            if math.isfinite(value):
                state.out_of_range += 1
            else:
                state.non_finite += 1
            values[i] = NAN
            bad = True
    return bad


class InputParser:
    """Decode received frames into a latest-value table; sample it into TickInputs."""

    def __init__(self, plan: Plan, validity: ValidityParams = ValidityParams()) -> None:
        self._validity = validity
        self._frames = tuple(_FrameState(f, validity) for f in plan.rx_frames)
        # snapshot(t_s, inp): generated for this plan (``_compile_snapshot``)
        self.snapshot = self._compile_snapshot(plan)
        self.unknown_id = 0
        self.malformed = 0
        rx_keys = {f.frame.key for f in self._frames}
        self._own_keys = frozenset(k for k in plan.tx_keys if k not in rx_keys)
        self.foreign_sender = 0
        self.foreign_t_s = -math.inf
        self.rejected = 0                  # frames counted bad (dropped, or a value NaN)
        self.counter_jumps = 0             # frames lost before the one received
        self._req_max = validity.request_torque_abs_max_nm
        self._req_rise = validity.request_torque_rise_nm_s
        self._req_last = NAN               # the previous sample's (limited) request
        self._req_t_s = NAN
        self.request_abs = 0
        self.request_rate = 0
        # update(t_s, arbitration_id, data): generated for this plan (``_compile_update``)
        self.update = self._compile_update()

    @property
    def frame_states(self) -> tuple[_FrameState, ...]:
        """The state of each mapped frame, in ``plan.rx_frames`` order (read and written back by
        ``replay.batch``, which runs ``update``'s rules over whole arrays of frames)."""
        return self._frames

    # ------------------------------------------------------------ per frame

    def _compile_update(self) -> Callable[[float, int, bytes], None]:
        """``update(t_s, arbitration_id, data)``: take one received frame (``arbitration_id``
        | EXTENDED_FLAG for 29-bit); never raises. Generated as one test per mapped frame
        and, for that frame, straight-line code (the module doc's table):

            received += 1; wrong DLC: drop, bad
            values = decode(data)
            E2E (``Protection.check``): CRC error or repeated counter: drop, bad;
                                        counter jump: count, keep
            latest values and time; a value out of range: NaN, bad; else good

        Any other ID is one of clutchd's own (another sender) or unknown, counted. The
        source holds only numbers and generated names.
        """
        namespace: dict[str, Any] = {"parser": self, "bad": self._bad, "good": self._good,
                                     "e2e_rejected": self._e2e_rejected, "range_failed": _range_failed,
                                     "other_id": self._other_id}
        lines = ["def update(t_s, arbitration_id, data):", "    try:"]
        for k, state in enumerate(self._frames):
            namespace[f"f{k}"], namespace[f"decode{k}"] = state, state.decode
            lines += [f"        if arbitration_id == {state.frame.key}:",
                      f"            f = f{k}",
                      "            f.received += 1",
                      f"            if len(data) != {state.length}:",
                      "                f.wrong_dlc += 1",
                      "                bad(f)",
                      "                return",
                      f"            values = decode{k}(data)"]
            if state.protection is not None:
                namespace[f"check{k}"] = state.protection.check
                lines += [f"            counter = values[{state.counter_index}]",
                          f"            result = check{k}(data, counter, values[{state.crc_index}], f.last_counter)",
                          "            if result and e2e_rejected(f, result):   # not E2E_OK: rare",
                          "                return",
                          "            f.last_counter = counter"]
            lines += ["            f.values = values",
                      "            f.t_last_s = t_s"]
            if state.checked:
                lines += ["            if range_failed(f, values):",
                          "                bad(f)",
                          "            elif f.bucket:",
                          "                good(f)"]
            else:
                lines += ["            if f.bucket:",
                          "                good(f)"]
            lines.append("            return")
        lines += ["        other_id(t_s, arbitration_id)",
                  "    except Exception:  # a malformed argument must not stop the receive path",
                  "        parser.malformed += 1"]
        exec(compile("\n".join(lines) + "\n", "<InputParser.update>", "exec"), namespace)
        return namespace["update"]  # type: ignore[no-any-return]

    def _e2e_rejected(self, state: _FrameState, result: int) -> bool:
        """Count an E2E result other than OK; True if the frame is dropped."""
        if result == E2E_CRC_ERROR:
            state.crc_error += 1
            self._bad(state)
            return True
        if result == E2E_COUNTER_REPEAT:
            state.counter_repeat += 1
            self._bad(state)
            return True
        if result == E2E_COUNTER_JUMP:   # frames were lost; this one is kept
            state.counter_jump += 1
            self.counter_jumps += 1
        return False

    def _other_id(self, t_s: float, arbitration_id: int) -> None:
        """A frame of no mapped ID: another sender on one of clutchd's own, or unknown."""
        if arbitration_id in self._own_keys:
            self.foreign_sender += 1
            self.foreign_t_s = t_s
        else:
            self.unknown_id += 1

    def _bad(self, state: _FrameState) -> None:
        v = self._validity
        self.rejected += 1
        state.bucket = min(state.bucket + v.bad_frame_weight, v.bucket_max)
        if state.valid and state.bucket >= v.trip_level:
            state.valid = False
            state.invalidated += 1

    def _good(self, state: _FrameState) -> None:
        v = self._validity
        state.bucket = max(state.bucket - v.good_frame_drain, 0)
        if not state.valid and state.bucket <= v.recover_level:
            state.valid = True

    # ------------------------------------------------------------ per tick

    def _compile_snapshot(self, plan: Plan) -> Callable[[float, TickInputs], None]:
        """``snapshot(t_s, inp)``: fill ``inp`` (in place) with the inputs at ``t_s``, SI values
        or NaN, and the validity flags; generated as straight-line code for ``plan``.

        Per frame: usable = valid and fresh (``_fresh``), its values sampled at the tick
        (``_sample_at_tick``) if it has continuous signals. Per input: internal = factor *
        bus + offset (dbcmap: unit on the bus -> internal unit), the bus value NaN where its
        frame is not usable, a "mean" of several sources NaN if any is missing. Then the
        request's plausibility, and the flags: every required measurement (request) input
        finite, and none of them unmapped. The source holds only TickInputs attribute names
        (dbcmap's INPUTS table, never a name from a config or DBC) and generated names.
        """
        namespace: dict[str, Any] = {"NAN": NAN, "isfinite": math.isfinite, "sample": _sample_at_tick,
                                     "plausible": self._plausible_request}
        lines = ["def snapshot(t_s, inp):"]
        used = {i for r in plan.inputs for i, _ in r.sources}
        for k, state in enumerate(self._frames):
            if state.extrapolated or k in used:
                namespace[f"f{k}"] = state
                lines.append(f"    u{k} = f{k}.valid and t_s - f{k}.t_last_s <= f{k}.timeout_s")
                lines.append(f"    v{k} = f{k}.values")
                if state.extrapolated:
                    lines.append(f"    s{k} = sample(f{k}, t_s)")
        local: dict[str, str] = {}
        for n, route in enumerate(plan.inputs):
            terms = [f"({'s' if j in self._frames[i].extrapolated else 'v'}{i}[{j}] if u{i} else NAN)"
                     for i, j in route.sources]
            bus = terms[0] if len(terms) == 1 else f"(0.0 + {' + '.join(terms)}) / {len(terms)}"
            namespace[f"k{n}"], namespace[f"c{n}"] = route.factor, route.offset
            local[route.attr] = f"x{n}"
            lines.append(f"    x{n} = k{n} * {bus} + c{n}")
            if route.attr != REQUEST_ATTR:   # stored after its plausibility check below
                lines.append(f"    inp.{route.attr} = x{n}")
        for name in plan.unmapped_inputs:
            attr = INPUTS[name][0]
            local[attr] = "NAN"
            lines.append(f"    inp.{attr} = NAN")
        lines.append(f"    xr = inp.{REQUEST_ATTR} = plausible(t_s, {local.get(REQUEST_ATTR, 'NAN')})")
        local[REQUEST_ATTR] = "xr"
        lines.append("    inp.t_s = t_s")
        required = [r for r in plan.inputs if r.required]
        unmapped = set(plan.unmapped_required)
        for flag, routes, possible in (
                ("measurements_valid", [r for r in required if not r.request], not (unmapped - set(REQUEST_INPUTS))),
                ("request_valid", [r for r in required if r.request], not (unmapped & set(REQUEST_INPUTS)))):
            lines.append(f"    inp.{flag} = {' and '.join([repr(possible)] + [f'isfinite({local[r.attr]})' for r in routes])}")
        exec(compile("\n".join(lines) + "\n", "<InputParser.snapshot>", "exec"), namespace)
        return namespace["snapshot"]  # type: ignore[no-any-return]

    def _plausible_request(self, t_s: float, req_nm: float) -> float:
        """The torque request clamped to its range and its rise rate (module doc)."""
        last, dt_s = self._req_last, t_s - self._req_t_s
        self._req_t_s = t_s
        if not math.isfinite(req_nm):
            self._req_last = NAN
            return req_nm
        if abs(req_nm) > self._req_max:
            self.request_abs += 1
            req_nm = math.copysign(self._req_max, req_nm)
        if last == last and dt_s > 0.0:
            # |T_k| <= |T_k-1| + rate * (t_k - t_k-1)
            allowed_nm = abs(last) + self._req_rise * dt_s
            if abs(req_nm) > allowed_nm:
                self.request_rate += 1
                req_nm = math.copysign(allowed_nm, req_nm)
        self._req_last = req_nm
        return req_nm

    # ------------------------------------------------------------ reporting

    def counters(self) -> dict[str, int]:
        """``{"<FRAME>.<counter>": n, ..., "unknown_id": n, "malformed": n}``."""
        out = {f"{s.frame.name}.{name}": getattr(s, name) for s in self._frames for name in COUNTER_NAMES}
        out["unknown_id"] = self.unknown_id
        out["malformed"] = self.malformed
        out["foreign_sender"] = self.foreign_sender
        out["request_abs"] = self.request_abs
        out["request_rate"] = self.request_rate
        return out

    def frame_status(self, t_s: float) -> dict[str, str]:
        """Per frame: "ok", "stale" (older than its timeout, or never seen) or "invalid" (bucket)."""
        return {s.frame.name: "invalid" if not s.valid else "ok" if _fresh(s, t_s) else "stale"
                for s in self._frames}

    def filters(self, own_ids: bool = False) -> list[dict[str, int | bool]]:
        """python-can filters accepting exactly the mapped frames (and clutchd's own IDs)."""
        out: list[dict[str, int | bool]] = []
        keys = [s.frame.key for s in self._frames] + (sorted(self._own_keys) if own_ids else [])
        for key in keys:
            if key & EXTENDED_FLAG:
                out.append({"can_id": key & EXTENDED_ID_MASK, "can_mask": EXTENDED_ID_MASK,
                            "extended": True})
            else:
                out.append({"can_id": key, "can_mask": STANDARD_ID_MASK, "extended": False})
        return out

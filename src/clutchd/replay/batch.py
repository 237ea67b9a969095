"""The replay frontend over arrays: a chunk of a log's frames decoded, checked and sampled at once.

Offline the frames are known before the ticks that read them, so the work of
``Replayer.feed`` (the timeline) and of ``InputParser.update`` / ``snapshot``
(decode, E2E, leaky bucket, freshness, sampling at the tick) can be done per
frame ID over numpy arrays instead of frame by frame; only the control core
(``Replayer.control``: Controller.step, gate, CSV row) still runs once per
tick, the same code as live. ``BatchFeeder`` takes the frames of one log in
file order in place of ``Replayer.feed`` and gives the same ticks, inputs,
counters and state, bit for bit (``tests/replay/test_replay_batch.py``
compares the two paths' CSV and summary bytes on clean and damaged logs).

State is the per-frame path's own. A chunk starts from the Replayer's and the
parser's state as they stand (``_FrameState`` of every frame, the request's
plausibility, the timeline) and writes it back at its end, so that a chunk
the arrays do not cover is simply fed frame by frame (``Replayer.feed``) and
the next one resumes from there:

  per frame, vectorised            per frame, in the per-frame code itself
  -----------------------------    -----------------------------------------
  DLC, decode (codec.fields),      the leaky bucket from a frame's first bad
  CRC (e2e.J1850_TABLE),           frame until it is empty again
  counter repeat / jump,           (InputParser._bad / _good, one call each)
  DBC range, late frames           the request's plausibility per tick
                                   (InputParser._plausible_request)
  per tick, vectorised             fed frame by frame (Replayer.feed)
  -----------------------------    -----------------------------------------
  the latest frame before it       the first frames of a log (until the first
  (np.searchsorted), freshness,    timestamp is confirmed), a frame that
  extrapolation, unit conversion,  opens a gap or has a corrupt timestamp and
  validity flags, spans            its successor; a chunk with more than
                                   MAX_JUMPS_PER_CHUNK of them; every frame of
                                   a plan the arrays cannot decode
                                   (``supported``)

Why the arrays give the same numbers. Each value is computed by the same IEEE
operations in the same order as the generated per-frame functions (raw * scale
+ offset, k * bus + c, (0.0 + a + b) / n, x_1 + (x_1 - x_0) * gain); integers
stay exact in float64 because a field decoded here is at most 53 bits
(``supported``). The E2E rule reduces to neighbours: among the frames that pass
the DLC and the CRC, a frame repeats the last accepted counter exactly when it
equals its predecessor's (a repeated value equals the accepted one), and a jump
is judged against that predecessor too. The timeline follows from the running
maximum M of the frame times: the ticks up to M have run once a frame has been
read, a tick at t runs before the first frame with M >= t (np.searchsorted), and
a frame is late when it is older than the last tick run before it.
"""

from __future__ import annotations

import bisect
import math
import operator
from collections.abc import Callable, Iterable, Sequence
from dataclasses import fields
from typing import Any

import numpy as np

from clutchd import logio
from clutchd.bus.dbcmap import INPUTS, REQUEST_INPUTS, Plan, RxFrame
from clutchd.bus.e2e import COUNTER_MODULO, CRC8_J1850_XOROUT, J1850_TABLE, NO_COUNTER
from clutchd.bus.parser import REQUEST_ATTR, InputParser
from clutchd.core.types import TickInputs
from clutchd.replay.timeline import _PENDING, US_PER_S, Replayer

CHUNK_FRAMES = 1 << 16         # frames gathered, at least, before they are decoded at once (~90 s of clutchd's bus)
# in the frontend process of a staged replay (stages.py): a chunk gives about half a message of
# ticks (TICKS_PER_BATCH on clutchd's bus), so that the control process starts early and a
# Ctrl-C there stops after a few seconds of log
STAGED_CHUNK_FRAMES = 1 << 14
MAX_JUMPS_PER_CHUNK = 8        # gaps / corrupt timestamps per chunk before it is fed frame by frame
MAX_EXACT_BITS = 53            # an integer field wider than this is not exact in float64
INT64_BITS = 63                # magnitude bits of numpy's int64, the integer decode's arithmetic
MAX_PAYLOAD_BYTES = 8          # a payload read as one 64-bit integer

_TABLE = np.frombuffer(J1850_TABLE, dtype=np.uint8)
_TICK_FIELDS = tuple(f.name for f in fields(TickInputs))   # pack_inputs' order
_TIME, _KEY, _DATA = (operator.itemgetter(i) for i in range(3))   # of a logio.Frame


def supported(plan: Plan) -> str:
    """Why the arrays cannot decode ``plan``'s frames ("" if they can): payloads beyond 8 bytes,
    integer fields beyond 53 bits, or whose integer scale and offset could leave int64 (Python's
    integers do not wrap, numpy's do)."""
    for frame in plan.rx_frames:
        if frame.codec.length > MAX_PAYLOAD_BYTES:
            return f"{frame.name}: {frame.codec.length}-byte payload"
        for name, f in zip(frame.codec.names, frame.codec.fields):
            if f.float_bits:
                continue
            if f.bits.length > MAX_EXACT_BITS:
                return f"{frame.name}.{name}: {f.bits.length}-bit integer"
            if (type(f.scale) is int and type(f.offset) is int
                    and max(f.bits.length + abs(f.scale).bit_length(), abs(f.offset).bit_length()) + 1 >= INT64_BITS):
                return f"{frame.name}.{name}: integer scale {f.scale} / offset {f.offset} beyond int64"
    return ""


def decode_rows(frame: RxFrame, payload: np.ndarray) -> np.ndarray:
    """``FrameCodec.decode`` of every row of ``payload`` ((n, length) uint8): (n, signals) float64.

    Per field as ``codec._compile_decoder``: raw = (x >> shift) & mask on the payload as
    a little- (Intel) or big-endian (Motorola) integer, sign-extended as (raw ^ half) -
    half, then raw * scale + offset (in integers while scale and offset are, as Python
    computes it), or the IEEE float of the bits * scale + offset.
    """
    n, length = payload.shape
    wide = np.zeros((n, MAX_PAYLOAD_BYTES), dtype=np.uint8)
    wide[:, :length] = payload
    x_le = wide.view("<u8").ravel()
    wide_be = np.zeros((n, MAX_PAYLOAD_BYTES), dtype=np.uint8)
    wide_be[:, MAX_PAYLOAD_BYTES - length:] = payload
    x_be = wide_be.view(">u8").ravel()
    out = np.empty((n, len(frame.codec.fields)), dtype=np.float64)
    with np.errstate(invalid="ignore", over="ignore"):      # NaN / inf bit patterns, as struct gives them
        for i, f in enumerate(frame.codec.fields):
            out[:, i] = _decode_field(f, x_be if f.bits.big_endian else x_le)
    return out


def _decode_field(f: Any, x: np.ndarray) -> np.ndarray:
    """One ``codec._Field`` out of the payloads read as 64-bit integers (``decode_rows``)."""
    raw = (x >> np.uint64(f.bits.shift)) & np.uint64(f.bits.mask)
    if f.float_bits == 32:
        return raw.astype(np.uint32).view(np.float32).astype(np.float64) * f.scale + f.offset
    if f.float_bits == 64:
        return raw.view(np.float64) * f.scale + f.offset
    signed = raw.astype(np.int64)
    if f.half:
        signed = (signed ^ f.half) - f.half
    if type(f.scale) is int and type(f.offset) is int:
        return (signed * f.scale + f.offset).astype(np.float64)
    return signed.astype(np.float64) * f.scale + f.offset


def crc_rows(frame: RxFrame, payload: np.ndarray) -> np.ndarray:
    """The J1850 CRC of every row of ``payload`` (e2e.py: ID bytes, payload with the CRC
    field's bits zero, final XOR), as ``Protection.compute_crc`` of each."""
    protection = frame.protection
    keep = protection.keep_mask
    state = np.full(len(payload), protection.seed, dtype=np.uint8)
    for i in range(payload.shape[1]):
        state = _TABLE[state ^ (payload[:, i] & np.uint8((keep >> (8 * i)) & 0xFF))]
    return state ^ np.uint8(CRC8_J1850_XOROUT)


def _exact_values(frame: RxFrame, data: bytes) -> list[Any]:
    """A frame's values as ``InputParser.update`` stores them: the codec's own decode, a value
    outside its DBC range NaN (not counted again)."""
    values = frame.codec.decode(data)
    for i, lo, hi in frame.checked:
        if not lo <= values[i] <= hi:
            values[i] = math.nan
    return values


class BatchFeeder:
    """``Replayer.feed`` over arrays (module doc): ``feed(frames)`` in file order, then ``finish()``.

    ``emit(ticks)`` takes the ticks computed here, each the ``pack_inputs`` tuple of its
    inputs (``Replayer.control_batch`` in this process, or a list sent to it); the
    ticks of frames fed frame by frame go through the Replayer's own ``_emit`` as ever,
    in order with them. ``frames_batched`` / ``frames_per_frame`` count the two ways.
    """

    def __init__(self, replayer: Replayer, emit: Callable[[list[tuple[Any, ...]]], None],
                 chunk_frames: int | None = None) -> None:
        self.replayer = replayer
        self.parser: InputParser = replayer.pipeline.parser
        self.plan: Plan = replayer.plan
        self.emit = emit
        self.chunk_frames = chunk_frames or CHUNK_FRAMES
        self.unsupported = supported(self.plan)
        self.frames_batched = 0
        self.frames_per_frame = 0
        self._buffer: list[logio.Frame] = []
        self._states = {state.frame.key: state for state in self.parser.frame_states}
        self._index = {frame.key: k for k, frame in enumerate(self.plan.rx_frames)}

    # ---------------------------------------------------------------- frames

    def feed(self, frames: Iterable[logio.Frame]) -> None:
        """Take frames in file order; decode them a chunk at a time."""
        self._buffer.extend(frames)
        if len(self._buffer) >= self.chunk_frames:
            chunk, self._buffer = self._buffer, []
            self._chunk(chunk)

    def finish(self, interrupted: bool = False) -> None:
        """The frames still buffered, then ``Replayer.finish``. Also when interrupted: every
        frame read before Ctrl-C is replayed, as ``Replayer.feed`` has fed each (at most one
        chunk, a fraction of a second of work)."""
        if self._buffer:
            chunk, self._buffer = self._buffer, []
            self._chunk(chunk)
        self.replayer.finish(interrupted)

    def _per_frame(self, frames: Sequence[logio.Frame]) -> None:
        self.frames_per_frame += len(frames)
        self.replayer.feed(frames)

    def _ready(self) -> bool:
        """The timeline runs ticks (no frame held for a closer look at its timestamp)."""
        r = self.replayer
        return r.origin_s is not None and r._pending is None and r._next_us != _PENDING and r._seen_frame

    def _chunk(self, frames: list[logio.Frame]) -> None:
        """Frames of one chunk: by arrays up to each frame that needs the timeline's closer look,
        that one (and its successor) frame by frame."""
        if self.unsupported:
            self._per_frame(frames)
            return
        start = jumps = 0
        while start < len(frames):
            if not self._ready():
                self._per_frame(frames[start:start + 1])
                start += 1
                continue
            if jumps > MAX_JUMPS_PER_CHUNK:
                self._per_frame(frames[start:])
                return
            end = self._batch(frames, start)
            if end < len(frames):
                jumps += 1
                self._per_frame(frames[end:end + 1])    # it is held; its successor decides
                end += 1
            start = end

    # ---------------------------------------------------------------- one run of frames

    def _batch(self, frames: list[logio.Frame], start: int) -> int:
        """Frames ``start:`` by arrays up to the first that opens a gap or may be a corrupt
        timestamp (the per-frame timeline's case); returns where it stopped."""
        r = self.replayer
        run = frames[start:] if start else frames
        t_s = np.fromiter(map(_TIME, run), dtype=np.float64, count=len(run))
        # as Replayer.feed: round((t_s - origin) * US_PER_S)
        t_us = np.rint((t_s - r.origin_s) * US_PER_S).astype(np.int64)
        dt_us = r.dt_us
        running_max = np.maximum.accumulate(t_us)
        # the next tick due before each frame: after the ticks up to the latest time so far
        next_before = np.empty_like(t_us)
        next_before[0] = r._next_us
        np.maximum((running_max[:-1] // dt_us + 1) * dt_us, r._next_us, out=next_before[1:])
        far = np.flatnonzero((t_us >= next_before) & (t_us - next_before > r.gap_us))
        n = int(far[0]) if len(far) else len(t_us)
        if n == 0:
            return start
        if n < len(t_us):
            t_us, running_max, next_before = t_us[:n], running_max[:n], next_before[:n]
        if n < len(run):
            run = run[:n]
        keys = np.fromiter(map(_KEY, run), dtype=np.int64, count=n)
        data = list(map(_DATA, run))
        self.frames_batched += n

        # ---- the timeline: late frames, the ticks these frames run
        late = np.flatnonzero(t_us < next_before - dt_us)
        if len(late):
            r.late_frames += len(late)
            r.max_late_s = max(r.max_late_s, int(np.max(next_before[late] - dt_us - t_us[late])) / US_PER_S)
        r._last_us = max(r._last_us, int(running_max[-1]))
        first_us = r._next_us
        r._next_us = max(first_us, (int(running_max[-1]) // dt_us + 1) * dt_us)
        tick_us = np.arange(first_us, r._next_us, dt_us, dtype=np.int64)
        # frames fed before each tick: those before the first one whose time reaches it
        fed = np.searchsorted(running_max, tick_us, side="left")
        tick_s = tick_us / US_PER_S

        # ---- per frame ID: decode, E2E, bucket; per tick: its latest frame
        frame_t_s = t_us / US_PER_S
        sampled: dict[int, tuple[np.ndarray, np.ndarray]] = {}     # frame index -> (usable, values)
        lengths = np.fromiter(map(len, data), dtype=np.int64, count=n)
        for key in np.unique(keys).tolist():
            positions = np.flatnonzero(keys == key)
            state = self._states.get(key)
            if state is None:                  # not a mapped frame: the parser's own handling
                for p in positions.tolist():
                    self.parser.update(float(frame_t_s[p]), key, data[p])
                continue
            k = self._index[key]
            sampled[k] = self._frame(state, positions, lengths, data, frame_t_s, fed, tick_s)
        for k, state in enumerate(self.parser.frame_states):
            if k not in sampled:
                sampled[k] = self._frame(state, np.empty(0, dtype=np.int64), lengths, data, frame_t_s, fed,
                                         tick_s)
        if len(tick_us):
            self._ticks(tick_s, sampled)
        return start + n

    def _frame(self, state: Any, positions: np.ndarray, lengths: np.ndarray, data: Sequence[bytes],
               frame_t_s: np.ndarray, fed: np.ndarray, tick_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One frame ID's frames at ``positions``: the parser's ``update`` for each (counters and
        final state written back into ``state``); returns per tick (usable, values)."""
        frame: RxFrame = state.frame
        parser = self.parser
        n = len(positions)
        values0 = np.array(state.values, dtype=np.float64)
        valid0, t_last0 = state.valid, state.t_last_s
        if n:
            state.received += n
            dlc_ok = lengths[positions] == state.length
            ok_pos = positions[dlc_ok]
            payload = np.frombuffer(b"".join([data[p] for p in ok_pos.tolist()]),
                                    dtype=np.uint8).reshape(len(ok_pos), state.length)
            values = decode_rows(frame, payload)
            kept_e2e = np.ones(len(ok_pos), dtype=bool)     # of the frames with the right DLC: not dropped
            if frame.protection is not None:
                crc_ok = crc_rows(frame, payload) == values[:, frame.crc_index]
                counter = values[:, frame.counter_index][crc_ok]
                previous = np.empty_like(counter)
                if len(counter):
                    previous[0] = state.last_counter
                    previous[1:] = counter[:-1]
                repeat = counter == previous
                jump = ~repeat & (previous != NO_COUNTER) & (counter != (previous + 1) % COUNTER_MODULO)
                state.crc_error += int(np.count_nonzero(~crc_ok))
                state.counter_repeat += int(np.count_nonzero(repeat))
                state.counter_jump += int(np.count_nonzero(jump))
                parser.counter_jumps += int(np.count_nonzero(jump))
                kept_e2e = crc_ok.copy()
                kept_e2e[crc_ok] = ~repeat
                if np.any(crc_ok):
                    last_checked = int(ok_pos[np.flatnonzero(crc_ok)[-1]])
                    state.last_counter = frame.codec.decode(data[last_checked])[frame.counter_index]
            acc_pos = ok_pos[kept_e2e]
            acc_values = values[kept_e2e]
            range_bad = np.zeros(len(acc_pos), dtype=bool)
            for i, lo, hi in frame.checked:
                column = acc_values[:, i]
                outside = ~((lo <= column) & (column <= hi))
                if np.any(outside):
                    finite = np.isfinite(column)
                    state.out_of_range += int(np.count_nonzero(outside & finite))
                    state.non_finite += int(np.count_nonzero(outside & ~finite))
                    column[outside] = np.nan
                    range_bad |= outside
            state.wrong_dlc += int(np.count_nonzero(~dlc_ok))
            # per frame of this ID, in file order: bad (dropped or a value NaN) or good
            good = np.zeros(n, dtype=bool)
            good[np.searchsorted(positions, acc_pos[~range_bad])] = True
            valid_after = self._bucket(state, good)
            if len(acc_pos):
                state.values = _exact_values(frame, data[int(acc_pos[-1])])
                state.t_last_s = float(frame_t_s[acc_pos[-1]])
        else:
            acc_pos = positions
            acc_values = np.empty((0, len(values0)), dtype=np.float64)
            valid_after = np.empty(0, dtype=bool)
        # ---- per tick: the latest accepted frame and the health after the latest frame fed
        j_acc = np.searchsorted(acc_pos, fed, side="left")            # 0: none in this chunk
        j_any = np.searchsorted(positions, fed, side="left")
        tick_values = np.vstack([values0[None, :], acc_values])[j_acc]
        t_last = np.concatenate([[t_last0], frame_t_s[acc_pos]])[j_acc]
        valid = np.concatenate([[valid0], valid_after])[j_any]
        # as the snapshot: valid and t_s - t_last_s <= timeout_s
        usable = valid & (tick_s - t_last <= state.timeout_s)
        if state.extrapolated and len(tick_s):
            tick_values = self._extrapolate(state, tick_s, t_last, tick_values)
        return usable, tick_values

    def _bucket(self, state: Any, good: np.ndarray) -> np.ndarray:
        """The leaky bucket over one ID's frames (``good``: per frame, else bad), by the parser's own
        ``_bad`` / ``_good``, from the first bad frame for as long as the bucket holds anything;
        returns ``state.valid`` after each frame."""
        n = len(good)
        valid_after = np.empty(n, dtype=bool)
        bad = np.flatnonzero(~good).tolist()
        if not bad and not state.bucket:
            valid_after[:] = state.valid
            return valid_after
        parser = self.parser
        good_list = good.tolist()
        i = 0
        while i < n:
            if not state.bucket:
                # good frames leave an empty bucket as it is: on to the next bad one
                b = bisect.bisect_left(bad, i)
                upto = bad[b] if b < len(bad) else n
                valid_after[i:upto] = state.valid
                i = upto
                if i == n:
                    break
            if good_list[i]:
                parser._good(state)
            else:
                parser._bad(state)
            valid_after[i] = state.valid
            i += 1
        return valid_after

    def _extrapolate(self, state: Any, tick_s: np.ndarray, t_last: np.ndarray,
                     tick_values: np.ndarray) -> np.ndarray:
        """``parser._sample_at_tick`` over the ticks: the continuous signals moved to each tick
        from the frames the ticks saw (its doc); ``state``'s x_last, x_prev, t_seen_s,
        t_prev_s and sampled written back as the last tick leaves them."""
        ex = list(state.extrapolated)
        seen_before = np.concatenate([[state.t_seen_s], t_last[:-1]])
        new = t_last != seen_before                     # a frame the previous tick did not see
        count = np.cumsum(new)                          # new ticks so far, per tick
        new_ticks = np.flatnonzero(new)
        # rows: x_prev at the start, x_last at the start, then the values at each new tick
        x_rows = np.vstack([np.array(state.x_prev, dtype=np.float64)[None, :],
                            np.array(state.x_last, dtype=np.float64)[None, :], tick_values[new_ticks]])
        t_rows = np.concatenate([[state.t_prev_s, state.t_seen_s], t_last[new_ticks]])
        x_0, x_1, t_prev = x_rows[count][:, ex], x_rows[count + 1][:, ex], t_rows[count]
        with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
            span_s = t_last - t_prev
            ahead_s = tick_s - t_last
            ahead_s = np.where(ahead_s > state.horizon_s, state.horizon_s, ahead_s)
            slope = (state.min_span_s <= span_s) & (span_s <= state.timeout_s) & (span_s > 0.0) & (ahead_s > 0.0)
            gain = (ahead_s / span_s)[:, None]
            # x(t) = x_1 + (x_1 - x_0) (t - t_1) / (t_1 - t_0), held without a previous value
            moved = np.where(x_0 == x_0, x_1 + (x_1 - x_0) * gain, x_1)
        out = tick_values.copy()
        out[:, ex] = np.where(slope[:, None], moved, tick_values[:, ex])
        last = int(count[-1])
        for i in ex:
            state.x_prev[i] = float(x_rows[last, i])
            state.x_last[i] = float(x_rows[last + 1, i])
            state.sampled[i] = float(out[-1, i])
        state.t_prev_s = float(t_rows[last])
        state.t_seen_s = float(t_last[-1])
        return out

    # ---------------------------------------------------------------- the ticks

    def _ticks(self, tick_s: np.ndarray, sampled: dict[int, tuple[np.ndarray, np.ndarray]]) -> None:
        """The snapshot of every tick (``InputParser._compile_snapshot``, over arrays), the spans
        and counts of ``Replayer._tick``, then ``emit``."""
        plan, parser, r = self.plan, self.parser, self.replayer
        inputs = r.pipeline.inputs
        columns: dict[str, Any] = {}
        nan = np.float64(np.nan)
        for route in plan.inputs:
            terms = [np.where(sampled[i][0], sampled[i][1][:, j], nan) for i, j in route.sources]
            if len(terms) == 1:
                bus = terms[0]
            else:
                bus = 0.0 + terms[0]
                for term in terms[1:]:
                    bus = bus + term
                bus = bus / len(terms)
            columns[route.attr] = route.factor * bus + route.offset
        for name in plan.unmapped_inputs:
            columns[INPUTS[name][0]] = nan
        times = tick_s.tolist()
        request = columns.get(REQUEST_ATTR)
        request = request.tolist() if isinstance(request, np.ndarray) else [math.nan] * len(times)
        plausible = parser._plausible_request
        columns[REQUEST_ATTR] = np.array([plausible(t, x) for t, x in zip(times, request)], dtype=np.float64)
        required = [route for route in plan.inputs if route.required]
        unmapped = set(plan.unmapped_required)
        for flag, routes, possible in (
                ("measurements_valid", [ro for ro in required if not ro.request],
                 not (unmapped - set(REQUEST_INPUTS))),
                ("request_valid", [ro for ro in required if ro.request], not (unmapped & set(REQUEST_INPUTS)))):
            ok = np.full(len(times), possible, dtype=bool)
            if possible:
                for route in routes:
                    ok &= np.isfinite(columns[route.attr])
            columns[flag] = ok
        columns["t_s"] = tick_s
        columns["command_delivered"] = True
        self._spans(times, columns["measurements_valid"], columns["request_valid"])
        if r.first_tick_s is None:
            r.first_tick_s = times[0]
        r.last_tick_s = times[-1]
        r.ticks += len(times)
        ordered = []
        for name in _TICK_FIELDS:
            column = columns.get(name, getattr(inputs, name))
            ordered.append(column.tolist() if isinstance(column, np.ndarray) and column.ndim
                           else [column.item() if isinstance(column, np.generic) else column] * len(times))
        self.emit(list(zip(*ordered)))

    def _spans(self, times: list[float], measurements: np.ndarray, request: np.ndarray) -> None:
        """``Replayer._tick``'s spans: updated where a flag changes (and at its first tick)."""
        r = self.replayer
        for flag, spans, attr in ((measurements, r.measurements, "_measurements_valid"),
                                  (request, r.request, "_request_valid")):
            last = getattr(r, attr)
            changes = np.flatnonzero(flag[1:] != flag[:-1]) + 1
            if last is None or bool(flag[0]) is not last:
                changes = np.concatenate([[0], changes])
            for i in changes.tolist():
                spans.update(bool(flag[i]), times[i])
            setattr(r, attr, bool(flag[-1]))

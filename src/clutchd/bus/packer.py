"""TickOutputs -> payloads of clutchd's frames, with counter and CRC (bus.md).

The output gate (core/gate.py) enforces the physical limits upstream; this is
the last guard so that encoding never fails: each value is converted to the
bus unit, a non-finite one is replaced by the signal's safe value (its DBC
initial value, else 0, inside the range) and counted, an out-of-range one is
clamped into the DBC range and counted, and a ``wrap`` output (the engagement
counter) wraps around modulo its range instead.
"""

from __future__ import annotations

import math

from clutchd.bus.dbcmap import Plan, TxFrame
from clutchd.bus.e2e import COUNTER_MODULO
from clutchd.core.types import TickOutputs

PACKER_COUNTER_NAMES = ("packed", "non_finite", "clamped")


class _TxState:
    """One TX frame's codec inputs and its alive counter."""

    __slots__ = ("frame", "encode", "protection", "values", "safe", "routes", "counter",
                 *PACKER_COUNTER_NAMES)

    def __init__(self, frame: TxFrame) -> None:
        self.frame = frame
        self.encode = frame.codec.encode
        self.protection = frame.protection
        self.values = list(frame.defaults)
        self.safe = frame.defaults
        self.routes = tuple((r.attr, r.index, r.factor, r.offset, r.lo, r.hi, r.wrap_steps,
                             r.resolution) for r in frame.outputs)
        self.counter = 0
        for name in PACKER_COUNTER_NAMES:
            setattr(self, name, 0)


class OutputPacker:
    """Pack the per-tick frames (CCU_1, CCU_2) and the slow ones (CCU_3) from TickOutputs."""

    def __init__(self, plan: Plan) -> None:
        states = [_TxState(f) for f in plan.tx_frames]
        self._fast = tuple(s for s in states if not s.frame.slow)
        self._slow = tuple(s for s in states if s.frame.slow)
        self._states = tuple(states)

    def pack_fast(self, out: TickOutputs) -> list[tuple[int, bytes]]:
        """``[(frame key, payload)]`` of the frames sent every tick."""
        return [self._pack(s, out) for s in self._fast]

    def pack_slow(self, out: TickOutputs) -> list[tuple[int, bytes]]:
        """``[(frame key, payload)]`` of the frames sent every ``loop.ccu3_every`` ticks."""
        return [self._pack(s, out) for s in self._slow]

    @staticmethod
    def _pack(state: _TxState, out: TickOutputs) -> tuple[int, bytes]:
        values = state.values
        for attr, index, factor, offset, lo, hi, wrap_steps, resolution in state.routes:
            # bus = (internal - offset) / factor  (inverse of dbcmap's conversion)
            value = (getattr(out, attr) - offset) / factor
            if not math.isfinite(value):
                value = state.safe[index]
                state.non_finite += 1
            elif wrap_steps:
                value = lo + (round((value - lo) / resolution) % wrap_steps) * resolution
            elif value < lo:
                value = lo
                state.clamped += 1
            elif value > hi:
                value = hi
                state.clamped += 1
            values[index] = value
        data = state.encode(values)
        protection = state.protection
        if protection is not None:
            data = protection.protect(data, state.counter)
            # counter: +1 modulo 16 per frame sent (bus.md)
            state.counter = (state.counter + 1) % COUNTER_MODULO
        state.packed += 1
        return state.frame.key, data

    def counters(self) -> dict[str, int]:
        """``{"<FRAME>.packed" / ".non_finite" / ".clamped": n}``."""
        return {f"{s.frame.name}.{name}": getattr(s, name)
                for s in self._states for name in PACKER_COUNTER_NAMES}

"""TickOutputs -> payloads of clutchd's frames, with counter and CRC (bus.md).

The output gate (core/gate.py) enforces the physical limits upstream; this is
the last guard so that encoding never fails: each value is converted to the
bus unit, a non-finite one is replaced by the signal's safe value (its DBC
initial value, else 0, inside the range) and counted, an out-of-range one is
clamped into the DBC range and counted, and a ``wrap`` output (the engagement
counter) wraps around modulo its range instead.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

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
        self._fast = tuple(_compile_pack(s) for s in states if not s.frame.slow)
        self._slow = tuple(_compile_pack(s) for s in states if s.frame.slow)
        self._states = tuple(states)

    def pack_fast(self, out: TickOutputs) -> list[tuple[int, bytes]]:
        """``[(frame key, payload)]`` of the frames sent every tick."""
        return [pack(out) for pack in self._fast]

    def pack_slow(self, out: TickOutputs) -> list[tuple[int, bytes]]:
        """``[(frame key, payload)]`` of the frames sent every ``loop.ccu3_every`` ticks."""
        return [pack(out) for pack in self._slow]

    def counters(self) -> dict[str, int]:
        """``{"<FRAME>.packed" / ".non_finite" / ".clamped": n}``."""
        return {f"{s.frame.name}.{name}": getattr(s, name)
                for s in self._states for name in PACKER_COUNTER_NAMES}


def _compile_pack(state: _TxState) -> Callable[[TickOutputs], tuple[int, bytes]]:
    """``pack(out) -> (frame key, payload)`` of one frame, generated once as straight-line
    code per output (the module doc's rules), encoded, counter and CRC applied. The source
    holds only TickOutputs attribute names (dbcmap's OUTPUTS table) and generated names."""
    protection = state.protection
    namespace: dict[str, Any] = {"state": state, "values": state.values, "safe": state.safe,
                                 "encode": state.encode, "key": state.frame.key,
                                 "protect": protection.protect if protection is not None else None}
    lines = ["def pack(out):"]
    for n, (attr, index, factor, offset, lo, hi, wrap_steps, resolution) in enumerate(state.routes):
        namespace.update({f"o{n}": offset, f"k{n}": factor, f"lo{n}": lo, f"hi{n}": hi, f"r{n}": resolution})
        # bus = (internal - offset) / factor  (inverse of dbcmap's conversion)
        lines += [f"    v = (out.{attr} - o{n}) / k{n}",
                  "    if v - v != 0.0:   # NaN or infinite",
                  f"        v = safe[{index}]",
                  "        state.non_finite += 1"]
        if wrap_steps:
            lines += ["    else:",
                      f"        v = lo{n} + (round((v - lo{n}) / r{n}) % {wrap_steps}) * r{n}"]
        else:
            lines += [f"    elif v < lo{n}:", f"        v = lo{n}", "        state.clamped += 1",
                      f"    elif v > hi{n}:", f"        v = hi{n}", "        state.clamped += 1"]
        lines.append(f"    values[{index}] = v")
    lines.append("    data = encode(values)")
    if protection is not None:
        # counter: +1 modulo 16 per frame sent (bus.md)
        lines += ["    data = protect(data, state.counter)",
                  f"    state.counter = (state.counter + 1) % {COUNTER_MODULO}"]
    lines += ["    state.packed += 1", "    return key, data"]
    exec(compile("\n".join(lines) + "\n", f"<OutputPacker.pack {state.frame.name}>", "exec"), namespace)
    return namespace["pack"]  # type: ignore[no-any-return]

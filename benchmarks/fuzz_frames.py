"""Fuzz clutchd's receive path with a million frames: no exception, no non-finite output.

Frames go through ``Receiver.deliver`` (what python-can's Notifier or a drain calls)
into a real ``Service`` (link, parser, controller, gate, packer), which ticks every
``FRAMES_PER_TICK`` frames. The mix: E2E-valid frames of every mapped ID with random
payloads (any raw value, in range or not) and mostly-in-sequence counters, the same
with a flipped bit, a wrong length or a repeated/jumping counter, random 11- and 29-bit
IDs with 0-64 bytes, frames on clutchd's own IDs (another sender), own echoes, remote
and error frames (bus-off, restart and other classes), and IEEE float frames holding
NaN, infinities and denormals (``eng_speed`` mapped onto ``FLOATS.F32Le`` of the test
DBC). After every tick every output must be finite and the command inside the gate.

    python benchmarks/fuzz_frames.py [--frames N] [--seed S]

Prints frames/s (goal: >= 1,000,000 frames, no exception, no non-finite output).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import pathlib
import random
import struct
import sys
import time

import can

from clutchd import config as config_mod
from clutchd.bus.codec import EXTENDED_FLAG, load_database
from clutchd.bus.dbcmap import InputMap, InputsMapping, compile_plan
from clutchd.bus.loopback import LoopbackBus
from clutchd.bus.transport import CAN_ERR_BUSOFF, CAN_ERR_RESTARTED
from clutchd.core.types import OUTPUT_SIGNAL_NAMES
from clutchd.service import Service

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "tests"))
from ecu_helpers import ManualClock  # noqa: E402

REPO = pathlib.Path(__file__).resolve().parents[1]
FLOAT_DBC = REPO / "tests" / "bus" / "data" / "field_like.dbc"
GOAL_FRAMES = 1_000_000
FRAMES_PER_TICK = 20
PERIOD_S = 0.01
FLOAT_SPECIALS = (math.nan, math.inf, -math.inf, 5e-324, -0.0, 3.4e38, 1e-45)



def _plan(cfg):
    files = config_mod.resolve_dbc_paths(cfg) + [str(FLOAT_DBC)]
    db, _ = load_database(files)
    mapping = dataclasses.replace(cfg.mapping, inputs=dataclasses.replace(
        InputsMapping(), eng_speed=InputMap("FLOATS.F32Le", required=True)))
    return compile_plan(db, mapping)


class Generator:
    """One random frame at a time into a reused can.Message (cheap: no allocation per frame)."""

    def __init__(self, plan, rng: random.Random) -> None:
        self.rng = rng
        self.rx = [f for f in plan.rx_frames]
        self.own = sorted(plan.tx_keys)
        self.counters = {f.key: 0 for f in self.rx}
        self.float_key = next(f.key for f in self.rx if f.name == "FLOATS")
        self.msg = can.Message(check=False)
        self.kinds = [self.valid] * 40 + [self.corrupted] * 15 + [self.wrong_length] * 8 + \
                     [self.random_id] * 10 + [self.own_id] * 4 + [self.echo] * 3 + [self.remote] * 2 + \
                     [self.error] * 3 + [self.float_frame] * 15

    def next(self) -> can.Message:
        m = self.msg
        m.is_remote_frame = m.is_error_frame = False
        m.is_rx = True
        self.rng.choice(self.kinds)()
        return m

    def _set(self, key: int, data: bytes) -> None:
        m = self.msg
        m.arbitration_id = key & 0x1FFFFFFF
        m.is_extended_id = bool(key & EXTENDED_FLAG)
        m.data = data
        m.dlc = len(data)

    def _protected(self, frame) -> bytes:
        data = self.rng.randbytes(frame.codec.length)
        if frame.protection is None:
            return data
        r = self.rng.random()
        step = 1 if r < 0.9 else 0 if r < 0.95 else self.rng.randrange(2, 16)    # in order, repeat, jump
        self.counters[frame.key] = (self.counters[frame.key] + step) % 16
        return frame.protection.protect(data, self.counters[frame.key])

    def valid(self) -> None:
        frame = self.rng.choice(self.rx)
        self._set(frame.key, self._protected(frame))

    def corrupted(self) -> None:
        frame = self.rng.choice(self.rx)
        data = bytearray(self._protected(frame))
        bit = self.rng.randrange(8 * len(data))
        data[bit // 8] ^= 1 << (bit % 8)
        self._set(frame.key, bytes(data))

    def wrong_length(self) -> None:
        frame = self.rng.choice(self.rx)
        data = self._protected(frame)
        n = self.rng.choice([0, 1, len(data) - 1, len(data) + 1, 12, 64])
        self._set(frame.key, (data * 8)[:n])

    def random_id(self) -> None:
        if self.rng.random() < 0.5:
            key = self.rng.randrange(0x800)
        else:
            key = self.rng.randrange(0x20000000) | EXTENDED_FLAG
        self._set(key, self.rng.randbytes(self.rng.choice([0, 3, 8, 8, 8, 16, 64])))

    def own_id(self) -> None:
        self._set(self.rng.choice(self.own), self.rng.randbytes(8))

    def echo(self) -> None:
        self.own_id()
        self.msg.is_rx = False

    def remote(self) -> None:
        self.valid()
        self.msg.is_remote_frame = True

    def error(self) -> None:
        error_class = self.rng.choice([CAN_ERR_BUSOFF, CAN_ERR_RESTARTED, self.rng.randrange(0x200)])
        self._set(error_class, self.rng.randbytes(8))
        self.msg.is_error_frame = True

    def float_frame(self) -> None:
        value = self.rng.choice(FLOAT_SPECIALS) if self.rng.random() < 0.5 else self.rng.uniform(-1e4, 1e4)
        self._set(self.float_key, struct.pack("<f", value) + self.rng.randbytes(4))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=GOAL_FRAMES)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    logging.basicConfig(level=logging.CRITICAL)   # clutchd logs each fault episode; a million here
    cfg = config_mod.load()
    plan = _plan(cfg)
    clock = ManualClock()
    bus = LoopbackBus("fuzz")
    service = Service(cfg, plan, bus, clock, rx_mode="poll")
    gen = Generator(plan, random.Random(args.seed))
    deliver = service.receiver.deliver
    gate = cfg.control.gate
    bad: list[str] = []
    ticks = 0
    t0 = time.perf_counter()
    try:
        for i in range(1, args.frames + 1):
            deliver(gen.next())
            if i % FRAMES_PER_TICK == 0:
                ticks += 1
                clock.t = ticks * PERIOD_S
                service.tick(clock.t, ticks)
                out = service.last_outputs
                for name in OUTPUT_SIGNAL_NAMES:
                    if not math.isfinite(getattr(out, name)):
                        bad.append(f"tick {ticks}: {name} = {getattr(out, name)}")
                if not gate.p_min_bar <= out.target_pressure_bar <= gate.p_max_bar:
                    bad.append(f"tick {ticks}: target pressure {out.target_pressure_bar} outside the gate")
    finally:
        bus.shutdown()
    elapsed = time.perf_counter() - t0
    c = service.parser.counters()
    total = lambda suffix: sum(v for k, v in c.items() if k.endswith(suffix))  # noqa: E731
    link = service.link
    print(f"fuzz_frames: {args.frames} frames, {ticks} ticks in {elapsed:.1f} s: "
          f"{args.frames / elapsed:,.0f} frames/s (generation included)")
    print(f"  parser: received {total('.received')}, crc_error {total('crc_error')}, counter_repeat "
          f"{total('counter_repeat')}, counter_jump {total('counter_jump')}, wrong_dlc {total('wrong_dlc')}, "
          f"out_of_range {total('out_of_range')}, non_finite {total('non_finite')}, unknown_id "
          f"{c['unknown_id']}, foreign_sender {c['foreign_sender']}, malformed {c['malformed']}")
    print(f"  receiver: own echoes {service.receiver.own_echo}, remote {service.receiver.remote_frames}; "
          f"link: error_frames {link.error_frames}, bus_off {link.bus_off}, restarted {link.restarted}")
    ok = not bad and c["malformed"] == 0 and args.frames >= GOAL_FRAMES
    for line in bad[:5]:
        print(f"  FAIL: {line}")
    if c["malformed"]:
        print(f"  FAIL: the parser's catch-all fired {c['malformed']} times")
    print(f"fuzz_frames: {'OK' if ok else 'FAIL'} (goal: >= {GOAL_FRAMES:,} frames, no exception, "
          f"no non-finite output)")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())

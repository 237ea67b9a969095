"""The daemon on python-can's virtual bus: rates, E2E on what it sends, validity, fallback, freeze."""

from __future__ import annotations

import asyncio
import itertools
import math

import can
import pytest

from ecu_helpers import STEADY, Ecu, reference_crc8_j1850
from clutchd import config as config_mod
from clutchd.bus.codec import load_database
from clutchd.clock import MonotonicClock, SimClock
from clutchd.core.types import CTRL_FALLBACK, CTRL_TORQUE
from clutchd.service import Service

_channel = itertools.count()



@pytest.fixture(scope="module")
def cfg():
    return config_mod.load()


@pytest.fixture(scope="module")
def plan(cfg):
    return config_mod.compile(cfg)[0]


@pytest.fixture(scope="module")
def db(cfg):
    return load_database(config_mod.resolve_dbc_paths(cfg))[0]


def _buses():
    kw = {"interface": "virtual", "channel": f"svc-{next(_channel)}", "preserve_timestamps": True}
    return can.Bus(**kw), can.Bus(**kw)


def check_e2e(db, msg: can.Message) -> None:
    """bus.md's E2E, recomputed from the definition (independent of clutchd's e2e module)."""
    m = db.get_message_by_frame_id(msg.arbitration_id)
    crc_sig = m.get_signal_by_name(f"{m.name}_CRC")
    zeroed = bytearray(msg.data)
    zeroed[crc_sig.start // 8] = 0  # the CRC signal is byte-aligned in clutchd.dbc
    assert crc_sig.start % 8 == 0 and crc_sig.length == 8
    crc = reference_crc8_j1850(m.frame_id.to_bytes(2, "little") + bytes(zeroed))
    assert msg.data[crc_sig.start // 8] == crc, f"{m.name}: bad CRC"


class Restbus:
    """The six input frames every 10 ms on the simulated clock; frames can be stopped."""

    def __init__(self, db, bus, clock, values=STEADY):
        self.ecu, self.bus, self.clock = Ecu(db), bus, clock
        self.values = {k: dict(v) for k, v in values.items()}
        self.silent: set[str] = set()
        self.corrupt: set[str] = set()
        self.repeat: set[str] = set()
        self.received: list[can.Message] = []

    async def run(self, until_s: float) -> None:
        t = 0.0
        last = {}
        while t < until_s:
            await self.clock.sleep_until(t)
            while (m := self.bus.recv(0)) is not None:
                self.received.append(m)
            for frame, values in self.values.items():
                if frame in self.silent:
                    continue
                if frame in self.repeat and frame in last:
                    counter = last[frame]
                else:
                    counter = None
                msg = self.ecu.message(frame, values, t_s=t, counter=counter,
                                       corrupt_crc=frame in self.corrupt)
                last[frame] = _counter_of(self.ecu.db, frame, msg.data)
                self.bus.send(msg)
            t += 0.01


def _counter_of(db, frame, data):
    return db.get_message_by_name(frame).decode(data, decode_choices=False)[f"{frame}_Counter"]


def run_sim(cfg, plan, db, script, until_s):
    """Service + Restbus on a SimClock; ``script(t_s, restbus)`` runs at every tick."""
    daemon_bus, ecu_bus = _buses()
    clock = SimClock()
    service = Service(cfg, plan, daemon_bus, clock, rx_mode="poll")
    restbus = Restbus(db, ecu_bus, clock)
    log = []
    service.tick_hooks.append(lambda t, inp, out: (script(t, restbus), log.append(
        (t, out.ctrl_mode, out.target_pressure_bar, out.estimation_frozen, out.est_clutch_torque_nm,
         inp.request_valid, inp.measurements_valid))))

    async def bus_side():
        try:
            await restbus.run(until_s)
        finally:
            service.request_stop()

    try:
        asyncio.run(clock.run_participants(bus_side(), service.run()))
    finally:
        daemon_bus.shutdown()
        ecu_bus.shutdown()
    return service, restbus, log


@pytest.mark.realtime
def test_rates_and_e2e_in_real_time(cfg, plan, db):
    """Real time on the monotonic clock: CCU_1/CCU_2 at 100 Hz, CCU_3 at 10 Hz, all E2E-valid."""
    daemon_bus, ecu_bus = _buses()
    clock = MonotonicClock()
    service = Service(cfg, plan, daemon_bus, clock)
    ecu = Ecu(db)
    received: list[can.Message] = []
    duration_s = 2.0
    span_s: list[float] = []

    async def sender():
        t0 = clock.now()
        k = 0
        while clock.now() - t0 < duration_s:
            k += 1
            await clock.sleep_until(t0 + k * 0.01)
            for frame, values in STEADY.items():
                ecu_bus.send(ecu.message(frame, values))
            while (m := ecu_bus.recv(0)) is not None:
                received.append(m)
        span_s.append(clock.now() - t0)
        service.request_stop()

    async def main():
        await asyncio.gather(sender(), service.run())

    try:
        asyncio.run(main())
    finally:
        daemon_bus.shutdown()
        ecu_bus.shutdown()
        clock.close()
    by_id = {}
    for m in received:
        by_id.setdefault(m.arbitration_id, []).append(m)
    n1, n2, n3 = (len(by_id.get(i, [])) for i in (0x200, 0x210, 0x220))
    # The schedule is 100 Hz: ticks run plus ticks skipped (a loaded machine may wake late;
    # those are counted, not replayed) make one slot per 10 ms of the run, which lasts 2 s
    # plus however late the sender's last wake-up was. Every tick run sends CCU_1 and CCU_2,
    # every tenth slot CCU_3; the last tick or two may land after the sender left.
    ran, skipped = service.stats.ticks, service.stats.skipped
    slots_due = span_s[0] / 0.01
    assert slots_due - 5 <= ran + skipped <= slots_due + 2, (ran, skipped, slots_due)
    assert ran - 2 <= n1 <= ran and ran - 2 <= n2 <= ran, (n1, n2, ran)
    slots = ran + skipped
    assert slots // 10 - skipped - 1 <= n3 <= slots // 10 + 1, (n3, slots, skipped)
    for m in received:
        check_e2e(db, m)
    # the inputs were valid, so clutchd was controlling torque, not in fallback
    assert service.last_outputs.ctrl_mode == CTRL_TORQUE
    c = service.parser.counters()
    assert c["EMS_1.crc_error"] == 0 and c["EMS_1.counter_repeat"] == 0
    # consecutive counters of each sent frame step by one
    for frames in by_id.values():
        counters = [_counter_of(db, db.get_message_by_frame_id(f.arbitration_id).name, f.data) for f in frames]
        assert all((b - a) % 16 == 1 for a, b in zip(counters, counters[1:]))


def test_bad_crc_and_repeated_counter_are_dropped_and_counted(cfg, plan, db):
    def script(t, rb):
        # two isolated bad frames of each kind, then a run of 20 bad CRCs
        (rb.corrupt.add if (1.0 <= t < 1.01 or 1.5 <= t < 1.51 or 3.0 <= t < 3.2)
         else rb.corrupt.discard)("EMS_1")
        (rb.repeat.add if (2.0 <= t < 2.01 or 2.5 <= t < 2.51) else rb.repeat.discard)("MCU_1")

    service, _, log = run_sim(cfg, plan, db, script, 4.0)
    c = service.parser.counters()
    assert c["EMS_1.crc_error"] == 22
    assert c["MCU_1.counter_repeat"] == 2
    valid = [(t, m) for (t, _, _, _, _, _, m) in log]
    # isolated bad frames do not flip validity (leaky bucket) ...
    assert all(m for t, m in valid if 0.5 < t < 3.0)
    # ... a run of them does, and good frames bring it back
    assert not all(m for t, m in valid if 3.0 < t < 3.2)
    assert all(m for t, m in valid if t > 3.5)


def test_hcu_loss_goes_to_fallback_ramps_to_fallback_pressure_and_recovers(cfg, plan, db):
    stop_s, back_s = 2.0, 4.0

    def script(t, rb):
        (rb.silent.add if stop_s <= t < back_s else rb.silent.discard)("HCU_1")

    service, _, log = run_sim(cfg, plan, db, script, 6.0)
    timeout_s = cfg.validity.timeout_periods * 0.01
    fb = cfg.control.fallback
    before = [p for (t, mode, p, *_ ) in log if 1.5 < t < stop_s]
    p_before = before[-1]
    assert p_before > fb.pressure_bar + 0.5
    first_fb = next(t for (t, mode, *_ ) in log if t >= stop_s and mode == CTRL_FALLBACK)
    assert first_fb - stop_s <= timeout_s + 0.02
    # the ramp: never faster than the configured rate, reaching the fallback pressure
    ramp = [(t, p) for (t, mode, p, *_ ) in log if first_fb <= t < back_s]
    for (t0, p0), (t1, p1) in zip(ramp, ramp[1:]):
        assert abs(p1 - p0) <= fb.rate_bar_s * (t1 - t0) + 1e-9
    assert abs(ramp[-1][1] - fb.pressure_bar) < 1e-6
    expected_ramp_s = (p_before - fb.pressure_bar) / fb.rate_bar_s
    t_reached = next(t for t, p in ramp if abs(p - fb.pressure_bar) < 1e-6)
    assert t_reached - first_fb == pytest.approx(expected_ramp_s, abs=0.03)
    # recovery: torque control again within one timeout of the frames' return
    rec = next(t for (t, mode, *_ ) in log if t >= back_s and mode == CTRL_TORQUE)
    assert rec - back_s <= timeout_s + 0.02


def test_ems_loss_freezes_estimation_feedforward_goes_on_and_recovers(cfg, plan, db):
    stop_s, back_s = 2.0, 3.0

    def script(t, rb):
        (rb.silent.add if stop_s <= t < back_s else rb.silent.discard)("EMS_1")

    service, _, log = run_sim(cfg, plan, db, script, 4.5)
    timeout_s = cfg.validity.timeout_periods * 0.01
    during = [row for row in log if stop_s + timeout_s + 0.02 < row[0] < back_s]
    assert during and all(frozen for (_, _, _, frozen, *_ ) in during)
    # feedforward continues: still torque control with the same non-zero pressure command
    assert all(mode == CTRL_TORQUE and p > 0.5 for (_, mode, p, *_ ) in during)
    # the estimate holds while frozen (it cannot be computed without engine data)
    est = [e for (*_, e, _, _) in during]
    assert max(est) - min(est) < 1e-9
    after = [row for row in log if row[0] > back_s + timeout_s + 0.05]
    assert after and not any(frozen for (_, _, _, frozen, *_ ) in after)
    assert all(math.isfinite(row[4]) for row in log)

"""The fault tests' rig: clutchd's Service on a fault-injecting bus against a scripted restbus.

On the simulated clock: the restbus (ECUs) sends the six input frames every
10 ms, E2E-protected with cantools and the reference CRC (independent of
clutchd's codec), and records every frame clutchd puts on the bus with the
time it arrived. clutchd's bus is a ``FaultyBus`` whose ``FaultInjector`` runs a
schedule of fault windows on the same clock. ``episode`` turns one fault window
into the figures of the README table (ticks to fallback, to recovery, survived).
"""

from __future__ import annotations

import asyncio
import itertools
import math
from dataclasses import dataclass, field

import can

from clutchd.bus.faulty import FaultInjector, FaultyBus
from clutchd.bus.loopback import LoopbackBus
from clutchd.clock import SimClock
from clutchd.core.types import CTRL_FALLBACK, CTRL_TORQUE
from clutchd.service import FAULT_FLAG_BUS, Service
from ecu_helpers import STEADY, Ecu

PERIOD_S = 0.01
CCU_1, CCU_2 = 0x200, 0x210
_channels = itertools.count()



class Restbus:
    """The input frames every period; ``extra(t)`` may add frames; records clutchd's frames."""

    def __init__(self, db, bus: can.BusABC, clock, values=STEADY) -> None:
        ecu = Ecu(db)
        self.db, self.bus, self.clock = db, bus, clock
        self.ids = {f: db.get_message_by_name(f).frame_id for f in values}
        # values are constant: one payload per counter value, encoded once
        self.payloads = {f: [ecu.payload(f, v, counter=c) for c in range(16)] for f, v in values.items()}
        self.silent: set[str] = set()
        self.extra = None
        self.received: list[tuple[float, can.Message]] = []    # (arrival time, clutchd's frame)

    def send_cycle(self, k: int, t_s: float = 0.0) -> None:
        """Period ``k``'s frames (E2E counter k mod 16), stamped ``t_s``, but the silent ones."""
        for frame, payloads in self.payloads.items():
            if frame not in self.silent:
                self.bus.send(can.Message(timestamp=t_s, arbitration_id=self.ids[frame],
                                          is_extended_id=False, data=payloads[k % 16]))

    async def run(self, until_s: float) -> None:
        for k in itertools.count():
            t = k * PERIOD_S
            if t >= until_s:
                return
            await self.clock.sleep_until(t)
            while (m := self.bus.recv(0)) is not None:
                self.received.append((t, m))
            self.send_cycle(k, t)
            for msg in (self.extra(t) if self.extra is not None else ()):
                self.bus.send(msg)


@dataclass
class Run:
    service: Service
    restbus: Restbus
    injector: FaultInjector
    ticks: list = field(default_factory=list)    # (t, ctrl_mode, p_t, link state, flags, p_target)


def run_service(cfg, plan, db, until_s: float, schedule=(), extra=None, script=None,
                values=STEADY, **service_kwargs) -> Run:
    """Service on a FaultyBus (faults per ``schedule``) vs the restbus, on a SimClock;
    ``service_kwargs`` go to ``Service`` (state file, learned values, fault memory)."""
    clock = SimClock()
    channel = f"faults-{next(_channels)}"
    injector = FaultInjector(clock.now, schedule)
    daemon_bus = FaultyBus(channel, injector=injector, preserve_timestamps=True)
    ecu_bus = LoopbackBus(channel)
    service = Service(cfg, plan, daemon_bus, clock, rx_mode="poll", **service_kwargs)
    restbus = Restbus(db, ecu_bus, clock, values)
    restbus.extra = extra
    run = Run(service, restbus, injector)

    def hook(t, inp, out):
        # the feedforward's target for the request and the current learned values (W37/W38, the
        # valve's play and the drag), before its rate limit
        req = inp.clutch_torque_req_nm
        target = service.controller.feedforward.target_bar if math.isfinite(req) else math.nan
        run.ticks.append((t, out.ctrl_mode, out.target_pressure_bar, service.link.state,
                          out.fault_flags, target))
        if script is not None:
            script(t, restbus, service)

    service.tick_hooks.append(hook)

    async def bus_side():
        try:
            await restbus.run(until_s)
        finally:
            service.request_stop()

    try:
        asyncio.run(clock.run_participants(bus_side(), service.run()))
    finally:
        service.link.stop()
        daemon_bus.shutdown()
        ecu_bus.shutdown()
    return run


def ccu_field(db, msg: can.Message, signal: str) -> float:
    return db.get_message_by_frame_id(msg.arbitration_id).decode(msg.data, decode_choices=False)[signal]


@dataclass
class Episode:
    start_s: float
    end_s: float
    ticks_to_fallback: int | None     # None: clutchd stayed out of fallback
    ticks_to_recovery: int | None     # None: not recovered within the run
    survived: bool
    why_not: str = ""


def episode(run: Run, start_s: float, end_s: float, gate, recover_within_ticks: int,
            until_s: float, p_tol_bar: float = 0.01) -> Episode:
    """The figures of one fault window.

    ticks_to_fallback  first tick at or after the start in CTRL_FALLBACK, in ticks
    ticks_to_recovery  first tick at or after the end in torque control whose CCU_1
                       reached the restbus, in ticks
    survived           no loss of control: every tick slot ran (none lost or replayed),
                       every command finite, within the gate's limits and rate, every
                       CCU_1 the restbus got was sent in the period it arrived (no stale
                       command, at most one per period: no burst), recovered within
                       ``recover_within_ticks``, and the target pressure back on the
                       feedforward's target for the request (as close as before the
                       fault, + ``p_tol_bar``) within 20 ticks more
    """
    ticks = [row for row in run.ticks if start_s - 0.5 <= row[0] <= until_s]
    problems = []
    for a, b in zip(ticks, ticks[1:]):
        if abs(b[0] - a[0] - PERIOD_S) > 1e-9:
            problems.append(f"tick gap {a[0]:.2f}->{b[0]:.2f}")
            break
    for t, _, p, *_ in ticks:
        if not (math.isfinite(p) and gate.p_min_bar <= p <= gate.p_max_bar):
            problems.append(f"p_t {p} at {t:.2f}")
            break
    step = gate.p_rate_bar_s * PERIOD_S + 1e-9
    if any(abs(b[2] - a[2]) > step for a, b in zip(ticks, ticks[1:])):
        problems.append("p_t rate")
    arrivals = [(t_rx, m.timestamp) for t_rx, m in run.restbus.received
                if m.arbitration_id == CCU_1 and start_s - 0.5 <= t_rx <= until_s]
    stale = [(a, s) for a, s in arrivals if a - s > PERIOD_S + 1e-9]
    if stale:
        problems.append(f"{len(stale)} stale CCU_1 (first sent {stale[0][1]:.2f}, arrived {stale[0][0]:.2f})")
    per_period: dict[float, int] = {}
    for a, _ in arrivals:
        per_period[round(a, 6)] = per_period.get(round(a, 6), 0) + 1
    if per_period and max(per_period.values()) > 1:
        problems.append("burst: several CCU_1 in one period")
    fallback = next((t for t, mode, *_ in ticks if t >= start_s and mode == CTRL_FALLBACK), None)
    ticks_to_fallback = None if fallback is None or fallback > end_s + 0.5 else round((fallback - start_s) / PERIOD_S)
    sent_stamps = {round(s, 6) for a, s in arrivals}
    recovered = next((t for t, mode, *_ in ticks if t >= end_s and mode == CTRL_TORQUE
                      and round(t, 6) in sent_stamps), None)
    ticks_to_recovery = None if recovered is None else round((recovered - end_s) / PERIOD_S)
    if ticks_to_recovery is None or ticks_to_recovery > recover_within_ticks:
        problems.append(f"recovery after {ticks_to_recovery} ticks")
    else:
        off_before = next(abs(p - target) for t, _, p, *_, target in reversed(ticks) if t < start_s)
        back = [(p, target) for t, _, p, *_, target in ticks if recovered <= t <= recovered + 20 * PERIOD_S]
        off_back = abs(back[-1][0] - back[-1][1])
        if not off_back <= off_before + p_tol_bar:
            problems.append(f"p_t {back[-1][0]:.3f} bar not back on its target {back[-1][1]:.3f}")
    return Episode(start_s, end_s, ticks_to_fallback, ticks_to_recovery, not problems, "; ".join(problems))


def bus_flag_seen_after(run: Run, db, t_s: float, within_s: float) -> bool:
    """A CCU_2 with FaultFlags bit 0 (bus) arrived in [t_s, t_s + within_s]."""
    return any(t_s <= t <= t_s + within_s and int(ccu_field(db, m, "FaultFlags")) & FAULT_FLAG_BUS
               for t, m in run.restbus.received if m.arbitration_id == CCU_2)

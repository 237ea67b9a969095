"""The fault rig (tests/faults/fault_rig.py) with the diagnostics' extras: a restored fault memory
and its file, learned values and their file, on the simulated clock."""

from __future__ import annotations

import asyncio
import itertools
import math

from clutchd.bus.faulty import FaultInjector, FaultyBus
from clutchd.bus.loopback import LoopbackBus
from clutchd.clock import SimClock
from clutchd.service import Service
from ecu_helpers import STEADY
from fault_rig import Restbus, Run

_channels = itertools.count()


def run_diag(cfg, plan, db, until_s: float, schedule=(), extra=None, script=None, values=STEADY,
             fault_memory=None, fault_memory_path=None, state_path=None, learned=None) -> Run:
    """``fault_rig.run_service`` plus the fault memory (restored, saved to its path) and learned values."""
    clock = SimClock()
    channel = f"diag-sim-{next(_channels)}"
    injector = FaultInjector(clock.now, schedule)
    daemon_bus = FaultyBus(channel, injector=injector, preserve_timestamps=True)
    ecu_bus = LoopbackBus(channel)
    service = Service(cfg, plan, daemon_bus, clock, rx_mode="poll", state_path=state_path, learned=learned,
                      fault_memory=fault_memory, fault_memory_path=fault_memory_path)
    restbus = Restbus(db, ecu_bus, clock, values)
    restbus.extra = extra
    run = Run(service, restbus, injector)

    def hook(t, inp, out):
        run.ticks.append((t, out.ctrl_mode, out.target_pressure_bar, service.link.state, out.fault_flags,
                          math.nan))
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

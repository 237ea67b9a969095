"""Bus faults through faulty.FaultyBus: clutchd keeps ticking, falls back, reopens, recovers, counts.

Each fault kind is injected five times (windows of 0.05 to 1.5 s, 3 s apart) into a
run of the real Service against the restbus on the simulated clock. Every window
must be survived without loss of control (fault_rig.episode), inputs lost for
longer than their timeout must put clutchd in fallback within that timeout, and
every window must be counted, in STATUS and on CCU_2.FaultFlags.
"""

from __future__ import annotations

import asyncio
import errno
import time

import can
import pytest

import fault_table as table
from fault_rig import PERIOD_S, Restbus, bus_flag_seen_after, episode, run_service
from clutchd.bus.faulty import FaultInjector, FaultyBus
from clutchd.bus.loopback import LoopbackBus
from clutchd.bus.transport import LINK_UP, Transmitter
from clutchd.clock import MonotonicClock
from clutchd.core.types import CTRL_TORQUE
from clutchd.service import Service

DURATIONS_S = (0.05, 0.15, 0.4, 0.8, 1.5)
GAP_S = 3.0
FIRST_S = 1.0

# kind -> (table label, inputs lost while on)
KINDS = {
    "down": ("interface down, then up", True),
    "bus_off": ("bus-off (error frame), restart", True),
    "enobufs": ("ENOBUFS on every send", False),
    "recv_raise": ("recv raising (EIO), poll mode", True),
    "dead": ("bus object dies (reopen needed)", True),
}
# A dead bus stays dead after the fault: its outage lasts until the reopen (>= reopen_after_s,
# longer than the inputs' timeout), so even its shortest window ends in fallback.
OUTAGE_OUTLASTS_FAULT = {"dead"}


def _schedule(kind):
    windows, t = [], FIRST_S
    for d in DURATIONS_S:
        windows.append((kind, t, t + d))
        t += d + GAP_S
    return windows, t


def _recover_bound_ticks(cfg) -> int:
    sup = cfg.supervision
    # a closed bus waits at most the longest backoff, after at most reopen_after_s of failing
    return round((sup.reopen_backoff_max_s + sup.reopen_after_s) / PERIOD_S) + 5


@pytest.mark.parametrize("kind", list(KINDS))
def test_bus_fault_is_survived_counted_and_recovered(cfg, plan, db, kind):
    label, inputs_lost = KINDS[kind]
    windows, until_s = _schedule(kind)
    run = run_service(cfg, plan, db, until_s, windows)
    link, injector = run.service.link, run.injector
    timeout_ticks = round(cfg.validity.timeout_periods)
    bound = _recover_bound_ticks(cfg)
    episodes = [episode(run, start, end, cfg.control.gate, bound, until_s) for _, start, end in windows]

    assert injector.injected[kind] == len(windows)
    for ep in episodes:
        assert ep.survived, f"{kind} {ep.start_s:.2f}-{ep.end_s:.2f}: {ep.why_not}"
        lost_ticks = (ep.end_s - ep.start_s) / PERIOD_S
        if not inputs_lost:
            assert ep.ticks_to_fallback is None
        elif lost_ticks > timeout_ticks + 2 or kind in OUTAGE_OUTLASTS_FAULT:
            # inputs stale after their timeout -> fallback, not later
            assert ep.ticks_to_fallback is not None and ep.ticks_to_fallback <= timeout_ticks + 2, ep
        elif lost_ticks < timeout_ticks - 1:
            assert ep.ticks_to_fallback is None, ep    # a short outage is bridged by freshness
        # the fault is on the bus afterwards: CCU_2.FaultFlags bit 0
        assert bus_flag_seen_after(run, db, ep.end_s, cfg.supervision.fault_flag_hold_s), ep
    # counted: one fault episode and one recovery per window, plus the kind's own counters
    assert link.faults == len(windows) and link.recoveries == len(windows), link.counters()
    assert link.state == LINK_UP
    fx = injector.effects
    if kind == "down":
        assert link.netdown > 0 and link.closes == 0         # the socket survives a down interface
        assert link.recv_errors == len(windows)               # one ENETDOWN per window
    elif kind == "bus_off":
        assert link.bus_off == len(windows) and link.restarted == len(windows)
        assert fx["tx_queued"] == 0 and fx["tx_released_stale"] == 0   # nothing sent while bus-off
        assert link.send_errors == 0
    elif kind == "enobufs":
        assert link.enobufs == link.send_errors > 0 and link.closes == 0
    elif kind == "recv_raise":
        assert link.recv_errors > 0 and link.closes >= 1 and link.reopens == link.closes
    elif kind == "dead":
        assert link.closes >= len(windows) and link.reopens >= len(windows) and link.open_failed > 0
        assert fx["opens_refused"] == link.open_failed
    status = run.service.status_line()
    assert f"bus_faults={len(windows)} recovered={len(windows)}" in status, status

    counters = {k: v for k, v in link.counters().items() if v and k not in ("faults", "recoveries")}
    bridged = sum(e.ticks_to_fallback is None for e in episodes)
    note = (" (inputs kept)" if not inputs_lost else
            f" ({bridged} window shorter than the timeout: bridged)" if bridged else "")
    table.record(kind, table.Row(
        label, len(episodes), sum(e.survived for e in episodes),
        table.ticks([e.ticks_to_fallback for e in episodes]) + note,
        table.ticks([e.ticks_to_recovery for e in episodes]),
        f"faults={link.faults}, recoveries={link.recoveries}, "
        + ", ".join(f"{k}={v}" for k, v in counters.items()) + "; CCU_2.FaultFlags bit 0"))


def test_each_fault_behaves_as_socketcan_shows_it():
    """The model behind the rows above, on a loopback pair (one fault at a time)."""
    injector = FaultInjector()
    bus, peer = FaultyBus("model", injector=injector), LoopbackBus("model")
    frame = can.Message(arbitration_id=0x100, is_extended_id=False, data=bytes(8))
    try:
        peer.send(frame)
        assert bus.recv(0) is not None                         # no fault: transparent
        injector.begin("down")
        peer.send(frame)
        with pytest.raises(can.CanOperationError) as e:
            bus.recv(0)
        assert e.value.error_code == errno.ENETDOWN            # once ...
        assert bus.recv(0) is None                             # ... then nothing: the frame is lost
        with pytest.raises(can.CanOperationError) as e:
            bus.send(frame)
        assert e.value.error_code == errno.ENETDOWN
        injector.end("down")
        bus.send(frame)
        assert peer.recv(0) is not None
        injector.begin("enobufs")
        with pytest.raises(can.CanOperationError) as e:
            bus.send(frame)
        assert e.value.error_code == errno.ENOBUFS
        injector.end("enobufs")
        injector.begin("recv_raise")
        for _ in range(3):
            with pytest.raises(can.CanOperationError) as e:
                bus.recv(0)
            assert e.value.error_code == errno.EIO
        injector.end("recv_raise")
        injector.begin("dead")
        with pytest.raises(can.CanInitializationError):
            FaultyBus("model", injector=injector)               # no such device while dead
        injector.end("dead")
        with pytest.raises(can.CanOperationError):
            bus.recv(0)                                        # the old object stays dead
        again = FaultyBus("model", injector=injector)         # a new one works
        peer.send(frame)
        assert again.recv(0) is not None
        again.shutdown()
        assert dict(injector.injected) == {"down": 1, "enobufs": 1, "recv_raise": 1, "dead": 1}
    finally:
        bus.shutdown()
        peer.shutdown()


def test_the_bus_off_model_would_burst_stale_frames_without_clutchd_holding_back():
    """Control for the bus-off row: a sender that does not stop at bus-off gets its old
    frames sent in one burst at the restart (the interface's queue), so that row's
    'no stale frame' can fail."""
    injector = FaultInjector()
    bus, peer = FaultyBus("burst-model", injector=injector), LoopbackBus("burst-model")
    try:
        tx = Transmitter(bus, {0x200}, clock=lambda: 1.0)
        injector.begin("bus_off")
        results = [tx.send(0x200, bytes(8)) for _ in range(12)]
        assert results == [True] * 10 + [False] * 2            # queued, then ENOBUFS
        assert tx.last_error.error_code == errno.ENOBUFS
        assert peer.recv(0) is None
        injector.end("bus_off")
        assert bus.recv(0).is_error_frame                      # BUSOFF
        assert bus.recv(0).is_error_frame                      # RESTARTED; the queue went out
        burst = [peer.recv(0) for _ in range(10)]
        assert all(m is not None and m.timestamp == 1.0 for m in burst)
    finally:
        bus.shutdown()
        peer.shutdown()


# python-can's Notifier re-raises in its thread after reporting the error: that is the fault
@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")
@pytest.mark.realtime
def test_recv_raising_in_the_notifier_thread_is_caught_and_the_reader_restarted(cfg, plan, db):
    """Live mode (python-can Notifier on the virtual bus, real clock): a recv that raises ends
    python-can's reader thread (its asyncio path only reports it); clutchd notices, reopens
    and receives again."""
    clock = MonotonicClock()
    t0 = time.monotonic()
    windows = [("recv_raise", t0 + 1.0 + i * 1.2, t0 + 1.3 + i * 1.2) for i in range(3)]
    until_s = 1.0 + 3 * 1.2 + 0.3
    injector = FaultInjector(time.monotonic, windows)
    channel = f"faults-notifier-{id(injector)}"
    daemon_bus = FaultyBus(channel, injector=injector, inner_interface="virtual")
    ecu_bus = can.Bus(interface="virtual", channel=channel)
    service = Service(cfg, plan, daemon_bus, clock)
    log = []
    service.tick_hooks.append(lambda t, inp, out: log.append((t, out.ctrl_mode, inp.request_valid,
                                                              service.link.state)))
    ecu = Restbus(db, ecu_bus, None)

    async def ecus():
        k = 0
        while time.monotonic() - t0 < until_s:
            k += 1
            await clock.sleep_until(t0 + k * PERIOD_S)
            ecu.send_cycle(k)
            while ecu_bus.recv(0) is not None:
                pass
        service.request_stop()

    async def main():
        await asyncio.gather(ecus(), service.run())

    try:
        asyncio.run(main())
    finally:
        service.link.stop()
        daemon_bus.shutdown()
        ecu_bus.shutdown()
        clock.close()
    link = service.link
    assert injector.injected["recv_raise"] == 3
    assert link.reader_died >= 3 and link.recv_errors >= 3
    assert link.reopens >= 3 and link.recoveries == link.faults == 3, link.counters()
    recovery_ticks, fallback_ticks, survived = [], [], 0
    for _, start, end in windows:
        fb = next((t for t, mode, valid, _ in log if t >= start and not valid), None)
        back = next((t for t, mode, valid, state in log
                     if t >= end and valid and mode == CTRL_TORQUE and state == LINK_UP), None)
        fallback_ticks.append(None if fb is None else round((fb - start) / PERIOD_S))
        recovery_ticks.append(None if back is None else round((back - end) / PERIOD_S))
        survived += back is not None and back - end < 1.0
    assert survived == 3, (fallback_ticks, recovery_ticks)
    table.record("recv_raise_notifier", table.Row(
        "recv raising in python-can's Notifier thread (live, real clock)", 3, survived,
        table.ticks(fallback_ticks) + " (request lost)", table.ticks(recovery_ticks),
        f"reader_died={link.reader_died}, recv_errors={link.recv_errors}, reopens={link.reopens}, "
        f"faults={link.faults}, recoveries={link.recoveries}"))

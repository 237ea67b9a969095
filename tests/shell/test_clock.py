"""The loop's clocks: a frame's reception time from the bus's own stamp."""

import time

import can
import pytest

from clutchd.bus.transport import Receiver
from clutchd.clock import FRAME_STAMP_MAX_AGE_S, MonotonicClock, SimClock


def test_monotonic_clock_puts_a_wall_clock_stamp_on_the_monotonic_base():
    clock = MonotonicClock(use_timerfd=False)
    now = time.monotonic()
    t_s = clock.frame_time(time.time() - 0.25)          # a frame received 250 ms ago
    assert t_s == pytest.approx(now - 0.25, abs=0.02)
    # no stamp (0.0), one on a device's own base, or one from the future: now
    for stamp in (0.0, 12345.6, time.time() - 2 * FRAME_STAMP_MAX_AGE_S, time.time() + 5.0, float("nan")):
        assert clock.frame_time(stamp) == pytest.approx(time.monotonic(), abs=0.02), stamp


def test_sim_clock_takes_the_simulated_stamp_never_a_future_one():
    clock = SimClock(t0_s=100.0)
    assert clock.frame_time(99.994) == 99.994
    for stamp in (100.5, 0.0, 100.0 - 2 * FRAME_STAMP_MAX_AGE_S, float("nan")):
        assert clock.frame_time(stamp) == 100.0, stamp


def test_receiver_delivers_the_reception_time_of_a_frame_drained_later():
    channel = f"clock-{time.monotonic_ns()}"
    rx = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    tx = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    clock = SimClock(t0_s=10.0)
    got = []
    receiver = Receiver(rx, lambda t, k, d, e: got.append(t), mode="poll", clock=clock.now,
                        frame_time=clock.frame_time)
    try:
        for stamp in (9.991, 9.996):
            tx.send(can.Message(timestamp=stamp, arbitration_id=0x100, is_extended_id=False, data=b"\0"))
        receiver.drain()                                  # drained at the tick, t = 10.0
    finally:
        rx.shutdown()
        tx.shutdown()
    assert got == [9.991, 9.996]


def test_bus_stamps_are_used_only_where_they_are_on_the_wall_clock():
    import dataclasses

    from clutchd import config as config_mod
    from clutchd.service import _frame_time

    cfg = config_mod.load()
    live, sim = MonotonicClock(use_timerfd=False), SimClock()

    def with_(interface, stamps="auto"):
        return dataclasses.replace(cfg, can={"interface": interface, "channel": "x"},
                                   loop=dataclasses.replace(cfg.loop, frame_stamps=stamps))

    assert _frame_time(with_("socketcan"), live) == live.frame_time
    assert _frame_time(with_("virtual"), live) == live.frame_time
    # a device clock converted once at open drifts from the wall clock: the time of hand-over
    assert _frame_time(with_("pcan"), live) is None
    assert _frame_time(with_("pcan", "bus"), live) == live.frame_time
    assert _frame_time(with_("socketcan", "arrival"), live) is None
    # the simulated buses stamp simulated time, whatever the interface
    assert _frame_time(with_("pcan", "arrival"), sim) == sim.frame_time

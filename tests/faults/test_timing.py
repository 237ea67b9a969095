"""Timing faults on the real clock: a CPU hog or a blocked loop, and a process stopped with
SIGSTOP: late ticks are counted and skipped (never replayed), the watchdog is not fed until
``healthy_after_ticks`` on-time ticks, control resumes without a burst of frames."""

from __future__ import annotations

import asyncio
import dataclasses
import os
import signal
import subprocess
import sys
import time

import can
import pytest

import fault_table as table
from fault_rig import CCU_1, CCU_2, PERIOD_S, Restbus, ccu_field
from notify_rig import NotifySocket, status_field
from clutchd.clock import MonotonicClock
from clutchd.core.types import CTRL_TORQUE
from clutchd.sdnotify import SdNotify
from clutchd.service import FAULT_FLAG_DATA, Service

WATCHDOG_USEC = 100_000          # systemd's WatchdogSec: feed every 50 ms
HOG_S, BLOCK_S = 0.3, 0.5        # a CPU hog in the loop thread, then a blocking call


def _spin(seconds: float) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        pass


@pytest.mark.realtime
def test_cpu_hog_and_blocked_loop_skip_ticks_withhold_the_watchdog_and_resume_without_burst(
        cfg, plan, db, tmp_path, monkeypatch):
    monkeypatch.setenv("WATCHDOG_USEC", str(WATCHDOG_USEC))
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    cfg = dataclasses.replace(cfg, loop=dataclasses.replace(cfg.loop, status_interval_s=0.05))
    healthy_after_s = cfg.supervision.healthy_after_ticks * PERIOD_S
    sock = NotifySocket(tmp_path / "notify")
    channel = f"faults-timing-{os.getpid()}"
    daemon_bus = can.Bus(interface="virtual", channel=channel)
    ecu_bus = can.Bus(interface="virtual", channel=channel)
    clock = MonotonicClock()
    service = Service(cfg, plan, daemon_bus, clock, notify=SdNotify(sock.path))
    ecu = Restbus(db, ecu_bus, None)
    stalls: list[tuple[float, float, float]] = []      # (monotonic start, end, wall end)
    t0 = time.monotonic()
    plan_s = [(1.5, _spin, HOG_S), (3.0, time.sleep, BLOCK_S)]
    modes, streaks = [], []

    def fed_after(stall) -> bool:
        return any(t > stall[1] for t in sock.times("WATCHDOG=1"))

    def hook(t, inp, out):
        modes.append((t, out.ctrl_mode))
        streaks.append((time.monotonic(), service.on_time_ticks))
        # the next stall only once the watchdog is fed again after the last one: a loaded
        # machine may need longer than the planned gap to string healthy_after_ticks together
        if plan_s and t - t0 >= plan_s[0][0] and (not stalls or fed_after(stalls[-1])):
            _, stall, seconds = plan_s.pop(0)
            start = time.monotonic()
            stall(seconds)                              # the loop thread is busy / blocked
            stalls.append((start, time.monotonic(), time.time()))

    service.tick_hooks.append(hook)

    async def ecus():
        k = 0
        # on a loaded machine more ticks may be late: run on until the watchdog is fed again
        while time.monotonic() - t0 < 4.5 or not (
                (len(stalls) == 2 and fed_after(stalls[1])) or time.monotonic() - t0 > 60):
            k += 1
            await clock.sleep_until(t0 + k * PERIOD_S)
            ecu.send_cycle(k)
        service.request_stop()

    async def main():
        await asyncio.gather(ecus(), service.run())

    try:
        asyncio.run(main())
    finally:
        clock.close()
        daemon_bus.shutdown()
        sock.close()
    frames, flags = [], []
    while (m := ecu_bus.recv(0)) is not None:
        if m.arbitration_id == CCU_1:
            frames.append(m.timestamp)
        elif m.arbitration_id == CCU_2:
            flags.append((m.timestamp, int(ccu_field(db, m, "FaultFlags"))))
    ecu_bus.shutdown()

    assert len(stalls) == 2, f"the watchdog was not fed again within 60 s of stall {len(stalls)}"
    stats = service.stats
    stall_ticks = [(end - start) / PERIOD_S for start, end, _ in stalls]
    assert stats.skipped >= sum(stall_ticks) - 4, (stats.skipped, stall_ticks)
    # the loaded test machine may add late ticks of its own: at least the two stalls
    assert service.counters.late_ticks >= 2
    assert len(frames) <= stats.ticks                   # one CCU_1 per tick run, none replayed
    watchdog = sock.times("WATCHDOG=1")
    to_feed, to_control, bursts = [], [], []
    healthy_after = cfg.supervision.healthy_after_ticks
    for start, end, wall_end in stalls:
        # not fed from the stall until the first tick that ends healthy_after_ticks on-time
        # ticks in a row (later than healthy_after_s if the loaded machine made more ticks late) ...
        t_healthy = next(t for t, n in streaks if t > end and n >= healthy_after)
        assert t_healthy - end >= healthy_after_s - 2 * PERIOD_S
        assert not [t for t in watchdog if start < t < t_healthy - 0.005], (start, end, t_healthy)
        # ... and then fed at once
        again = min(t for t in watchdog if t > end)
        assert again - t_healthy < WATCHDOG_USEC / 2e6 + 0.1, (again, t_healthy)
        to_feed.append(round((again - end) / PERIOD_S))
        # no burst: after the stall at most one CCU_1 per period (one more for a tick already due)
        after = [ts for ts in frames if wall_end <= ts <= wall_end + 0.1]
        bursts.append(len(after))
        assert len(after) <= 0.1 / PERIOD_S + 2, len(after)
        # the late ticks are on the bus: CCU_2.FaultFlags bit 1 (input or timing)
        assert any(wall_end <= ts <= wall_end + 0.2 and f & FAULT_FLAG_DATA for ts, f in flags)
        back = next(t for t, mode in modes if t >= end and mode == CTRL_TORQUE)
        to_control.append(round((back - end) / PERIOD_S))
    status = sock.last("STATUS=")
    assert status is not None and status_field(status, "skipped") == stats.skipped
    assert status_field(status, "late_ticks") == service.counters.late_ticks
    table.record("late_tick", table.Row(
        f"late ticks: {HOG_S:g} s CPU hog, {BLOCK_S:g} s blocked loop (real clock)", 2, 2,
        "- (inputs and outputs stall together)",
        f"{table.ticks(to_control)} (watchdog fed again after {table.ticks(to_feed)})",
        f"skipped={stats.skipped}, late_ticks={service.counters.late_ticks}, CCU_1 in the 10 periods after: "
        f"{table.ticks(bursts)}; CCU_2.FaultFlags bit 1"))


@pytest.mark.realtime
def test_sigstop_sigcont_counts_skipped_ticks_and_withholds_the_watchdog(tmp_path):
    """The daemon as a process (``clutchd run``), stopped for 0.5 s with SIGSTOP."""
    conf = tmp_path / "clutchd.yaml"
    conf.write_text("loop:\n  status_interval_s: 0.05\n")
    sock = NotifySocket(tmp_path / "notify")
    env = dict(os.environ, NOTIFY_SOCKET=sock.path, WATCHDOG_USEC="200000")
    env.pop("WATCHDOG_PID", None)
    proc = subprocess.Popen([sys.executable, "-m", "clutchd", "run", "--config", str(conf),
                             "--bus", "virtual:faults-sigstop"], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    stop_s = 0.5
    try:
        # generous: start-up and 50 on-time ticks on a loaded machine (returns as soon as fed)
        assert sock.wait_for("WATCHDOG=1", 60.0), "never became healthy"
        time.sleep(0.3)
        proc.send_signal(signal.SIGSTOP)
        time.sleep(stop_s)
        proc.send_signal(signal.SIGCONT)
        resumed = time.monotonic()
        # fed again after 50 on-time ticks (later if the loaded machine makes more ticks late)
        end = resumed + 40.0
        while time.monotonic() < end and not [t for t in sock.times("WATCHDOG=1") if t > resumed]:
            time.sleep(0.05)
        time.sleep(0.2)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
        sock.close()
    assert proc.returncode == 0, err
    healthy_after_s = 50 * PERIOD_S
    watchdog = sock.times("WATCHDOG=1")
    # stamped when the test reads them: one read while the daemon was stopped was sent before
    # the stop (in flight), so the window that counts opens at the resume
    assert not [t for t in watchdog if resumed < t < resumed + healthy_after_s - 0.05]
    again = min(t for t in watchdog if t > resumed)
    statuses = [m for t, m in sock.messages if m.startswith("STATUS=") and t > resumed + 0.2]
    skipped = status_field(statuses[-1], "skipped")
    assert skipped >= stop_s / PERIOD_S - 5, skipped
    assert status_field(statuses[-1], "late_ticks") >= 1
    assert "ms late" in err and "skipped" in err
    assert sock.times("READY=1") and sock.times("STOPPING=1")
    table.record("sigstop", table.Row(
        f"process stopped {stop_s:g} s (SIGSTOP, SIGCONT)", 1, 1, "- (the whole process stops)",
        f"watchdog fed again after {round((again - resumed) / PERIOD_S)}",
        f"skipped={skipped}, late_ticks={status_field(statuses[-1], 'late_ticks')}; "
        f"in STATUS via sd_notify"))

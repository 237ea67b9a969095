"""Closed loop on a bus: the virtual vehicle and clutchd, on one clock.

``run_vehicle`` is the asyncio shell around ``sim.ecus.VirtualVehicle`` (which
does no I/O): it wakes at the vehicle's next event, sends the frames that are
due with their simulated timestamps and hands clutchd's frames back to the
actuator ECU. ``closed_loop`` runs it beside a real ``Service`` on python-can's
virtual bus and a ``SimClock``: the real encode -> bus -> decode path, as fast as
the CPU allows, deterministic. The demo and the in-process HIL tests use it;
``clutchd sim`` uses ``run_vehicle`` alone against a separate ``clutchd run``.
"""

from __future__ import annotations

import asyncio
import itertools
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import can

from clutchd import config as config_mod
from clutchd.bus.transport import Receiver
from clutchd.clock import Clock, SimClock
from clutchd.config import Config
from clutchd.core.learned import LearnedState
from clutchd.core.types import TickInputs, TickOutputs
from clutchd.service import Service, load_learned
from clutchd.sim.ecus import VirtualVehicle, Wire
from clutchd.sim.scenario import Scenario

_channels = itertools.count()
WAKE_LEAD_S = 1e-6  # batched wake-ups fall this much before clutchd's tick, never after it
STAMP_DECIMALS = 6   # SO_TIMESTAMP and candump logs: microseconds


class CandumpRecorder:
    """``record`` callback writing a candump ``-l`` log (``(ts) iface ID#DATA``) via python-can."""

    def __init__(self, path: str | Path, channel: str, time_offset_s: float = 0.0):
        """``time_offset_s`` is added to each stamp (monotonic -> Unix time for live runs)."""
        self._writer = can.CanutilsLogWriter(str(path), channel=channel)
        self._msg = can.Message(is_extended_id=False)
        self._offset_s = time_offset_s

    def __call__(self, t_s: float, arbitration_id: int, data: bytes) -> None:
        m = self._msg
        m.timestamp, m.arbitration_id, m.data, m.dlc = t_s + self._offset_s, arbitration_id, data, len(data)
        self._writer.on_message_received(m)

    def close(self) -> None:
        self._writer.stop()


async def run_vehicle(vehicle: VirtualVehicle, bus: can.BusABC, clock: Clock,
                      until_s: float | None = None,
                      record: Callable[[float, int, bytes], None] | None = None,
                      wake_period_s: float | None = None) -> None:
    """Play the vehicle on ``bus`` until its scenario ends (or ``until_s`` of scenario time).

    Without ``wake_period_s`` the vehicle wakes at each of its events (real time on
    a real bus). With it, it wakes once per period just before clutchd's ticks and
    sends what fell due since, each frame stamped with its own time: on the
    simulated clock clutchd then sees exactly the frames that had arrived by each
    tick, at a fraction of the wake-ups. clutchd's frames are then taken at their
    send stamps (the bus must preserve timestamps), so the actuator still acts on
    each command from the instant it was sent.
    """
    t0 = clock.now()
    batch = wake_period_s is not None

    def on_rx(t: float, key: int, data: bytes, is_error: bool) -> None:
        if is_error:
            return
        if record is not None:
            record(t, key, data)
        vehicle.on_frame(t - t0, key, data)

    rx = Receiver(bus, on_rx, mode="poll", clock=None if batch else clock.now)
    msg = can.Message(is_extended_id=False, dlc=8)
    end_s = vehicle.scenario.duration_s if until_s is None else until_s
    k = 0
    while vehicle.t_s < end_s:
        if batch:
            k += 1
            t_wake = k * wake_period_s - WAKE_LEAD_S
        else:
            t_wake = vehicle.next_event_s()
        await clock.sleep_until(t0 + t_wake)
        rx.drain()
        vehicle.step_to(max(t_wake, clock.now() - t0))
        for arbitration_id, data, ts in vehicle.frames_due():
            # stamped to the microsecond, as the kernel stamps a received frame (and a
            # candump log keeps it): a replay of the recording sees the same instants
            stamp_s = round(t0 + ts, STAMP_DECIMALS)
            msg.arbitration_id, msg.data, msg.timestamp = arbitration_id, data, stamp_s
            try:
                bus.send(msg, timeout=0.0)
            except (can.CanError, OSError):
                vehicle.counters["bus_send_failed"] = vehicle.counters.get("bus_send_failed", 0) + 1
                continue
            if record is not None:
                record(stamp_s, arbitration_id, data)


@dataclass
class TickLog:
    """What clutchd did at every tick, for the HIL assertions and the demo's table."""

    t_s: list[float] = field(default_factory=list)
    est_clutch_torque_nm: list[float] = field(default_factory=list)
    est_clutch_torque_paper_nm: list[float] = field(default_factory=list)
    est_clutch_torque_fused_nm: list[float] = field(default_factory=list)
    target_pressure_bar: list[float] = field(default_factory=list)
    slope_gain: list[float] = field(default_factory=list)
    parallel_shift_bar: list[float] = field(default_factory=list)
    torque_constant: list[float] = field(default_factory=list)
    ctrl_mode: list[int] = field(default_factory=list)
    slip_engaged: list[bool] = field(default_factory=list)
    engagement_count: list[int] = field(default_factory=list)

    def __call__(self, t_s: float, inp: TickInputs, out: TickOutputs) -> None:
        self.t_s.append(t_s)
        self.est_clutch_torque_nm.append(out.est_clutch_torque_nm)
        self.est_clutch_torque_paper_nm.append(out.est_clutch_torque_paper_nm)
        self.est_clutch_torque_fused_nm.append(out.est_clutch_torque_fused_nm)
        self.target_pressure_bar.append(out.target_pressure_bar)
        self.slope_gain.append(out.slope_gain)
        self.parallel_shift_bar.append(out.parallel_shift_bar)
        self.torque_constant.append(out.torque_constant)
        self.ctrl_mode.append(out.ctrl_mode)
        self.slip_engaged.append(out.slip_engaged)
        self.engagement_count.append(out.engagement_count)


@dataclass
class ClosedLoopResult:
    vehicle: VirtualVehicle
    ticks: TickLog
    learned: LearnedState
    service: Service


def closed_loop(scenario: Scenario, cfg: Config | None = None, learned: LearnedState | None = None,
                state_path: Path | None = None, duration_s: float | None = None,
                record: Callable[[float, int, bytes], None] | None = None,
                progress: Callable[[float, float], None] | None = None,
                restart_at_s: float | None = None,
                bus_interface: str = "clutchd_loopback",
                on_service: Callable[[Service], None] | None = None) -> ClosedLoopResult:
    """Run ``scenario`` against clutchd in this process, on simulated time, to its end.

    ``restart_at_s`` (needs ``state_path``): stop the daemon there as SIGTERM would
    (it saves its learned values), start a new one from the saved file on the next
    tick, and let the vehicle carry on: a daemon restart mid-scenario.
    ``bus_interface``: any in-process python-can interface that keeps timestamps
    (``virtual`` works too, at about half the speed: ``benchmarks/bench_hil.py``).
    ``on_service``: called with each daemon before it runs (to add tick hooks that read it).
    """
    cfg = cfg or config_mod.load()
    plan, _ = config_mod.compile(cfg)
    channel = f"clutchd-hil-{next(_channels)}"
    kwargs = {"interface": bus_interface, "channel": channel, "preserve_timestamps": True}
    daemon_bus, vehicle_bus = can.Bus(**kwargs), can.Bus(**kwargs)
    vehicle = VirtualVehicle(scenario, Wire.from_dbc(config_mod.resolve_dbc_paths(cfg)))
    end_s = min(duration_s, scenario.duration_s) if duration_s is not None else scenario.duration_s
    clock = SimClock()
    ticks = TickLog()

    def new_service(initial: LearnedState | None) -> Service:
        svc = Service(cfg, plan, daemon_bus, clock, state_path=state_path, learned=initial,
                      rx_mode="poll")
        svc.tick_hooks.append(ticks)
        if progress is not None:
            svc.tick_hooks.append(lambda t, inp, out: progress(t, end_s))
        if on_service is not None:
            on_service(svc)
        return svc

    services = [new_service(learned)]
    if restart_at_s is not None:
        if state_path is None:
            raise ValueError("restart_at_s needs a state_path to save the learned values to")
        services[0].tick_hooks.append(lambda t, inp, out: t >= restart_at_s and services[0].request_stop())

    async def vehicle_task() -> None:
        try:
            await run_vehicle(vehicle, vehicle_bus, clock, end_s, record, cfg.loop.period_s)
        finally:
            services[-1].request_stop()

    async def service_task() -> None:
        await services[0].run()
        if restart_at_s is not None and vehicle.t_s < end_s:
            restored, reason = load_learned(cfg, state_path)
            if reason is not None:
                raise RuntimeError(f"restart: {reason}")
            services.append(new_service(restored))
            await clock.sleep_until(clock.now() + cfg.loop.period_s)
            await services[-1].run()

    try:
        asyncio.run(clock.run_participants(vehicle_task(), service_task()))
    finally:
        daemon_bus.shutdown()
        vehicle_bus.shutdown()
    return ClosedLoopResult(vehicle, ticks, services[-1].controller.learned_state(), services[-1])

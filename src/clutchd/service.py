"""The asyncio daemon: a thin imperative shell around the functional core.

Lifecycle (uvicorn style), top to bottom: ``startup`` (compile the DBC plan,
load learned values, open the receiver) -> ``main_loop`` (fixed-step ticks)
-> ``shutdown`` (save learned values atomically, shut the bus down), inside
captured SIGTERM/SIGINT; a second SIGINT forces exit.

One tick, in a fixed order (openpilot ``Controls.step``):
    1. sample    drain the receiver (poll mode) and snapshot the latest-value store
    2. control   ``Controller.step`` (validity -> net torque -> observer -> slip ->
                 adaptation -> feedforward, all in the core)
    3. gate      ``OutputGate.apply``: finite values, absolute and rate limits
    4. publish   pack CCU_1 + CCU_2 (CCU_3 every ``ccu3_every`` ticks) and send;
                 a failed send drops this tick's frame (a late pressure command is
                 worse than none)
    5. account   lateness, skipped ticks, watchdog, STATUS, periodic state save

The loop never blocks on I/O: reception is an ``add_reader``/Notifier callback
that only updates the store, sends are non-blocking, and the state file is
written in an executor thread.
"""

from __future__ import annotations

import asyncio
import logging
import signal
from dataclasses import dataclass
from pathlib import Path

import can

from clutchd import persist
from clutchd.bus.dbcmap import Plan
from clutchd.bus.transport import Receiver, Transmitter
from clutchd.clock import Clock
from clutchd.config import Config
from clutchd.core.learned import LearnedState
from clutchd.pipeline import Pipeline
from clutchd.core.types import CTRL_FALLBACK
from clutchd.loopstats import LoopStats
from clutchd.sdnotify import SdNotify

log = logging.getLogger("clutchd")

_MODE_NAMES = {0: "open", 1: "torque", 2: "locked", 3: "fallback"}


def load_learned(cfg: Config, path: Path | None) -> tuple[LearnedState | None, str | None]:
    """The learned values at start-up: from ``path`` when it holds an acceptable state.

    A corrupt, mismatched or out-of-bounds file means nominal values, one line
    saying why, and the file kept aside for inspection (never overwritten).
    """
    if path is None:
        return None, None
    problem = persist.check_permissions(path)
    if problem is not None and cfg.state.writable_by_others == "refuse":
        raise PermissionError(f"refusing state file: {problem}")
    data, reason = persist.load_json(path)
    if data is None:
        if reason is not None:
            kept = persist.quarantine(path)
            reason += f"; kept as {kept}" if kept else ""
        return None, reason or problem
    state, reason = LearnedState.from_dict(data, cfg.control)
    if reason is not None:
        kept = persist.quarantine(path)
        reason = f"{path}: {reason}" + (f"; kept as {kept}" if kept else "")
        return None, reason
    return state, problem


@dataclass
class ServiceCounters:
    error_frames: int = 0
    saves: int = 0
    save_failed: int = 0


class Service:
    """One clutchd instance on one bus and one clock."""

    def __init__(self, cfg: Config, plan: Plan, bus: can.BusABC, clock: Clock,
                 state_path: Path | None = None, learned: LearnedState | None = None,
                 notify: SdNotify | None = None, rx_mode: str | None = None):
        self.cfg = cfg
        self.bus = bus
        self.clock = clock
        self.state_path = state_path
        self.dt_s = cfg.loop.period_s
        self.pipeline = Pipeline(plan, cfg.validity, cfg.control, self.dt_s, learned)
        self.parser = self.pipeline.parser
        self.controller = self.pipeline.controller
        self.inputs = self.pipeline.inputs
        self.receiver = Receiver(bus, self._on_frame, mode=rx_mode or cfg.loop.rx_mode,
                                 clock=clock.now, on_error=self._on_rx_error)
        self.sender = Transmitter(bus, plan.tx_keys, clock=clock.now)
        self.stats = LoopStats(cfg.loop.lateness_window)
        self.counters = ServiceCounters()
        self.notify = notify or SdNotify("")
        self.stop_event = asyncio.Event()
        self.ready = False
        self.last_outputs = None
        self._save_task: asyncio.Future | None = None
        self._next_save_s = 0.0
        self._next_status_s = 0.0
        self._next_watchdog_s = 0.0
        self._watchdog_interval_s = self.notify.watchdog_usec() / 2e6
        self.tick_hooks: list = []
        self._send_fail_streak = 0
        self._late_streak = 0

    # -- receive path: only updates the latest-value store -------------------------------
    def _on_frame(self, t_s: float, arbitration_id: int, data: bytes, is_error_frame: bool) -> None:
        if is_error_frame:
            self.counters.error_frames += 1
            return
        self.pipeline.update(t_s, arbitration_id, data)

    def _on_rx_error(self, exc: BaseException) -> None:
        log.error("CAN receive failed: %s: %s", type(exc).__name__, exc)

    # -- one tick ---------------------------------------------------------------------------
    def tick(self, t_s: float, k: int) -> None:
        # 1. sample  2. control  3. gate
        if self.receiver.mode == "poll":
            self.receiver.drain()
        out = self.pipeline.step(t_s)
        # 4. publish
        sent_all = self._send(self.pipeline.packer.pack_fast(out))
        if k % self.cfg.loop.ccu3_every == 0:
            sent_all &= self._send(self.pipeline.packer.pack_slow(out))
        self.last_outputs = out
        for hook in self.tick_hooks:
            hook(t_s, self.inputs, out)
        if sent_all and not self.ready:
            self.ready = True
            self.notify.notify("READY=1")

    def _send(self, frames: list[tuple[int, bytes]]) -> bool:
        ok = True
        for arbitration_id, data in frames:
            if self.sender.send(arbitration_id, data):
                self._send_fail_streak = 0
            else:
                ok = False
                self._send_fail_streak += 1
        return ok

    def healthy(self) -> bool:
        """Feed the watchdog only when ticks are on time and frames go out."""
        return self.ready and self._send_fail_streak == 0 and self._late_streak == 0

    def status_line(self) -> str:
        s = self.stats.summary()
        mode = _MODE_NAMES.get(self.last_outputs.ctrl_mode if self.last_outputs else CTRL_FALLBACK)
        return (f"ticks={s['ticks']} skipped={s['skipped']} late_p99={s['p99_ms']:.2f}ms "
                f"late_max={s['max_ms']:.2f}ms mode={mode} "
                f"inputs={'valid' if self.inputs.measurements_valid else 'INVALID'} "
                f"request={'valid' if self.inputs.request_valid else 'LOST'} "
                f"send_failed={self.sender.send_errors} rx_errors={self.receiver.recv_errors}")

    # -- persistence ------------------------------------------------------------------------
    def _save_in_background(self) -> None:
        if self.state_path is None or (self._save_task is not None and not self._save_task.done()):
            return
        data = self.controller.learned_state().to_dict()
        loop = asyncio.get_running_loop()
        self._save_task = loop.run_in_executor(None, persist.save_atomic, self.state_path, data)
        self._save_task.add_done_callback(self._saved)

    def _saved(self, fut: asyncio.Future) -> None:
        if fut.cancelled() or fut.exception() is not None:
            self.counters.save_failed += 1
            log.error("saving learned values to %s failed: %s", self.state_path,
                      "cancelled" if fut.cancelled() else fut.exception())
        else:
            self.counters.saves += 1

    def save_now(self) -> None:
        """Synchronous final save at shutdown (the loop is no longer ticking)."""
        if self.state_path is None:
            return
        persist.save_atomic(self.state_path, self.controller.learned_state().to_dict())
        self.counters.saves += 1

    # -- lifecycle --------------------------------------------------------------------------
    def request_stop(self) -> None:
        self.stop_event.set()

    async def main_loop(self) -> None:
        dt = self.dt_s
        t0 = self.clock.now()
        self._late_streak = 0
        self._next_save_s = t0 + self.cfg.state.save_interval_s
        self._next_status_s = t0
        self._next_watchdog_s = t0
        k = 0
        while not self.stop_event.is_set():
            scheduled = t0 + k * dt
            await self.clock.sleep_until(scheduled)
            now = self.clock.now()
            lateness = now - scheduled
            # A tick that wakes after the next one was due is late: skip to the current
            # slot (counted), never burst-replay the missed ones.
            skipped = int(lateness // dt)
            if skipped:
                k += skipped
                scheduled = t0 + k * dt
                lateness = now - scheduled
                self._late_streak += 1
            else:
                self._late_streak = 0
            self.stats.record(lateness, skipped)
            self.tick(scheduled, k)
            k += 1
            self._account(now)

    def _account(self, now: float) -> None:
        if now >= self._next_save_s:
            self._next_save_s = now + self.cfg.state.save_interval_s
            self._save_in_background()
        if self.notify.enabled:
            if now >= self._next_status_s:
                self._next_status_s = now + self.cfg.loop.status_interval_s
                self.notify.notify("STATUS=" + self.status_line())
            if self._watchdog_interval_s and now >= self._next_watchdog_s and self.healthy():
                self._next_watchdog_s = now + self._watchdog_interval_s
                self.notify.notify("WATCHDOG=1")

    async def run(self) -> int:
        """startup -> main_loop -> shutdown; returns the process exit code."""
        loop = asyncio.get_running_loop()
        installed = []
        interrupts = 0

        def on_signal(sig: int) -> None:
            nonlocal interrupts
            interrupts += sig == signal.SIGINT
            if interrupts >= 2:
                raise SystemExit(130)
            log.info("signal %s: stopping", signal.Signals(sig).name)
            self.request_stop()

        for sig in (signal.SIGTERM, signal.SIGINT):
            try:
                loop.add_signal_handler(sig, on_signal, sig)
                installed.append(sig)
            except (RuntimeError, ValueError):
                pass  # not the main thread (tests): the caller stops us with request_stop()
        self.receiver.start(loop)
        self._next_status_s = self.clock.now()
        try:
            await self.main_loop()
        finally:
            self.notify.notify("STOPPING=1")
            for sig in installed:
                loop.remove_signal_handler(sig)
            self.receiver.stop()
            if self._save_task is not None:
                await asyncio.wait([self._save_task], timeout=self.cfg.state.shutdown_timeout_s)
            try:
                self.save_now()
            except OSError as exc:
                log.error("final save of learned values to %s failed: %s", self.state_path, exc)
                return 1
        return 0

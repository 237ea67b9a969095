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
    5. account   lateness, skipped ticks, watchdog, STATUS, periodic state save; the fault
                 memory steps on this tick's fault detection (diag/shell.py: DTCs)

Diagnostics (``diag`` section, diag/): a UDS server on ISO-TP in can-isotp's threads hands
complete requests to the loop between ticks; the answers are pure (diag/uds.py); a reset of
the adaptation swaps in a control core built in a worker thread.

The loop never blocks on I/O: reception is an ``add_reader``/Notifier callback
that only updates the store, sends are non-blocking, and the state file is
written in an executor thread.

Faults (``supervision`` section): the bus is a ``BusLink`` (bus/transport.py)
that counts every send/receive error and error frame, stops sending while the
controller is bus-off, and closes and reopens a failing bus with bounded
backoff; inputs lost meanwhile go stale and the core falls back. A frame from
another node on clutchd's own IDs (two controllers on one bus) silences clutchd
for ``foreign_sender_hold_s`` after the last one. Every fault is counted, shown
in STATUS and raises a bit of ``CCU_2.FaultFlags`` for ``fault_flag_hold_s``:
bit 0 bus (link errors, error frames, reopening, another sender), bit 1 input
or timing (rejected or lost frames, clamped requests, late ticks, and the engine
torque contradicted by the motor side: core/crosscheck.py). The watchdog
is fed only after ``healthy_after_ticks`` on-time ticks in a row and while the
bus has not been out longer than ``watchdog_bus_grace_s``.
"""

from __future__ import annotations

import asyncio
import logging
import math
import signal
from dataclasses import dataclass
from pathlib import Path

import can

from clutchd import config as config_mod
from clutchd import persist
from clutchd.bus.dbcmap import Plan
from clutchd.bus.transport import LINK_UP, BusLink, Opener, Receiver, Transmitter
from clutchd.clock import Clock
from clutchd.config import Config
from clutchd.core.controller import Controller
from clutchd.core.learned import LearnedState
from clutchd.diag.dtc import FaultMemory
from clutchd.diag.shell import DiagShell
from clutchd.pipeline import Pipeline
from clutchd.core.types import CTRL_FALLBACK
from clutchd.loopstats import LoopStats
from clutchd.sdnotify import SdNotify

log = logging.getLogger("clutchd")

_MODE_NAMES = {0: "open", 1: "torque", 2: "locked", 3: "fallback"}

FAULT_FLAG_BUS = 1     # CCU_2.FaultFlags bit 0
FAULT_FLAG_DATA = 2    # CCU_2.FaultFlags bit 1 (input or timing)


def check_config_files(cfg: Config) -> None:
    """Refuse (or warn about, ``supervision.config_writable_by_others``) a config or DBC
    file that others may write: whoever can write it decides what clutchd commands."""
    paths = [Path(source) for source in cfg.sources if Path(source).is_file()]
    try:
        paths += [Path(p) for p in config_mod.resolve_dbc_paths(cfg)]
    except config_mod.ConfigError:
        pass  # a missing DBC is compile()'s to report
    for path in paths:
        problem = persist.check_permissions(path)
        if problem is None:
            continue
        if cfg.supervision.config_writable_by_others == "refuse":
            raise PermissionError(f"refusing config file: {problem}")
        log.warning("config file: %s", problem)


def load_learned(cfg: Config, path: Path | None) -> tuple[LearnedState | None, str | None]:
    """The learned values at start-up: from ``path`` when it holds an acceptable state.

    First the start-up checks of the files clutchd trusts (``check_config_files``;
    a state file writable by others is refused or warned per
    ``state.writable_by_others``), raising PermissionError to refuse. A corrupt,
    truncated, wrong-version, mismatched or out-of-bounds file means nominal
    values, one line saying why, and the file kept aside for inspection (never
    overwritten). Temporary files of a killed save are removed.
    """
    check_config_files(cfg)
    if path is None:
        return None, None
    problem = persist.check_permissions(path)
    if problem is not None and cfg.state.writable_by_others == "refuse":
        raise PermissionError(f"refusing state file: {problem}")
    data, reason = persist.load_json_kept(path)
    if data is None:
        return None, reason or problem
    try:
        state, reason = LearnedState.from_dict(data, cfg.control)
    except Exception as exc:  # noqa: BLE001 - from_dict must not raise; if it does, the file is bad
        reason = f"corrupt learned state: {type(exc).__name__}: {exc}"
    if reason is not None:
        return None, persist.reject(path, reason)
    return state, problem


# interfaces whose frames are stamped on the wall clock (the kernel's SO_TIMESTAMP, the
# sender's time.time()): ``loop.frame_stamps: auto`` uses their stamps
WALL_CLOCK_STAMPS = frozenset({"socketcan", "virtual"})


def _frame_time(cfg: Config, clock: Clock):
    """How the receiver dates a frame (``loop.frame_stamps``): the bus's stamp on the loop's
    clock, or None (the clock at hand-over). A simulated clock always takes the stamp: the
    simulated buses stamp simulated time."""
    mode = cfg.loop.frame_stamps
    if mode == "auto":
        mode = "bus" if cfg.can.get("interface") in WALL_CLOCK_STAMPS else "arrival"
    return clock.frame_time if mode == "bus" or not clock.real_time else None


@dataclass
class ServiceCounters:
    saves: int = 0
    save_failed: int = 0
    late_ticks: int = 0          # wake-ups after the next tick was due (each skipped >= 1)
    foreign_episodes: int = 0


class FaultFlags:
    """``CCU_2.FaultFlags``: a bit is set while its last fault is less than ``hold_s`` old.

    A fault is a growing event count or a degraded state, so a one-tick fault is
    still on the bus for ``hold_s`` (in frames sent after it, if none could go out
    during it).
    """

    def __init__(self, hold_s: float) -> None:
        self._hold_s = hold_s
        self._bus_events = 0
        self._data_events = 0
        self._bus_until_s = -math.inf
        self._data_until_s = -math.inf

    def update(self, t_s: float, bus_events: int, bus_degraded: bool, data_events: int,
               data_degraded: bool) -> int:
        if bus_events != self._bus_events or bus_degraded:
            self._bus_events = bus_events
            self._bus_until_s = t_s + self._hold_s
        if data_events != self._data_events or data_degraded:
            self._data_events = data_events
            self._data_until_s = t_s + self._hold_s
        return ((FAULT_FLAG_BUS if t_s < self._bus_until_s else 0)
                | (FAULT_FLAG_DATA if t_s < self._data_until_s else 0))


class Service:
    """One clutchd instance on one bus and one clock."""

    def __init__(self, cfg: Config, plan: Plan, bus: can.BusABC, clock: Clock,
                 state_path: Path | None = None, learned: LearnedState | None = None,
                 notify: SdNotify | None = None, rx_mode: str | None = None,
                 opener: Opener | None = None, fault_memory: FaultMemory | None = None,
                 fault_memory_path: Path | None = None, diag_bus: can.BusABC | None = None):
        """``opener`` opens a fresh bus when the link reopens; default: the way ``bus`` was
        opened (``transport.open_bus``), else the receiver restarts on the same bus.
        ``fault_memory``: the restored fault memory (diag/store.py; None: empty), saved to
        ``fault_memory_path``; ``diag_bus``: the UDS server's bus (None: no server)."""
        self.cfg = cfg
        self.clock = clock
        self.state_path = state_path
        self.dt_s = cfg.loop.period_s
        self.pipeline = Pipeline(plan, cfg.validity, cfg.control, self.dt_s, learned)
        self.parser = self.pipeline.parser
        self.controller = self.pipeline.controller
        self.inputs = self.pipeline.inputs
        sup = cfg.supervision
        self.link = BusLink(bus, self._on_frame, plan.tx_keys, mode=rx_mode or cfg.loop.rx_mode,
                            clock=clock.now, frame_time=_frame_time(cfg, clock), opener=opener,
                            filters=self.parser.filters(own_ids=True),
                            reopen_after_s=sup.reopen_after_s, backoff_min_s=sup.reopen_backoff_min_s,
                            backoff_max_s=sup.reopen_backoff_max_s, open_in_thread=clock.real_time)
        self.fault_flags = FaultFlags(sup.fault_flag_hold_s)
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
        self._on_time_ticks = 0
        self._t_s = 0.0
        self._silent = False
        self._command_delivered = True      # the last tick's CCU_1 reached the bus (Pipeline.step)
        self._ccu3_now = False              # send CCU_3 at the next tick (the adaptation was reset)
        self.diag = (DiagShell(self, cfg.diag, fault_memory, fault_memory_path, diag_bus,
                               started_nominal=learned is None) if cfg.diag.enabled else None)

    # the link's current bus and its receiving and sending ends
    @property
    def bus(self) -> can.BusABC | None:
        return self.link.bus

    @property
    def receiver(self) -> Receiver:
        return self.link.receiver

    @property
    def sender(self) -> Transmitter:
        return self.link.transmitter

    # -- receive path: only updates the latest-value store -------------------------------
    def _on_frame(self, t_s: float, arbitration_id: int, data: bytes, is_error_frame: bool) -> None:
        self.pipeline.update(t_s, arbitration_id, data)

    # -- one tick ---------------------------------------------------------------------------
    def tick(self, t_s: float, k: int) -> None:
        self._t_s = t_s
        link, parser = self.link, self.parser
        # 1. sample  2. control  3. gate
        link.begin_tick(t_s)
        out = self.pipeline.step(t_s, self._command_delivered)
        silent = self._other_sender(t_s)
        out.fault_flags = self.fault_flags.update(
            t_s, link.fault_events() + parser.foreign_sender, link.state != LINK_UP or silent,
            parser.rejected + parser.counter_jumps + parser.request_abs + parser.request_rate
            + self.stats.skipped, out.estimates_disagree)
        # 4. publish
        sent_all = self._command_delivered = self._send(self.pipeline.packer.pack_fast(out), silent)
        if k % self.cfg.loop.ccu3_every == 0 or self._ccu3_now:
            self._ccu3_now = False
            sent_all &= self._send(self.pipeline.packer.pack_slow(out), silent)
        link.end_tick(t_s)
        self.last_outputs = out
        if self.diag is not None:
            self.diag.tick(t_s, out)
        for hook in self.tick_hooks:
            hook(t_s, self.inputs, out)
        if sent_all and not self.ready:
            self.ready = True
            self.notify.notify("READY=1")

    def _other_sender(self, t_s: float) -> bool:
        """True while another node sent on clutchd's IDs within ``foreign_sender_hold_s``."""
        hold_s = self.cfg.supervision.foreign_sender_hold_s
        silent = t_s - self.parser.foreign_t_s <= hold_s
        if silent and not self._silent:
            self.counters.foreign_episodes += 1
            log.error("another node sends on clutchd's IDs: not sending until %.1f s after its "
                      "last frame", hold_s)
        elif self._silent and not silent:
            log.warning("no other sender on clutchd's IDs for %.1f s: sending again", hold_s)
        self._silent = silent
        return silent

    def _send(self, frames: list[tuple[int, bytes]], silent: bool) -> bool:
        ok = True
        link = self.link
        for arbitration_id, data in frames:
            if silent:
                link.suppress()
                ok = False
            elif not link.send(arbitration_id, data):
                ok = False
        return ok

    @property
    def on_time_ticks(self) -> int:
        """On-time ticks in a row (0 after a late or overrunning tick)."""
        return self._on_time_ticks

    def healthy(self) -> bool:
        """Feed the watchdog only after ``healthy_after_ticks`` on-time ticks in a row and while
        the bus has not been out longer than ``watchdog_bus_grace_s`` (bus faults shorter than
        that are clutchd's to handle: counted, reopened, shown)."""
        sup = self.cfg.supervision
        return (self.ready and self._on_time_ticks >= sup.healthy_after_ticks
                and self.link.outage_s(self._t_s) <= sup.watchdog_bus_grace_s)

    def status_line(self) -> str:
        s = self.stats.summary()
        mode = _MODE_NAMES.get(self.last_outputs.ctrl_mode if self.last_outputs else CTRL_FALLBACK)
        link, parser = self.link, self.parser
        flags = self.last_outputs.fault_flags if self.last_outputs else 0
        # net-torque periods per kind: accepted/closed since start
        net = self.controller.netorque
        kinds = "".join(f"{kind}={n}/{n + sum(net.n_discarded[kind].values())} " for kind, n in net.n_accepted.items())
        return (f"ticks={s['ticks']} skipped={s['skipped']} late_p99={s['p99_ms']:.2f}ms "
                f"late_max={s['max_ms']:.2f}ms mode={mode} "
                f"inputs={'valid' if self.inputs.measurements_valid else 'INVALID'} "
                f"request={'valid' if self.inputs.request_valid else 'LOST'} "
                f"send_failed={link.send_errors} rx_errors={link.recv_errors} "
                f"bus={link.state} bus_faults={link.faults} recovered={link.recoveries} "
                f"reopens={link.reopens} open_failed={link.open_failed} enobufs={link.enobufs} "
                f"netdown={link.netdown} error_frames={link.error_frames} bus_off={link.bus_off} "
                f"not_sent={link.tx_suppressed} other_sender={parser.foreign_sender} "
                f"rejected={parser.rejected} counter_jumps={parser.counter_jumps} "
                f"clamped={parser.request_abs + parser.request_rate} "
                f"implausible={self.controller.adaptation.implausible} "
                f"disagree={self.controller.crosscheck.episodes} guard={self.controller.adaptation.guard.episodes} "
                f"{kinds}"
                f"late_ticks={self.counters.late_ticks} fault_flags={flags}"
                + (f" {self.diag.status()}" if self.diag is not None else ""))

    # -- diagnostics' actions (diag/shell.py, on the loop thread between ticks) -----------------
    def new_controller(self, learned: LearnedState) -> Controller:
        """A control core starting from ``learned``: about 25 ms of work (the discretisations),
        so the diagnostics build it in a worker thread, not between two ticks."""
        return Controller(self.cfg.control, self.dt_s, learned)

    def keep_learned_file(self) -> Path | None:
        """Keep the learned-values file aside (``NAME.reset-<time>``, diag/store.py) before a reset
        of the adaptation: file I/O, for a worker thread. Raises OSError if it cannot be kept
        (then the adaptation must not be reset). None: no file (or no state path)."""
        from clutchd.diag.store import keep_learned_file

        return keep_learned_file(self.state_path) if self.state_path is not None else None

    def reset_adaptation(self, controller: Controller | None = None, old_file_kept: bool = False) -> None:
        """Learned values back to nominal (UDS RoutineControl 0x0201): the next engagement starts
        from the nominal map; CCU_3 goes out at the next tick; the nominal values are saved after
        any save still running. The old file must be kept first (``keep_learned_file``, which the
        diagnostics run in their worker thread: ``old_file_kept``); otherwise it is kept here, and
        if that raises OSError nothing is reset. ``controller``: one already built from the
        nominal values (``new_controller``)."""
        if self.state_path is not None and not old_file_kept:
            self.keep_learned_file()
        nominal = LearnedState.nominal(self.cfg.control)
        self.controller = self.pipeline.controller = controller or self.new_controller(nominal)
        self._ccu3_now = True
        log.warning("adaptation reset to nominal values (diagnostic request)")
        if self.state_path is not None:
            self._write_state_after(persist.save_atomic, self.state_path, nominal.to_dict())

    def soft_reset(self, controller: Controller | None = None) -> None:
        """UDS ECUReset softReset: the control core restarts from its learned values (every
        estimate, filter and detector anew, as after a start); the output gate's rate limits
        carry on, so the command does not jump. ``controller``: one already built from the
        learned values (``new_controller``)."""
        controller = controller or self.new_controller(self.controller.learned_state())
        self.controller = self.pipeline.controller = controller
        log.warning("soft reset (diagnostic request)")

    def _write_state_after(self, fn, *args) -> None:
        """Run ``fn(*args)`` in a thread once the state write in progress (if any) is done."""
        previous = self._save_task
        loop = asyncio.get_running_loop()

        async def chained():
            if previous is not None and not previous.done():
                await asyncio.wait([previous])
            await loop.run_in_executor(None, fn, *args)

        self._save_task = asyncio.ensure_future(chained())
        self._save_task.add_done_callback(self._saved)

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
        self._on_time_ticks = 0
        self._next_save_s = t0 + self.cfg.state.save_interval_s
        self._next_status_s = t0
        self._next_watchdog_s = t0
        k = 0
        healthy_after = self.cfg.supervision.healthy_after_ticks
        while not self.stop_event.is_set():
            scheduled = t0 + k * dt
            await self.clock.sleep_until(scheduled)
            now = self.clock.now()
            lateness = now - scheduled
            # A tick that wakes after the next one was due is late: skip to the current
            # slot (counted), never burst-replay the missed ones; the watchdog waits for
            # ``healthy_after_ticks`` on-time ticks again.
            skipped = int(lateness // dt)
            if skipped:
                self.counters.late_ticks += 1
                if self._on_time_ticks >= healthy_after:  # log once per unhealthy spell
                    log.warning("tick %.1f ms late: %d ticks skipped", lateness * 1e3, skipped)
                k += skipped
                scheduled = t0 + k * dt
                lateness = now - scheduled
                self._on_time_ticks = 0
            else:
                self._on_time_ticks += 1
            self.stats.record(lateness, skipped)
            self.tick(scheduled, k)
            k += 1
            if self.clock.now() - scheduled >= dt:
                self._on_time_ticks = 0       # this tick overran its period: not healthy either
            self._account(now)

    def _account(self, now: float) -> None:
        if now >= self._next_save_s:
            self._next_save_s = now + self.cfg.state.save_interval_s
            self._save_in_background()
        if self.diag is not None:
            self.diag.account(now)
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
        self.link.start(loop)
        if self.diag is not None:
            self.diag.start(loop)
        self._next_status_s = self.clock.now()
        try:
            await self.main_loop()
        finally:
            self.notify.notify("STOPPING=1")
            for sig in installed:
                loop.remove_signal_handler(sig)
            self.link.stop()
            # the learned values first: nothing in the diagnostics' stop can keep them from disk
            deadline = loop.time() + self.cfg.state.shutdown_timeout_s     # one budget for both waits
            if self._save_task is not None:
                await asyncio.wait([self._save_task], timeout=self.cfg.state.shutdown_timeout_s)
            failed = False
            try:
                self.save_now()
            except OSError as exc:
                log.error("final save of learned values to %s failed: %s", self.state_path, exc)
                failed = True
            if self.diag is not None:
                try:
                    await self.diag.stop(max(deadline - loop.time(), 0.0))
                except Exception:  # noqa: BLE001 - stopping must go on; the learned values are saved
                    log.exception("stopping the diagnostics failed")
            if failed:
                return 1
        return 0

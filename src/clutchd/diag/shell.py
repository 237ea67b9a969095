"""The diagnostics' imperative shell: the fault memory stepped by the tick, the UDS server on its bus.

``DiagShell`` belongs to one ``Service``. Per tick (``tick``, in the service's
step 5 "account", after the frames went out) it copies the service's fault
detection into an ``Observation``, lets ``Monitors`` turn it into test results and
steps the ``FaultMemory``: a few dict operations, no I/O. ``account`` saves a
changed fault memory in an executor thread, at most every ``save_min_interval_s``.
Requests arrive from the ISO-TP threads (diag/transport.py) on the loop thread, are
answered by the pure ``UdsServer`` and its actions carried out here before the response is
queued: clearing the memory at once; resetting the adaptation and the soft reset build the
new control core in a worker thread (25 ms: more than two ticks) and swap it in on the loop.

It is also the server's ``EcuPort``: the DIDs read from the service's learned
values, counters and last outputs, and ``clutch_open`` for the conditions of a reset.
"""

from __future__ import annotations

import asyncio
import logging
import math
import os
import time
from pathlib import Path
from typing import TYPE_CHECKING

import can

from clutchd import __version__, persist
from clutchd.diag import dids as did_table
from clutchd.diag.config import DiagConfig
from clutchd.diag.dtc import FaultMemory, FaultMemoryParams
from clutchd.diag.monitors import Monitors, Observation
from clutchd.diag.store import discard_kept, save_fault_memory
from clutchd.core.learned import LearnedState
from clutchd.diag.uds import NEGATIVE_SID, NRC_BRR, NRC_CNC, NRC_GR, SID_ER, SID_RC, UdsParams, UdsServer

if TYPE_CHECKING:
    from clutchd.service import Service

log = logging.getLogger("clutchd.diag")
RPM_PER_RAD_S = 60.0 / (2.0 * math.pi)
RESTART_SIDS = (bytes([SID_ER]), bytes([SID_RC]))    # ECUReset, RoutineControl: busy while one is built


class DiagShell:
    def __init__(self, service: "Service", diag: DiagConfig, memory: FaultMemory | None = None,
                 path: Path | None = None, bus: can.BusABC | None = None,
                 started_nominal: bool = True) -> None:
        """``memory``: the restored fault memory (None: empty); ``path``: where it is saved
        (None: not saved); ``bus``: the diagnostic bus for the UDS server (None: no server);
        ``started_nominal``: the learned values at start are nominal (learned_age from now)."""
        self.service = service
        self.cfg = diag
        self.fault_memory = memory if memory is not None else FaultMemory(FaultMemoryParams.from_config(diag))
        self.path = path
        self.bus = bus
        self.monitors = Monitors(diag.monitor_start_delay_s, diag.event_pass_ticks)
        self.obs = Observation()
        self.server = UdsServer(UdsParams.from_config(diag), os.urandom)
        self.endpoint = None
        self._started_nominal = started_nominal
        self._e2e_rejected = self._e2e_jumps = 0
        self._last_obs = Observation()        # the last tick's observation (the fast path)
        self._have_last = False
        self._last_changes = -1
        self._same_ticks = 0
        self._settle_ticks = max(diag.debounce_ticks, diag.event_debounce_ticks, diag.event_pass_ticks) + 1
        self._monitors_from_s = math.inf      # set at the first tick (the monitors' start delay)
        self._saved_changes = -1
        self._next_save_s = 0.0
        self._save_task: asyncio.Future | None = None
        self.saves = 0
        self.save_failed = 0
        self.request_cpu_s = 0.0          # CPU time of the loop thread spent answering requests
        self.restarts = 0                 # control cores swapped in (reset adaptation, soft reset)
        self.restarts_refused = 0         # reset requests refused after they were accepted (below)
        self._restart_pending = False     # a control core is being built: another reset is busy (0x21)
        self._stopping = False            # the service's stop began: requests and results are dropped
        clock = service.clock
        self.wall = time.time if clock.real_time else clock.now

    # ------------------------------------------------------------ lifecycle

    def start(self, loop: asyncio.AbstractEventLoop) -> None:
        """A new operation cycle; the UDS server listens (if it has a bus)."""
        self.fault_memory.start_cycle()
        if self._started_nominal:           # else: since whenever the stored values started
            self.fault_memory.adaptation_since_s = self.wall()
        if self.bus is not None:
            from clutchd.diag.transport import IsoTpEndpoint

            self.endpoint = IsoTpEndpoint(self.bus, self.cfg)
            self.endpoint.start(loop, self._on_request)

    async def stop(self, timeout_s: float | None = None) -> None:
        """Stop listening; wait for a running save (at most ``timeout_s``; None: the service's
        ``shutdown_timeout_s``), then save synchronously. A restart still being built is dropped."""
        self._stopping = True
        if self.endpoint is not None:
            self.endpoint.stop()
            self.endpoint = None
        if timeout_s is None:
            timeout_s = self.service.cfg.state.shutdown_timeout_s
        if self._save_task is not None and not self._save_task.done():
            await asyncio.wait([self._save_task], timeout=timeout_s)
        self.save_now()

    def save_now(self) -> None:
        if self.path is None:
            return
        try:
            save_fault_memory(self.path, self.fault_memory.to_dict())
            self.saves += 1
        except OSError as exc:
            self.save_failed += 1
            log.error("saving the fault memory to %s failed: %s", self.path, exc)

    # ------------------------------------------------------------ per tick

    def tick(self, t_s: float, out) -> None:
        svc, obs = self.service, self.obs
        if self._monitors_from_s == math.inf:
            self._monitors_from_s = t_s + self.cfg.monitor_start_delay_s
        link, parser, inputs = svc.link, svc.parser, svc.inputs
        obs.link_state = link.state
        obs.measurements_valid = inputs.measurements_valid
        obs.request_valid = inputs.request_valid
        obs.estimates_disagree = out.estimates_disagree
        obs.foreign_frames = parser.foreign_sender
        obs.request_clamped = parser.request_abs + parser.request_rate
        # the per-frame E2E counters only when one of their totals moved (a CRC error or a
        # repeated counter is a rejected frame): the common tick costs two comparisons
        if parser.rejected != self._e2e_rejected or parser.counter_jumps != self._e2e_jumps:
            self._e2e_rejected, self._e2e_jumps = parser.rejected, parser.counter_jumps
            counts = parser.counters()
            obs.crc_errors = sum(v for k, v in counts.items() if k.endswith(".crc_error"))
            obs.counter_errors = sum(v for k, v in counts.items()
                                     if k.endswith(".counter_repeat") or k.endswith(".counter_jump"))
        obs.skipped_ticks = svc.stats.skipped
        obs.save_failed = svc.counters.save_failed
        # Fast path: once the same observation has come for longer than any debounce or pass
        # count, every counter is saturated and stepping again changes nothing (each new result
        # equals the last): skip until something differs. Compared field by field with the
        # last tick's copy (preallocated): the common tick builds nothing.
        last, memory = self._last_obs, self.fault_memory
        if (self._have_last and obs.same_as(last) and memory.changes == self._last_changes
                and t_s >= self._monitors_from_s):
            self._same_ticks += 1
            if self._same_ticks > self._settle_ticks:
                return
        else:
            self._same_ticks = 0
            last.copy_from(obs)
            self._have_last = True
        memory.step(self.wall(), self.monitors.evaluate(t_s, obs), self._snapshot)
        self._last_changes = memory.changes

    def _snapshot(self) -> dict[str, float | None]:
        """The inputs and the command of this tick, in the units of DID 0x0120."""
        inp, out = self.service.inputs, self.service.last_outputs
        return {
            "eng_speed_rpm": inp.eng_speed_rad_s * RPM_PER_RAD_S, "mot_speed_rpm": inp.mot_speed_rad_s * RPM_PER_RAD_S,
            "eng_torque_nom_nm": inp.eng_torque_nom_nm, "mot_torque_nm": inp.mot_torque_nm,
            "clutch_torque_req_nm": inp.clutch_torque_req_nm, "clutch_mode_req": inp.clutch_mode_req,
            "oil_temp_degc": inp.oil_temp_degc,
            "target_pressure_bar": out.target_pressure_bar if out is not None else math.nan,
            "ctrl_mode": float(out.ctrl_mode) if out is not None else math.nan,
            "link_state": float(did_table.LINK_STATE_CODES.get(self.service.link.state, math.nan)),
        }

    def account(self, now_s: float) -> None:
        """Save a changed fault memory, at most every ``save_min_interval_s``, in a thread."""
        memory = self.fault_memory
        if (self.path is None or memory.changes == self._saved_changes or now_s < self._next_save_s
                or (self._save_task is not None and not self._save_task.done())):
            return
        self._next_save_s = now_s + self.cfg.save_min_interval_s
        self._saved_changes = memory.changes
        loop = asyncio.get_running_loop()
        self._save_task = loop.run_in_executor(None, save_fault_memory, self.path, memory.to_dict())
        self._save_task.add_done_callback(self._saved)

    def _saved(self, fut: asyncio.Future) -> None:
        if fut.cancelled() or fut.exception() is not None:
            self.save_failed += 1
            self._saved_changes = -1          # try again
            log.error("saving the fault memory to %s failed: %s", self.path,
                      "cancelled" if fut.cancelled() else fut.exception())
        else:
            self.saves += 1

    # ------------------------------------------------------------ UDS requests (loop thread)

    def _on_request(self, request: bytes, functional: bool) -> None:
        if self._stopping or self.service.stop_event.is_set():
            return                              # stopping: no new actions (the tester times out)
        self.handle(request, functional)

    def handle(self, request: bytes, functional: bool = False) -> bytes | None:
        """Answer one request; carry out its actions; queue the response. Returns the response
        (for a restart: the one queued once the new core is swapped in; a refusal then is
        queued instead)."""
        cpu0_s = time.thread_time()
        try:
            return self._handle(request, functional)
        finally:
            self.request_cpu_s += time.thread_time() - cpu0_s

    def _handle(self, request: bytes, functional: bool) -> bytes | None:
        if self._restart_pending and request[:1] in RESTART_SIDS:
            # one restart at a time, and the server's state untouched: ask to repeat it later
            self.restarts_refused += 1
            response = bytes([NEGATIVE_SID, request[0], NRC_BRR])
            self._respond(response)
            return response
        reply = self.server.handle(self.service.clock.now(), request, functional, self)
        restart = None
        for action in reply.actions:
            if action.kind == "clear_dtc":
                n = self.fault_memory.clear(action.arg)
                log.warning("UDS: fault memory cleared (group %06X, %d DTCs)", action.arg, n)
            elif action.kind in ("reset_adaptation", "ecu_reset"):
                restart = action.kind
        if restart is not None:
            self._restart(restart, request, reply.response)    # responds when it is done
            return reply.response
        self._respond(reply.response)
        return reply.response

    def _respond(self, response: bytes | None) -> None:
        if response is not None and self.endpoint is not None:
            self.endpoint.send(response)

    def _restart(self, kind: str, request: bytes, response: bytes | None) -> None:
        """Build the new control core in a worker thread (``Service.new_controller``: ~25 ms, more
        than two ticks) and, for a reset of the adaptation, keep the old learned-values file
        aside there first (``Service.keep_learned_file``); then, on the loop, check the clutch
        is still open, swap the core in and answer. The old core runs meanwhile; a second reset
        request meanwhile is answered 0x21 busyRepeatRequest (``_handle``). Refused (no swap):
        the old file could not be kept, or the clutch closed meanwhile (0x22); the build failed
        (0x10); the service's stop began (no answer)."""
        svc = self.service
        reset = kind == "reset_adaptation"
        learned = LearnedState.nominal(svc.cfg.control) if reset else svc.controller.learned_state()

        def prepare():
            """(worker thread) the old file kept (reset), then the new core: (core, kept, keep error)."""
            kept = keep_error = None
            if reset:
                try:
                    kept = svc.keep_learned_file()
                except OSError as exc:
                    keep_error = exc
                    return None, None, keep_error         # not reset: no core needed
            return svc.new_controller(learned), kept, keep_error

        self._restart_pending = True
        loop = asyncio.get_running_loop()
        if svc.clock.real_time:
            building = loop.run_in_executor(None, prepare)
        else:                                   # a simulated clock: no time passes while building
            building = loop.create_future()
            try:
                building.set_result(prepare())
            except Exception as exc:  # noqa: BLE001 - answered as a failed build below
                building.set_exception(exc)

        def refuse(nrc: int) -> None:
            self.restarts_refused += 1
            self._respond(bytes([NEGATIVE_SID, request[0], nrc]))

        def built(fut: asyncio.Future) -> None:
            self._restart_pending = False
            if self._stopping or svc.stop_event.is_set():
                log.warning("UDS %s dropped: the service is stopping", kind)
                return                          # the old file, if kept, stays: NAME is unchanged
            if fut.cancelled() or fut.exception() is not None:
                log.error("UDS %s failed: %s", kind, "cancelled" if fut.cancelled() else fut.exception())
                refuse(NRC_GR)
                return
            controller, kept, keep_error = fut.result()
            if keep_error is not None:
                log.error("UDS reset of the adaptation refused: the old learned values in %s cannot "
                          "be kept aside (%s); nothing reset", svc.state_path, keep_error)
                refuse(NRC_CNC)
                return
            if not self.clutch_open():          # checked at the request; the core comes >= 25 ms later
                log.warning("UDS %s refused: the clutch is no longer open", kind)
                if kept is not None:            # NAME still holds the same values
                    loop.run_in_executor(None, discard_kept, kept)
                refuse(NRC_CNC)
                return
            if reset:
                svc.reset_adaptation(controller, old_file_kept=True)
                if kept is not None:
                    log.warning("old learned values kept as %s", kept)
                self.fault_memory.adaptation_since_s = self.wall()
                self.fault_memory.changes += 1
            else:
                svc.soft_reset(controller)
                self.fault_memory.start_cycle()
            self.restarts += 1
            self._respond(response)

        building.add_done_callback(built)

    # ------------------------------------------------------------ EcuPort

    def clutch_open(self) -> bool:
        out = self.service.last_outputs
        return (out is not None and not out.slip_engaged
                and out.target_pressure_bar <= self.cfg.reset_max_pressure_bar)

    def read_did(self, did: int) -> bytes | None:
        spec = did_table.BY_ID.get(did)
        if spec is None or did == did_table.SNAPSHOT_DID:
            return None
        return did_table.encode(spec, self._did_values(spec.name))

    def _did_values(self, name: str):
        svc = self.service
        if name == "software_version":
            return f"clutchd {__version__}"
        learned = svc.controller.learned_state()
        if name == "config_key":
            return learned.config_key
        if name == "alpha":
            return {"alpha": learned.alpha}
        if name == "beta":
            return {"beta_bar": learned.beta_bar}
        if name == "torque_constant":
            return {"l": learned.l_hat}
        if name == "lambda":
            return {"lambda_bar": learned.lambda_bar}
        if name == "engagement_count":
            return {"engagements": learned.engagements}
        if name == "learned_age":
            return {"age_s": max(self.wall() - self.fault_memory.adaptation_since_s, 0.0)}
        if name == "fault_counters":
            link, parser = svc.link, svc.parser
            return {"send_errors": link.send_errors, "recv_errors": link.recv_errors,
                    "error_frames": link.error_frames, "bus_off": link.bus_off, "reopens": link.reopens,
                    "rejected": parser.rejected, "counter_jumps": parser.counter_jumps,
                    "clamped": parser.request_abs + parser.request_rate,
                    "disagree": svc.controller.crosscheck.episodes, "late_ticks": svc.counters.late_ticks,
                    "save_failed": svc.counters.save_failed}
        if name == "live":
            out, inp = svc.last_outputs, svc.inputs
            if out is None:
                return {}
            return {"est_clutch_torque_nm": out.est_clutch_torque_nm, "est_eng_torque_nm": out.est_eng_torque_nm,
                    "target_pressure_bar": out.target_pressure_bar, "target_current_ma": out.target_current_ma,
                    "ctrl_mode": out.ctrl_mode, "slip_engaged": int(out.slip_engaged),
                    "adapt_active": int(out.adapt_active), "eng_speed_rpm": inp.eng_speed_rad_s * RPM_PER_RAD_S,
                    "mot_speed_rpm": inp.mot_speed_rad_s * RPM_PER_RAD_S}
        raise KeyError(name)    # a DID of the table without a value here: a bug

    def status(self) -> str:
        """For the STATUS line: DTCs failing now / confirmed, and the UDS counters."""
        m, c = self.fault_memory, self.server.counters
        failing = sum(1 for s in m.status.values() if s & 0x01)
        confirmed = sum(1 for s in m.status.values() if s & 0x08)
        return (f"dtc_failing={failing} dtc_confirmed={confirmed} uds_requests={c.requests} "
                f"uds_negative={c.negative} uds_dropped={c.dropped_flood}")


def prepare(cfg, state_path: Path | None) -> dict:
    """For ``clutchd run``: the restored fault memory, its path and the UDS server's bus, as
    ``Service`` keyword arguments (empty when ``diag.enabled`` is false). A file others may
    write is refused (PermissionError) or warned about as the learned values' is; a bad
    fault-memory file is logged and kept aside (store.py); a diagnostic bus that cannot be
    opened is logged and the daemon runs without the server (control comes first)."""
    from clutchd.diag.store import fault_memory_path, load_fault_memory
    from clutchd.diag.transport import diag_filters

    diag = cfg.diag
    if not diag.enabled:
        return {}
    path = fault_memory_path(diag.fault_memory_path, state_path)
    problem = persist.check_permissions(path) if path is not None else None
    if problem is not None:             # as for the learned values (state.writable_by_others)
        if cfg.state.writable_by_others == "refuse":
            raise PermissionError(f"refusing fault memory file: {problem}")
        log.warning("fault memory file: %s", problem)
    memory, reason = load_fault_memory(path, FaultMemoryParams.from_config(diag))
    if reason:
        log.warning("fault memory: %s; starting empty", reason)
    try:
        bus = can.Bus(**cfg.can, can_filters=diag_filters(diag))
    except Exception as exc:  # noqa: BLE001 - python-can raises driver-specific types
        log.error("diagnostics: cannot open the CAN bus %s for the UDS server: %s", cfg.can, exc)
        bus = None
    return {"fault_memory": memory, "fault_memory_path": path, "diag_bus": bus}

"""clutchd's Service in real time on python-can's virtual bus, with its UDS server, for udsoncan's client.

The service and a restbus (the six input frames every 10 ms, E2E by cantools and the
reference CRC) run in one event loop on a background thread, on the monotonic clock;
the test thread is the tester (``clutchd.diag.tester.connect``: udsoncan's client on
can-isotp) on another bus object of the same virtual channel. ``on_loop(fn)`` runs
``fn(service)`` on the loop thread between ticks, to read or change state safely.
"""

from __future__ import annotations

import asyncio
import itertools
import threading
from concurrent.futures import Future
from dataclasses import replace
from pathlib import Path

import can

from clutchd.clock import MonotonicClock
from clutchd.diag.tester import connect
from clutchd.service import Service
from ecu_helpers import STEADY, Ecu

PERIOD_S = 0.01
START_TIMEOUT_S = 5.0
_channels = itertools.count()


def live_config(cfg, **diag):
    channel = f"diag-{next(_channels)}"
    return replace(cfg, can={"interface": "virtual", "channel": channel, "preserve_timestamps": True},
                   diag=replace(cfg.diag, **diag))


class LiveVehicle:
    def __init__(self, cfg, plan, db, state_path: Path | None = None, learned=None, fault_memory=None,
                 fault_memory_path: Path | None = None, values=STEADY) -> None:
        self.cfg, self.plan, self.db = cfg, plan, db
        self.state_path, self.learned = state_path, learned
        self.fault_memory, self.fault_memory_path = fault_memory, fault_memory_path
        self.values = {k: dict(v) for k, v in values.items()}
        self.silent: set[str] = set()
        self.corrupt: set[str] = set()        # frames sent with a wrong CRC
        self.ccu3: list[tuple[float, can.Message]] = []
        self.ccu1_s: list[float] = []           # arrival of every CCU_1 at the restbus
        self.service: Service | None = None
        self.exit_code: int | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None

    # ------------------------------------------------------------ lifecycle

    def __enter__(self) -> "LiveVehicle":
        self._thread = threading.Thread(target=self._main, name="live-vehicle", daemon=True)
        self._thread.start()
        if not self._ready.wait(START_TIMEOUT_S):
            raise RuntimeError(f"the service did not start: {self._error}")
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def stop(self) -> None:
        if self._loop is not None and self.service is not None and self._thread.is_alive():
            self._loop.call_soon_threadsafe(self.service.request_stop)
        self._thread.join(10.0)
        if self._error is not None:
            raise self._error

    def _main(self) -> None:
        kw = dict(self.cfg.can)
        daemon_bus, diag_bus, ecu_bus = can.Bus(**kw), can.Bus(**kw), can.Bus(**kw)
        clock = MonotonicClock()
        try:
            self.service = Service(self.cfg, self.plan, daemon_bus, clock, state_path=self.state_path,
                                   learned=self.learned, fault_memory=self.fault_memory,
                                   fault_memory_path=self.fault_memory_path, diag_bus=diag_bus)
            self.exit_code = asyncio.run(self._run(ecu_bus, clock))
        except BaseException as exc:  # noqa: BLE001 - reported to the test thread
            self._error = exc
            self._ready.set()
        finally:
            for bus in (daemon_bus, diag_bus, ecu_bus):
                bus.shutdown()
            clock.close()

    async def _run(self, ecu_bus, clock) -> int:
        self._loop = asyncio.get_running_loop()
        restbus = asyncio.ensure_future(self._restbus(ecu_bus, clock))
        self._loop.call_later(0.3, self._ready.set)
        try:
            return await self.service.run()
        finally:
            restbus.cancel()

    async def _restbus(self, bus, clock) -> None:
        ecu = Ecu(self.db)
        t0 = clock.now()
        for k in itertools.count(1):
            await clock.sleep_until(t0 + k * PERIOD_S)
            for frame, values in self.values.items():
                if frame not in self.silent:
                    bus.send(can.Message(arbitration_id=self.db.get_message_by_name(frame).frame_id,
                                         is_extended_id=False,
                                         data=ecu.payload(frame, values, corrupt_crc=frame in self.corrupt)))
            while (m := bus.recv(0)) is not None:
                if m.arbitration_id == 0x220:
                    self.ccu3.append((clock.now(), m))
                elif m.arbitration_id == 0x200:
                    self.ccu1_s.append(clock.now())

    # ------------------------------------------------------------ from the test thread

    def on_loop(self, fn):
        """``fn(service)`` on the loop thread; its result."""
        fut: Future = Future()

        def call() -> None:
            try:
                fut.set_result(fn(self.service))
            except BaseException as exc:  # noqa: BLE001
                fut.set_exception(exc)

        self._loop.call_soon_threadsafe(call)
        return fut.result(5.0)

    def client(self, secret: bytes | None = None, timeout_s: float = 2.0):
        return connect(self.cfg.can, self.cfg.diag, secret, timeout_s)


def raw(client, request: str, timeout_s: float = 2.0) -> str:
    """One request as raw bytes (malformed ones too) over ISO-TP; the response as hex."""
    client.conn.empty_rxqueue()
    client.conn.send(bytes.fromhex(request.replace(" ", "")))
    return client.conn.wait_frame(timeout=timeout_s, exception=True).hex(" ")

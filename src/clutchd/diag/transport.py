"""ISO-TP (ISO 15765-2) for the UDS server, on can-isotp's python-can transport, off the loop.

Two ``isotp.NotifierBasedCanStack`` share one python-can ``Notifier`` on the
diagnostic bus (a second bus object on the same interface and channel as the
control's, filtered to the two request IDs): one receives the physical requests
(``request_id`` -> ``response_id``), one the functional ones (``functional_id``,
single frames only, ISO 15765-2 9.6.2: that stack is in can-isotp's ``listen_mode``, so
it never transmits, no flow control to a first frame, and a request longer than a single
frame that it still assembles is dropped and counted, ``functional_dropped``). can-isotp runs each stack's segmentation,
flow control and timeouts in its own threads; one bridge thread per stack waits
for a complete request and hands it to the event loop
(``call_soon_threadsafe``), where the UDS server (pure, microseconds) answers it
between two ticks; the response goes back to the physical stack's queue (never
blocking: a full queue drops it, counted). A slow or flooding tester therefore
costs the control loop at most one short callback per complete request, and the
server's rate limit caps those.

The kernel's CAN_ISOTP socket is not used yet (this machine has no kernel CAN):
``can-isotp``'s python-can stack works on every python-can interface.
"""

from __future__ import annotations

import asyncio
import logging
import threading
from collections.abc import Callable

import can
import isotp

log = logging.getLogger("clutchd.diag")
# can-isotp logs a warning per malformed frame; clutchd counts them instead (``isotp_errors``),
# so that a tester sending garbage cannot fill the journal
ISOTP_LOGGER = "clutchd.diag.isotp"
logging.getLogger(ISOTP_LOGGER).setLevel(logging.ERROR)

# a functional request is one single frame: at most 7 bytes on classic CAN, normal addressing
FUNCTIONAL_MAX_BYTES = 7
BRIDGE_WAIT_S = 0.1           # a bridge thread checks for stop this often
STOP_TIMEOUT_S = 1.0
RequestCallback = Callable[[bytes, bool], None]     # (request, functional)


def isotp_params(diag) -> dict:
    """can-isotp's parameters from the ``diag:`` section."""
    return {"stmin": diag.isotp_stmin_ms, "blocksize": diag.isotp_block_size, "tx_padding": diag.isotp_padding,
            "tx_data_min_length": 8, "rx_flowcontrol_timeout": diag.isotp_timeout_ms,
            "rx_consecutive_frame_timeout": diag.isotp_timeout_ms, "max_frame_size": diag.max_request_bytes,
            "logger_name": ISOTP_LOGGER}


def diag_filters(diag) -> list[dict]:
    return [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in (diag.request_id, diag.functional_id)]


class IsoTpEndpoint:
    """The server's two ISO-TP stacks on ``bus`` and their bridge threads (module doc)."""

    def __init__(self, bus: can.BusABC, diag) -> None:
        self.bus = bus
        self._diag = diag
        self._notifier: can.Notifier | None = None
        self._stacks: list[tuple[isotp.NotifierBasedCanStack, bool]] = []
        self._threads: list[threading.Thread] = []
        self._stop = threading.Event()
        self.isotp_errors = 0
        self.responses_dropped = 0
        self.functional_dropped = 0      # functional requests longer than a single frame
        self.received = 0
        self.sent = 0

    def start(self, loop: asyncio.AbstractEventLoop, on_request: RequestCallback) -> None:
        diag = self._diag
        self._notifier = can.Notifier(self.bus, [], timeout=BRIDGE_WAIT_S)
        params = isotp_params(diag)
        for rxid, functional in ((diag.request_id, False), (diag.functional_id, True)):
            address = isotp.Address(isotp.AddressingMode.Normal_11bits, txid=diag.response_id, rxid=rxid)
            # the functional stack only listens: no flow control for a first frame (functional
            # requests are single frames, ISO 15765-2 9.6.2); its answers go out on the physical one
            stack = isotp.NotifierBasedCanStack(self.bus, self._notifier, address=address,
                                                error_handler=self._on_isotp_error,
                                                params=dict(params, listen_mode=functional))
            stack.start()
            self._stacks.append((stack, functional))
        self._physical = self._stacks[0][0]
        self._stop.clear()
        for stack, functional in self._stacks:
            t = threading.Thread(target=self._bridge, args=(stack, functional, loop, on_request),
                                 name=f"clutchd-uds-{'functional' if functional else 'physical'}", daemon=True)
            t.start()
            self._threads.append(t)

    def _bridge(self, stack, functional: bool, loop: asyncio.AbstractEventLoop, on_request: RequestCallback) -> None:
        while not self._stop.is_set():
            data = stack.recv(block=True, timeout=BRIDGE_WAIT_S)
            if data is None:
                continue
            if functional and len(data) > FUNCTIONAL_MAX_BYTES:
                # segmented after all (the tester sent its consecutive frames without flow control):
                # not a functional request, dropped and counted
                self.functional_dropped += 1
                continue
            self.received += 1
            try:
                loop.call_soon_threadsafe(on_request, bytes(data), functional)
            except RuntimeError:        # the loop closed under us: stopping
                return

    def _on_isotp_error(self, exc: Exception) -> None:
        """can-isotp's error handler (its thread): malformed or late frames, counted."""
        self.isotp_errors += 1
        log.debug("ISO-TP: %s: %s", type(exc).__name__, exc)

    def send(self, response: bytes) -> bool:
        """Queue a response on the physical stack; never blocks (a full queue drops it)."""
        try:
            self._physical.send(response)
        except (RuntimeError, ValueError) as exc:
            self.responses_dropped += 1
            log.warning("UDS response dropped: %s", exc)
            return False
        self.sent += 1
        return True

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(STOP_TIMEOUT_S)
        self._threads.clear()
        for stack, _ in self._stacks:
            stack.stop()
        self._stacks.clear()
        if self._notifier is not None:
            self._notifier.stop(STOP_TIMEOUT_S)
            self._notifier = None

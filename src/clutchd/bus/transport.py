"""python-can transport: open the bus, receive without blocking the loop, send without raising.

Receiving, three ways, all ending in ``callback(t_s, frame_key, data, is_error_frame)``:
  "auto", the bus has a file descriptor (socketcan): ``loop.add_reader`` on it and
          ``bus.recv(timeout=0)`` until nothing is left (bounded per wake-up).
  "auto", no descriptor (virtual, most vendor drivers): python-can's ``Notifier``
          with ``loop=``, i.e. its reader thread hands each message to the loop
          (``call_soon_threadsafe``); the callback always runs on the loop thread.
  "poll"  nothing runs by itself; the owner calls ``drain()`` at each tick. Used on
          the simulated clock, where it makes reception deterministic.
Exceptions from ``recv`` are caught, counted and passed to ``on_error`` (python-can's
Notifier would otherwise log them at debug level or end its thread silently).
``t_s`` is ``clock()`` at reception if a clock is given (live: the loop's monotonic
clock, to compare with tick times), else the message's own timestamp (simulation
with ``preserve_timestamps=True``: the plant stamps frames with sim time).

A filter that the driver does not apply in the kernel/hardware is applied by
python-can in ``recv`` itself, and then ``recv(timeout=0)`` returns None for a
queued frame that fails the filter although more frames wait behind it; ``drain``
would stop early every tick and the queue would grow. ``open_bus`` therefore
gives filters only to drivers that apply them below python-can; elsewhere the
parser drops foreign frames itself (and counts them as ``unknown_id``).
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable, Iterable, Mapping
from typing import Literal

import can

from clutchd.bus.codec import EXTENDED_FLAG

LOG = logging.getLogger(__name__)

FrameCallback = Callable[[float, int, bytes, bool], None]
ErrorCallback = Callable[[BaseException], None]
DEFAULT_MAX_FRAMES_PER_DRAIN = 4096  # bounds one drain so a flooded bus cannot starve the loop
EXTENDED_ID_MASK = 0x1FFFFFFF


def _driver_filters(bus: can.BusABC) -> bool:
    """True if the driver applies filters itself (it overrides python-can's hook)."""
    return type(bus)._apply_filters is not can.BusABC._apply_filters


def open_bus(can_kwargs: Mapping[str, object], filters: list[dict] | None = None) -> can.BusABC:
    """``can.Bus(**can_kwargs)`` with ``filters`` where the driver applies them (see module doc)."""
    bus = can.Bus(**dict(can_kwargs), can_filters=filters)
    if filters and not _driver_filters(bus):
        bus.set_filters(None)
    return bus


def _log_error(exc: BaseException) -> None:
    LOG.error("CAN receive failed: %s: %s", type(exc).__name__, exc)


class Receiver:
    """Deliver every received frame to ``callback`` on the event loop's thread."""

    def __init__(self, bus: can.BusABC, callback: FrameCallback,
                 mode: Literal["auto", "poll"] = "auto", clock: Callable[[], float] | None = None,
                 on_error: ErrorCallback = _log_error,
                 max_frames_per_drain: int = DEFAULT_MAX_FRAMES_PER_DRAIN) -> None:
        self._bus = bus
        self._callback = callback
        self.mode = mode
        self._clock = clock
        self._on_error = on_error
        self._max_frames = max_frames_per_drain
        self._loop: asyncio.AbstractEventLoop | None = None
        self._fd = -1
        self._notifier: can.Notifier | None = None
        self.received = 0
        self.remote_frames = 0
        self.recv_errors = 0
        self.last_error: BaseException | None = None
        # python-can's Notifier (with a loop) ends its reader thread after reporting an error
        self.alive = True

    # ------------------------------------------------------------ lifecycle

    def start(self, loop: asyncio.AbstractEventLoop | None = None) -> str:
        """Start receiving ("auto"); return how: "fd", "notifier" or "poll"."""
        if self.mode == "poll":
            return "poll"
        self._loop = loop or asyncio.get_running_loop()
        try:
            self._fd = self._bus.fileno()
        except NotImplementedError:
            self._fd = -1
        if self._fd >= 0:
            self._loop.add_reader(self._fd, self.drain)
            return "fd"
        self._notifier = can.Notifier(self._bus, [_Listener(self)], timeout=0.1, loop=self._loop)
        return "notifier"

    def stop(self) -> None:
        """Stop receiving (bounded: the Notifier thread wakes every 0.1 s)."""
        if self._fd >= 0 and self._loop is not None:
            self._loop.remove_reader(self._fd)
            self._fd = -1
        if self._notifier is not None:
            self._notifier.stop(timeout=1.0)
            self._notifier = None

    # ------------------------------------------------------------ receiving

    def drain(self) -> int:
        """Take every frame waiting now (at most ``max_frames_per_drain``); return how many."""
        n = 0
        recv = self._bus.recv
        while n < self._max_frames:
            try:
                msg = recv(0.0)
            except Exception as exc:  # noqa: BLE001 - any driver error is counted and reported
                self.report_error(exc)
                break
            if msg is None:
                break
            n += 1
            self.deliver(msg)
        return n

    def deliver(self, msg: can.Message) -> None:
        """Hand one message to the callback (remote frames are counted and skipped)."""
        if msg.is_remote_frame:
            self.remote_frames += 1
            return
        self.received += 1
        key = msg.arbitration_id | EXTENDED_FLAG if msg.is_extended_id else msg.arbitration_id
        t_s = self._clock() if self._clock is not None else msg.timestamp
        self._callback(t_s, key, msg.data, msg.is_error_frame)

    def report_error(self, exc: BaseException) -> None:
        """Count a receive error and pass it on."""
        self.recv_errors += 1
        self.last_error = exc
        self._on_error(exc)


class _Listener(can.Listener):
    """Routes python-can Notifier events (already on the loop thread) to the Receiver."""

    def __init__(self, receiver: Receiver) -> None:
        self._receiver = receiver

    def on_message_received(self, msg: can.Message) -> None:
        self._receiver.deliver(msg)

    def on_error(self, exc: Exception) -> None:
        self._receiver.alive = False
        self._receiver.report_error(exc)


class Transmitter:
    """Send clutchd's frames; never raises, refuses frames outside ``allowed_keys``."""

    def __init__(self, bus: can.BusABC, allowed_keys: Iterable[int],
                 clock: Callable[[], float] | None = None) -> None:
        self._bus = bus
        self._allowed = frozenset(allowed_keys)
        self._clock = clock
        self.sent = 0
        self.refused = 0
        self.send_errors = 0
        self.last_error: BaseException | None = None

    def send(self, arbitration_id: int, data: bytes) -> bool:
        """Send one frame now (no waiting for the TX queue); False if refused or failed.

        ``arbitration_id`` is a frame key (| EXTENDED_FLAG for 29-bit). ``can.CanError``
        and ``OSError`` (e.g. ENOBUFS, interface down) are counted, not raised.
        """
        if arbitration_id not in self._allowed:
            self.refused += 1
            return False
        msg = can.Message(
            timestamp=self._clock() if self._clock is not None else 0.0,
            arbitration_id=arbitration_id & EXTENDED_ID_MASK,
            is_extended_id=bool(arbitration_id & EXTENDED_FLAG),
            data=data)
        try:
            self._bus.send(msg, timeout=0.0)
        except (can.CanError, OSError) as exc:
            self.send_errors += 1
            self.last_error = exc
            return False
        self.sent += 1
        return True

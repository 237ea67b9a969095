"""python-can transport: open the bus, receive without blocking the loop, send without raising,
and keep the link alive through bus faults (``BusLink``).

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
``t_s`` is the frame's reception time: ``frame_time(msg.timestamp)`` where given (the
service: the bus's own stamp on the loop's clock, so that a frame drained at a tick
keeps the instant it arrived, which the alignment of speeds to the tick needs), else
``clock()`` at delivery, else the message's own timestamp.
On a bus opened with ``receive_own_messages`` (python-can's virtual one), a frame
marked ``is_rx`` False is our own echo: counted and not delivered, so that any frame
on clutchd's own IDs that does reach the parser was sent by another node. On
socketcan ``is_rx`` False also marks frames of other sockets on this host (another
process on vcan0, a local gateway), so it is not used there.

A filter that the driver does not apply in the kernel/hardware is applied by
python-can in ``recv`` itself, and then ``recv(timeout=0)`` returns None for a
queued frame that fails the filter although more frames wait behind it; ``drain``
would stop early every tick and the queue would grow. ``open_bus`` therefore
gives filters only to drivers that apply them below python-can; elsewhere the
parser drops foreign frames itself (and counts them as ``unknown_id``).

``BusLink`` owns the bus, its Receiver and its Transmitter, and is stepped by the
tick (``begin_tick`` / ``send`` / ``end_tick``). States:
  up        the last tick's sends and receptions worked
  failing   an operation failed; sends are still tried every tick (the probe) and
            the first clean tick with frames out (and, if reception failed, with a
            frame received since) is the recovery. ENETDOWN
            (interface down: the socket stays valid and works again once the
            interface is up) and ENOBUFS (TX queue full) only probe; any other
            error (a dead bus object, EIO, ENODEV, a reader thread that ended)
            closes the bus after ``reopen_after_s`` of failing (at once for a dead
            reader)
  closed    no bus; reopened through ``opener`` at the retry time (in a worker thread
            where the clock is real time: a driver may take seconds to open, the
            ticks go on meanwhile without a bus). The wait starts
            at ``backoff_min_s`` and doubles per close that was not followed by a
            recovery, up to ``backoff_max_s``. A reopened bus sends nothing until it
            has received a data frame: a controller that is bus-off takes frames into
            its queue without a word (the error frame went to the old socket) and
            would send them, stale, at its restart
  bus-off   an error frame reported bus-off: nothing is sent (a bus-off controller
            queues frames and would send them, stale, in a burst at its restart)
            until an error frame reports the restart or a data frame arrives
Nothing is ever queued or retried by the link: a frame that cannot go out now is
dropped and counted (a late pressure command is worse than none).
"""

from __future__ import annotations

import asyncio
import errno
import logging
import weakref
from collections.abc import Callable, Iterable, Mapping
from typing import Literal

import can

from clutchd.bus.codec import EXTENDED_FLAG
from clutchd.bus.message import message

LOG = logging.getLogger(__name__)

FrameCallback = Callable[[float, int, bytes, bool], None]
ErrorCallback = Callable[[BaseException], None]
Opener = Callable[[], can.BusABC]
DEFAULT_MAX_FRAMES_PER_DRAIN = 4096  # bounds one drain so a flooded bus cannot starve the loop
EXTENDED_ID_MASK = 0x1FFFFFFF

# Error classes in the ID of a SocketCAN error frame (linux/can/error.h).
CAN_ERR_TX_TIMEOUT = 0x001
CAN_ERR_LOSTARB = 0x002
CAN_ERR_CRTL = 0x004
CAN_ERR_PROT = 0x008
CAN_ERR_TRX = 0x010
CAN_ERR_ACK = 0x020
CAN_ERR_BUSOFF = 0x040
CAN_ERR_BUSERROR = 0x080
CAN_ERR_RESTARTED = 0x100

# errno of a failure that does not call for reopening the bus (see the module doc)
TRANSIENT_ERRNOS = frozenset({errno.ENETDOWN, errno.ENOBUFS})

LINK_UP, LINK_FAILING, LINK_CLOSED, LINK_BUS_OFF = "up", "failing", "closed", "bus-off"
LINK_COUNTER_NAMES = (
    "send_errors",      # sends that raised (all kinds)
    "enobufs",          # ... of them ENOBUFS (TX queue full)
    "netdown",          # ... of them ENETDOWN (interface down)
    "recv_errors",      # receptions that raised (incl. a reader thread's last one)
    "reader_died",      # python-can Notifier threads that ended on an error
    "error_frames",     # error frames received, every class
    "bus_off",          # ... reporting bus-off
    "restarted",        # ... reporting the controller's restart
    "faults",           # episodes: the link left "up"
    "recoveries",       # episodes that ended: back to "up"
    "closes",           # buses closed to be reopened
    "reopens",          # buses opened again
    "open_failed",      # reopen attempts that raised
    "tx_suppressed",    # frames not sent: bus-off, closed, or the owner's choice
)
FAULT_COUNTER_NAMES = ("send_errors", "recv_errors", "reader_died", "error_frames", "faults",
                       "closes", "open_failed")


def _driver_filters(bus: can.BusABC) -> bool:
    """True if the driver applies filters itself (it overrides python-can's hook)."""
    return type(bus)._apply_filters is not can.BusABC._apply_filters


_OPENERS: "weakref.WeakKeyDictionary[can.BusABC, Opener]" = weakref.WeakKeyDictionary()


def register_opener(bus: can.BusABC, opener: Opener) -> None:
    """Record how to open another bus like ``bus`` (for ``BusLink``'s reopening)."""
    _OPENERS[bus] = opener


def reopener(bus: can.BusABC) -> Opener | None:
    """How to open a fresh bus like ``bus``, if it was opened by ``open_bus`` (or registered)."""
    try:
        return _OPENERS.get(bus)
    except TypeError:  # not weak-referenceable: never registered
        return None


def apply_filters(bus: can.BusABC, filters: list[dict] | None) -> None:
    """``filters`` where the driver applies them below python-can, none elsewhere (module doc)."""
    bus.set_filters(filters if filters and _driver_filters(bus) else None)


def open_bus(can_kwargs: Mapping[str, object], filters: list[dict] | None = None) -> can.BusABC:
    """``can.Bus(**can_kwargs)`` with ``filters`` where the driver applies them (see module doc).

    The bus remembers how it was opened: ``reopener(bus)`` opens another one the same way.
    """
    kwargs = dict(can_kwargs)
    bus = can.Bus(**kwargs, can_filters=filters)
    if filters and not _driver_filters(bus):
        bus.set_filters(None)
    register_opener(bus, lambda: open_bus(kwargs, filters))
    return bus


def error_number(exc: BaseException) -> int | None:
    """The errno behind a python-can or OS error, if it carries one."""
    code = getattr(exc, "error_code", None)
    if code is None:
        code = getattr(exc, "errno", None)
    return code if isinstance(code, int) else None


def _log_error(exc: BaseException) -> None:
    LOG.error("CAN receive failed: %s: %s", type(exc).__name__, exc)


class Receiver:
    """Deliver every received frame to ``callback`` on the event loop's thread."""

    def __init__(self, bus: can.BusABC, callback: FrameCallback,
                 mode: Literal["auto", "poll"] = "auto", clock: Callable[[], float] | None = None,
                 on_error: ErrorCallback = _log_error,
                 max_frames_per_drain: int = DEFAULT_MAX_FRAMES_PER_DRAIN,
                 frame_time: Callable[[float], float] | None = None) -> None:
        self._bus = bus
        self._callback = callback
        self.mode = mode
        # is_rx False marks our own echo only on a bus asked to echo (the virtual one): on
        # socketcan it also marks every frame sent by another socket of this host.
        self._echoes = bool(getattr(bus, "receive_own_messages", False))
        self._clock = clock
        self._frame_time = frame_time
        self._on_error = on_error
        self._max_frames = max_frames_per_drain
        self._loop: asyncio.AbstractEventLoop | None = None
        self._fd = -1
        self._notifier: can.Notifier | None = None
        self._generation = 0                  # of the current reader (a Notifier's listener)
        self.received = 0
        self.remote_frames = 0
        self.own_echo = 0
        self.recv_errors = 0
        self.last_error: BaseException | None = None
        # python-can's Notifier (with a loop) ends its reader thread after reporting an error
        self.alive = True

    # ------------------------------------------------------------ lifecycle

    def start(self, loop: asyncio.AbstractEventLoop | None = None) -> str:
        """Start receiving ("auto"); return how: "fd", "notifier" or "poll"."""
        self.alive = True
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
        self._notifier = can.Notifier(self._bus, [_Listener(self, self._generation)], timeout=0.1,
                                      loop=self._loop)
        return "notifier"

    def stop(self, wait: bool = True) -> None:
        """Stop receiving (bounded: the Notifier thread wakes every 0.1 s). ``wait`` False:
        do not wait for the Notifier's thread, which ends by itself within that time."""
        self._generation += 1                 # whatever the old reader still hands over is dropped
        if self._fd >= 0 and self._loop is not None:
            self._loop.remove_reader(self._fd)
            self._fd = -1
        if self._notifier is not None:
            self._notifier.stop(timeout=1.0 if wait else 0.0)
            self._notifier = None

    def attach(self, bus: can.BusABC) -> None:
        """Receive from ``bus`` from now on (stopped; ``start`` again). Counters carry on."""
        self.stop()
        self._bus = bus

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
        """Hand one message to the callback (remote frames and own echoes counted and skipped)."""
        if msg.is_remote_frame:
            self.remote_frames += 1
            return
        if self._echoes and not msg.is_rx:
            self.own_echo += 1
            return
        self.received += 1
        key = msg.arbitration_id | EXTENDED_FLAG if msg.is_extended_id else msg.arbitration_id
        if self._frame_time is not None:
            t_s = self._frame_time(msg.timestamp)
        else:
            t_s = self._clock() if self._clock is not None else msg.timestamp
        self._callback(t_s, key, msg.data, msg.is_error_frame)

    def report_error(self, exc: BaseException) -> None:
        """Count a receive error and pass it on."""
        self.recv_errors += 1
        self.last_error = exc.with_traceback(None)
        self._on_error(exc)


class _Listener(can.Listener):
    """Routes python-can Notifier events (already on the loop thread) to the Receiver,
    unless the Receiver was stopped since (a stopped Notifier's thread may still hand
    over its last message or error)."""

    def __init__(self, receiver: Receiver, generation: int) -> None:
        self._receiver = receiver
        self._generation = generation

    def on_message_received(self, msg: can.Message) -> None:
        if self._receiver._generation == self._generation:
            self._receiver.deliver(msg)

    def on_error(self, exc: Exception) -> None:
        if self._receiver._generation == self._generation:
            self._receiver.alive = False
            self._receiver.report_error(exc)


class Transmitter:
    """Send clutchd's frames; never raises, refuses frames outside ``allowed_keys``."""

    def __init__(self, bus: can.BusABC, allowed_keys: Iterable[int],
                 clock: Callable[[], float] | None = None) -> None:
        self.bus = bus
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
        msg = message(self._clock() if self._clock is not None else 0.0, arbitration_id & EXTENDED_ID_MASK,
                      bool(arbitration_id & EXTENDED_FLAG), data)
        try:
            self.bus.send(msg, timeout=0.0)
        except (can.CanError, OSError) as exc:
            self.send_errors += 1
            # kept without its traceback: the frames would tie up the message and the bus
            self.last_error = exc.with_traceback(None)
            return False
        self.sent += 1
        return True


class BusLink:
    """The bus, its Receiver and Transmitter, kept alive through faults (module doc).

    ``on_frame`` gets every data frame (error frames are the link's). ``opener``
    opens a fresh bus for a reopen (default: ``reopener(bus)``; without one, a
    "reopen" restarts the receiver on the same bus object). ``filters`` are
    applied to every bus the link opens.
    """

    def __init__(self, bus: can.BusABC, on_frame: FrameCallback, allowed_keys: Iterable[int], *,
                 mode: Literal["auto", "poll"] = "auto", clock: Callable[[], float] | None = None,
                 frame_time: Callable[[float], float] | None = None,
                 opener: Opener | None = None, filters: list[dict] | None = None,
                 reopen_after_s: float = 0.2, backoff_min_s: float = 0.1,
                 backoff_max_s: float = 2.0, open_in_thread: bool = True) -> None:
        self.bus: can.BusABC | None = bus
        self._open_in_thread = open_in_thread
        self._opening: asyncio.Future | None = None    # a reopen running in a worker thread
        self._on_frame = on_frame
        self._opener = opener if opener is not None else reopener(bus)
        self._same_bus = bus if self._opener is None else None   # "reopened" when there is no opener
        self._filters = filters
        self._reopen_after_s = reopen_after_s
        self._backoff_min_s = backoff_min_s
        self._backoff_max_s = backoff_max_s
        self.receiver = Receiver(bus, self._deliver, mode=mode, clock=clock, on_error=self._rx_error,
                                 frame_time=frame_time)
        self.transmitter = Transmitter(bus, allowed_keys, clock=clock)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._owned = False               # the link opened the current bus (and shuts it down)
        self.state = LINK_UP
        self._since_s = 0.0               # when the current state began
        self._fault_since_s = 0.0         # when the link last left "up"
        self._last_up_s = 0.0
        self._retry_at_s = 0.0
        self._backoff_s = backoff_min_s
        self._tick_failed = False
        self._tick_sent = False
        self._needs_reopen = False
        self._rx_failed = False           # set by the receive path (possibly between ticks)
        self._rx_fault = False            # this fault involved reception: recovery needs a frame
        self._rx_seen = False             # a data frame arrived since the fault (or the reopen)
        self._await_rx = False            # reopened: no sending before a data frame arrives
        self._restarted = False           # evidence that a bus-off controller is back
        self.last_error: str = ""
        for name in LINK_COUNTER_NAMES:
            setattr(self, name, 0)

    # ------------------------------------------------------------ lifecycle

    def start(self, loop: asyncio.AbstractEventLoop | None = None) -> None:
        self._loop = loop or asyncio.get_running_loop()
        if self.bus is not None:
            apply_filters(self.bus, self._filters)
            self.receiver.start(self._loop)

    def stop(self) -> None:
        """Stop receiving; shut down a bus the link opened itself (the caller owns the first)."""
        self.receiver.stop()
        if self._opening is not None:           # a reopen still running: close what it opens
            self._opening.add_done_callback(_shutdown_opened)
            self._opening = None
        if self._owned and self.bus is not None:
            _shutdown_quietly(self.bus)
            self.bus = None

    # ------------------------------------------------------------ per tick

    def begin_tick(self, t_s: float) -> None:
        """Reopen when due, take the frames waiting (poll mode), notice a dead reader."""
        if self.state == LINK_CLOSED:
            if self._opening is None:
                if t_s < self._retry_at_s:
                    return
                self._opening = self._start_open()
            if not self._opening.done():
                return                          # still opening: this tick runs without a bus
            opening, self._opening = self._opening, None
            self._open(t_s, opening)
            if self.state == LINK_CLOSED:
                return
        if self.receiver.mode == "poll":
            self.receiver.drain()
        if not self.receiver.alive:
            self.reader_died += 1
            self._fail(t_s, f"reader stopped: {self.receiver.last_error}")
            self._close(t_s)

    def can_send(self) -> bool:
        """False while closed, bus-off, or reopened and not yet heard from: frames are then
        dropped, not queued."""
        return self.state != LINK_CLOSED and self.state != LINK_BUS_OFF and not self._await_rx

    def send(self, key: int, data: bytes) -> bool:
        """Send one frame now, or drop it (counted); never raises, never queues."""
        if not self.can_send():
            self.tx_suppressed += 1
            return False
        tx = self.transmitter
        errors_before = tx.send_errors
        if tx.send(key, data):
            self._tick_sent = True
            return True
        if tx.send_errors == errors_before:      # refused: not one of clutchd's frames
            return False
        exc = tx.last_error
        code = error_number(exc)
        self.send_errors += 1
        self.enobufs += code == errno.ENOBUFS
        self.netdown += code == errno.ENETDOWN
        self._tick_failed = True
        self._needs_reopen |= code not in TRANSIENT_ERRNOS
        self.last_error = f"send: {type(exc).__name__}: {exc}"
        return False

    def suppress(self) -> None:
        """The owner chose not to send a frame this tick (counted)."""
        self.tx_suppressed += 1

    def end_tick(self, t_s: float) -> None:
        """Decide the link's state from what this tick's operations did."""
        failed = self._tick_failed or self._rx_failed
        if self.state == LINK_BUS_OFF:
            if self._restarted:
                self._restarted = False
                self._set(LINK_FAILING, t_s)     # probe from the next tick
        elif self.state != LINK_CLOSED:
            if failed:
                self._fail(t_s, self.last_error)
                if self._needs_reopen and t_s - self._since_s >= self._reopen_after_s:
                    self._close(t_s)
            elif self._tick_sent and self.state == LINK_FAILING and (self._rx_seen or not self._rx_fault):
                self.recoveries += 1
                LOG.warning("CAN bus: recovered after %.3f s", t_s - self._fault_since_s)
                self._backoff_s = self._backoff_min_s
                self._needs_reopen = self._rx_fault = False
                self._set(LINK_UP, t_s)
        if self.state == LINK_UP:
            self._last_up_s = t_s
        self._tick_failed = self._tick_sent = self._rx_failed = False

    def outage_s(self, t_s: float) -> float:
        """How long the link has not been up (0 while up)."""
        return 0.0 if self.state == LINK_UP else t_s - self._last_up_s

    def fault_events(self) -> int:
        """A number that grows with every fault the link sees (for the fault flags)."""
        return sum(getattr(self, name) for name in FAULT_COUNTER_NAMES)

    def counters(self) -> dict[str, int]:
        out = {name: getattr(self, name) for name in LINK_COUNTER_NAMES}
        out["own_echo"] = self.receiver.own_echo
        return out

    # ------------------------------------------------------------ internals

    def _deliver(self, t_s: float, key: int, data: bytes, is_error_frame: bool) -> None:
        if not is_error_frame:
            self._rx_seen = True
            self._await_rx = False
            if self.state == LINK_BUS_OFF:
                self._restarted = True           # frames arrive: the controller is on the bus again
            self._on_frame(t_s, key, data, False)
            return
        self.error_frames += 1
        error_class = key & ~EXTENDED_FLAG
        if error_class & CAN_ERR_BUSOFF:
            self.bus_off += 1
            if self.state != LINK_BUS_OFF:
                self._fail(t_s, "bus-off")
                self._set(LINK_BUS_OFF, t_s)
                self._restarted = False
                self._flush_tx()
        if error_class & CAN_ERR_RESTARTED:
            self.restarted += 1
            self._restarted = True

    def _rx_error(self, exc: BaseException) -> None:
        self.recv_errors += 1
        self._rx_failed = self._rx_fault = True
        self._needs_reopen |= error_number(exc) not in TRANSIENT_ERRNOS
        self.last_error = f"receive: {type(exc).__name__}: {exc}"

    def _set(self, state: str, t_s: float) -> None:
        self.state = state
        self._since_s = t_s

    def _fail(self, t_s: float, reason: str) -> None:
        if self.state == LINK_UP:
            self.faults += 1
            self._fault_since_s = t_s
            self._rx_seen = False
            LOG.error("CAN bus fault: %s", reason)
            self._set(LINK_FAILING, t_s)

    def _close(self, t_s: float) -> None:
        """Stop using the bus; retry at ``t_s`` + backoff (doubling until a recovery)."""
        self.closes += 1
        self.receiver.stop(wait=False)          # never block the tick on a reader thread
        if self._opener is not None and self.bus is not None:
            _shutdown_quietly(self.bus)
            self.bus = None
        self._retry_at_s = t_s + self._backoff_s
        LOG.error("CAN bus closed (%s); reopening in %.2f s", self.last_error, self._backoff_s)
        self._backoff_s = min(2.0 * self._backoff_s, self._backoff_max_s)
        self._needs_reopen = False
        self._set(LINK_CLOSED, t_s)

    def _start_open(self) -> asyncio.Future:
        """Run the opener: in a worker thread, or here where blocking costs no time (a simulated
        clock); without an opener the same bus object is "reopened"."""
        if self._opener is not None and self._open_in_thread:
            return self._loop.run_in_executor(None, self._opener)
        done = self._loop.create_future()
        try:
            done.set_result(self._same_bus if self._opener is None else self._opener())
        except Exception as exc:  # noqa: BLE001 - drivers raise their own types
            done.set_exception(exc)
        return done

    def _open(self, t_s: float, opening: asyncio.Future) -> None:
        if self._opener is None:
            bus = self._same_bus
        else:
            try:
                bus = opening.result()
            except Exception as exc:  # noqa: BLE001 - drivers raise their own types
                self.open_failed += 1
                self.last_error = f"open: {type(exc).__name__}: {exc}"
                self._retry_at_s = t_s + self._backoff_s
                LOG.error("CAN bus reopen failed (%s); next try in %.2f s", exc, self._backoff_s)
                self._backoff_s = min(2.0 * self._backoff_s, self._backoff_max_s)
                return
            self._owned = True
        self.reopens += 1
        self._rx_seen = False
        self._await_rx = True
        self.bus = bus
        self.transmitter.bus = bus
        self.receiver.attach(bus)
        try:
            apply_filters(bus, self._filters)
            self.receiver.start(self._loop)
        except Exception as exc:  # noqa: BLE001 - a bus that cannot even start is failing
            self._rx_error(exc)
        self._set(LINK_FAILING, t_s)            # probe: up at the first clean tick

    def _flush_tx(self) -> None:
        """Drop whatever the driver still holds to send (where it can), so nothing stale goes out."""
        try:
            self.bus.flush_tx_buffer()
        except (NotImplementedError, can.CanError, OSError, AttributeError):
            pass


def _shutdown_opened(opening: asyncio.Future) -> None:
    if not opening.cancelled() and opening.exception() is None and opening.result() is not None:
        _shutdown_quietly(opening.result())


def _shutdown_quietly(bus: can.BusABC) -> None:
    try:
        bus.shutdown()
    except Exception as exc:  # noqa: BLE001 - a dying bus may fail to close; it is dropped anyway
        LOG.debug("shutting down a failed bus: %s", exc)

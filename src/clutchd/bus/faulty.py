"""A fault-injecting python-can bus: wraps any bus (socketcan, virtual, clutchd_loopback).

``FaultyBus`` passes everything through to its inner bus until its
``FaultInjector`` switches a fault on; the faults behave the way SocketCAN
shows them to a process:

  down       interface down: the next ``recv`` raises ENETDOWN once, frames that
             arrive meanwhile are lost, every ``send`` raises ENETDOWN. A bus
             opened while down opens (binding to a down interface works).
  bus_off    the controller went bus-off: an error frame with CAN_ERR_BUSOFF is
             received, frames that arrive meanwhile are lost, ``send`` queues up
             to ``tx_queue_frames`` frames (the interface's queue) and then raises
             ENOBUFS. At the restart an error frame with CAN_ERR_RESTARTED is
             received and the queued frames go out, stale, in one burst (unless
             ``flush_tx_buffer`` dropped them).
  enobufs    every ``send`` raises ENOBUFS (TX queue full).
  recv_raise every ``recv`` raises EIO (a driver error; in python-can's Notifier
             this ends the reader thread).
  dead       the bus object dies: every operation on it raises, for good; opening
             a new bus raises CanInitializationError until the fault ends.

The injector's faults are switched by a schedule of ``(kind, start_s, end_s)``
windows on a clock (``clock()``; on the simulated clock the faults start and end
at exact simulated times) or by hand (``begin``/``end``). One injector can
drive several buses; each bus reacts to a change at its next operation. It
counts what it injected (``injected``) and what it did (``effects``).

The buses that ``FaultyBus`` opens again (``clutchd.bus.transport.reopener``)
share its injector, which keeps a weak set of the buses it drives (``buses``).
"""

from __future__ import annotations

import errno
import threading
import time
import weakref
from collections import Counter, deque
from collections.abc import Callable, Iterable

import can

from clutchd.bus.transport import CAN_ERR_BUSOFF, CAN_ERR_RESTARTED, register_opener, reopener

FAULT_KINDS = ("down", "bus_off", "enobufs", "recv_raise", "dead")
DEFAULT_INNER_INTERFACE = "clutchd_loopback"
DEFAULT_TX_QUEUE_FRAMES = 10       # a SocketCAN interface's default txqueuelen
RECV_SLICE_S = 0.005               # a blocking recv checks for injected frames this often


class FaultInjector:
    """Which faults are on, from a schedule on ``clock`` or by hand; counts everything."""

    def __init__(self, clock: Callable[[], float] | None = None,
                 schedule: Iterable[tuple[str, float, float]] = (),
                 tx_queue_frames: int = DEFAULT_TX_QUEUE_FRAMES) -> None:
        self._clock = clock
        events = []
        for kind, start_s, end_s in schedule:
            _check_kind(kind)
            if not end_s > start_s:
                raise ValueError(f"fault window {kind}: end {end_s} must be after start {start_s}")
            events += [(start_s, 1, kind), (end_s, -1, kind)]
        # at equal times an end comes before a start, so back-to-back windows do not merge
        self._events = sorted(events, key=lambda e: (e[0], e[1]))
        self._next = 0
        self._depth: Counter[str] = Counter()
        self.active: frozenset[str] = frozenset()
        self.changes = 0                   # grows at every switch; buses compare it
        self.tx_queue_frames = tx_queue_frames
        self.injected: Counter[str] = Counter()      # windows started, per kind
        self.ended: Counter[str] = Counter()         # windows ended, per kind
        self.effects: Counter[str] = Counter()
        self.buses: "weakref.WeakSet[FaultyBus]" = weakref.WeakSet()   # the buses it drives
        self._lock = threading.Lock()

    def update(self) -> frozenset[str]:
        """Apply the schedule up to ``clock()``; return the active faults."""
        if self._clock is None or self._next >= len(self._events):
            return self.active
        now = self._clock()
        if now < self._events[self._next][0]:
            return self.active
        with self._lock:
            while self._next < len(self._events) and self._events[self._next][0] <= now:
                _, step, kind = self._events[self._next]
                self._next += 1
                self._switch(kind, step)
        return self.active

    def now(self) -> float:
        """The injector's time (its clock, else the wall clock)."""
        return self._clock() if self._clock is not None else time.time()

    def begin(self, kind: str) -> None:
        _check_kind(kind)
        with self._lock:
            self._switch(kind, 1)

    def end(self, kind: str) -> None:
        _check_kind(kind)
        with self._lock:
            self._switch(kind, -1)

    def _switch(self, kind: str, step: int) -> None:
        was = self._depth[kind] > 0
        self._depth[kind] = max(self._depth[kind] + step, 0)
        now = self._depth[kind] > 0
        if now != was:
            (self.injected if now else self.ended)[kind] += 1
            self.active = frozenset(k for k, d in self._depth.items() if d > 0)
            self.changes += 1


def _check_kind(kind: str) -> None:
    if kind not in FAULT_KINDS:
        raise ValueError(f"unknown fault {kind!r} (known: {', '.join(FAULT_KINDS)})")


def _operation_error(what: str, code: int) -> can.CanOperationError:
    return can.CanOperationError(f"{what}: [Errno {code}] {errno.errorcode.get(code, code)}", code)


class FaultyBus(can.BusABC):
    """A python-can bus that injects ``injector``'s faults into ``inner`` (module doc)."""

    def __init__(self, channel: str = "faulty", inner: can.BusABC | None = None,
                 injector: FaultInjector | None = None,
                 inner_interface: str = DEFAULT_INNER_INTERFACE, **kwargs) -> None:
        if injector is not None and "dead" in injector.update():
            injector.effects["opens_refused"] += 1
            raise can.CanInitializationError(f"{channel}: [Errno {errno.ENODEV}] No such device")
        can_filters = kwargs.pop("can_filters", None)
        super().__init__(channel=channel, can_filters=can_filters)
        self.inner = inner if inner is not None else can.Bus(interface=inner_interface, channel=channel,
                                                             **kwargs)
        self.channel = channel
        self.channel_info = f"faulty {self.inner.channel_info}"
        self.injector = injector
        if injector is not None:
            injector.buses.add(self)
        self._seen_changes = injector.changes if injector is not None else 0
        # starts and ends seen, per kind (a window may start and end between two operations)
        self._seen_started = Counter(injector.injected) if injector is not None else Counter()
        self._seen_ended = Counter(injector.ended) if injector is not None else Counter()
        self._dead = False
        self._recv_error: int | None = None          # one recv error to raise (ENETDOWN)
        self._rx_injected: deque[can.Message] = deque()
        self._tx_queue: deque[tuple[float, int, bool, bytes]] = deque()
        if inner is None:
            register_opener(self, lambda: FaultyBus(channel, injector=injector,
                                                    inner_interface=inner_interface, **kwargs))
        elif (inner_opener := reopener(inner)) is not None:
            register_opener(self, lambda: FaultyBus(channel, inner=inner_opener(), injector=injector))

    # ------------------------------------------------------------ fault transitions

    def _sync(self) -> frozenset[str]:
        """React to the injector's changes since the last operation; return the active faults."""
        injector = self.injector
        if injector is None:
            return frozenset()
        active = injector.update()
        if injector.changes == self._seen_changes:
            return active
        self._seen_changes = injector.changes
        started = {k for k in FAULT_KINDS if injector.injected[k] != self._seen_started[k]}
        ended = {k for k in FAULT_KINDS if injector.ended[k] != self._seen_ended[k]}
        self._seen_started, self._seen_ended = Counter(injector.injected), Counter(injector.ended)
        effects = injector.effects
        if "down" in started:
            self._recv_error = errno.ENETDOWN
        if "bus_off" in started:
            self._rx_injected.append(_error_frame(CAN_ERR_BUSOFF, injector.now()))
            effects["error_frames"] += 1
        if "bus_off" in ended:
            self._rx_injected.append(_error_frame(CAN_ERR_RESTARTED, injector.now()))
            effects["error_frames"] += 1
            while self._tx_queue:
                ts, arbitration_id, extended, data = self._tx_queue.popleft()
                self.inner.send(can.Message(timestamp=ts, arbitration_id=arbitration_id,
                                            is_extended_id=extended, data=data))
                effects["tx_released_stale"] += 1
        if "dead" in started:
            self._dead = True
        return active

    def _check_alive(self) -> None:
        if self._dead:
            self.injector.effects["dead_operations"] += 1
            raise can.CanOperationError("Cannot operate on a closed bus")

    # ------------------------------------------------------------ python-can hooks

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        active = self._sync()
        if not active and not self._dead:
            self.inner.send(msg, timeout)
            return
        self._check_alive()
        effects = self.injector.effects
        if "down" in active:
            effects["send_raised"] += 1
            raise _operation_error("Failed to transmit", errno.ENETDOWN)
        if "enobufs" in active:
            effects["send_raised"] += 1
            raise _operation_error("Failed to transmit", errno.ENOBUFS)
        if "bus_off" in active:
            if len(self._tx_queue) >= self.injector.tx_queue_frames:
                effects["send_raised"] += 1
                raise _operation_error("Failed to transmit", errno.ENOBUFS)
            self._tx_queue.append((msg.timestamp, msg.arbitration_id, msg.is_extended_id, bytes(msg.data)))
            effects["tx_queued"] += 1
            return
        self.inner.send(msg, timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            remaining = None if deadline is None else max(deadline - time.monotonic(), 0.0)
            msg = self._recv_step(RECV_SLICE_S if remaining is None else min(remaining, RECV_SLICE_S))
            if msg is not None or (deadline is not None and time.monotonic() >= deadline):
                return msg, False

    def _recv_step(self, wait_s: float) -> can.Message | None:
        active = self._sync()
        if self._rx_injected:
            return self._rx_injected.popleft()
        if not active and not self._dead:
            return self.inner.recv(wait_s)
        self._check_alive()
        effects = self.injector.effects
        if self._recv_error is not None:
            code, self._recv_error = self._recv_error, None
            effects["recv_raised"] += 1
            raise _operation_error("Error receiving", code)
        if "recv_raise" in active:
            effects["recv_raised"] += 1
            raise _operation_error("Error receiving", errno.EIO)
        msg = self.inner.recv(wait_s)
        if "down" in active or "bus_off" in active:
            # the interface receives nothing: everything that arrived is lost
            while msg is not None:
                effects["rx_lost"] += 1
                msg = self.inner.recv(0.0)
        return msg

    @property
    def queued_frames(self) -> int:
        """Frames a bus-off controller holds to send at its restart."""
        return len(self._tx_queue)

    def flush_tx_buffer(self) -> None:
        if self.injector is not None:
            self.injector.effects["tx_flushed"] += len(self._tx_queue)
        self._tx_queue.clear()

    def fileno(self) -> int:
        return self.inner.fileno()

    def shutdown(self) -> None:
        try:
            self.inner.shutdown()
        finally:
            super().shutdown()


def _error_frame(error_class: int, t_s: float) -> can.Message:
    return can.Message(timestamp=t_s, arbitration_id=error_class, is_extended_id=False,
                       is_error_frame=True, data=bytes(8), check=False)

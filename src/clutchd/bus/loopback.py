"""An in-process python-can bus for the simulated clock: no threads, no locks, no deep copies.

python-can's ``virtual`` interface is made for threads: every send deep-copies
the message once per receiver and every receive goes through a locked queue,
about 14 us per frame, which alone would cap the virtual vehicle + clutchd at
about 50x real time (``benchmarks/bench_hil.py`` measures both buses in one
run). On the simulated clock everything runs on one thread, so this bus makes
one immutable copy per send, shared by all receivers, in plain deques.

It is an ordinary python-can backend (``can.BusABC``), registered as the
interface ``clutchd_loopback``: ``can.Bus(interface="clutchd_loopback",
channel="demo")``. Buses on the same channel name in one process see each
other's frames. A receiver's queue is bounded; when full, the oldest frame is
dropped and counted (``overruns``), like a controller's receive FIFO.
"""

from __future__ import annotations

from collections import deque

import can

from clutchd.bus.message import received_copy

DEFAULT_QUEUE_FRAMES = 65536

_CHANNELS: dict[str, list["LoopbackBus"]] = {}


class LoopbackBus(can.BusABC):
    def __init__(self, channel: str = "loopback", receive_own_messages: bool = False,
                 queue_frames: int = DEFAULT_QUEUE_FRAMES, **kwargs) -> None:
        super().__init__(channel=channel, **kwargs)
        self.channel = str(channel)
        self.channel_info = f"clutchd loopback {self.channel}"
        self._own = receive_own_messages
        self._queue: deque[can.Message] = deque()
        self._max = queue_frames
        self.overruns = 0
        self._peers = _CHANNELS.setdefault(self.channel, [])
        self._peers.append(self)
        self._open = True

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if not self._open:
            raise can.CanOperationError("loopback bus is shut down")
        # One copy per send, shared read-only by the receivers (the sender may reuse msg).
        copy = received_copy(msg, self.channel)
        for peer in self._peers:
            if peer is self and not self._own:
                continue
            q = peer._queue
            if len(q) >= peer._max:
                q.popleft()
                peer.overruns += 1
            q.append(copy)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """The next frame that passes the filters, or None at once (nothing can arrive while
        we would wait): ``BusABC.recv`` without its timing loop and per-frame debug log
        (0.22 vs 0.56 us per filtered frame)."""
        queue = self._queue
        while queue:
            msg = queue.popleft()
            if self._filters is None or self._matches_filters(msg):
                return msg
        return None

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        # Never waits: on the simulated clock nothing can arrive while we would block.
        if self._queue:
            return self._queue.popleft(), False
        return None, False

    def shutdown(self) -> None:
        if self._open:
            self._open = False
            self._peers.remove(self)
            if not self._peers:
                _CHANNELS.pop(self.channel, None)
        super().shutdown()

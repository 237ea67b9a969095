"""Receiver (fd reader, Notifier, poll) and Transmitter: nothing blocks, nothing raises, all is counted."""

from __future__ import annotations

import asyncio
import collections
import errno
import os
import threading

import can
import pytest

from clutchd.bus.codec import EXTENDED_FLAG
from clutchd.bus.transport import Receiver, Transmitter, open_bus


class Recorder:
    def __init__(self) -> None:
        self.frames: list[tuple[float, int, bytes, bool]] = []
        self.threads: set[int] = set()

    def __call__(self, t_s, key, data, is_error_frame) -> None:
        self.frames.append((t_s, key, bytes(data), is_error_frame))
        self.threads.add(threading.get_ident())


async def _wait_for(predicate, timeout_s: float = 2.0) -> None:
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout_s
    while not predicate():
        assert loop.time() < end, "timed out"
        await asyncio.sleep(0.005)


class PipeBus:
    """A bus with a readable file descriptor (like socketcan): one pipe byte per queued frame."""

    def __init__(self) -> None:
        self._r, self._w = os.pipe()
        os.set_blocking(self._r, False)
        self.queue: collections.deque = collections.deque()
        self.fail_next = False

    def put(self, msg: can.Message) -> None:
        self.queue.append(msg)
        os.write(self._w, b"x")

    def fileno(self) -> int:
        return self._r

    def recv(self, timeout=None):
        if self.fail_next:
            self.fail_next = False
            raise can.CanOperationError("interface went down")
        if not self.queue:
            return None
        os.read(self._r, 1)
        return self.queue.popleft()

    def close(self) -> None:
        os.close(self._r)
        os.close(self._w)


def test_auto_mode_uses_the_file_descriptor_and_survives_recv_errors():
    bus = PipeBus()
    recorder = Recorder()
    errors = []

    async def main():
        receiver = Receiver(bus, recorder, on_error=errors.append)
        assert receiver.start() == "fd"
        for i in range(5):
            bus.put(can.Message(timestamp=i * 0.01, arbitration_id=0x100 + i, is_extended_id=False,
                                data=bytes([i])))
        bus.put(can.Message(arbitration_id=0x1ABCDEF, is_extended_id=True, data=b"\x01"))
        await _wait_for(lambda: len(recorder.frames) == 6)
        bus.fail_next = True
        bus.put(can.Message(arbitration_id=0x101, is_extended_id=False, data=b"\x02"))
        await _wait_for(lambda: len(recorder.frames) == 7)
        receiver.stop()
        return receiver

    receiver = asyncio.run(main())
    bus.close()
    assert [f[1] for f in recorder.frames[:5]] == [0x100, 0x101, 0x102, 0x103, 0x104]
    assert recorder.frames[0][0] == 0.0 and recorder.frames[4][0] == 0.04
    assert recorder.frames[5][1] == 0x1ABCDEF | EXTENDED_FLAG
    assert recorder.threads == {threading.get_ident()}
    assert receiver.recv_errors == 1 and isinstance(errors[0], can.CanOperationError)
    assert receiver.received == 7


def test_auto_mode_without_fd_uses_the_notifier_on_the_loop_thread(can_kwargs, ecu_bus):
    bus = open_bus(can_kwargs, [{"can_id": 0x100, "can_mask": 0x7FF, "extended": False}])
    recorder = Recorder()

    async def main():
        receiver = Receiver(bus, recorder, clock=lambda: 42.0)
        assert receiver.start() == "notifier"
        for i in range(10):
            ecu_bus.send(can.Message(arbitration_id=0x100, is_extended_id=False, data=bytes([i])))
        ecu_bus.send(can.Message(arbitration_id=0x100, is_extended_id=False, is_remote_frame=True))
        await _wait_for(lambda: len(recorder.frames) == 10 and receiver.remote_frames == 1)
        receiver.stop()
        return receiver

    try:
        receiver = asyncio.run(main())
    finally:
        bus.shutdown()
    assert [f[2] for f in recorder.frames] == [bytes([i]) for i in range(10)]
    assert {f[0] for f in recorder.frames} == {42.0}       # the injected clock, not the stamp
    assert recorder.threads == {threading.get_ident()}
    assert receiver.alive


class FailingBus(can.BusABC):
    """A bus without fd whose recv fails: python-can's Notifier thread ends on it."""

    def __init__(self) -> None:
        super().__init__(channel="failing")

    def _recv_internal(self, timeout):
        raise can.CanOperationError("device unplugged")

    def send(self, msg, timeout=None):
        raise OSError(errno.ENOBUFS, "No buffer space available")


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")
def test_notifier_errors_are_counted_and_reported_not_swallowed():
    bus = FailingBus()
    errors = []

    async def main():
        receiver = Receiver(bus, Recorder(), on_error=errors.append)
        assert receiver.start() == "notifier"
        await _wait_for(lambda: receiver.recv_errors == 1)
        await _wait_for(lambda: not receiver.alive)
        receiver.stop()
        return receiver

    try:
        receiver = asyncio.run(main())
    finally:
        bus.shutdown()
    assert isinstance(errors[0], can.CanOperationError)
    assert not receiver.alive


def test_poll_mode_drains_everything_waiting(can_kwargs, ecu_bus):
    bus = open_bus(can_kwargs, None)
    try:
        recorder = Recorder()
        receiver = Receiver(bus, recorder, mode="poll", max_frames_per_drain=7)
        assert receiver.start() == "poll"
        assert receiver.drain() == 0
        for i in range(10):
            ecu_bus.send(can.Message(timestamp=i, arbitration_id=0x120, is_extended_id=False, data=b""))
        assert receiver.drain() == 7          # bounded per call
        assert receiver.drain() == 3
        assert [f[0] for f in recorder.frames] == list(range(10))   # preserve_timestamps
    finally:
        bus.shutdown()


def test_transmitter_refuses_foreign_ids_and_never_raises(can_kwargs, ecu_bus):
    bus = open_bus(can_kwargs, None)
    transmitter = Transmitter(bus, {0x200, 0x210})
    assert transmitter.send(0x200, bytes(8))
    received = ecu_bus.recv(timeout=1.0)
    assert received.arbitration_id == 0x200 and not received.is_extended_id
    assert not transmitter.send(0x100, bytes(8))       # not one of clutchd's frames
    assert transmitter.refused == 1 and ecu_bus.recv(timeout=0.05) is None
    bus.shutdown()
    assert not transmitter.send(0x210, bytes(8))       # interface gone
    assert transmitter.send_errors == 1 and isinstance(transmitter.last_error, can.CanError)
    failing = FailingBus()
    try:
        enobufs = Transmitter(failing, {0x200})
        assert not enobufs.send(0x200, bytes(8))
        assert enobufs.send_errors == 1 and enobufs.last_error.errno == errno.ENOBUFS
    finally:
        failing.shutdown()
    assert transmitter.sent == 1

"""Clocks for the fixed-step loop: one protocol, a precise monotonic clock and a simulated one.

``MonotonicClock`` wakes the event loop through a Linux timerfd armed at an
absolute CLOCK_MONOTONIC time and watched with ``loop.add_reader``: plain
``asyncio.sleep`` wakes 1-2 ms late at 100 Hz on these machines, the timerfd
within about 0.25 ms (``benchmarks/bench_loop.py`` measures both in one run).
Where timerfd is unavailable it falls back to ``loop.call_at``.

``SimClock`` is a discrete-event clock for the virtual vehicle, the demo and
the HIL tests: every participant task awaits ``sleep_until``; time advances to
the earliest wake-up only when *all* registered participants are waiting, so a
run is deterministic and as fast as the CPU allows.
"""

from __future__ import annotations

import asyncio
import ctypes
import ctypes.util
import heapq
import os
import time
from collections.abc import Awaitable
from typing import Protocol

CLOCK_MONOTONIC = 1
TFD_TIMER_ABSTIME = 1
TFD_NONBLOCK = os.O_NONBLOCK
TFD_CLOEXEC = os.O_CLOEXEC
# A bus stamp older than this is on another time base (none at all, a device's own clock),
# not a frame that old: a stalled loop (a stopped process) may leave frames queued for
# hundreds of ms, and those must read as old, not as fresh.
FRAME_STAMP_MAX_AGE_S = 1.0


class Clock(Protocol):
    # True: a blocking call costs time on this clock (the loop must hand it to a thread)
    real_time: bool

    def now(self) -> float: ...

    def frame_time(self, stamp_s: float) -> float:
        """When a frame with the bus's own timestamp ``stamp_s`` was received, on this clock."""
        ...

    async def sleep_until(self, t_s: float) -> None: ...


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


class _Itimerspec(ctypes.Structure):
    _fields_ = [("it_interval", _Timespec), ("it_value", _Timespec)]


def _load_timerfd():
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        libc.timerfd_create.argtypes = [ctypes.c_int, ctypes.c_int]
        libc.timerfd_settime.argtypes = [ctypes.c_int, ctypes.c_int,
                                         ctypes.POINTER(_Itimerspec), ctypes.c_void_p]
        return libc
    except (OSError, AttributeError):
        return None


class MonotonicClock:
    """Wall time on CLOCK_MONOTONIC (same base as ``time.monotonic``), woken by a timerfd.

    Several tasks may sleep at once: the wake-ups wait in a heap and the timerfd
    is armed for the earliest.
    """

    real_time = True

    def __init__(self, use_timerfd: bool = True):
        self._libc = _load_timerfd() if use_timerfd else None
        self._fd = -1
        if self._libc is not None:
            fd = self._libc.timerfd_create(CLOCK_MONOTONIC, TFD_NONBLOCK | TFD_CLOEXEC)
            self._fd = fd if fd >= 0 else -1
        self._spec = _Itimerspec()
        self._waiters: list[tuple[float, int, asyncio.Future]] = []
        self._seq = 0
        self._loop: asyncio.AbstractEventLoop | None = None

    @property
    def precise(self) -> bool:
        return self._fd >= 0

    def now(self) -> float:
        return time.monotonic()

    def frame_time(self, stamp_s: float) -> float:
        """The bus's stamp (wall clock: the kernel's SO_TIMESTAMP on socketcan, the sender's
        ``time.time()`` on python-can's virtual bus) moved onto the monotonic clock. A stamp
        on another base (device time, none at all) or from the future reads as now."""
        now = time.monotonic()
        t_s = stamp_s + (now - time.time())
        return t_s if now - FRAME_STAMP_MAX_AGE_S <= t_s <= now else now

    def _arm(self, t_s: float) -> bool:
        sec = int(t_s)
        self._spec.it_value.tv_sec = sec
        self._spec.it_value.tv_nsec = int((t_s - sec) * 1e9)
        return self._libc.timerfd_settime(self._fd, TFD_TIMER_ABSTIME, ctypes.byref(self._spec), None) == 0

    def _on_expiry(self) -> None:
        try:
            os.read(self._fd, 8)
        except BlockingIOError:
            pass
        now = time.monotonic()
        while self._waiters and self._waiters[0][0] <= now:
            fut = heapq.heappop(self._waiters)[2]
            if not fut.done():
                fut.set_result(None)
        if self._waiters:
            self._arm(self._waiters[0][0])

    async def sleep_until(self, t_s: float) -> None:
        loop = asyncio.get_running_loop()
        if self._fd < 0:
            delay = t_s - time.monotonic()
            if delay > 0:
                await asyncio.sleep(delay)
            return
        if self._loop is not loop:
            if self._loop is not None and not self._loop.is_closed():
                self._loop.remove_reader(self._fd)
            loop.add_reader(self._fd, self._on_expiry)
            self._loop = loop
            self._waiters.clear()
        if t_s <= time.monotonic():
            return
        fut = loop.create_future()
        self._seq += 1
        heapq.heappush(self._waiters, (t_s, self._seq, fut))
        if self._waiters[0][2] is fut and not self._arm(t_s):
            self._waiters.remove((t_s, self._seq, fut))
            heapq.heapify(self._waiters)
            await asyncio.sleep(max(0.0, t_s - time.monotonic()))
            return
        await fut

    def close(self) -> None:
        if self._fd >= 0:
            if self._loop is not None and not self._loop.is_closed():
                self._loop.remove_reader(self._fd)
            os.close(self._fd)
            self._fd = -1


class SimClock:
    """Deterministic simulated time shared by registered asyncio participants."""

    real_time = False        # time stands still while a participant runs

    def __init__(self, t0_s: float = 0.0):
        self._now = t0_s
        self._participants = 0
        self._waiters: list[tuple[float, int, asyncio.Future]] = []
        self._seq = 0

    def now(self) -> float:
        return self._now

    def frame_time(self, stamp_s: float) -> float:
        """The simulated buses stamp frames with simulated time; a stamp from the future or
        on another base reads as now (as on the monotonic clock)."""
        now = self._now
        return stamp_s if now - FRAME_STAMP_MAX_AGE_S <= stamp_s <= now else now

    def register(self) -> None:
        """A task that will drive its timing through this clock."""
        self._participants += 1

    def unregister(self) -> None:
        """The task is done; the others may now run without it."""
        self._participants -= 1
        self._advance()

    def _advance(self) -> None:
        if self._waiters and len(self._waiters) >= self._participants:
            t_s, _, fut = heapq.heappop(self._waiters)
            self._now = max(self._now, t_s)
            fut.set_result(None)

    async def run_participants(self, *coros: Awaitable) -> list:
        """Run ``coros`` concurrently as participants of this clock.

        All register before any of them sleeps (or time would run ahead of one not yet
        started); each unregisters when it ends, however it ends, so the others go on.
        """
        async def participant(coro: Awaitable):
            try:
                return await coro
            finally:
                self.unregister()

        for _ in coros:
            self.register()
        return await asyncio.gather(*(participant(c) for c in coros))

    async def sleep_until(self, t_s: float) -> None:
        fut = asyncio.get_running_loop().create_future()
        self._seq += 1
        heapq.heappush(self._waiters, (t_s, self._seq, fut))
        self._advance()
        await fut

    def close(self) -> None:
        pass

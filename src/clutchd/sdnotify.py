"""Tiny synchronous sd_notify(3): READY=1, WATCHDOG=1, STATUS=... to $NOTIFY_SOCKET.

A no-op without NOTIFY_SOCKET (not started by systemd). The datagram socket is
non-blocking, so a stuck service manager can never stall the control loop; a
failed send is counted, not raised.
"""

from __future__ import annotations

import os
import socket


class SdNotify:
    def __init__(self, address: str | None = None):
        address = address if address is not None else os.environ.get("NOTIFY_SOCKET", "")
        self.failures = 0
        self._sock: socket.socket | None = None
        self._addr: str | bytes = ""
        if address:
            # A leading '@' names a Linux abstract socket (a leading NUL byte).
            self._addr = b"\0" + address[1:].encode() if address.startswith("@") else address
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            self._sock.setblocking(False)

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def notify(self, state: str) -> bool:
        if self._sock is None:
            return False
        try:
            self._sock.sendto(state.encode(), self._addr)
            return True
        except OSError:
            self.failures += 1
            return False

    def watchdog_usec(self) -> int:
        """systemd's WATCHDOG_USEC for this process, 0 when the watchdog is off."""
        if os.environ.get("WATCHDOG_PID", str(os.getpid())) != str(os.getpid()):
            return 0
        try:
            return int(os.environ.get("WATCHDOG_USEC", "0"))
        except ValueError:
            return 0

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

"""A fake systemd notify socket: a Unix datagram socket read in a thread, each message stamped."""

from __future__ import annotations

import socket
import threading
import time
from pathlib import Path


class NotifySocket:
    def __init__(self, path: Path) -> None:
        self.path = str(path)
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self._sock.bind(self.path)
        self._sock.settimeout(0.05)
        self.messages: list[tuple[float, str]] = []     # (time.monotonic(), datagram)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        while not self._stop.is_set():
            try:
                data = self._sock.recv(4096)
            except socket.timeout:
                continue
            except OSError:
                return
            self.messages.append((time.monotonic(), data.decode()))

    def times(self, prefix: str) -> list[float]:
        return [t for t, m in self.messages if m.startswith(prefix)]

    def last(self, prefix: str) -> str | None:
        found = [m for _, m in self.messages if m.startswith(prefix)]
        return found[-1] if found else None

    def wait_for(self, prefix: str, timeout_s: float) -> bool:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if self.times(prefix):
                return True
            time.sleep(0.01)
        return False

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        self._sock.close()


def status_field(status: str, key: str) -> int:
    """``ticks=... skipped=12 ...`` -> 12."""
    for item in status.removeprefix("STATUS=").split():
        k, _, v = item.partition("=")
        if k == key:
            return int(v)
    raise KeyError(key)

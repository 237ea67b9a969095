"""No network listener: after start-up the daemon holds no inet socket and no listening or bound
Unix socket; its status goes out only as sd_notify datagrams."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from notify_rig import NotifySocket

INET_TABLES = ("tcp", "tcp6", "udp", "udp6", "raw", "raw6", "udplite", "udplite6")
UNIX_ACCEPTCON = 0x10000      # __SO_ACCEPTCON in /proc/net/unix Flags: a listening socket


def _socket_inodes(pid: int) -> set[int]:
    out = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            out.add(int(target[len("socket:["):-1]))
    return out


def _table(pid: int, name: str) -> list[list[str]]:
    path = Path(f"/proc/{pid}/net/{name}")
    if not path.exists():
        return []
    return [line.split() for line in path.read_text().splitlines()[1:]]


def test_no_listening_socket_after_start_status_only_via_sd_notify(tmp_path):
    sock = NotifySocket(tmp_path / "notify")
    proc = subprocess.Popen([sys.executable, "-m", "clutchd", "run", "--bus", "virtual:faults-sec"],
                            env=dict(os.environ, NOTIFY_SOCKET=sock.path), stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    try:
        assert sock.wait_for("READY=1", 20.0), "not ready"
        # running, not only started: a periodic status line has gone out
        assert sock.wait_for("STATUS=ticks=", 20.0), "no status line"
        inodes = _socket_inodes(proc.pid)
        inet = {name: [row for row in _table(proc.pid, name) if int(row[9]) in inodes]
                for name in INET_TABLES}
        unix = [row for row in _table(proc.pid, "unix") if int(row[6]) in inodes]
        assert proc.poll() is None
    finally:
        proc.terminate()
        proc.communicate(timeout=20)
        sock.close()
    assert not any(inet.values()), inet                # no TCP/UDP/raw socket at all
    assert inodes, "expected the notify and event-loop sockets"
    assert len(unix) == len(inodes), (inodes, unix)    # every socket it holds is a Unix socket
    for row in unix:
        flags, path = int(row[3], 16), row[7] if len(row) > 7 else ""
        assert not flags & UNIX_ACCEPTCON, row         # not listening
        assert not path, row                           # not bound to a name
    statuses = [m for _, m in sock.messages if m.startswith("STATUS=ticks=")]
    assert statuses and "bus=up" in statuses[-1]

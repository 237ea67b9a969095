"""Atomic, versioned store of the learned values (the ECU's adaptation memory, method.md 6).

Written as JSON to a temporary file in the same directory, fsync'd, renamed
over the old file and the directory fsync'd, so a crash or power loss at any
instant leaves either the old or the new file, never a torn one. Loading never
raises: an unreadable, corrupt or rejected file gives ``None`` plus one line
saying why, and the bad file is kept aside (``<name>.bad-<UTC time>``) for
inspection instead of being overwritten by the next save.
"""

from __future__ import annotations

import json
import os
import stat
import tempfile
import time
from pathlib import Path
from typing import Any


def check_permissions(path: Path) -> str | None:
    """A problem line if ``path`` (or its directory) is writable by others, else None."""
    for p in (path, path.parent):
        try:
            mode = p.stat().st_mode
        except OSError:
            continue
        if mode & stat.S_IWOTH and not (p.is_dir() and mode & stat.S_ISVTX):
            return f"{p} is writable by others (mode {stat.filemode(mode)})"
    return None


def save_atomic(path: Path, data: dict[str, Any]) -> None:
    """Write ``data`` as JSON to ``path`` atomically (temp, fsync, rename, dir fsync)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = json.dumps(data, indent=1, sort_keys=True, allow_nan=False).encode()
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(payload)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    dfd = os.open(path.parent, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(dfd)
    finally:
        os.close(dfd)


def quarantine(path: Path) -> Path | None:
    """Move a rejected state file aside so the next save cannot destroy the evidence."""
    target = path.with_name(f"{path.name}.bad-{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime())}")
    try:
        os.replace(path, target)
        return target
    except OSError:
        return None


def load_json(path: Path) -> tuple[dict[str, Any] | None, str | None]:
    """(data, None) for a readable JSON object; (None, reason) otherwise; (None, None) if absent."""
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        return None, None
    except OSError as exc:
        return None, f"{path}: cannot read ({exc.strerror})"
    try:
        data = json.loads(raw)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        return None, f"{path}: not valid JSON ({exc})"
    if not isinstance(data, dict):
        return None, f"{path}: expected a JSON object, got {type(data).__name__}"
    return data, None

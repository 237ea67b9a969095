"""Atomic, versioned store of the learned values (the ECU's adaptation memory, method.md 6).

Written as JSON to a temporary file in the same directory, fsync'd, renamed
over the old file and the directory fsync'd, so a crash or power loss at any
instant leaves either the old or the new file, never a torn one (a kill at the
wrong instant may leave a temporary ``.NAME.*.tmp`` behind: ``remove_stale_temps``
clears those at start-up). Loading never raises: an unreadable, oversized,
corrupt or rejected file gives ``None`` plus one line saying why, and the bad
file is kept aside (``<name>.bad-<UTC time>``, never overwriting an earlier one,
at most ``MAX_KEPT`` of them) for inspection instead of being overwritten by the
next save.
"""

from __future__ import annotations

import json
import os
import stat
import tempfile
import time
from pathlib import Path
from typing import Any

MAX_STATE_BYTES = 1 << 20     # a learned-values file is about 1 kB; anything this big is not one
MAX_KEPT = 10                 # quarantined files kept per state file (the oldest go first)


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


def _temp_prefix(path: Path) -> str:
    return f".{path.name}."


def save_atomic(path: Path, data: dict[str, Any]) -> None:
    """Write ``data`` as JSON to ``path`` atomically (temp, fsync, rename, dir fsync)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = json.dumps(data, indent=1, sort_keys=True, allow_nan=False).encode()
    fd, tmp = tempfile.mkstemp(prefix=_temp_prefix(path), suffix=".tmp", dir=path.parent)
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


def remove_stale_temps(path: Path) -> int:
    """Delete temporary files a killed save left beside ``path``; return how many.

    Only the one process that owns ``path`` may call this (at start-up, before it saves).
    """
    removed = 0
    try:
        names = os.listdir(path.parent)
    except OSError:
        return 0
    prefix = _temp_prefix(path)
    for name in names:
        if name.startswith(prefix) and name.endswith(".tmp"):
            try:
                os.unlink(path.parent / name)
                removed += 1
            except OSError:
                pass
    return removed


def quarantine(path: Path) -> Path | None:
    """Move a rejected state file aside so the next save cannot destroy the evidence.

    The name is ``NAME.bad-<UTC time>`` (``-1``, ``-2``... if taken: an earlier
    file is never overwritten); beyond ``MAX_KEPT`` such files the oldest go.
    """
    stem = f"{path.name}.bad-{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime())}"
    for n in range(MAX_KEPT + 1):
        target = path.with_name(stem if n == 0 else f"{stem}-{n}")
        try:
            os.link(path, target)        # fails if the target exists: no overwrite
        except FileExistsError:
            continue
        except OSError:
            # no hard links here (FAT, some FUSE): a rename, after checking the name is free
            if target.exists():
                continue
            try:
                os.replace(path, target)
            except OSError:
                return None
        else:
            try:
                os.unlink(path)
            except OSError:
                return None
        _prune_kept(path)
        return target
    return None


def _prune_kept(path: Path) -> None:
    kept = sorted(path.parent.glob(f"{path.name}.bad-*"), key=lambda p: p.stat().st_mtime_ns)
    for old in kept[:-MAX_KEPT]:
        try:
            old.unlink()
        except OSError:
            pass


def _reject_constant(name: str) -> None:
    raise ValueError(f"{name} is not a number JSON allows")


def load_json(path: Path) -> tuple[dict[str, Any] | None, str | None]:
    """(data, None) for a readable JSON object; (None, reason) otherwise; (None, None) if absent."""
    try:
        with open(path, "rb") as f:
            raw = f.read(MAX_STATE_BYTES + 1)
    except FileNotFoundError:
        return None, None
    except OSError as exc:
        return None, f"{path}: cannot read ({exc.strerror})"
    if len(raw) > MAX_STATE_BYTES:
        return None, f"{path}: larger than {MAX_STATE_BYTES} bytes, not a learned-values file"
    try:
        data = json.loads(raw, parse_constant=_reject_constant)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        return None, f"{path}: not valid JSON ({exc})"
    except (ValueError, RecursionError) as exc:
        return None, f"{path}: not valid JSON ({type(exc).__name__}: {exc})"
    if not isinstance(data, dict):
        return None, f"{path}: expected a JSON object, got {type(data).__name__}"
    return data, None


def reject(path: Path, reason: str) -> str:
    """Set a file whose content was refused aside (``quarantine``); the reason, saying where it went."""
    kept = quarantine(path)
    return f"{path}: {reason}" + (f"; kept as {kept}" if kept else "")


def load_json_kept(path: Path) -> tuple[dict[str, Any] | None, str | None]:
    """``load_json`` after removing a killed save's temporaries; a file it cannot use is set aside
    (``quarantine``) and the reason says where. (None, None): no file."""
    remove_stale_temps(path)
    data, reason = load_json(path)
    if data is None and reason is not None:
        kept = quarantine(path)
        reason += f"; kept as {kept}" if kept else ""
    return data, reason


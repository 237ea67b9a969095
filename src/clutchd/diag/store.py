"""The fault memory's file, and the learned values set aside at a reset: persist.py's rules.

The fault memory is saved exactly as the learned values are (``persist.save_atomic``:
temp file, fsync, rename, directory fsync), beside them as ``<state file>.dtc.json``
unless ``diag.fault_memory_path`` names another file. Loading never raises: an
absent file is an empty memory; a corrupt, truncated, foreign or out-of-bounds one
is an empty memory, one line saying why, and the file kept aside as
``NAME.bad-<time>`` (``persist.quarantine``), like a corrupt learned-values file.

A reset of the adaptation keeps the old learned-values file beside the new one as
``NAME.reset-<UTC time>`` (never overwriting an earlier one; a hard link, or a copy where
the file system has no hard links) before the nominal values can be saved over ``NAME``:
if it cannot be kept, the adaptation is not reset (``keep_learned_file``).
"""

from __future__ import annotations

import logging
import os
import shutil
import time
from pathlib import Path
from typing import Any

from clutchd import persist
from clutchd.diag.dtc import FaultMemory, FaultMemoryParams

FAULT_MEMORY_SUFFIX = ".dtc.json"
MAX_SET_ASIDE = 100      # names tried per second before giving up
log = logging.getLogger("clutchd.diag")


def fault_memory_path(diag_path: str, state_path: Path | None) -> Path | None:
    """Where the fault memory lives: ``diag.fault_memory_path``, else beside the learned values."""
    if diag_path:
        return Path(diag_path)
    if state_path is None:
        return None
    return state_path.with_name(state_path.name + FAULT_MEMORY_SUFFIX)


def load_fault_memory(path: Path | None, params: FaultMemoryParams) -> tuple[FaultMemory, str | None]:
    """The stored fault memory, or an empty one and why (a bad file is kept aside)."""
    if path is None:
        return FaultMemory(params), None
    data, reason = persist.load_json_kept(path)
    if data is None:
        return FaultMemory(params), reason
    memory, reason = FaultMemory.from_dict(data, params)
    if reason is not None:
        reason = persist.reject(path, reason)
    return memory, reason


def save_fault_memory(path: Path, data: dict[str, Any]) -> None:
    persist.save_atomic(path, data)


def keep_learned_file(path: Path) -> Path | None:
    """Keep the current learned-values file as ``NAME.reset-<time>`` (never over an earlier one).

    A hard link where the file system has them; where it has none (FAT, some overlays) or
    refuses one (EPERM), a copy, fsync'd. Either way the directory is fsync'd, so the kept
    file is on disk before the caller saves the nominal values over ``NAME``. Returns the
    name it was kept as (None: there was no file). Raises OSError if the file cannot be
    kept (then the caller must not save over it: nothing is lost).
    """
    if not path.exists():
        return None
    stem = f"{path.name}.reset-{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime())}"
    for n in range(MAX_SET_ASIDE):
        target = path.with_name(stem if n == 0 else f"{stem}-{n}")
        try:
            os.link(path, target)               # fails if taken: an earlier one is never overwritten
        except FileExistsError:
            continue
        except OSError as exc:                  # no hard links here (FAT, overlays, EPERM): a copy
            log.info("cannot hard-link %s (%s): copying it instead", path, exc)
            try:
                _copy_exclusive(path, target)   # exclusive too
            except FileExistsError:
                continue
        _fsync_dir(path.parent)
        return target
    raise OSError(f"cannot keep {path} aside: {stem}-* all taken")


def _copy_exclusive(src: Path, target: Path) -> None:
    """Copy ``src`` to a new file ``target`` (FileExistsError if taken) and fsync it; on a failure
    the partial copy is removed."""
    fd = os.open(target, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    try:
        with os.fdopen(fd, "wb") as out, open(src, "rb") as inp:
            shutil.copyfileobj(inp, out)
            out.flush()
            shutil.copystat(src, target)
            os.fsync(out.fileno())
    except BaseException:
        try:
            os.unlink(target)
        except FileNotFoundError:
            pass
        raise


def _fsync_dir(directory: Path) -> None:
    dfd = os.open(directory, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(dfd)
    finally:
        os.close(dfd)


def discard_kept(kept: Path | None) -> None:
    """Remove a kept file again (a reset that was not carried out: ``NAME`` still holds the same values)."""
    if kept is None:
        return
    try:
        os.unlink(kept)
    except OSError as exc:
        log.warning("cannot remove %s: %s", kept, exc)

"""What ``clutchd fleet SOURCE`` replays: a manifest, or a folder of VEHICLE/*.log, local or any fsspec URL.

Manifest (YAML or JSON, ``.yaml``/``.yml``/``.json``)::

    vehicles:
      - id: V0001                   # unique, non-empty
        config: v0001.yaml          # optional: clutchd config of this vehicle (else --config / embedded)
        logs: [day01.log, day02.log.gz, s3://bucket/V0001/day03.blf]   # in the order replayed

Relative paths are taken against the manifest's folder (same filesystem). A
folder ``SOURCE/VEHICLE/*.{log,asc,blf}[.gz]``: one vehicle per sub-folder, its
logs in the order of their file names (name them so: ``2026-01-31T08-00.log``),
every vehicle with ``--config``. Everything is checked here, on the client,
before a task is submitted: a problem is a ``SourceError`` naming the file and
the entry (``fleet.yaml: vehicles[3].logs[1]: expected a path, got 42``). A log
that is listed but cannot be read is not a problem of the source: it is reported
as that log's failure and the rest of the fleet goes on.
"""

from __future__ import annotations

import posixpath
from dataclasses import dataclass
from typing import Any

from clutchd.fleet.chain import LOG_SUFFIXES

MANIFEST_SUFFIXES = (".yaml", ".yml", ".json")
VEHICLE_KEYS = frozenset(("id", "config", "logs"))


class SourceError(ValueError):
    """A manifest or folder that cannot be replayed: the message names file and entry."""


@dataclass(frozen=True)
class VehicleSource:
    vehicle_id: str
    logs: tuple[str, ...]            # paths or URLs, in order
    config: str | None = None        # path or URL of its clutchd config, None: the fleet's default


def is_url(path: str) -> bool:
    return "://" in path


def join(base: str, path: str) -> str:
    """``path`` against the folder ``base`` (a local path or a URL), unless it is absolute."""
    if is_url(path) or path.startswith("/"):
        return path
    if is_url(base):
        protocol, _, rest = base.partition("://")
        return f"{protocol}://{posixpath.normpath(posixpath.join(rest, path))}"
    return posixpath.normpath(posixpath.join(base, path))


def _parent(url: str) -> str:
    if is_url(url):
        protocol, _, rest = url.partition("://")
        return f"{protocol}://{posixpath.dirname(rest)}"
    return posixpath.dirname(url) or "."


def load_source(source: str) -> list[VehicleSource]:
    """The vehicles of a manifest or a folder (module doc); raises ``SourceError``."""
    import fsspec

    try:
        fs, path = fsspec.core.url_to_fs(source)
    except (ValueError, ImportError) as exc:
        raise SourceError(f"{source}: cannot open: {exc}") from None
    try:
        is_dir = fs.isdir(path)
    except OSError as exc:
        raise SourceError(f"{source}: cannot open: {exc}") from None
    if is_dir:
        return _folder(fs, path, source)
    if not source.lower().endswith(MANIFEST_SUFFIXES):
        raise SourceError(f"{source}: neither a folder nor a manifest ({', '.join(MANIFEST_SUFFIXES)})")
    try:
        with fsspec.open(source, "rt", encoding="utf-8") as f:
            text = f.read()
    except (OSError, UnicodeDecodeError) as exc:
        raise SourceError(f"{source}: cannot read: {exc}") from None
    return parse_manifest(text, source)


def parse_manifest(text: str, source: str) -> list[VehicleSource]:
    """The vehicles of a manifest's text (``source``: its name in messages and the base of its paths)."""
    import yaml

    try:
        doc = yaml.safe_load(text)      # JSON is YAML
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" line {mark.line + 1}" if mark is not None else ""
        raise SourceError(f"{source}:{where}: not YAML/JSON: {getattr(exc, 'problem', exc)}") from None
    if not isinstance(doc, dict) or "vehicles" not in doc:
        raise SourceError(f"{source}: expected a mapping with a 'vehicles' list")
    unknown = set(doc) - {"vehicles"}
    if unknown:
        raise SourceError(f"{source}: unknown key(s) {', '.join(map(str, sorted(unknown)))} (expected: vehicles)")
    entries = doc["vehicles"]
    if not isinstance(entries, list) or not entries:
        raise SourceError(f"{source}: vehicles: expected a non-empty list")
    base = _parent(source)
    vehicles: list[VehicleSource] = []
    seen: dict[str, int] = {}
    for i, entry in enumerate(entries):
        where = f"{source}: vehicles[{i}]"
        if not isinstance(entry, dict):
            raise SourceError(f"{where}: expected a mapping with id and logs")
        unknown = set(entry) - VEHICLE_KEYS
        if unknown:
            raise SourceError(f"{where}: unknown key(s) {', '.join(map(str, sorted(unknown)))} "
                              f"(expected: {', '.join(sorted(VEHICLE_KEYS))})")
        vid = entry.get("id")
        if isinstance(vid, int) and not isinstance(vid, bool):
            vid = str(vid)
        if not isinstance(vid, str) or not vid.strip():
            raise SourceError(f"{where}.id: expected a non-empty vehicle id, got {vid!r}")
        if vid in seen:
            raise SourceError(f"{where}.id: {vid!r} is also vehicles[{seen[vid]}]")
        seen[vid] = i
        logs = entry.get("logs")
        if not isinstance(logs, list) or not logs:
            raise SourceError(f"{where}.logs: expected a non-empty list of log paths")
        for j, log in enumerate(logs):
            if not isinstance(log, str) or not log:
                raise SourceError(f"{where}.logs[{j}]: expected a path, got {log!r}")
        config = entry.get("config")
        if config is not None and (not isinstance(config, str) or not config):
            raise SourceError(f"{where}.config: expected a path, got {config!r}")
        vehicles.append(VehicleSource(vid, tuple(join(base, p) for p in logs),
                                      join(base, config) if config is not None else None))
    return vehicles


def _folder(fs: Any, root: str, source: str) -> list[VehicleSource]:
    """SOURCE/VEHICLE/*.log...: vehicles in name order, each one's logs in name order."""
    protocols = (fs.protocol,) if isinstance(fs.protocol, str) else tuple(fs.protocol)

    def url(path: str) -> str:
        return path if "file" in protocols else fs.unstrip_protocol(path)

    vehicles = []
    for entry in sorted(fs.ls(root, detail=True), key=lambda e: e["name"]):
        if entry["type"] != "directory":
            continue
        name = posixpath.basename(entry["name"].rstrip("/"))
        logs = sorted(e["name"] for e in fs.ls(entry["name"], detail=True)
                      if e["type"] == "file" and e["name"].lower().endswith(LOG_SUFFIXES))
        if logs:
            vehicles.append(VehicleSource(name, tuple(url(p) for p in logs)))
    if not vehicles:
        raise SourceError(f"{source}: no vehicle: expected sub-folders VEHICLE/ holding "
                          f"{', '.join('*' + s for s in LOG_SUFFIXES)}")
    return vehicles

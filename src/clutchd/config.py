"""clutchd's configuration: one YAML file validated into typed, frozen dataclasses.

Sections (each a dataclass owned by the module that uses it):

    can       keyword arguments of ``can.Bus(**can)``: any python-can interface
    dbc       the DBC files (merged) and whether cantools' strict checks apply
    mapping   logical inputs/outputs -> ``MESSAGE.SIGNAL`` names, units, E2E per frame
    validity  freshness and leaky-bucket validity of received frames
    loop      the fixed-step loop: period, CCU_3 divider, receive mode, reporting
    control   every parameter of the functional core (observer, slip, TPTM, feedforward,
              gate, fallback, net torque, driveline)
    state     where and how often the learned values are saved
    diag      UDS on ISO-TP (IDs, timing, security) and the fault memory (diag/config.py)

``load(path)`` raises ``ConfigError`` with ``file:line: key.path: message``;
``load([a, b, ...])`` merges several files in order, later keys winning
(``configload``: sections key by key, other values whole), validated once after
the merge, an error naming the file and line of the key that won. The
DBC and the mapping are checked together by ``compile(cfg)`` at start-up, so a
mapped name missing from the DBC also stops start-up with the key that names it.
The defaults describe the shipped virtual vehicle; ``config/clutchd.yaml`` spells
them out.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from importlib import resources
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

import can

from clutchd.bus.codec import load_database
from clutchd.bus.dbcmap import MappingConfig, MappingError, compile_plan
from clutchd.bus.parser import ValidityParams
from clutchd.configload import ConfigError, compose_merged, load_dataclass, node_at, paths_of, to_plain, where
from clutchd.core.controller import ControllerParams
from clutchd.diag.config import DiagConfig, id_conflict
from clutchd.params import param, require

PKG_PREFIX = "pkg:"  # a DBC path "pkg:NAME" is a DBC shipped inside the clutchd package


def _default_can() -> dict[str, Any]:
    return {"interface": "virtual", "channel": "clutchd"}


@dataclass(frozen=True)
class DbcConfig:
    files: tuple[str, ...] = ("pkg:clutchd.dbc",)
    strict: bool = True


@dataclass(frozen=True)
class LoopConfig:
    period_s: float = param(0.01, 0.001, 0.1, "s", "control tick")
    ccu3_every: int = param(10, 1, 1000, "ticks", "CCU_3 is sent every this many ticks")
    rx_mode: Literal["auto", "poll"] = "auto"
    # when a frame was received: "bus" = the interface's own stamp (socketcan: the kernel's;
    # needs stamps on the wall clock), "arrival" = the loop's clock when the frame is handed
    # over, "auto" = "bus" for socketcan and virtual, "arrival" for other interfaces (whose
    # device clocks may drift from the wall clock)
    frame_stamps: Literal["auto", "bus", "arrival"] = "auto"
    status_interval_s: float = param(1.0, 0.05, 3600.0, "s", "STATUS= line period")
    lateness_window: int = param(6000, 10, 10_000_000, "ticks", "ticks kept for lateness p99")


@dataclass(frozen=True)
class StateConfig:
    path: str = ""          # empty: learned values are not persisted (overridden by --state)
    save_interval_s: float = param(10.0, 0.1, 86400.0, "s", "periodic save of the learned values")
    shutdown_timeout_s: float = param(2.0, 0.1, 60.0, "s", "wait for a running save at shutdown")
    writable_by_others: Literal["refuse", "warn"] = "refuse"


@dataclass(frozen=True)
class SupervisionConfig:
    """Fault handling of the daemon: reopening the bus, another sender, health, fault flags."""

    reopen_after_s: float = param(0.2, 0.01, 60.0, "s", "a bus failing this long (other than interface "
                                  "down or TX queue full) is closed and reopened")
    reopen_backoff_min_s: float = param(0.1, 0.01, 60.0, "s", "first wait before reopening a closed bus")
    reopen_backoff_max_s: float = param(2.0, 0.01, 600.0, "s", "the wait doubles per failed reopen up to this")
    foreign_sender_hold_s: float = param(1.0, 0.0, 3600.0, "s", "send nothing while another node sent "
                                         "on clutchd's IDs within this")
    fault_flag_hold_s: float = param(1.0, 0.0, 3600.0, "s", "a CCU_2.FaultFlags bit stays set this long "
                                     "after its last fault")
    healthy_after_ticks: int = param(50, 1, 1_000_000, "ticks", "on-time ticks after a late one before "
                                     "the watchdog is fed again")
    watchdog_bus_grace_s: float = param(10.0, 0.0, 3600.0, "s", "a bus outage longer than this stops "
                                        "feeding the watchdog (systemd then restarts clutchd)")
    config_writable_by_others: Literal["refuse", "warn"] = "refuse"

    def __post_init__(self) -> None:
        require(self.reopen_backoff_min_s <= self.reopen_backoff_max_s,
                "supervision: reopen_backoff_min_s must be <= reopen_backoff_max_s")


@dataclass(frozen=True)
class Config:
    can: dict[str, Any] = field(default_factory=_default_can)
    dbc: DbcConfig = field(default_factory=DbcConfig)
    mapping: MappingConfig = field(default_factory=MappingConfig)
    validity: ValidityParams = field(default_factory=ValidityParams)
    loop: LoopConfig = field(default_factory=LoopConfig)
    control: ControllerParams = field(default_factory=ControllerParams)
    state: StateConfig = field(default_factory=StateConfig)
    supervision: SupervisionConfig = field(default_factory=SupervisionConfig)
    diag: DiagConfig = field(default_factory=DiagConfig)          # UDS server, fault memory (diag/)
    source: str = field(default="<defaults>", compare=False)     # the (last) file loaded
    sources: tuple[str, ...] = field(default=(), compare=False)  # every file loaded, in merge order


def default_config_path() -> Path:
    return Path(str(resources.files("clutchd") / "data" / "clutchd.yaml"))


def _check_can(cfg: Config) -> None:
    interface = cfg.can.get("interface")
    source, line = _where_key(cfg, ("can", "interface"))
    if line is None:
        source, line = _where_key(cfg, ("can",))
    if not isinstance(interface, str):
        raise ConfigError(source, line, "can.interface", "required: a python-can interface name")
    if interface not in can.interfaces.VALID_INTERFACES:
        raise ConfigError(source, line, "can.interface",
                          f"{interface!r} is not a python-can interface "
                          f"(known: {', '.join(sorted(can.interfaces.VALID_INTERFACES))})")


def load(path: str | Path | Sequence[str | Path] | None = None) -> Config:
    """Load and validate a config file, or several merged in order (later keys win), validated
    after the merge (None or an empty list: the embedded default)."""
    paths = paths_of(path) if path is not None else []
    if not paths:
        paths = [default_config_path()]
    cfg = replace(load_dataclass(Config, paths), source=str(paths[-1]), sources=tuple(map(str, paths)))
    _check_can(cfg)
    return cfg


def with_can(cfg: Config, can_kwargs: dict[str, Any]) -> Config:
    """``cfg`` with its ``can:`` section replaced (``--bus`` on the command line)."""
    out = replace(cfg, can=dict(can_kwargs))
    _check_can(out)
    return out


def resolve_dbc_paths(cfg: Config) -> list[str]:
    """The DBC files, a relative path against the folder of the config file that names it."""
    source, line = _where_key(cfg, ("dbc", "files"))
    base = Path(source).parent if source != "<defaults>" else Path.cwd()
    out = []
    for i, name in enumerate(cfg.dbc.files):
        if name.startswith(PKG_PREFIX):
            p = Path(str(resources.files("clutchd") / "data" / name[len(PKG_PREFIX):]))
        else:
            p = Path(name) if Path(name).is_absolute() else base / name
        if not p.is_file():
            raise ConfigError(source, line, f"dbc.files[{i}]", f"DBC file not found: {p}")
        out.append(str(p))
    return out


def _where_key(cfg: Config, keys: tuple[str, ...]) -> tuple[str, int | None]:
    """(file, line) of the value of a key path in the merged config files (for errors found
    after loading): the deepest key of the path that is there; (``cfg.source``, None) if none."""
    try:
        root = compose_merged(Config, cfg.sources or ((cfg.source,) if cfg.source != "<defaults>" else ()))
    except ConfigError:
        return cfg.source, None
    for depth in range(len(keys), 0, -1):
        node = node_at(root, keys[:depth])
        if node is not None:
            return where(node, cfg.source)
    return cfg.source, None


def compile(cfg: Config):
    """DBC + mapping -> the frozen plan; errors become ConfigErrors naming the key and line."""
    files = resolve_dbc_paths(cfg)
    try:
        db, problems = load_database(files, cfg.dbc.strict)
    except Exception as exc:  # cantools raises many types for a broken DBC
        raise ConfigError(*_where_key(cfg, ("dbc", "files")), "dbc.files", f"cannot load DBC: {exc}") from None
    try:
        plan = compile_plan(db, cfg.mapping)
    except MappingError as exc:
        # The message starts with the config key it is about ("mapping.inputs.x.signal: ...").
        key = str(exc).split(":", 1)[0]
        raise ConfigError(*_where_key(cfg, tuple(key.split("."))), "", str(exc)) from None
    conflict = id_conflict(cfg.diag, {m.frame_id: m.name for m in db.messages if not m.is_extended_frame})
    if conflict is not None:
        raise ConfigError(*_where_key(cfg, tuple(conflict[0].split("."))), *conflict)
    return plan, problems


REDACTED = "<redacted>"
SECRET_KEYS = (("diag", "security_secret"),)     # never printed: whoever knows it may reset the adaptation


def effective(cfg: Config) -> dict[str, Any]:
    """The effective configuration as plain data (``clutchd check-config`` prints it), secrets
    redacted (``SECRET_KEYS``)."""
    d = to_plain(cfg)
    d.pop("source", None)
    d.pop("sources", None)
    for section, key in SECRET_KEYS:
        if isinstance(d.get(section), dict) and key in d[section]:
            d[section][key] = REDACTED
    return d

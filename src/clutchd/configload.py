"""YAML -> frozen dataclasses, by reflection, with the key path and file line in every error.

The parameter dataclasses of the core and the bus declare their own types,
bounds (``clutchd.params.param``) and cross-field rules (``__post_init__``);
this module only walks a YAML node tree against them. Using the composed node
tree rather than ``yaml.safe_load`` keeps each value's line for the message:

    config/clutchd.yaml:42: control.tptm.alpha_max: 9.0 is above the maximum 5.0

Several files (``--config vehicle.yaml --config calibration.yaml``) are merged
as node trees before anything is built (``merge_nodes``): a section (a field
holding a dataclass) merges key by key, any other value (a number, a list, a
free mapping such as ``can:`` or ``mapping.frames``) is replaced whole by the
later file's. The merged tree is then validated once, so a cross-field rule
sees the merged values, and every node keeps the file and line it came from:
an error names the file and line of the key that won.
"""

from __future__ import annotations

import dataclasses
import io
import math
import types
import typing
from pathlib import Path
from collections.abc import Sequence
from typing import Any, Literal, Union, get_args, get_origin

import yaml


class ConfigError(ValueError):
    """A rejected configuration; ``str()`` is one line naming file, line and key."""

    def __init__(self, source: str, line: int | None, key: str, message: str):
        where = f"{source}:{line}" if line is not None else source
        super().__init__(f"{where}: {key}: {message}" if key else f"{where}: {message}")
        self.source, self.line, self.key, self.message = source, line, key, message

    def __reduce__(self):
        # picklable with its own arguments: it crosses process pools (replay --independent, fleet)
        return type(self), (self.source, self.line, self.key, self.message)


def compose_file(path: str | Path) -> yaml.Node | None:
    """Parse a YAML file into a node tree; unreadable or malformed YAML is a ConfigError.

    Every node's ``start_mark.name`` is ``str(path)``: the file it came from, kept
    through a merge of several files."""
    source = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(source, None, "", f"cannot read: {exc}") from None
    stream = io.StringIO(text)
    stream.name = source   # the marks' name: the file of every node (yaml.Reader reads it)
    try:
        return yaml.compose(stream, Loader=yaml.SafeLoader)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        line = mark.line + 1 if mark is not None else None
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise ConfigError(source, line, "", f"invalid YAML: {problem}") from None


class _Walker:
    def __init__(self, source: str):
        self.source = source

    def fail(self, node: yaml.Node | None, key: str, message: str) -> typing.NoReturn:
        line = node.start_mark.line + 1 if node is not None else None
        raise ConfigError(_source_of(node, self.source), line, key, message)

    def scalar(self, node: yaml.Node, key: str) -> Any:
        if not isinstance(node, yaml.ScalarNode):
            self.fail(node, key, "expected a single value, got a "
                      + ("mapping" if isinstance(node, yaml.MappingNode) else "list"))
        return yaml.SafeLoader(" ").construct_object(node)

    def build(self, tp: Any, node: yaml.Node, key: str, base: Any = None) -> Any:
        origin = get_origin(tp)
        if dataclasses.is_dataclass(tp):
            return self.dataclass(tp, node, key, base)
        if origin is Literal:
            value = self.scalar(node, key)
            choices = get_args(tp)
            if value not in choices:
                self.fail(node, key, f"{value!r} is not one of {', '.join(map(repr, choices))}")
            return value
        if origin in (Union, types.UnionType):
            args = [a for a in get_args(tp) if a is not type(None)]
            if isinstance(node, yaml.ScalarNode) and self.scalar(node, key) is None:
                if len(args) < len(get_args(tp)):
                    return None
            return self.build(args[0], node, key)
        if origin is tuple:
            if not isinstance(node, yaml.SequenceNode):
                self.fail(node, key, "expected a list")
            args = get_args(tp)
            if len(args) == 2 and args[1] is Ellipsis:
                return tuple(self.build(args[0], n, f"{key}[{i}]") for i, n in enumerate(node.value))
            if len(node.value) != len(args):
                self.fail(node, key, f"expected a list of {len(args)} values, got {len(node.value)}")
            return tuple(self.build(a, n, f"{key}[{i}]") for i, (a, n) in enumerate(zip(args, node.value)))
        if origin is dict:
            if not isinstance(node, yaml.MappingNode):
                self.fail(node, key, "expected a mapping")
            ktype, vtype = get_args(tp)
            out = {}
            for knode, vnode in node.value:
                name = str(self.scalar(knode, key))
                out[name] = self.build(vtype, vnode, f"{key}.{name}")
            return out
        if tp is Any:
            if isinstance(node, yaml.ScalarNode):
                return self.scalar(node, key)
            return yaml.SafeLoader(" ").construct_document(node)
        return self.primitive(tp, node, key)

    def primitive(self, tp: type, node: yaml.Node, key: str) -> Any:
        value = self.scalar(node, key)
        if tp is bool:
            if not isinstance(value, bool):
                self.fail(node, key, f"expected true or false, got {value!r}")
            return value
        if tp is int:
            if isinstance(value, bool) or not isinstance(value, int):
                self.fail(node, key, f"expected an integer, got {value!r}")
            return value
        if tp is float:
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                self.fail(node, key, f"expected a number, got {value!r}")
            if not math.isfinite(value):
                self.fail(node, key, f"expected a finite number, got {value!r}")
            return float(value)
        if tp is str:
            if not isinstance(value, str):
                self.fail(node, key, f"expected a string, got {value!r}")
            return value
        self.fail(node, key, f"unsupported type {tp!r} (a bug in the schema)")

    def dataclass(self, cls: type, node: yaml.Node | None, key: str, base: Any = None) -> Any:
        """Build ``cls`` from a mapping node; keys not given keep the value of ``base``
        (the enclosing section's default for this field), else the class default."""
        if node is None or (isinstance(node, yaml.ScalarNode) and self.scalar(node, key) is None):
            if base is not None:
                return base
            try:
                return cls()
            except TypeError:
                self.fail(node, key, "section is required")
        if not isinstance(node, yaml.MappingNode):
            self.fail(node, key, "expected a mapping")
        hints = typing.get_type_hints(cls)
        fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
        kwargs: dict[str, Any] = {}
        for knode, vnode in node.value:
            name = self.scalar(knode, key)
            sub = f"{key}.{name}" if key else str(name)
            if name not in fields:
                self.fail(knode, sub, f"unknown key (known: {', '.join(sorted(fields))})")
            if name in kwargs:
                self.fail(knode, sub, "duplicate key")
            value = self.build(hints[name], vnode, sub, _default_of(fields[name]))
            self.check_bounds(fields[name], value, vnode, sub)
            kwargs[name] = value
        try:
            return dataclasses.replace(base, **kwargs) if base is not None else cls(**kwargs)
        except TypeError as exc:
            self.fail(node, key, str(exc))
        except ValueError as exc:
            self.fail(node, key, str(exc))

    def check_bounds(self, f: dataclasses.Field, value: Any, node: yaml.Node, key: str) -> None:
        lo, hi, unit = f.metadata.get("lo"), f.metadata.get("hi"), f.metadata.get("unit", "")
        if not isinstance(value, (int, float)) or isinstance(value, bool):
            return
        unit = f" {unit}" if unit else ""
        if lo is not None and value < lo:
            self.fail(node, key, f"{value}{unit} is below the minimum {lo}{unit}")
        if hi is not None and value > hi:
            self.fail(node, key, f"{value}{unit} is above the maximum {hi}{unit}")


def _default_of(f: dataclasses.Field) -> Any:
    """The default value of a field that holds a section (None for plain fields)."""
    if f.default is not dataclasses.MISSING:
        return f.default if dataclasses.is_dataclass(f.default) else None
    if f.default_factory is not dataclasses.MISSING:
        value = f.default_factory()
        return value if dataclasses.is_dataclass(value) else None
    return None


def _source_of(node: yaml.Node | None, default: str) -> str:
    """The file a node came from (``compose_file`` names its marks), else ``default``."""
    name = getattr(getattr(node, "start_mark", None), "name", None)
    return name if isinstance(name, str) and not name.startswith("<") else default


def _section_class(tp: Any) -> type | None:
    """The dataclass a field of type ``tp`` holds (``X`` or ``X | None``), else None."""
    if dataclasses.is_dataclass(tp):
        return tp
    if get_origin(tp) in (Union, types.UnionType):
        args = [a for a in get_args(tp) if a is not type(None)]
        if len(args) == 1 and dataclasses.is_dataclass(args[0]):
            return args[0]
    return None


def _is_null(node: yaml.Node | None) -> bool:
    return node is None or (isinstance(node, yaml.ScalarNode) and node.tag == "tag:yaml.org,2002:null")


def _keyed(node: yaml.MappingNode, source: str) -> dict[Any, tuple[yaml.Node, yaml.Node]]:
    """A mapping node's entries by key, a duplicate key within one file a ConfigError."""
    out: dict[Any, tuple[yaml.Node, yaml.Node]] = {}
    for knode, vnode in node.value:
        name = knode.value if isinstance(knode, yaml.ScalarNode) else id(knode)
        if name in out:
            raise ConfigError(_source_of(knode, source), knode.start_mark.line + 1, str(name), "duplicate key")
        out[name] = (knode, vnode)
    return out


def merge_nodes(cls: type, base: yaml.Node | None, over: yaml.Node | None, source: str = "") -> yaml.Node | None:
    """``over`` laid on ``base`` for the dataclass ``cls`` (module docstring): a section merges
    key by key, any other value is replaced whole; an empty (null) ``over`` keeps ``base``.
    The nodes are not copied; the merged mapping carries ``over``'s marks (its file)."""
    if _is_null(over):
        return base
    if _is_null(base) or not isinstance(base, yaml.MappingNode) or not isinstance(over, yaml.MappingNode):
        return over
    try:
        hints = typing.get_type_hints(cls)
    except Exception:  # noqa: BLE001 - a schema bug surfaces when the walker builds it
        hints = {}
    merged = _keyed(base, source)
    for name, (knode, vnode) in _keyed(over, source).items():
        section = _section_class(hints.get(name)) if isinstance(name, str) else None
        if name in merged and section is not None:
            vnode = merge_nodes(section, merged[name][1], vnode, source)
        merged[name] = (knode, vnode)
    return yaml.MappingNode(over.tag, list(merged.values()), over.start_mark, over.end_mark,
                            flow_style=over.flow_style)


def paths_of(paths: str | Path | Sequence[str | Path]) -> list[Path]:
    """One path or several, as a list (a str or Path is one file)."""
    if isinstance(paths, (str, Path)):
        return [Path(paths)]
    return [Path(p) for p in paths]


def compose_merged(cls: type, paths: str | Path | Sequence[str | Path]) -> yaml.Node | None:
    """The node trees of ``paths`` composed and merged in order (later keys win) for ``cls``."""
    node: yaml.Node | None = None
    for path in paths_of(paths):
        node = merge_nodes(cls, node, compose_file(path), str(path))
    return node


def node_at(node: yaml.Node | None, keys: Sequence[str]) -> yaml.Node | None:
    """The value node at a key path of a (merged) tree, None where the path is not there."""
    for key in keys:
        if not isinstance(node, yaml.MappingNode):
            return None
        for knode, vnode in node.value:
            if getattr(knode, "value", None) == key:
                node = vnode
                break
        else:
            return None
    return node


def where(node: yaml.Node | None, default: str) -> tuple[str, int | None]:
    """(file, line) of a node of a merged tree (``default`` and None without one)."""
    if node is None:
        return default, None
    return _source_of(node, default), node.start_mark.line + 1


def load_dataclass(cls: type, path: str | Path | Sequence[str | Path]) -> Any:
    """Load one YAML file, or several merged in order (module docstring), into the frozen
    dataclass ``cls``; validated once, after the merge; raises ConfigError naming the file
    and line of the offending key."""
    files = paths_of(path)
    if not files:
        raise ConfigError("<no file>", None, "", "no configuration file given")
    node = compose_merged(cls, files)
    return _Walker(str(files[-1])).dataclass(cls, node, "")


def to_plain(obj: Any) -> Any:
    """A dataclass tree as plain dicts/lists (for printing the effective config)."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (tuple, list)):
        return [to_plain(v) for v in obj]
    if isinstance(obj, dict):
        return {k: to_plain(v) for k, v in obj.items()}
    return obj

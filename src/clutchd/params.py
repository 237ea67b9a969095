"""Declaring parameters: frozen dataclasses whose fields carry their bounds and unit.

Every tunable of clutchd is a field of a frozen dataclass declared with
``param(default, lo, hi, unit)``. The YAML loader (``clutchd.config``) reads the
bounds from the field metadata and rejects an out-of-range value with its key
path and file line; cross-field rules go in ``__post_init__`` as ``ValueError``
(the loader reports those with the section's line). Core code never imports
yaml: this module is stdlib only.
"""

from __future__ import annotations

import math
from dataclasses import field
from typing import Any


def param(default: Any, lo: float | None = None, hi: float | None = None, unit: str = "",
          doc: str = "") -> Any:
    """A dataclass field with inclusive bounds ``[lo, hi]`` and a unit for messages."""
    return field(default=default, metadata={"lo": lo, "hi": hi, "unit": unit, "doc": doc})


def table(default: tuple, unit: str = "", doc: str = "") -> Any:
    """A dataclass field holding an immutable tuple (lists in YAML become tuples)."""
    return field(default=default, metadata={"unit": unit, "doc": doc})


def require(cond: bool, message: str) -> None:
    """Raise ``ValueError(message)`` unless ``cond``: for ``__post_init__`` rules."""
    if not cond:
        raise ValueError(message)


def require_increasing(name: str, values: tuple[float, ...], strict: bool = True) -> None:
    """Reject a table axis that is not (strictly) increasing or not finite."""
    require(len(values) >= 2, f"{name}: needs at least 2 points, has {len(values)}")
    require(all(math.isfinite(v) for v in values), f"{name}: values must be finite")
    for i in range(1, len(values)):
        ok = values[i] > values[i - 1] if strict else values[i] >= values[i - 1]
        require(ok, f"{name}: not {'strictly ' if strict else ''}increasing at index {i} "
                    f"({values[i - 1]} -> {values[i]})")

"""What calibration identifies: one value with its uncertainty, or the reason it could not.

    Estimate.value        the identified value, in ``unit``
    Estimate.sigma        its standard uncertainty (1 sigma), same unit
    Estimate.n            how many samples or events it rests on (``n_what`` says which)
    Estimate.key          the config key it sets (dotted path), "" if it only informs
    Estimate.overlay      the value written to that key (a unit conversion or a table), if any
    Estimate.reason       why it was not identified (then ``value`` is None)
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any


@dataclass
class Estimate:
    name: str
    unit: str
    value: float | None = None
    sigma: float = math.nan
    n: int = 0
    n_what: str = "samples"
    key: str = ""
    overlay: Any = None
    reason: str = ""
    detail: dict[str, Any] = field(default_factory=dict)

    @property
    def identified(self) -> bool:
        return self.value is not None and math.isfinite(self.value)

    @classmethod
    def missing(cls, name: str, unit: str, reason: str, key: str = "", n: int = 0,
                n_what: str = "samples") -> Estimate:
        return cls(name, unit, reason=reason, key=key, n=n, n_what=n_what)


def combine(name: str, parts: list[Estimate]) -> Estimate | None:
    """Inverse-variance mean of the identified ``parts`` (one per log), None if none is."""
    ok = [p for p in parts if p.identified and math.isfinite(p.sigma) and p.sigma > 0.0]
    if not ok:
        return None
    if len(ok) == 1:
        return ok[0]
    w = [1.0 / p.sigma ** 2 for p in ok]
    value = sum(wi * p.value for wi, p in zip(w, ok)) / sum(w)  # type: ignore[operator]
    first = ok[0]
    return Estimate(name, first.unit, value, math.sqrt(1.0 / sum(w)), sum(p.n for p in ok), first.n_what,
                    first.key, None, "", {"per_log": [(p.detail.get("log", "?"), p.value, p.sigma) for p in ok]})

"""Learned values (method.md 6): the adaptation memory, like an ECU's.

``LearnedState`` is a frozen snapshot of everything clutchd learns: the TPTM
parameters of the independent method (alpha, beta_bar, and the averages of
W26-W27 behind beta), the RLS state (x, P; W17-W24) and the torque constant of
the net-torque estimate (l_hat, l_avg, N15-N16, from the application periods;
l_win, info_win from the open-clutch windows, netorque.py), plus counters.

It is versioned and keyed to the configuration it was learned under
(``config_key``: a hash of the nominal maps and every bound), so values learned
against other maps are never applied. ``from_dict`` never raises: a corrupt,
wrong-version, mismatched or out-of-bounds dict yields the nominal state and a
one-line reason. Persistence (atomic write) is the shell's (persist.py).

Fields and units: alpha (-), beta_bar (bar), lambda_bar (bar, = lambda_n +
beta_bar, the learned touch point in target pressure), delta_bar (bar, W26
mean of the latest engagement) with its sample count n_delta, m_lambda (W27
count, capped), rls_x = (alpha, beta), rls_p = P (2x2, symmetric), l_hat and
l_avg (-), n_periods (accepted net-torque periods), engagements, l_win (-, the
windows' torque constant), info_win (-, its information: 1/variance, 0 = none
learned) and n_windows (accepted windows).

Version 2 added l_win, info_win, n_windows; a version-1 file is read with them
at nominal (nothing learned from windows: the state of an engine no window has
seen), so an upgrade keeps what the clutch has learned.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any

from clutchd.core.tptm import MonotoneMap

if TYPE_CHECKING:
    from clutchd.core.controller import ControllerParams

LEARNED_STATE_VERSION = 2
_READABLE_VERSIONS = (1, LEARNED_STATE_VERSION)
_CONSISTENCY_TOL = 1e-9       # lambda_bar - lambda_n vs beta_bar, |P12| vs its bound (round-off)


def config_key(params: "ControllerParams") -> str:
    """Hash of the nominal maps and all bounds the learned values depend on."""
    t, r, n, f = params.tptm, params.tptm.rls, params.netorque, params.feedforward
    basis = {
        "tptm": [t.pressure_bar, t.torque_nm], "cpm": [f.cpm_current_ma, f.cpm_pressure_bar],
        "alpha": [t.alpha_min, t.alpha_max], "beta": [t.beta_min_bar, t.beta_max_bar],
        "rls_p": [r.p_alpha_min, r.p_alpha_max, r.p_beta_min_bar2, r.p_beta_max_bar2, r.rho_max],
        "l": [n.l_min, n.l_max]
    }
    return hashlib.sha256(json.dumps(basis, sort_keys=True).encode()).hexdigest()[:16]


@dataclass(frozen=True)
class LearnedState:
    version: int
    config_key: str
    alpha: float
    beta_bar: float
    lambda_bar: float
    delta_bar: float
    n_delta: int
    m_lambda: int
    rls_x: tuple[float, float]
    rls_p: tuple[tuple[float, float], tuple[float, float]]
    l_hat: float
    l_avg: float
    n_periods: int
    engagements: int
    l_win: float = 1.0
    info_win: float = 0.0
    n_windows: int = 0

    @classmethod
    def nominal(cls, params: "ControllerParams") -> "LearnedState":
        """The state of a new clutch: nominal maps (alpha 1, beta 0), l = 1 (no window's information),
        RLS at its initial P."""
        lambda_n = _lambda_n(params)
        r = params.tptm.rls
        return cls(version=LEARNED_STATE_VERSION, config_key=config_key(params), alpha=1.0, beta_bar=0.0,
                   lambda_bar=lambda_n, delta_bar=lambda_n, n_delta=0, m_lambda=0, rls_x=(1.0, 0.0),
                   rls_p=((r.p0_alpha, 0.0), (0.0, r.p0_beta_bar2)), l_hat=1.0, l_avg=1.0, n_periods=0,
                   engagements=0, l_win=1.0, info_win=0.0, n_windows=0)

    def to_dict(self) -> dict[str, Any]:
        """JSON-able dict (tuples become lists) with "version"."""
        d = asdict(self)
        d["rls_x"] = list(self.rls_x)
        d["rls_p"] = [list(row) for row in self.rls_p]
        return d

    @classmethod
    def from_dict(cls, d: Any, params: "ControllerParams") -> tuple["LearnedState", str | None]:
        """Parse and check a stored dict: (state, None), or (nominal state, one-line reason)."""
        try:
            state = cls._parse(d, params)
            problem = state.problem(params)
        except (TypeError, ValueError, KeyError, OverflowError) as exc:   # OverflowError: a huge int
            problem = f"corrupt learned state: {exc}"
        if problem is not None:
            return cls.nominal(params), problem
        return state, None

    @classmethod
    def _parse(cls, d: Any, params: "ControllerParams") -> "LearnedState":
        if not isinstance(d, dict):
            raise TypeError(f"expected a mapping, got {type(d).__name__}")
        if d.get("version") not in _READABLE_VERSIONS:
            raise ValueError(f"version {d.get('version')!r} is not one of {_READABLE_VERSIONS}")
        if d.get("config_key") != config_key(params):
            raise ValueError(f"config_key {d.get('config_key')!r} does not match this configuration "
                             f"({config_key(params)}): learned under other maps or bounds")
        rls_x = d["rls_x"]
        rls_p = d["rls_p"]
        if not (isinstance(rls_x, (list, tuple)) and len(rls_x) == 2):
            raise ValueError("rls_x: expected 2 numbers")
        if not (isinstance(rls_p, (list, tuple)) and len(rls_p) == 2
                and all(isinstance(row, (list, tuple)) and len(row) == 2 for row in rls_p)):
            raise ValueError("rls_p: expected a 2x2 matrix")
        return cls(version=LEARNED_STATE_VERSION, config_key=d["config_key"],
                   alpha=_number(d, "alpha"), beta_bar=_number(d, "beta_bar"),
                   lambda_bar=_number(d, "lambda_bar"), delta_bar=_number(d, "delta_bar"),
                   n_delta=_count(d, "n_delta"), m_lambda=_count(d, "m_lambda"),
                   rls_x=(_number(rls_x, 0, "rls_x"), _number(rls_x, 1, "rls_x")),
                   rls_p=((_number(rls_p[0], 0, "rls_p"), _number(rls_p[0], 1, "rls_p")),
                          (_number(rls_p[1], 0, "rls_p"), _number(rls_p[1], 1, "rls_p"))),
                   l_hat=_number(d, "l_hat"), l_avg=_number(d, "l_avg"),
                   n_periods=_count(d, "n_periods"), engagements=_count(d, "engagements"),
                   **_windows(d))

    def problem(self, params: "ControllerParams") -> str | None:
        """None if every value lies within its configured bounds, else the first violation."""
        t, r, n = params.tptm, params.tptm.rls, params.netorque
        lambda_n = _lambda_n(params)
        (p11, p12), (p21, p22) = self.rls_p
        checks = (
            (t.alpha_min <= self.alpha <= t.alpha_max, f"alpha {self.alpha} outside [{t.alpha_min}, {t.alpha_max}]"),
            (t.beta_min_bar <= self.beta_bar <= t.beta_max_bar,
             f"beta_bar {self.beta_bar} outside [{t.beta_min_bar}, {t.beta_max_bar}]"),
            (abs(self.lambda_bar - lambda_n - self.beta_bar) <= _CONSISTENCY_TOL,
             f"lambda_bar {self.lambda_bar} is not lambda_n {lambda_n} + beta_bar {self.beta_bar}"),
            (math.isfinite(self.delta_bar), f"delta_bar {self.delta_bar} not finite"),
            (t.alpha_min <= self.rls_x[0] <= t.alpha_max, f"rls alpha {self.rls_x[0]} outside bounds"),
            (t.beta_min_bar <= self.rls_x[1] <= t.beta_max_bar, f"rls beta {self.rls_x[1]} outside bounds"),
            (p12 == p21, "rls_p not symmetric"),
            (r.p_alpha_min <= p11 <= r.p_alpha_max, f"rls_p[0][0] {p11} outside [{r.p_alpha_min}, {r.p_alpha_max}]"),
            (r.p_beta_min_bar2 <= p22 <= r.p_beta_max_bar2,
             f"rls_p[1][1] {p22} outside [{r.p_beta_min_bar2}, {r.p_beta_max_bar2}]"),
            (abs(p12) <= r.rho_max * math.sqrt(p11 * p22) + _CONSISTENCY_TOL, "rls_p correlation beyond rho_max"),
            (n.l_min <= self.l_hat <= n.l_max, f"l_hat {self.l_hat} outside [{n.l_min}, {n.l_max}]"),
            (n.l_min <= self.l_avg <= n.l_max, f"l_avg {self.l_avg} outside [{n.l_min}, {n.l_max}]"),
            (n.l_min <= self.l_win <= n.l_max, f"l_win {self.l_win} outside [{n.l_min}, {n.l_max}]"),
            (0.0 <= self.info_win <= n.win_info_max, f"info_win {self.info_win} outside [0, {n.win_info_max}]"),
        )
        for ok, message in checks:
            if not ok:
                return f"learned state out of bounds: {message}"
        return None


def _lambda_n(params: "ControllerParams") -> float:
    """x-intercept lambda_n of f_n."""
    return MonotoneMap(params.tptm.pressure_bar, params.tptm.torque_nm, "tptm").x_floor


def _number(container: Any, key: Any, name: str | None = None) -> float:
    value = container[key]
    label = name or key
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise TypeError(f"{label}: expected a number, got {type(value).__name__}")
    if not math.isfinite(value):
        raise ValueError(f"{label}: {value} is not finite")
    return float(value)


def _count(d: dict, key: str) -> int:
    value = d[key]
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise ValueError(f"{key}: expected a non-negative integer, got {value!r}")
    return value


def _windows(d: dict) -> dict[str, Any]:
    """The open-clutch windows' fields; a version-1 file predates them (nothing learned from windows)."""
    if d["version"] == 1:
        return {"l_win": 1.0, "info_win": 0.0, "n_windows": 0}
    return {"l_win": _number(d, "l_win"), "info_win": _number(d, "info_win"), "n_windows": _count(d, "n_windows")}

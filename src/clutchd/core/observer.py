"""Forward clutch torque observer (W8-W13, method.md 1).

Symbols and units:

    w_e       measured engine speed                       rad/s
    w_e_hat   observer's engine speed state               rad/s
    T_e       engine net torque = l * T_e_nom (N, method.md 5)   Nm
    T_ec_hat  estimated engine clutch torque              Nm
    J_e       engine-side inertia (DrivelineParams)        kg m^2
    w0        observer natural frequency                  rad/s
    l_obs, d  observer gains of W9 (l_obs = J_e w0^2, d = 2 w0)

The observer (W8, W9)

    d(w_e_hat)/dt = (T_e - T_ec_hat) / J_e
    d(T_ec_hat)/dt = -d T_ec_hat - l_obs (w_e - w_e_hat)

with d = 2 sqrt(l_obs/J_e) (W11) is, from (T_e - J_e dw_e/dt) to T_ec_hat,

    T_ec_hat(s) = w0^2 / (s + w0)^2 * (T_e - J_e s w_e)(s),    w0 = sqrt(l_obs/J_e)

Departure: W13 as printed, w0^2/(s + w0), lacks the square. It is a critically
damped second-order low pass: gain 1/2 (-6 dB) at w0, -3 dB at
w0 * sqrt(sqrt(2) - 1) ~ 0.644 w0. It is configured by its natural frequency or
its -3 dB cut-off in Hz, never by raw l_obs and d.

W9's gain is called ``l_obs`` here because ``l`` is the torque constant of the
net-torque paper (T_e = l T_e_nom), which also feeds this observer.

Discretization: the 2-state linear system with inputs u = [T_e, w_e] is
discretized exactly (zero-order hold, matrix exponential once at start-up,
``discretize.zoh``); it is stable for any dt and w_e is never differentiated.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal, Protocol

import numpy as np

from clutchd.core.discretize import zoh
from clutchd.core.fused import FusedParams
from clutchd.params import param, require

# |G(j w)| = 1/sqrt(2) of w0^2/(s+w0)^2 at w = w0 * sqrt(sqrt(2) - 1)
CUTOFF_3DB_PER_W0 = math.sqrt(math.sqrt(2.0) - 1.0)


@dataclass(frozen=True)
class ObserverParams:
    """Clutch torque observer tuning (W8-W13) and input plausibility.

    Bandwidth: T_ec_hat lags the true torque by the filter's group delay 2/w0, the
    price of not differentiating w_e. On the virtual vehicle's idle slip ramps
    (30-90 Nm/s) that lag is most of the estimate error (3.6 of 3.9 Nm RMS at
    2.5 Hz), while an engine speed noise of 2 rpm every 10 ms, white, reaches T_ec_hat
    as only ~J_e sigma_w sqrt(dt w0^3/4) = 0.2 Nm at 3.5 Hz (an angle sensor's, as
    the virtual vehicle's, less); hence 3.5 Hz (3.0 Nm RMS).
    """

    method: Literal["paper", "fused"] = param(
        "fused", doc="the clutch torque estimate the adapters and CCU_2 use: paper (W8-W13, engine side) or "
                     "fused (both inertias, fused.py); the other is computed beside it and reported")
    fused: FusedParams = field(default_factory=FusedParams)
    bandwidth_hz: float = param(3.5, 0.05, 50.0, "Hz", "w0/(2 pi), or the -3 dB cut-off, see bandwidth_kind")
    bandwidth_kind: Literal["natural", "cutoff_3db"] = param(
        "natural", doc="natural: bandwidth_hz = w0/(2 pi); cutoff_3db: the -3 dB frequency of w0^2/(s+w0)^2")
    reinit_after_s: float = param(0.05, 0.0, 60.0, "s",
                                  "after a data gap longer than this, T_ec_hat restarts from T_e (quasi-static)")
    settle_s: float = param(0.3, 0.0, 60.0, "s", "after a (re)start the estimate is not used for this long")
    speed_abs_max_rad_s: float = param(1500.0, 1.0, None, "rad/s", "a larger |w_e| is treated as invalid")
    torque_abs_max_nm: float = param(2000.0, 1.0, None, "Nm", "a larger |T_e| is treated as invalid")

    def __post_init__(self) -> None:
        require(self.method in ("paper", "fused"), f"method: must be paper or fused, got {self.method!r}")
        require(self.bandwidth_kind in ("natural", "cutoff_3db"),
                f"bandwidth_kind: must be natural or cutoff_3db, got {self.bandwidth_kind!r}")

    @property
    def w0_rad_s(self) -> float:
        """Natural frequency w0 of W13 (corrected) in rad/s."""
        w = 2.0 * math.pi * self.bandwidth_hz
        return w if self.bandwidth_kind == "natural" else w / CUTOFF_3DB_PER_W0


@dataclass(frozen=True)
class ObserverCoefficients:
    """The exact ZOH discretization x_{k+1} = Ad x_k + Bd u_k, x = [w_e_hat, T_ec_hat], u = [T_e, w_e]."""

    w0_rad_s: float
    l_obs: float          # W9 l = J_e w0^2, Nm/rad
    d_per_s: float        # W9 d = 2 w0 (W11)
    a11: float
    a12: float
    a21: float
    a22: float
    b11: float
    b12: float
    b21: float
    b22: float

    @classmethod
    def compute(cls, w0_rad_s: float, j_e_kgm2: float, dt_s: float) -> "ObserverCoefficients":
        require(w0_rad_s > 0.0 and j_e_kgm2 > 0.0, "observer: w0 and J_e must be > 0")
        # W11: d = 2 sqrt(l/J_e) = 2 w0, so l = J_e w0^2
        l_obs = j_e_kgm2 * w0_rad_s * w0_rad_s
        d = 2.0 * w0_rad_s
        # W8: dw_e_hat = (T_e - T_ec_hat)/J_e ; W9: dT_ec_hat = -d T_ec_hat - l (w_e - w_e_hat)
        a = np.array([[0.0, -1.0 / j_e_kgm2], [l_obs, -d]])
        b = np.array([[1.0 / j_e_kgm2, 0.0], [0.0, -l_obs]])
        ad, bd = zoh(a, b, dt_s)
        return cls(w0_rad_s, l_obs, d, float(ad[0, 0]), float(ad[0, 1]), float(ad[1, 0]), float(ad[1, 1]),
                   float(bd[0, 0]), float(bd[0, 1]), float(bd[1, 0]), float(bd[1, 1]))

    def speed_offset_per_nm(self) -> float:
        """w_e_hat - w_e per Nm of T_ec_hat in any constant-acceleration steady state (W9 = 0)."""
        # 0 = -d T_ec_hat - l (w_e - w_e_hat)  =>  w_e_hat - w_e = d T_ec_hat / l
        return self.d_per_s / self.l_obs


class ClutchTorqueObserver:
    """W8-W9 discretized exactly; holds on invalid data and restarts sensibly.

    ``step(t_e_nm, w_e_rad_s, valid)`` advances one tick and returns T_ec_hat.
    Invalid (``valid`` False, non-finite or implausible inputs): both states are
    held and ``settled`` is False. When data returns, w_e_hat is put where the
    steady state of W9 puts it for the held T_ec_hat (w_e + d T_ec_hat/l, so the
    restart injects no transient); after a gap longer than ``reinit_after_s``
    (or at the very first sample) T_ec_hat itself restarts from T_e, the
    quasi-static value (engine acceleration unknown, taken as 0). The estimate is
    ``settled`` again ``settle_s`` after a restart.
    """

    __slots__ = ("params", "dt_s", "coeffs", "w_e_hat_rad_s", "t_ec_hat_nm", "settled",
                 "_gap_ticks", "_since_start_ticks", "_reinit_ticks", "_settle_ticks", "_initialised", "_offset",
                 "_speed_max", "_torque_max")

    def __init__(self, params: ObserverParams, j_e_kgm2: float, dt_s: float) -> None:
        self.params = params
        self.dt_s = dt_s
        self.coeffs = ObserverCoefficients.compute(params.w0_rad_s, j_e_kgm2, dt_s)
        self._offset = self.coeffs.speed_offset_per_nm()
        self._speed_max = params.speed_abs_max_rad_s
        self._torque_max = params.torque_abs_max_nm
        self.w_e_hat_rad_s = 0.0
        self.t_ec_hat_nm = 0.0
        self.settled = False
        self._reinit_ticks = round(params.reinit_after_s / dt_s)
        self._settle_ticks = round(params.settle_s / dt_s)
        self._gap_ticks = 0
        self._since_start_ticks = 0
        self._initialised = False

    def step(self, t_e_nm: float, w_e_rad_s: float, valid: bool) -> float:
        """One tick of W8-W9 (exact ZOH); returns T_ec_hat in Nm."""
        # abs() of NaN compares False, so one test rejects NaN, inf and implausible values
        if not (valid and abs(w_e_rad_s) <= self._speed_max and abs(t_e_nm) <= self._torque_max):
            self._gap_ticks += 1
            self.settled = False
            return self.t_ec_hat_nm
        restart = not self._initialised or self._gap_ticks > self._reinit_ticks
        if restart:
            # restart from the quasi-static value: T_ec = T_e - J_e dw_e with dw_e unknown -> 0
            self.t_ec_hat_nm = t_e_nm
            self._since_start_ticks = 0
            self._initialised = True
        if restart or self._gap_ticks:
            # W9 steady state: w_e_hat = w_e + (d/l) T_ec_hat, so the restart adds no transient
            self.w_e_hat_rad_s = w_e_rad_s + self._offset * self.t_ec_hat_nm
            self._gap_ticks = 0
        c = self.coeffs
        w_hat = self.w_e_hat_rad_s
        t_hat = self.t_ec_hat_nm
        # x_{k+1} = Ad x_k + Bd [T_e, w_e]   (W8-W9, exact ZOH)
        self.w_e_hat_rad_s = c.a11 * w_hat + c.a12 * t_hat + c.b11 * t_e_nm + c.b12 * w_e_rad_s
        self.t_ec_hat_nm = c.a21 * w_hat + c.a22 * t_hat + c.b21 * t_e_nm + c.b22 * w_e_rad_s
        self._since_start_ticks += 1
        self.settled = self._since_start_ticks >= self._settle_ticks
        return self.t_ec_hat_nm


class TorqueFilter(Protocol):
    """An estimator's response from the true clutch torque to its estimate (the adapters' F[.])."""

    def step(self, u: float) -> float: ...


class ObserverFilter:
    """The observer's own T_e -> T_ec_hat channel (w_e held at 0) as a filter for a model signal.

    The adapters pass the model's clutch torque through this, so that model and
    T_ec_hat carry the same filter lag and are compared like with like
    (method.md 3). Same coefficients as the observer, so the same discretization.
    """

    __slots__ = ("_a11", "_a12", "_a21", "_a22", "_b1", "_b2", "_offset", "x1", "y")

    def __init__(self, coeffs: ObserverCoefficients) -> None:
        self._a11, self._a12, self._a21, self._a22 = coeffs.a11, coeffs.a12, coeffs.a21, coeffs.a22
        self._b1, self._b2 = coeffs.b11, coeffs.b21
        self._offset = coeffs.speed_offset_per_nm()
        self.x1 = 0.0   # the speed-like state (w_e_hat with w_e = 0)
        self.y = 0.0    # the filtered output

    def reset(self, u: float) -> None:
        """Put the filter in its steady state for a constant input u."""
        self.y = u
        self.x1 = self._offset * u

    def step(self, u: float) -> float:
        x1 = self.x1
        y = self.y
        self.x1 = self._a11 * x1 + self._a12 * y + self._b1 * u
        self.y = self._a21 * x1 + self._a22 * y + self._b2 * u
        return self.y

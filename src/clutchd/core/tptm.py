"""Target-pressure-to-torque model (TPTM) and its two adapters (W17-W36, method.md 3).

Symbols and units:

    p_t       target piston pressure (the command)                    bar
    p_a       actuator-model pressure: p_t through dead time, play, lag    bar
    h         valve play (target/actual hysteresis), nominal, by oil temperature  bar
    T_ec_hat  transmitted clutch torque estimate (observer, signed by slip)  Nm
    f_n       nominal TPTM, a monotone table, zero at and below lambda_n  Nm(bar)
    lambda_n  x-intercept of f_n (last table pressure with zero torque)   bar
    alpha     slope gain, beta parallel shift of the x-axis: T = alpha f_n(p_t - beta)   -, bar
    phi_mu    friction factor of the pack's predicted temperature (packtemp.py):
              T = alpha phi_mu f_n(p_t - beta), alpha and beta learned at temp_ref_degc   -
    F[.]      the clutch torque estimator's own response: the paper observer's w0^2/(s+w0)^2
              (observer.ObserverFilter) or the fused filter's (fused.FusedResponse)

Time alignment (method.md 3), what clutchd does: the *model prediction* is
passed through the same dynamics the measurement went through. T_ec_hat lags
p_t by the actuator (dead time + valve play + first-order lag, configured in
``TptmParams``) and by the observer filter, so every regressor is built as

    phi = F[ f_n(A[p_t] - beta) ]      A = dead time, play, lag on the pressure, F = observer filter

i.e. the torque the observer would output if the model were true, and compared
with T_ec_hat. The nonlinearity f_n sits between A and F, as in the plant
(actuator acts on pressure, the observer filters torque), so no ramp bias.

Departure (the play in A): method.md defines beta on the rising branch of the
target -> actual pressure chain; the valve's play makes the actual pressure
depend on the command's history (h/2 below the command rising, h/2 above it
falling, unchanged inside the play). A without the play misreads every sample
that is not on the settled rising branch: on the virtual vehicle's idle slip
engagements the adapted p_t creeps down by ~0.1-0.15 bar during a 3 s hold
(inside the play, so the valve does not move) and each release is a falling
branch; both look like "more torque at less pressure" and pushed alpha_hat up by
13-21 % and, through W28, beta_hat up by 0.02-0.09 bar after 10 engagements on a
clutch whose TPTM did not change at all (thermal coefficients set to 0). With the
play modelled every slip sample is aligned (``ActuatorModel``): the same run ends
within 1 % and 0.035 bar (both methods). The width is nominal, so falling-branch samples keep an
error of (h_true - h) f_n'.

What the model leaves out, and what clutchd adds (departures, not in the papers),
each measured on the virtual vehicle's 60-engagement idle run (issue 5; worst
|error| against the truth once clutchd has closed each of engagements 10-60):
  * The map's zero (``OpenClutchZero``): T_ec_hat is the engine ECU's torque minus
    inertia (W8), so an offset of that torque reads as torque the pressure did
    not make, and the adapters learned it as a shift (a 2 Nm offset: beta -0.09 bar,
    the hold 6 % off its request). It is measured with the clutch released and
    subtracted, extrapolated through the engagement by its rate of change (the
    EMS's offset drift inside an engagement: independent alpha 3.04 % held,
    2.46 % extrapolated; RLS 2.31 / 2.09 %).
  * The pack's drag (``drag_nm_s_rad``): a wet pack transmits b_drag |w_e - w_m|
    by oil shear at any pressure, part of T_ec_hat and of the torque the hybrid
    controller asked for, but not of the map. Taken off T_ec_hat before the
    detection and the samples, and off the request, every hold gets its request
    instead of the request plus the drag (+0.42 Nm at idle slip).
  * Temperature (``touch_point_per_k_bar``, packtemp.py): the touch point drifts
    with the oil temperature (-0.01 bar per engagement as the oil warms over a
    burst, +0.06 bar after a rest that cooled it) and the pack's friction rises
    3-6 % within one 3 s hold as it heats. One (alpha, beta) per clutch state
    followed both with a lag: alpha 4.7 %, beta 0.032 bar with both unmodelled.
    beta_hat now moves with the measured oil temperature by a nominal
    sensitivity, and alpha is scaled by the friction the pack's predicted
    temperature implies; the adapters learn the rest (alpha and beta at
    ``temp_ref_degc``): independent 3.0 % / 0.011 bar, RLS 2.3 % / 0.027 bar.
  * What remains is the engine torque's relative map error (the EMS's +-2 %),
    unobservable at idle (no net torque period at standstill): with an exact
    engine torque 0.75 % / 0.010 bar (independent) and 0.49 % / 0.016 bar (RLS).

Two adapters run side by side on the same data; ``TptmParams.method`` selects
which one the feedforward uses (the other is telemetry / a comparison).

Independent (3b, W25-W36), with departures and why:
  * Band samples (W25) are selected on the *model* torque alpha_hat phi, not on
    the noisy T_ec_hat: a threshold on a noisy value keeps samples by their
    noise (a bias at both band edges).
  * W26 averages p_t over the band and W28 subtracts lambda_n. That mean
    depends on where in the band the samples fell (the ramp profile) and on
    alpha; method.md demands lambda_n at the same torque band. clutchd takes
    the band's x-intercept from the band alone, as a line through its samples
    along the linearized, aligned model
        T_ec_hat = a phi - b phi',   phi' = F[f_n'(A[p_t] - beta_hat)],   d_beta = b / a
    (least squares over the engagement's band samples, W26 as running sums),
    and the engagement's intercept is delta = lambda_n + beta_hat + d_beta. The
    slope a is the band's own: an intercept is a property of the map's shape,
    not of its scale, so beta does not inherit alpha_hat's error. Taking alpha_hat
    for a instead (a one-parameter fit) made the band the place where alpha's
    errors turned into beta's: on the virtual vehicle's idle run the ramp up
    meets a pack cooled since the last hold, ~3-5 % less friction than the
    alpha_hat that hold left, and beta_hat settled 0.05-0.08 bar above the truth,
    alpha_hat 5-12 % above it along the alpha-beta valley (both now centred on
    the truth). At the true (alpha, beta), b = 0 whatever pressures the engagement
    used; linear in T_ec_hat, so noise does not bias it. An engagement whose band
    samples do not span pressures (1 - r^2 of phi and phi' below
    ``fit_spread_min``) or fit no rising line does not update lambda.
  * alpha_hat was fitted under the old beta_hat, so at the end of an engagement it
    takes the step consistent with the beta change that W27 applies:
    d(ln alpha_hat) = kappa rho d(beta_hat), rho the alpha law's weighted mean of
    phi'/phi, kappa = 1 - exp(-gamma dt sum w) the share of its error the alpha
    law removed during the engagement.
  * W27 with m capped at ``lambda_avg_max_n``: a cumulative mean stops
    tracking a drifting clutch; capped, it becomes an exponential average.
  * W32 prints d(alpha)/dt = -gamma eps without the regressor; clutchd uses the
    normalized gradient gamma eps phi / (1 + phi^2/mu) (method.md) on samples
    with phi > ``phi_min_nm`` (W29), alpha projected onto its bounds.
  * eps is clipped at ``eps_max_nm`` in both laws (the band fit uses
    alpha_hat phi - eps for T_ec_hat): one torque spike must not move beta.

RLS (3a, W17-W24), departures: the innovation (T_ec_hat - g) that W24 as
printed omits; process noise Q (random walk per data sample, since the clutch
changes with use); P bounded above and below with a correlation limit; the
innovation clipped at a number of sigmas (outliers); x projected on its bounds.
"""

from __future__ import annotations

import math
from bisect import bisect_left, bisect_right
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np

from clutchd.core.discretize import ticks_covering, zoh
from clutchd.core.guard import OutcomeGuard, OutcomeGuardParams
from clutchd.core.observer import TorqueFilter
from clutchd.params import param, require, require_increasing, table


def validate_monotone_table(name: str, x: tuple[float, ...], y: tuple[float, ...]) -> None:
    """Reject a map table that is not monotone (ValueError naming the table).

    x strictly increasing; y finite, non-decreasing, flat only in a leading
    segment at its first value (a dead zone), rising on the last segment (so
    the map and its inverse extrapolate beyond the table).
    """
    require_increasing(f"{name} x", x)
    require(len(y) == len(x), f"{name}: {len(x)} x values but {len(y)} y values")
    require(all(math.isfinite(v) for v in y), f"{name} y: values must be finite")
    for i in range(1, len(y)):
        require(y[i] >= y[i - 1], f"{name} y: decreases at index {i} ({y[i - 1]} -> {y[i]}): not monotone")
        require(y[i] > y[i - 1] or y[i - 1] == y[0],
                f"{name} y: flat at index {i} after rising; only a leading dead zone may be flat")
    require(y[-1] > y[-2], f"{name} y: the last segment must rise")


class MonotoneMap:
    """Piecewise-linear monotone map y = f(x) with derivative and exact inverse.

    Below the table: the first value (flat). Above: the last segment extended.
    ``inverse(y)`` is exact to the forward map: f(inverse(y)) == y for every
    y >= y0; at or below y0 it returns ``x_floor``, the end of the leading dead
    zone (for the TPTM: the x-intercept lambda_n).
    """

    __slots__ = ("x", "y", "slope", "x_floor", "y_floor", "_last")

    def __init__(self, x: tuple[float, ...], y: tuple[float, ...], name: str = "map") -> None:
        validate_monotone_table(name, x, y)
        self.x = tuple(float(v) for v in x)
        self.y = tuple(float(v) for v in y)
        self.slope = tuple((self.y[i + 1] - self.y[i]) / (self.x[i + 1] - self.x[i])
                           for i in range(len(x) - 1))
        floor = 0
        while self.y[floor + 1] == self.y[0]:
            floor += 1
        self.x_floor = self.x[floor]
        self.y_floor = self.y[0]
        self._last = len(x) - 2   # index of the last segment

    def value(self, x: float) -> float:
        i = bisect_right(self.x, x) - 1
        if i < 0:
            return self.y_floor
        if i > self._last:
            i = self._last
        return self.y[i] + self.slope[i] * (x - self.x[i])

    def derivative(self, x: float) -> float:
        """Right derivative df/dx (the slope of the segment x lies in)."""
        i = bisect_right(self.x, x) - 1
        if i < 0:
            return 0.0
        return self.slope[i if i <= self._last else self._last]

    def value_and_slope(self, x: float) -> tuple[float, float]:
        """``(value(x), derivative(x))`` from one segment search."""
        i = bisect_right(self.x, x) - 1
        if i < 0:
            return self.y_floor, 0.0
        if i > self._last:
            i = self._last
        slope = self.slope[i]
        return self.y[i] + slope * (x - self.x[i]), slope

    def inverse(self, y: float) -> float:
        if not y > self.y_floor:
            return self.x_floor
        j = bisect_left(self.y, y)          # y[j-1] < y <= y[j], so segment j-1 rises
        i = j - 1 if j <= self._last + 1 else self._last
        return self.x[i] + (y - self.y[i]) / self.slope[i]


@dataclass(frozen=True)
class IndependentParams:
    """Independent estimation (W25-W36)."""

    band_lo_nm: float = param(8.0, 0.0, 1000.0, "Nm", "c5 of W25: band samples need c5 < alpha_hat phi")
    band_hi_nm: float = param(60.0, 0.0, 1000.0, "Nm", "c6 of W25: band samples need alpha_hat phi < c6")
    min_band_samples: int = param(3, 1, 100000, "ticks",
                                  "an engagement with fewer band samples does not update lambda (W27)")
    lambda_avg_max_n: int = param(2, 0, 100000, "engagements",
                                  "cap of m in W27: 1/(m+1) is the weight of the newest engagement")
    gamma: float = param(0.0005, 0.0, 100.0, "1/(Nm^2 s)",
                         "W32 gradient gain (with regressor, normalized); alpha's time constant "
                         "(1 + phi^2/mu)/(gamma phi^2) is 1.4 s at phi = 60 Nm: a hold's estimate "
                         "averages T_ec_hat's error over the hold")
    mu_nm2: float = param(2500.0, 1e-6, 1e9, "Nm^2", "normalization of W32: gamma eps phi / (1 + phi^2/mu)")
    phi_min_nm: float = param(15.0, 0.0, 1000.0, "Nm", "W29: alpha adapts only where the regressor phi exceeds this")
    eps_max_nm: float = param(20.0, 0.1, 1000.0, "Nm", "W31's eps is clipped to +-this in both laws (outliers)")
    fit_spread_min: float = param(0.01, 1e-9, 1.0, "-",
                                  "W26 band fit: 1 - r^2 of phi and phi' below this (the band samples do not "
                                  "span pressures) does not update lambda")

    def __post_init__(self) -> None:
        require(self.band_lo_nm < self.band_hi_nm,
                f"band_lo_nm (c5 = {self.band_lo_nm}) must be < band_hi_nm (c6 = {self.band_hi_nm})")


@dataclass(frozen=True)
class RlsParams:
    """Extended RLS (W17-W24) with process noise and covariance bounds."""

    r_nm2: float = param(4.0, 1e-6, 1e6, "Nm^2", "R of W22-W23: variance of T_ec_hat about the model")
    q_alpha_per_s: float = param(2e-5, 0.0, 1.0, "1/s", "Q: random-walk variance of alpha per second of data")
    q_beta_bar2_per_s: float = param(2e-5, 0.0, 1.0, "bar^2/s",
                                     "Q: random-walk variance of beta per second of data (0.009 bar over an "
                                     "idle engagement's ~4 s of data, about the touch point's drift per "
                                     "engagement; more lets beta take up the hold's heating along the valley)")
    p0_alpha: float = param(0.04, 1e-9, 10.0, "-", "initial variance of alpha")
    p0_beta_bar2: float = param(0.09, 1e-9, 10.0, "bar^2", "initial variance of beta")
    p_alpha_min: float = param(1e-6, 0.0, 10.0, "-", "lower bound of P[alpha, alpha]")
    p_alpha_max: float = param(0.1, 1e-9, 10.0, "-", "upper bound of P[alpha, alpha]")
    p_beta_min_bar2: float = param(1e-6, 0.0, 10.0, "bar^2", "lower bound of P[beta, beta]")
    p_beta_max_bar2: float = param(0.25, 1e-9, 10.0, "bar^2", "upper bound of P[beta, beta]")
    rho_max: float = param(0.98, 0.0, 0.999, "-", "bound of |P12|/sqrt(P11 P22): keeps P positive definite")
    innovation_clip_sigma: float = param(3.0, 0.5, 100.0, "sigma", "innovations beyond this many sqrt(S) are clipped")

    def __post_init__(self) -> None:
        require(self.p_alpha_min < self.p_alpha_max, "rls: p_alpha_min must be < p_alpha_max")
        require(self.p_beta_min_bar2 < self.p_beta_max_bar2, "rls: p_beta_min_bar2 must be < p_beta_max_bar2")
        require(self.p_alpha_min <= self.p0_alpha <= self.p_alpha_max, "rls: p0_alpha outside its bounds")
        require(self.p_beta_min_bar2 <= self.p0_beta_bar2 <= self.p_beta_max_bar2,
                "rls: p0_beta_bar2 outside its bounds")


@dataclass(frozen=True)
class TptmParams:
    """Nominal TPTM f_n, bounds of alpha/beta, actuator alignment model, both adapters."""

    method: Literal["independent", "rls"] = param("independent", doc="the adapter the feedforward uses")
    learn: bool = param(True, doc="adapt alpha and beta; false: the learned values stay as loaded (the nominal "
                                  "map without a state file; the models of oil temperature and pack heat still "
                                  "move them), e.g. to calibrate or to measure the map without learning")
    pressure_bar: tuple[float, ...] = table((0.0, 1.0, 1.25, 1.5, 2.0, 2.5, 3.0, 4.0, 5.0, 6.0, 8.0, 10.0),
                                            "bar", "f_n x axis: target piston pressure")
    torque_nm: tuple[float, ...] = table((0.0, 0.0, 4.0, 10.0, 26.0, 44.0, 63.0, 102.0, 142.0, 182.0, 262.0, 342.0),
                                         "Nm", "f_n y axis: clutch torque, zero at and below lambda_n")
    alpha_min: float = param(0.5, 0.01, 10.0, "-", "lower bound of alpha")
    alpha_max: float = param(2.0, 0.01, 10.0, "-", "upper bound of alpha")
    beta_min_bar: float = param(-1.0, -10.0, 10.0, "bar", "lower bound of beta")
    beta_max_bar: float = param(1.0, -10.0, 10.0, "bar", "upper bound of beta")
    actuator_delay_s: float = param(0.02, 0.0, 1.0, "s",
                                    "alignment: dead time from p_t to the piston pressure (rounded to whole ticks)")
    actuator_lag_s: float = param(0.06, 0.0, 5.0, "s", "alignment: first-order lag from p_t to the piston pressure")
    actuator_play_temp_degc: tuple[float, ...] = table((-20.0, 110.0), "degC",
                                                       "alignment: oil temperatures of the valve play table")
    actuator_play_bar: tuple[float, ...] = table((0.20, 0.05), "bar",
                                                 "alignment: full width of the valve play (target/actual "
                                                 "hysteresis) at those oil temperatures")
    reverse_torque_max_nm: float = param(10.0, 0.0, 1e6, "Nm",
                                         "plausibility: a sample whose transmitted torque opposes the slip by "
                                         "more than this is rejected (a clutch cannot drive against its slip)")
    capacity_margin_nm: float = param(20.0, 0.0, 1e6, "Nm",
                                      "plausibility: a sample above alpha_max f_n(A[p_t] - beta_min) + this, "
                                      "more than any map within the bounds can carry, is rejected")
    command_holdoff_s: float = param(0.5, 0.0, 60.0, "s",
                                     "no adaptation while clutchd's commands do not reach the bus, nor for "
                                     "this long after they do again: meanwhile the actuator ECU acts on its "
                                     "timeout (de-energised), and then needs its dead time and lag")
    temp_ref_degc: float = param(40.0, -40.0, 200.0, "degC",
                                 "oil temperature the learned alpha and beta refer to (packtemp.py, "
                                 "touch_point_per_k_bar)")
    touch_point_per_k_bar: float = param(-0.01, -0.1, 0.1, "bar/K",
                                         "nominal touch-point change per kelvin of oil temperature: beta_hat "
                                         "follows the measured oil temperature by it between engagements; 0: "
                                         "the papers' model")
    oil_temp_min_degc: float = param(-40.0, -100.0, 300.0, "degC", "an oil temperature below this is not believed")
    oil_temp_max_degc: float = param(160.0, -100.0, 300.0, "degC", "an oil temperature above this is not believed")
    drag_nm_s_rad: float = param(0.005, 0.0, 1.0, "Nm s/rad",
                                 "the pack's viscous drag b_drag (oil shear, in the slip direction, with or "
                                 "without pressure): not the map's torque, so taken off T_ec_hat before the "
                                 "detection, the zero and the adapters, and off the request before W37; 0: the "
                                 "papers' model")
    zero_time_constant_s: float = param(1.0, 0.0, 600.0, "s",
                                        "time constant of the map's zero, T_ec_hat with the clutch released "
                                        "on an open request (OpenClutchZero); 0: no zero is subtracted")
    zero_max_nm: float = param(5.0, 0.0, 1000.0, "Nm", "bound of |zero|")
    zero_settle_s: float = param(1.0, 0.0, 600.0, "s", "released this long before T_ec_hat counts for the zero")
    zero_trend_time_constant_s: float = param(4.0, 0.0, 600.0, "s",
                                              "time constant of the zero's rate of change (4x "
                                              "zero_time_constant_s: critically damped); 0: the zero is "
                                              "held through an engagement")
    zero_trend_horizon_s: float = param(10.0, 0.0, 600.0, "s",
                                        "the zero follows its rate at most this long after its last measured "
                                        "tick, then holds (its rate forgotten)")
    independent: IndependentParams = IndependentParams()
    rls: RlsParams = RlsParams()
    guard: OutcomeGuardParams = OutcomeGuardParams()

    def __post_init__(self) -> None:
        require(self.method in ("independent", "rls"), f"method: must be independent or rls, got {self.method!r}")
        validate_monotone_table("tptm", self.pressure_bar, self.torque_nm)
        require(self.torque_nm[0] == 0.0, "tptm torque_nm: must start at 0 (zero torque below lambda_n)")
        require(self.alpha_min <= 1.0 <= self.alpha_max, "alpha bounds must contain the nominal 1.0")
        require(self.beta_min_bar <= 0.0 <= self.beta_max_bar, "beta bounds must contain the nominal 0.0")
        require_increasing("actuator_play_temp_degc", self.actuator_play_temp_degc)
        require(len(self.actuator_play_bar) == len(self.actuator_play_temp_degc),
                "actuator_play_bar: one width per actuator_play_temp_degc point")
        require(all(0.0 <= h < 2.0 for h in self.actuator_play_bar), "actuator_play_bar: widths must be in [0, 2) bar")
        require(self.oil_temp_min_degc < self.oil_temp_max_degc, "oil_temp_min_degc must be < oil_temp_max_degc")


def clip(x: float, lo: float, hi: float) -> float:
    """``min(max(x, lo), hi)``, the same value bit for bit (a NaN passes through), at a fraction of
    the builtins' call cost (the adapters clip several values per tick)."""
    x = lo if lo > x else x
    return hi if hi < x else x


def interpolate_clamped(x_table: tuple[float, ...], y_table: tuple[float, ...], x: float) -> float:
    """Piecewise-linear y(x) through the table, held at the end values outside it."""
    if x <= x_table[0]:
        return y_table[0]
    if x >= x_table[-1]:
        return y_table[-1]
    i = bisect_right(x_table, x) - 1
    return y_table[i] + (y_table[i + 1] - y_table[i]) * (x - x_table[i]) / (x_table[i + 1] - x_table[i])


def valve_after(valve_bar: float, command_bar: float, half_bar: float) -> float:
    """The valve output once ``command_bar`` acts on it through a play of half width ``half_bar``:
    unchanged while |command - valve| <= h/2, else dragged along (h/2 behind the command)."""
    if command_bar - valve_bar > half_bar:
        return command_bar - half_bar
    if valve_bar - command_bar > half_bar:
        return command_bar + half_bar
    return valve_bar


class ActuatorModel:
    """A[p_t]: dead time (whole ticks), valve play of width h(theta_oil), first-order lag; the alignment model.

    The play (backlash) is the valve's target/actual hysteresis (W Fig. 3, 13d): the
    valve output p_v stays put while |p_cmd - p_v| <= h/2 and is dragged along
    beyond (p_v = p_cmd - h/2 rising, p_cmd + h/2 falling). The model's output is the
    lag of p_v + h/2: on the settled rising branch it is the command itself, so beta
    keeps its method.md 3 meaning (the rising-branch shift of the whole chain, the
    plant's own h/2 included), and a hold whose p_t drifts down inside the play, a
    release (falling branch, h more pressure than rising at the same command) and a
    re-apply are all aligned. Without the play those samples read as "more torque at
    less pressure" (module docstring: the bias this caused).
    The width the adapters assume is nominal: a falling-branch sample is off by
    (h_true - h) f_n' (about 0.5 Nm for the DESIGN range of 0.05-0.2 bar).

    ``h`` follows the oil temperature through a nominal table; a missing temperature
    keeps the last width, before the first one the narrowest of the table.
    """

    __slots__ = ("_ring", "_index", "_a", "_b", "_play_temp", "_play_width", "_oil_temp_degc", "_half_bar",
                 "_valve_bar", "p_bar")

    def __init__(self, delay_s: float, lag_s: float, play_temp_degc: tuple[float, ...],
                 play_bar: tuple[float, ...], dt_s: float) -> None:
        self._ring = [0.0] * round(delay_s / dt_s)
        self._index = 0
        if lag_s > 0.0:
            # d p_a/dt = (p_v + h/2 - p_a) / tau, exact ZOH
            ad, bd = zoh(np.array([[-1.0 / lag_s]]), np.array([[1.0 / lag_s]]), dt_s)
            self._a, self._b = float(ad[0, 0]), float(bd[0, 0])
        else:
            self._a, self._b = 0.0, 1.0
        self._play_temp = play_temp_degc
        self._play_width = play_bar
        self._oil_temp_degc = math.nan     # the temperature _half_bar was looked up for
        self._half_bar = 0.5 * min(play_bar)
        self._valve_bar = -self._half_bar    # p_v + h/2 = 0: released
        self.p_bar = 0.0

    def step(self, p_t_bar: float, oil_temp_degc: float = math.nan) -> float:
        ring = self._ring
        if ring:
            delayed = ring[self._index]
            ring[self._index] = p_t_bar
            self._index = (self._index + 1) % len(ring)
        else:
            delayed = p_t_bar
        # h(theta_oil), looked up again only when the temperature changes (a missing one keeps the last)
        if oil_temp_degc != self._oil_temp_degc and math.isfinite(oil_temp_degc):
            self._oil_temp_degc = oil_temp_degc
            self._half_bar = 0.5 * interpolate_clamped(self._play_temp, self._play_width, oil_temp_degc)
        # play: p_v is dragged along only beyond +-h/2
        half = self._half_bar
        valve = self._valve_bar = valve_after(self._valve_bar, delayed, half)
        p_a = self.p_bar = self._a * self.p_bar + self._b * (valve + half)
        return p_a

    @property
    def half_play_bar(self) -> float:
        """h/2 of the nominal play at the last oil temperature."""
        return self._half_bar


class IndependentAdapter:
    """Independent estimation of beta (moving averages W26-W28) and alpha (gradient W29-W32)."""

    __slots__ = ("fn", "lambda_n", "dt_s", "_p", "alpha_min", "alpha_max", "beta_min", "beta_max",
                 "_f_value", "_f_slope", "phi_nm", "phi_slope_nm_per_bar", "eps_nm", "alpha", "beta", "lambda_bar",
                 "delta_bar", "n_delta", "m_lambda", "_n", "_s_pp", "_s_pq", "_s_qq", "_s_tp", "_s_tq", "_w_sum",
                 "_rho_bar")

    def __init__(self, params: TptmParams, fn: MonotoneMap, make_filter: Callable[[], TorqueFilter], dt_s: float,
                 alpha: float, beta: float, lambda_bar: float, delta_bar: float, n_delta: int,
                 m_lambda: int) -> None:
        self.fn = fn
        self.lambda_n = fn.x_floor
        self.dt_s = dt_s
        self._p = params.independent
        self.alpha_min, self.alpha_max = params.alpha_min, params.alpha_max
        self.beta_min, self.beta_max = params.beta_min_bar, params.beta_max_bar
        self._f_value = make_filter()
        self._f_slope = make_filter()
        self.phi_nm = 0.0
        self.phi_slope_nm_per_bar = 0.0
        self.eps_nm = 0.0
        self.alpha = alpha
        self.beta = beta
        self.lambda_bar = lambda_bar
        self.delta_bar = delta_bar      # delta of the latest closed engagement (W26)
        self.n_delta = n_delta          # its number of band samples
        self.m_lambda = m_lambda        # W27 m (capped)
        self._open_engagement()

    def _open_engagement(self) -> None:
        """Empty the open engagement's accumulators."""
        # W26 sums of the band samples (least squares of the band's line)
        self._n = 0
        self._s_pp = self._s_pq = self._s_qq = self._s_tp = self._s_tq = 0.0
        # weighted mean of F[f_n']/phi over the alpha samples: d(ln alpha_hat)/d(beta) of the alpha fit
        self._w_sum = 0.0
        self._rho_bar = 0.0

    def step(self, p_a_bar: float, torque_nm: float, data_ok: bool, friction_factor: float = 1.0) -> bool:
        """One tick; returns True if alpha or the band sums were updated. ``friction_factor``: phi_mu
        of packtemp.py, the model T = alpha phi_mu f_n(p - beta)."""
        f_z, df_z = self.fn.value_and_slope(p_a_bar - self.beta)
        # aligned regressor phi = phi_mu F[f_n(p_a - beta_hat)] (W29) and its slope phi_mu F[f_n'(p_a - beta_hat)]
        # (phi_mu changes over seconds, F within a tenth of one: F[phi_mu f] = phi_mu F[f])
        phi = friction_factor * self._f_value.step(f_z)
        slope = friction_factor * self._f_slope.step(df_z)
        self.phi_nm = phi
        self.phi_slope_nm_per_bar = slope
        if not data_ok:
            return False
        p = self._p
        updated = False
        alpha = self.alpha
        model_nm = alpha * phi
        # W30-W31: eps = alpha_hat f_n(p_t - beta_hat) - T_ec_hat, clipped (outliers) for both laws
        eps = clip(model_nm - torque_nm, -p.eps_max_nm, p.eps_max_nm)
        self.eps_nm = eps
        if p.band_lo_nm < model_nm < p.band_hi_nm and slope > 0.0:
            # W25 on the model torque (noise-free); W26 as the sums of the band's line
            # T_ec_hat = a phi - b phi' (model_nm - eps is T_ec_hat with its outliers clipped)
            t = model_nm - eps
            self._n += 1
            self._s_pp += phi * phi
            self._s_pq += phi * slope
            self._s_qq += slope * slope
            self._s_tp += t * phi
            self._s_tq += t * slope
            updated = True
        if phi > p.phi_min_nm:
            # W32 corrected: d(alpha_hat) = -gamma dt eps phi / (1 + phi^2/mu), projected on the bounds
            weight = phi * phi / (1.0 + phi * phi / p.mu_nm2)
            alpha -= p.gamma * self.dt_s * eps * weight / phi
            self.alpha = clip(alpha, self.alpha_min, self.alpha_max)
            # rho = weighted mean of F[f_n'] / phi, with the gradient's own weights
            self._w_sum += weight
            self._rho_bar += weight / self._w_sum * (slope / phi - self._rho_bar)
            updated = True
        return updated

    def shift_beta(self, d_beta_bar: float) -> None:
        """Move the learned intercepts by ``d_beta_bar`` (the touch point's known oil temperature drift)."""
        beta = clip(self.beta + d_beta_bar, self.beta_min, self.beta_max)
        self.delta_bar += beta - self.beta
        self.beta = beta
        self.lambda_bar = self.lambda_n + beta

    def end_engagement(self) -> None:
        """W26-W28 at the end of an engagement: the band's line, its intercept averaged (module docstring)."""
        p = self._p
        s_pp, s_pq, s_qq = self._s_pp, self._s_pq, self._s_qq
        # normal equations of T_ec_hat = a phi - b phi' over the band samples
        det = s_pp * s_qq - s_pq * s_pq
        if self._n >= p.min_band_samples and det > p.fit_spread_min * s_pp * s_qq:
            a = (s_qq * self._s_tp - s_pq * self._s_tq) / det
            b = (s_pq * self._s_tp - s_pp * self._s_tq) / det
            if a > 0.0:
                # W26 result: the x-intercept this engagement sees
                delta = self.lambda_n + self.beta + b / a
                m = min(self.m_lambda, p.lambda_avg_max_n)
                # W27: lambda <- m/(m+1) lambda + 1/(m+1) delta
                lam = m / (m + 1) * self.lambda_bar + delta / (m + 1)
                self.m_lambda = min(m + 1, p.lambda_avg_max_n)
                # W28: beta_hat = lambda_hat - lambda_n, projected on its bounds
                beta = clip(lam - self.lambda_n, self.beta_min, self.beta_max)
                # alpha_hat consistent with the new beta_hat: d(ln alpha) = kappa rho d(beta)
                kappa = 1.0 - math.exp(-p.gamma * self.dt_s * self._w_sum)
                self.alpha = clip(self.alpha * (1.0 + kappa * self._rho_bar * (beta - self.beta)),
                                  self.alpha_min, self.alpha_max)
                self.beta = beta
                self.lambda_bar = self.lambda_n + beta
                self.delta_bar = delta
                self.n_delta = self._n
        self._open_engagement()


class RlsAdapter:
    """Extended RLS on x = [alpha, beta] (W17-W24) with Joseph form, Q, P bounds and projection."""

    __slots__ = ("fn", "_p", "alpha_min", "alpha_max", "beta_min", "beta_max",
                 "_f_value", "_f_slope", "_q1", "_q2", "alpha", "beta", "p11", "p12", "p22",
                 "phi_nm", "innovation_nm", "s_nm2", "k_alpha", "k_beta")

    def __init__(self, params: TptmParams, fn: MonotoneMap, make_filter: Callable[[], TorqueFilter], dt_s: float,
                 x: tuple[float, float], p: tuple[tuple[float, float], tuple[float, float]]) -> None:
        self.fn = fn
        self._p = params.rls
        self.alpha_min, self.alpha_max = params.alpha_min, params.alpha_max
        self.beta_min, self.beta_max = params.beta_min_bar, params.beta_max_bar
        self._f_value = make_filter()
        self._f_slope = make_filter()
        # Q per data tick: random walk of the clutch with use
        self._q1 = params.rls.q_alpha_per_s * dt_s
        self._q2 = params.rls.q_beta_bar2_per_s * dt_s
        self.alpha, self.beta = x
        self.p11, self.p12, self.p22 = p[0][0], p[0][1], p[1][1]
        self.phi_nm = 0.0
        self.innovation_nm = 0.0
        self.s_nm2 = 0.0
        self.k_alpha = 0.0
        self.k_beta = 0.0

    def shift_beta(self, d_beta_bar: float) -> None:
        """Move beta by ``d_beta_bar`` (the touch point's known oil temperature drift)."""
        self.beta = clip(self.beta + d_beta_bar, self.beta_min, self.beta_max)

    def step(self, p_a_bar: float, torque_nm: float, data_ok: bool, friction_factor: float = 1.0) -> bool:
        """One tick; returns True if x was updated. ``friction_factor`` as for the independent method."""
        f_z, df_z = self.fn.value_and_slope(p_a_bar - self.beta)
        # W21 aligned: dg/dalpha = phi_mu F[f_n(p - beta)], dg/dbeta = -alpha phi_mu F[f_n'(p - beta)]
        h1 = self.phi_nm = friction_factor * self._f_value.step(f_z)
        h2 = -self.alpha * friction_factor * self._f_slope.step(df_z)
        if not data_ok or (h1 == 0.0 and h2 == 0.0):
            return False
        p = self._p
        r_nm2 = p.r_nm2
        p11, p12, p22 = self.p11, self.p12, self.p22
        ph1 = p11 * h1 + p12 * h2
        ph2 = p12 * h1 + p22 * h2
        # W22: S = H P H^T + R, K = P H^T / S
        s = h1 * ph1 + h2 * ph2 + r_nm2
        k1 = ph1 / s
        k2 = ph2 / s
        # innovation T_ec_hat - g(x, p) with g = alpha f_n(p - beta) (omitted in W24 as printed), clipped
        innovation = torque_nm - self.alpha * h1
        limit = p.innovation_clip_sigma * math.sqrt(s)
        innovation = clip(innovation, -limit, limit)
        # W24 corrected: x_k = x_{k-1} + K (T_ec_hat - g(x_{k-1})), projected on the bounds
        self.alpha = clip(self.alpha + k1 * innovation, self.alpha_min, self.alpha_max)
        self.beta = clip(self.beta + k2 * innovation, self.beta_min, self.beta_max)
        # W23 Joseph form P = (I - K H) P (I - K H)^T + K R K^T, + Q (departure): it keeps P
        # symmetric positive semi-definite for any K, also the clipped / projected steps
        a11 = 1.0 - k1 * h1
        a12 = -k1 * h2
        a21 = -k2 * h1
        a22 = 1.0 - k2 * h2
        m11 = a11 * p11 + a12 * p12
        m12 = a11 * p12 + a12 * p22
        m21 = a21 * p11 + a22 * p12
        m22 = a21 * p12 + a22 * p22
        n11 = m11 * a11 + m12 * a12 + r_nm2 * k1 * k1 + self._q1
        n12 = m11 * a21 + m12 * a22 + r_nm2 * k1 * k2
        n22 = m21 * a21 + m22 * a22 + r_nm2 * k2 * k2 + self._q2
        # bounds on P: variances in [min, max], correlation |rho| <= rho_max (positive definite)
        n11 = clip(n11, p.p_alpha_min, p.p_alpha_max)
        n22 = clip(n22, p.p_beta_min_bar2, p.p_beta_max_bar2)
        c = p.rho_max * math.sqrt(n11 * n22)
        self.p11, self.p12, self.p22 = n11, clip(n12, -c, c), n22
        self.innovation_nm = innovation
        self.s_nm2 = s
        self.k_alpha = k1
        self.k_beta = k2
        return True


class OpenClutchZero:
    """The torque T_ec_hat reads with no pressure-made torque: the zero of the map T = alpha f_n(p - beta).

    f_n is 0 at and below lambda_n, so the adapters' samples must be the torque the
    pressure makes. With the clutch released on an open request (slipping, no
    engagement) T_ec_hat less the pack's modelled drag (``drag_nm_s_rad``) is what
    the drag model misses plus the engine ECU's torque offset (W8: T_ec_hat is that
    torque minus inertia), and both change slowly: the zero is tracked over the
    released ticks from ``zero_settle_s`` after the release on (the idle control's
    transient after a release is not the zero), subtracted from every sample of the
    next engagement in the same slip direction (the drag follows the slip, the
    offset does not: another direction gets no zero). On the virtual vehicle the
    EMS's +-1 Nm offset alone is +-3 % of a 30 Nm hold.

    The offset drifts (+-0.1 Nm/s on the virtual vehicle, 0.6 Nm over one engagement),
    so the zero is a level z and a rate r (Holt's linear trend, an alpha-beta tracker),
    extrapolated through the engagement it cannot be measured in::

        z <- z + r dt                  every tick, up to zero_trend_horizon_s (then r <- 0)
        z <- z + g (T_ec_hat - z),  g = 1 - exp(-dt / zero_time_constant_s)        released
        r <- r + g_r g (T_ec_hat - z) / dt,  g_r = 1 - exp(-dt / zero_trend_time_constant_s)

    i.e. s^2 + s/tau + 1/(tau tau_r) in continuous time: critically damped at tau_r = 4 tau.
    """

    __slots__ = ("zero_nm", "rate_nm_s", "direction", "_dt_s", "_gain", "_rate_gain", "_max_nm",
                 "_settle_ticks", "_released_ticks", "_horizon_ticks", "_unmeasured_ticks")

    def __init__(self, params: TptmParams, dt_s: float) -> None:
        self._dt_s = dt_s
        self._gain = _smoothing_gain(params.zero_time_constant_s, dt_s)
        self._rate_gain = _smoothing_gain(params.zero_trend_time_constant_s, dt_s) if self._gain else 0.0
        self._max_nm = params.zero_max_nm
        self._settle_ticks = ticks_covering(params.zero_settle_s, dt_s)
        self._horizon_ticks = ticks_covering(params.zero_trend_horizon_s, dt_s)
        self._released_ticks = 0
        self._unmeasured_ticks = 0
        self.zero_nm = 0.0
        self.rate_nm_s = 0.0
        self.direction = 0              # slip direction the zero was measured in (0: none yet)

    def step(self, released: bool, torque_nm: float, direction: int) -> None:
        """One tick: ``released`` on an open request, ``torque_nm`` T_ec_hat less the drag, signed
        by ``direction`` (the slip direction); a non-finite one is not a reading."""
        measured = released and math.isfinite(torque_nm)
        self._released_ticks = self._released_ticks + 1 if measured else 0
        if self._released_ticks <= self._settle_ticks:
            # not measurable this tick: extrapolate, up to the horizon; beyond it the rate is stale
            if self._unmeasured_ticks < self._horizon_ticks:
                self._unmeasured_ticks += 1
                self.zero_nm = clip(self.zero_nm + self.rate_nm_s * self._dt_s, -self._max_nm, self._max_nm)
            else:
                self.rate_nm_s = 0.0
            return
        if direction != self.direction:
            self.direction = direction
            self.zero_nm = self.rate_nm_s = 0.0
        self._unmeasured_ticks = 0
        predicted_nm = self.zero_nm + self.rate_nm_s * self._dt_s
        innovation_nm = self._gain * (torque_nm - predicted_nm)
        zero_nm = predicted_nm + innovation_nm
        if -self._max_nm <= zero_nm <= self._max_nm:
            self.zero_nm = zero_nm
            self.rate_nm_s += self._rate_gain * innovation_nm / self._dt_s
        else:
            # held on its bound: no rate (else it winds up for as long as the reading stays out)
            self.zero_nm = clip(zero_nm, -self._max_nm, self._max_nm)
            self.rate_nm_s = 0.0

    def correct(self, torque_nm: float, direction: int) -> float:
        """The pressure-made part of a sample signed by ``direction``."""
        return torque_nm - self.zero_nm if direction == self.direction else torque_nm


def _smoothing_gain(time_constant_s: float, dt_s: float) -> float:
    """Per-tick gain of an exponential average with this time constant (0: none)."""
    return 1.0 - math.exp(-dt_s / time_constant_s) if time_constant_s > 0.0 else 0.0


class TptmAdaptation:
    """Both adapters on one actuator model; ``alpha``/``beta`` are those of the selected method."""

    __slots__ = ("fn", "actuator", "independent", "rls", "use_rls", "_learn", "friction_factor", "alpha", "beta",
                 "active", "oil_temp_degc", "_beta_per_k", "_temp_ref_degc", "guard", "_f_nominal",
                 "implausible", "_reverse_max_nm", "_capacity_gain", "_capacity_shift_bar", "_capacity_margin_nm")

    def __init__(self, params: TptmParams, fn: MonotoneMap, make_filter: Callable[[], TorqueFilter], dt_s: float,
                 alpha: float, beta: float, lambda_bar: float, delta_bar: float, n_delta: int, m_lambda: int,
                 rls_x: tuple[float, float], rls_p: tuple[tuple[float, float], tuple[float, float]]) -> None:
        self.fn = fn
        self.actuator = ActuatorModel(params.actuator_delay_s, params.actuator_lag_s,
                                      params.actuator_play_temp_degc, params.actuator_play_bar, dt_s)
        self.independent = IndependentAdapter(params, fn, make_filter, dt_s, alpha, beta, lambda_bar, delta_bar,
                                              n_delta, m_lambda)
        self.rls = RlsAdapter(params, fn, make_filter, dt_s, rls_x, rls_p)
        # the nominal map's prediction, aligned like the adapters' regressors (guard.py)
        self.guard = OutcomeGuard(params.guard)
        self._f_nominal = make_filter()
        self.use_rls = params.method == "rls"
        self._learn = params.learn
        self.friction_factor = 1.0
        self._beta_per_k = params.touch_point_per_k_bar
        self._temp_ref_degc = params.temp_ref_degc
        self.oil_temp_degc = params.temp_ref_degc     # the oil temperature the adapters' beta refers to
        self.active = False
        self.implausible = 0              # samples rejected as contradicting physics
        self._reverse_max_nm = params.reverse_torque_max_nm
        self._capacity_gain, self._capacity_shift_bar = params.alpha_max, params.beta_min_bar
        self._capacity_margin_nm = params.capacity_margin_nm
        self._select()

    def _select(self) -> None:
        source = self.rls if self.use_rls else self.independent
        self.alpha = source.alpha * self.friction_factor
        self.beta = source.beta

    def step(self, p_t_bar: float, torque_nm: float, data_ok: bool, oil_temp_degc: float = math.nan,
             friction_factor: float = 1.0) -> None:
        """One tick: actuator model, both adapters; ``active`` = the selected one updated.

        ``alpha`` is the selected adapter's slope gain times ``friction_factor`` (phi_mu of
        packtemp.py): the slope of the map at this instant, what the feedforward inverts;
        the adapters' own alpha is the slow part they learn and persist.

        A sample that no clutch within the bounds could produce is rejected (counted in
        ``implausible``), not learned from: torque against the slip direction, or above
        the largest capacity the bounds allow at the aligned pressure,
        alpha_max f_n(A[p_t] - beta_min).
        """
        p_a = self.actuator.step(p_t_bar, oil_temp_degc)
        # the touch point follows the oil temperature: beta by its nominal sensitivity (a missing one: unchanged)
        if oil_temp_degc != self.oil_temp_degc and math.isfinite(oil_temp_degc):
            d_beta = self._beta_per_k * (oil_temp_degc - self.oil_temp_degc)
            self.oil_temp_degc = oil_temp_degc
            self.independent.shift_beta(d_beta)
            self.rls.shift_beta(d_beta)
        data_ok = data_ok and self._learn
        if data_ok and not (-self._reverse_max_nm <= torque_nm <= self._capacity_gain * self.fn.value(
                p_a - self._capacity_shift_bar) + self._capacity_margin_nm):
            self.implausible += 1
            data_ok = False
        # the nominal map's prediction phi_mu F[f_n(A[p_t] - beta_T)] (guard.py), every tick (a filter)
        nominal_nm = friction_factor * self._f_nominal.step(self.fn.value(p_a - self.nominal_beta_bar()))
        selected = self.rls if self.use_rls else self.independent
        alpha_before = selected.alpha
        learn = data_ok and not self.guard.held
        independent_active = self.independent.step(p_a, torque_nm, learn, friction_factor)
        rls_active = self.rls.step(p_a, torque_nm, learn, friction_factor)
        if data_ok:
            # the learned map's prediction with this tick's regressor and the alpha it was made with
            self.guard.sample(torque_nm, alpha_before * selected.phi_nm, nominal_nm)
        self.friction_factor = friction_factor
        self.active = rls_active if self.use_rls else independent_active
        self._select()

    def end_engagement(self) -> None:
        """W26-W28 for the independent method, then the guard: a held engagement pulls both
        adapters' maps the guard's share of the way back to nominal."""
        self.independent.end_engagement()
        if self.guard.end_engagement():
            share, beta_t = self.guard.pull, self.nominal_beta_bar()
            for adapter in (self.independent, self.rls):
                adapter.alpha += share * (1.0 - adapter.alpha)
                adapter.shift_beta(share * (beta_t - adapter.beta))
        self._select()

    def nominal_beta_bar(self) -> float:
        """beta_T: the nominal map's shift at the current oil temperature (the touch point's drift)."""
        return self._beta_per_k * (self.oil_temp_degc - self._temp_ref_degc)

    def at_reference(self, pressure_bar: float) -> float:
        """A learned pressure (beta, lambda, delta) moved from the current oil temperature to
        ``temp_ref_degc``, the one persisted values refer to."""
        return pressure_bar - self._beta_per_k * (self.oil_temp_degc - self._temp_ref_degc)

    def beta_at_reference(self, beta_bar: float) -> float:
        """``at_reference`` for a beta, kept on its bounds."""
        return clip(self.at_reference(beta_bar), self.independent.beta_min, self.independent.beta_max)

    def touch_point_bar(self) -> float:
        """Learned touch point in target pressure, lambda_n + beta_hat (pre-fill reference)."""
        return self.fn.x_floor + self.beta

"""Engine net torque compensation: the torque constant l (N paper, N7-N22; method.md 5).

The engine ECU's nominal (forward-model) net torque T_e_nom is off by a slowly varying
factor; clutchd learns the torque constant l with ``T_e = l * T_e_nom`` (N12) from the
*change* of the engine net torque over short application periods, estimated backward
from the output-shaft compliance model (N7, N10, N11), and hands ``l * T_e_nom`` to the
clutch torque observer (method.md 1): the two papers chain.

Symbols (SI; names in code carry the unit)

    ========  ==========================  =========  ===================================
    symbol    code                        unit       meaning
    ========  ==========================  =========  ===================================
    T_e       l * T_e_nom                 Nm         engine net torque (compensated)
    T_e_nom   eng_torque_nom_nm           Nm         nominal net torque, engine ECU
    T_m       mot_torque_nm               Nm         motor torque
    T_o       (only its change dT_o)      Nm         output shaft torque, at the wheel
    w_e       eng_speed_rad_s             rad/s      engine speed
    w_m       mot_speed_rad_s             rad/s      motor speed (= w_t, gear locked)
    w_t       trans_in_speed_rad_s        rad/s      transmission input speed
    w_s       (1-k_m) w_t + k_m w_m       rad/s      shaft input speed used in N10
    k_m       w_m_weight                  -          share of w_m in w_s
    w_w       wheel_speed_rad_s           rad/s      wheel speed
    w_rel     w_s/(i_t i_f) - w_w         rad/s      output shaft twist rate
    d_a       piston_pos_mm               mm         engine clutch piston position
    J_e       J_e_kgm2                    kg m^2     engine side inertia
    J_mc      J_mc_kgm2 = J_m + J_c       kg m^2     motor + transmission input (N6)
    i_t, i_f  gear_ratios, final_drive    -          gear ratio (actual gear), final drive
    k_o, b_o  k_o_nm_per_rad, b_o_...     Nm/rad,    output shaft stiffness and damping,
                                          Nm s/rad   referred to the wheel
    l, l_hat  l_hat                       -          torque constant, its estimate
    l_avg     l_avg                       -          long-horizon average torque constant
    mu, nu    mu, nu_nm2                  -, Nm^2    normalized gradient gain and offset
    l_k       (per period)                -          |dT_e_back|/|dT_e_nom| of one period
    L1, L2    L1_mm, L2_mm                mm         period 1 piston window (N21)
    a, b      p2_torque_min_nm, p2_wh...  Nm, rad/s  period 2 torque/wheel speed (N22)
    g_lo,g_hi p2_gear_hold_min/max_s      s          period 2 gear holding window (N22)
    t_s       gear_hold_s                 s          time since the gear last changed
    w0        2 pi deriv_filter_hz        rad/s      corner of the signal filter
    ========  ==========================  =========  ===================================

The paper's alpha, beta, gamma, delta of N22 are called a, b, g_lo, g_hi here because
alpha and beta are the TPTM's slope and shift in clutchd; the paper's nomenclature gives
gamma and delta in "mm", a typo for seconds (they bound a holding time).

Departures from the printed paper, and why

* N11 prints ``dT_e = dT_o/(i_t i_f) - d(T_m + J_e dw_e + J_mc dw_m)``. Summing N1 and N5
  gives N7 with ``+J_e dw_e + J_mc dw_m``; the printed inertia terms have the wrong
  sign. clutchd uses ``dT_e = dT_o/(i_t i_f) - dT_m + J_e d(dw_e) + J_mc d(dw_m)``.
* N10 integrates the twist rate from 0: the shaft angle then drifts without bound. Only
  changes are needed, so the integral is restarted at the start t0 of each period.
* N16 is a continuous simple gradient with a fixed gain; applied once per period in
  discrete time it is stable only for ``lambda dT_e_nom^2 < 2``, i.e. it depends on the
  size of the torque change. clutchd uses the normalized gradient
  ``l_hat += mu |dT_e_nom| eps / (nu + dT_e_nom^2)`` with 0 < mu < 2 and projects l_hat
  onto [l_min, l_max]. N17 prints "l = l - l": it means ``l_tilde = l_hat - l``; the
  discrete N18 is then ``l_tilde <- (1 - mu dT_e_nom^2/(nu + dT_e_nom^2)) l_tilde``, a
  contraction for 0 < mu < 2. Default mu = 0.3: l is a slowly varying uncertainty, so
  the single-period error is attenuated to about sqrt(mu/(2 - mu)) = 0.42 of itself in
  l_hat, while l = 1 -> 1/0.7 still settles within 0.03 in about 10 periods.
* The paper does not say how it differentiates. Here every signal entering a difference
  (w_e, w_m, w_s, w_w, T_m, T_e_nom) passes through the same critically damped low pass
  ``H = w0^2/(s + w0)^2`` (exact ZOH, ``FilteredSignal``) and is read at mid-tick: torques
  as ``(y_k + y_{k-1})/2``, accelerations as the filtered derivative
  ``(y_k - y_{k-1})/dt`` of w_e and w_m (never raw differences of quantized speeds), the
  shaft integral by the midpoint rule. Because every term sees the same H at the same
  instant, the filter's delay cancels in ``dT_e_back`` versus ``dT_e_nom`` (like for
  like) and the sampled Newton identity holds exactly (see ``FilteredSignal``).
* N10 takes the transmission input speed w_t. Every application period has the
  transmission clutch locked (gear held, no shift: the paper's own assumption, N5-N6),
  so the motor speed w_m measures the same shaft, and N10 may use
  ``w_s = (1 - k_m) w_t + k_m w_m`` with ``k_m = w_m_weight``. The default is 0, N10 as
  printed: the motor inverter samples its speed in the task that steps its torque, so
  w_m's samples sit where the speed's slope changes, and every linear reconstruction
  of them between frames errs the same way while the torque ramps (the drive scenario's
  periods, c = 1.0: l_k c 1.043 with k_m = 0.8, 1.011 with 0). A k_m > 0 pays where the
  speed noise is white, which integrates into the shaft angle as a random walk (the
  paper's "accumulated by sensor noise"): sigma_t^2/(sigma_t^2 + sigma_m^2) is then the
  inverse-variance weight. The speed checks below apply to w_t and w_m either way.
* Added guards the paper leaves implicit: a period is discarded (and counted by reason)
  when a sample inside it is missing or implausible (NaN/inf, ``measurements_valid``
  False, out of range, a speed step no vehicle can make), the gear is not a table gear
  or changes, a shift is active, it began before the filters settled after missing data
  or a gear change, period 1 lasts longer than ``period1_max_s`` or sees the wheel speed
  at or below ``p1_wheel_speed_min_rad_s`` (standstill: the brakes hold the shaft and the
  wheel speed sensors drop out; an engine clutch slipping there, or an actuator dropping
  out and grabbing again, is not the paper's engagement), ``|dT_e_nom|`` is not
  above ``dT_nom_min_nm``, the measured ratio is implausible (opposite signs, or
  ``l_k = |dT_e_back|/|dT_e_nom|`` outside ``[l_min/ratio_gate, l_max*ratio_gate]``), or
  it is an outlier: once ``outlier_min_periods`` periods are averaged, ``|l_k - l_avg|
  > outlier_rel * l_avg``. A run of ``outlier_max_in_row`` outliers means the average
  is stale (a changed engine or ECU): from then on periods are learned from again until
  one agrees with the average, so the gate cannot lock l out. The gate is for gross
  errors (a glitching ECU or sensor), not noise: one period's l_k scatters by about 25 %
  rms on the virtual vehicle's drive cycle, so the default 0.75 sits at 3 sigma; a
  narrower gate cuts into that scatter and drags l_avg towards its early value.
* Long-horizon average (N, section 3: "the torque constant should be averaged over a long
  period of time ... while the estimated and nominal engine net torque data are
  accumulated"): each accepted period measures its own torque constant
  ``l_k = |dT_e_back|/|dT_e_nom|`` (N15 with eps = 0), projected onto the bounds, and
  ``l_avg += (l_k - l_avg) / min(n_periods, avg_periods)``: a running mean that turns
  into an exponential average over ``avg_periods`` periods, restorable from
  (l_avg, n_periods). Averaging l_k rather than l_hat keeps l_hat's start-up transient
  out of the average. ``observer_uses`` says which of l_hat ("instantaneous") or l_avg
  ("averaged", default) ``step`` returns.
* Period 2's torque condition ``T_e > a`` uses the compensated torque ``l * T_e_nom``
  (the paper's T_e), with the l the observer uses.

numpy is used once, at construction (``discretize.zoh``); per tick the estimator does
scalar math on floats, allocating nothing but a ``PeriodRecord`` when a period closes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from clutchd.core.discretize import ticks_covering, zoh
from clutchd.params import param, require, table
from clutchd.core.types import TickInputs

# GearActual on the bus: 15 = between gears (bus.md, TCU_1).
GEAR_BETWEEN = 15


@dataclass(frozen=True)
class DrivelineParams:
    """Nominal driveline of the vehicle (DESIGN.md numbers; N1-N10, method.md).

    The road load coefficients describe N9; clutchd estimates the output shaft torque
    with the compliance model N10 instead, as the paper does (N9 has more uncertain
    terms: mass, grade, wind).
    """

    J_e_kgm2: float = param(0.18, 1e-4, 10.0, "kg m^2",
                            "engine + dual-mass flywheel + clutch drum")
    J_m_kgm2: float = param(0.07, 1e-4, 10.0, "kg m^2", "motor rotor + clutch hub")
    J_c_kgm2: float = param(0.05, 0.0, 10.0, "kg m^2", "transmission input")
    gear_ratios: tuple[float, ...] = table((4.212, 2.637, 1.800, 1.386, 1.000, 0.772), "-",
                                           "i_t per gear, index = gear - 1")
    final_drive_ratio: float = param(3.195, 0.1, 20.0, "-", "i_f")
    k_o_nm_per_rad: float = param(12000.0, 1.0, 1e7, "Nm/rad",
                                  "output shaft stiffness, referred to the wheel")
    b_o_nm_s_per_rad: float = param(60.0, 0.0, 1e5, "Nm s/rad",
                                    "output shaft damping, referred to the wheel")
    wheel_radius_m: float = param(0.317, 0.1, 1.0, "m", "r_w")
    vehicle_mass_kg: float = param(1650.0, 100.0, 50000.0, "kg", "m_v")
    rolling_resist_coeff: float = param(0.010, 0.0, 0.1, "-", "K_rr")
    air_density_kg_m3: float = param(1.2, 0.5, 2.0, "kg/m^3", "rho")
    drag_coeff: float = param(0.29, 0.0, 2.0, "-", "C_d")
    frontal_area_m2: float = param(2.2, 0.1, 20.0, "m^2", "A")

    def __post_init__(self) -> None:
        require(len(self.gear_ratios) >= 1, "gear_ratios: needs at least one gear")
        require(all(math.isfinite(i) and i > 0.0 for i in self.gear_ratios),
                "gear_ratios: every ratio must be finite and > 0")

    @property
    def J_mc_kgm2(self) -> float:
        """J_mc = J_m + J_c (N6): motor side with the transmission clutch locked."""
        return self.J_m_kgm2 + self.J_c_kgm2


@dataclass(frozen=True)
class NetTorqueParams:
    """Application periods and torque-constant adaptation (N11-N22, method.md 5)."""

    period: Literal["period1", "period2", "both"] = param(
        "period1", doc="application period(s) used: N21, N22 or both")
    L1_mm: float = param(5.6, 0.0, 100.0, "mm", "period 1 (N21): lower piston position bound")
    L2_mm: float = param(7.1, 0.0, 100.0, "mm", "period 1 (N21): upper piston position bound")
    period1_max_s: float = param(3.0, 0.05, 60.0, "s", "a longer period 1 is discarded")
    p1_wheel_speed_min_rad_s: float = param(
        5.0, 0.0, None, "rad/s",
        "a period 1 with w_w at or below this inside is discarded: at standstill the output shaft is "
        "held by the brakes and the wheel speed sensors read 0 (dropout)")
    p2_torque_min_nm: float = param(20.0, None, None, "Nm", "period 2 (N22): a, T_e > a")
    p2_wheel_speed_min_rad_s: float = param(5.0, 0.0, None, "rad/s", "period 2 (N22): b, w_w > b")
    p2_gear_hold_min_s: float = param(2.0, 0.0, 600.0, "s", "period 2 (N22): g_lo < t_s")
    p2_gear_hold_max_s: float = param(8.0, 0.0, 600.0, "s", "period 2 (N22): t_s < g_hi")
    dT_nom_min_nm: float = param(20.0, 0.0, 1000.0, "Nm",
                                 "periods with |dT_e_nom| not above this are discarded")
    mu: float = param(0.3, 0.0, 2.0, "-", "normalized gradient gain, 0 < mu < 2")
    nu_nm2: float = param(100.0, 0.0, 1e8, "Nm^2", "normalization offset nu")
    l_min: float = param(0.5, 0.01, 10.0, "-", "lower bound of l_hat and l_avg")
    l_max: float = param(2.0, 0.01, 10.0, "-", "upper bound of l_hat and l_avg")
    ratio_gate: float = param(
        2.0, 1.0, 100.0, "-",
        "a period with |dT_e_back|/|dT_e_nom| outside [l_min/gate, l_max*gate] is discarded")
    avg_periods: int = param(20, 1, 100000, "periods", "horizon of the long-horizon average l_avg")
    outlier_rel: float = param(0.75, 0.0, 100.0, "-",
                               "a period with |l_k - l_avg| above this times l_avg is an outlier")
    outlier_min_periods: int = param(10, 0, 100000, "periods",
                                     "the outlier gate acts once this many periods are averaged")
    outlier_max_in_row: int = param(5, 1, 100000, "periods",
                                    "after this many outliers in a row the average is stale: "
                                    "periods are learned from again until one agrees with it")
    observer_uses: Literal["instantaneous", "averaged"] = param(
        "averaged", doc="torque constant handed to the observer: l_hat or l_avg")
    w_m_weight: float = param(0.0, 0.0, 1.0, "-",
                              "share k_m of the motor speed in the shaft input speed of N10, "
                              "w_s = (1 - k_m) w_t + k_m w_m (transmission clutch locked; "
                              "0: N10 as printed, see the module doc)")
    deriv_filter_hz: float = param(5.0, 0.1, 100.0, "Hz",
                                   "w0/(2 pi) of the w0^2/(s+w0)^2 filter on every signal")
    filter_settle_s: float = param(0.3, 0.0, 10.0, "s",
                                   "valid data and gear hold needed before a period may start")
    speed_abs_max_rad_s: float = param(1500.0, 1.0, None, "rad/s", "larger |speed| is garbage")
    speed_step_max_rad_s2: float = param(3000.0, 1.0, None, "rad/s^2",
                                         "larger tick-to-tick speed change is garbage")
    torque_abs_max_nm: float = param(1000.0, 1.0, None, "Nm", "larger |torque| is garbage")

    def __post_init__(self) -> None:
        require(self.period in ("period1", "period2", "both"),
                f"period: must be period1, period2 or both, got {self.period!r}")
        require(self.observer_uses in ("instantaneous", "averaged"),
                f"observer_uses: must be instantaneous or averaged, got {self.observer_uses!r}")
        require(self.L1_mm < self.L2_mm, f"L1_mm ({self.L1_mm}) must be < L2_mm ({self.L2_mm})")
        require(self.p2_gear_hold_min_s < self.p2_gear_hold_max_s,
                "p2_gear_hold_min_s must be < p2_gear_hold_max_s")
        require(0.0 < self.mu < 2.0, f"mu: must satisfy 0 < mu < 2, got {self.mu}")
        require(self.l_min < self.l_max, f"l_min ({self.l_min}) must be < l_max ({self.l_max})")


@dataclass(frozen=True)
class PeriodRecord:
    """One closed application period, accepted or discarded."""

    kind: str            # "period1" | "period2"
    t_start_s: float     # t0: first tick inside the period
    t_end_s: float       # t1: first tick outside it (or where it was cut)
    gear: int            # gear at t0, 0 when none
    dT_e_nom_nm: float   # filtered T_e_nom(t1) - T_e_nom(t0); NaN when not computed
    dT_e_back_nm: float  # backward estimate of the change (N11 corrected); NaN when not computed
    accepted: bool
    reason: str          # "accepted" or one of DISCARD_REASONS


DISCARD_REASONS: tuple[str, ...] = (
    "invalid_data",   # a sample inside was missing, non-finite, out of range or a jump
    "unsettled",      # began within filter_settle_s of missing data or a gear change
    "no_gear",        # neutral or a gear outside the ratio table
    "shift",          # shift active or "between gears" inside
    "gear_change",    # the gear differs from the one at t0
    "too_long",       # period 1 longer than period1_max_s
    "standstill",     # period 1 with the wheel speed at or below p1_wheel_speed_min_rad_s inside
    "small_change",   # |dT_e_nom| not above dT_nom_min_nm
    "implausible",    # dT_e_back and dT_e_nom of opposite sign, or their ratio out of the gate
    "outlier",        # l_k far from the running average l_avg
)
ACCEPTED = "accepted"


class FilteredSignal:
    """One signal through the critically damped low pass ``H = w0^2/(s + w0)^2``.

    State-variable form ``y' = v``, ``v' = w0^2 (u - y) - 2 w0 v``, discretized exactly
    for a zero-order-hold input over ``dt_s`` by ``discretize.zoh`` once at start-up
    (stable for any dt, unity DC gain); each tick is then four multiply-adds on floats.

    Read at mid-tick: ``mid`` = (y_k + y_{k-1})/2 and ``slope`` = (y_k - y_{k-1})/dt, the
    filtered derivative (a band-limited differentiator ``H(z) (1 - z^-1)/dt``: no raw
    difference of quantized samples). Why mid-tick and not the derivative state v: a
    speed and the torques driving it obey, sample by sample,
    ``J (w_k - w_{k-1})/dt = (T_k + T_{k-1})/2`` (exact for piecewise linear torque); one
    linear filter applied to every sequence keeps that identity, so ``J slope(w)`` and
    ``mid(T)`` agree exactly. The state v sampled at the ticks does not (it under-reads a
    ramping acceleration by about a^2/12, 2.5 % of dT_e on a slipping engagement).
    """

    __slots__ = ("y", "y_prev", "v", "_p11", "_p12", "_p21", "_p22", "_g1", "_g2", "_inv_dt")

    def __init__(self, w0_rad_s: float, dt_s: float) -> None:
        w0_sq = w0_rad_s * w0_rad_s
        phi, gamma = zoh(np.array([[0.0, 1.0], [-w0_sq, -2.0 * w0_rad_s]]),
                         np.array([[0.0], [w0_sq]]), dt_s)
        self._p11, self._p12 = float(phi[0, 0]), float(phi[0, 1])
        self._p21, self._p22 = float(phi[1, 0]), float(phi[1, 1])
        self._g1, self._g2 = float(gamma[0, 0]), float(gamma[1, 0])
        self._inv_dt = 1.0 / dt_s
        self.y = self.y_prev = self.v = 0.0

    def reset(self, u: float) -> None:
        """Start at rest on ``u`` (first sample, or after missing data)."""
        self.y = self.y_prev = u
        self.v = 0.0

    def update(self, u: float) -> None:
        """One tick with input ``u`` held over it: x <- Ad x + Bd u."""
        y = self.y
        v = self.v
        self.y_prev = y
        self.y = self._p11 * y + self._p12 * v + self._g1 * u
        self.v = self._p21 * y + self._p22 * v + self._g2 * u

    @property
    def mid(self) -> float:
        """Filtered value at mid-tick, (y_k + y_{k-1})/2."""
        return 0.5 * (self.y + self.y_prev)

    @property
    def slope(self) -> float:
        """Filtered derivative at mid-tick, (y_k - y_{k-1})/dt."""
        return (self.y - self.y_prev) * self._inv_dt


# Period tracker states.
_IDLE = 0      # waiting for the condition
_ACTIVE = 1    # inside a period
_BLOCKED = 2   # cut (too long): waiting for the condition to end before a new period


class _Period:
    """Book-keeping of one kind of application period (scalar slots, reused)."""

    __slots__ = ("kind", "state", "t_start_s", "n_ticks", "gear", "ratio", "reason",
                 "T_e_nom0_nm", "T_m0_nm", "inertia0_nm", "w_rel0_rad_s", "twist_rad")

    def __init__(self, kind: str) -> None:
        self.kind = kind
        self.state = _IDLE
        self.t_start_s = 0.0
        self.n_ticks = 0
        self.gear = 0
        self.ratio = 1.0
        self.reason = ACCEPTED
        self.T_e_nom0_nm = 0.0
        self.T_m0_nm = 0.0
        self.inertia0_nm = 0.0
        self.w_rel0_rad_s = 0.0
        self.twist_rad = 0.0


class NetTorqueEstimator:
    """Learns the torque constant over application periods; ``step`` returns the l to use.

    ``NetTorqueEstimator(params, driveline, dt_s, l_hat, l_avg, n_periods)``: the learned
    values are passed in (restored state), clamped to ``[l_min, l_max]``; non-finite ones
    fall back to 1. Attributes after each step: ``l_hat``, ``l_avg``, ``n_periods``
    (accepted periods), ``n_discarded`` (reason -> count), ``last_period``
    (``PeriodRecord`` or None), ``est_eng_torque_nm`` (``l * T_e_nom``, NaN when T_e_nom
    is missing), ``active`` (a period is open). ``step`` never raises.
    """

    def __init__(self, params: NetTorqueParams, driveline: DrivelineParams, dt_s: float,
                 l_hat: float = 1.0, l_avg: float = 1.0, n_periods: int = 0) -> None:
        require(math.isfinite(dt_s) and dt_s > 0.0, f"dt_s must be finite and > 0, got {dt_s}")
        self.params = params
        self.driveline = driveline
        self.dt_s = dt_s
        self.l_hat = self._project(l_hat)
        self.l_avg = self._project(l_avg)
        self.n_periods = n_periods if isinstance(n_periods, int) and n_periods > 0 else 0
        self.n_discarded: dict[str, int] = {r: 0 for r in DISCARD_REASONS}
        self.last_period: PeriodRecord | None = None
        self.est_eng_torque_nm = math.nan

        p = params
        self._use_avg = p.observer_uses == "averaged"
        self._periods = tuple(_Period(k) for k in ("period1", "period2")
                              if p.period in (k, "both"))
        self._need_piston = p.period != "period2"
        self._settle_ticks = ticks_covering(p.filter_settle_s, dt_s)
        self._p1_max_ticks = ticks_covering(p.period1_max_s, dt_s)
        self._speed_step_max = p.speed_step_max_rad_s2 * dt_s
        # i_t i_f per gear, index = gear - 1
        self._overall_ratios = tuple(i_t * driveline.final_drive_ratio
                                     for i_t in driveline.gear_ratios)
        w0 = 2.0 * math.pi * p.deriv_filter_hz
        self._f_we = FilteredSignal(w0, dt_s)
        self._f_wm = FilteredSignal(w0, dt_s)
        self._f_ws = FilteredSignal(w0, dt_s)  # w_s, the shaft input speed of N10
        self._f_ww = FilteredSignal(w0, dt_s)
        self._f_tm = FilteredSignal(w0, dt_s)
        self._f_te = FilteredSignal(w0, dt_s)
        self._valid_ticks = 0        # consecutive valid samples (filters run on them)
        self._gear_prev = 0          # 0: none / unknown
        self._gear_hold_ticks = 0    # t_s in ticks
        self._prev_w_e = self._prev_w_m = self._prev_w_t = self._prev_w_w = 0.0  # last valid
        self._outliers_in_row = 0    # consecutive periods discarded as outliers

    @property
    def torque_constant(self) -> float:
        """The l the observer uses: l_avg ("averaged") or l_hat ("instantaneous")."""
        return self.l_avg if self._use_avg else self.l_hat

    @property
    def active(self) -> bool:
        """True while an application period is open."""
        return any(pr.state == _ACTIVE for pr in self._periods)

    @property
    def gear_hold_s(self) -> float:
        """t_s of N22: time the current gear has been held (0 with no valid gear)."""
        return self._gear_hold_ticks * self.dt_s

    def _project(self, value: float) -> float:
        """Projection onto [l_min, l_max]; a non-finite value becomes 1 (nominal)."""
        if not math.isfinite(value):
            value = 1.0
        return min(max(value, self.params.l_min), self.params.l_max)

    # ------------------------------------------------------------------ tick
    def step(self, inp: TickInputs) -> float:
        """One tick: sample checks, filters, gear holding time, periods; returns l."""
        p = self.params
        w_e = inp.eng_speed_rad_s
        w_m = inp.mot_speed_rad_s
        w_t = inp.trans_in_speed_rad_s
        w_w = inp.wheel_speed_rad_s
        T_m = inp.mot_torque_nm
        T_e_nom = inp.eng_torque_nom_nm
        gear_raw = inp.gear
        shift = inp.shift_active
        d_a = inp.piston_pos_mm

        l_used = self.l_avg if self._use_avg else self.l_hat   # torque_constant
        self.est_eng_torque_nm = l_used * T_e_nom if math.isfinite(T_e_nom) else math.nan

        # sample checks: the shell says valid, finite, in range, no impossible speed step
        # (abs() of NaN compares False, so "abs(x) <= max" also rejects NaN)
        vmax = p.speed_abs_max_rad_s
        tmax = p.torque_abs_max_nm
        step_max = self._speed_step_max
        if (inp.measurements_valid and math.isfinite(gear_raw) and math.isfinite(shift)
                and (math.isfinite(d_a) or not self._need_piston)
                and abs(w_e) <= vmax and abs(w_m) <= vmax and abs(w_t) <= vmax and abs(w_w) <= vmax
                and abs(T_m) <= tmax and abs(T_e_nom) <= tmax
                and (self._valid_ticks == 0
                     or (abs(w_e - self._prev_w_e) <= step_max and abs(w_m - self._prev_w_m) <= step_max
                         and abs(w_t - self._prev_w_t) <= step_max and abs(w_w - self._prev_w_w) <= step_max))):
            valid = True
            # w_s = (1 - k_m) w_t + k_m w_m: one shaft, two sensors (module doc)
            w_s = w_t + p.w_m_weight * (w_m - w_t)
            if self._valid_ticks == 0:
                self._f_we.reset(w_e)
                self._f_wm.reset(w_m)
                self._f_ws.reset(w_s)
                self._f_ww.reset(w_w)
                self._f_tm.reset(T_m)
                self._f_te.reset(T_e_nom)
            else:
                self._f_we.update(w_e)
                self._f_wm.update(w_m)
                self._f_ws.update(w_s)
                self._f_ww.update(w_w)
                self._f_tm.update(T_m)
                self._f_te.update(T_e_nom)
            self._valid_ticks += 1
            self._prev_w_e = w_e
            self._prev_w_m = w_m
            self._prev_w_t = w_t
            self._prev_w_w = w_w
            gear = self._table_gear(gear_raw, shift)
        else:
            valid = False
            self._valid_ticks = 0
            gear = 0
        if gear != 0 and gear == self._gear_prev:
            self._gear_hold_ticks += 1
        else:
            self._gear_hold_ticks = 0
        self._gear_prev = gear

        for pr in self._periods:
            if not valid:
                # Condition unknown: an open period stays open, spoiled; nothing starts.
                if pr.state == _ACTIVE:
                    self._spoil(pr, "invalid_data")
                    self._advance(pr, inp.t_s, True, 0, gear_raw, shift)
                continue
            if pr.kind == "period1":
                # N21: L1 < d_a < L2
                cond = p.L1_mm < d_a < p.L2_mm
            else:
                # N22: T_e > a, w_w > b, g_lo < t_s < g_hi
                t_s = self._gear_hold_ticks * self.dt_s
                cond = (l_used * T_e_nom > p.p2_torque_min_nm
                        and w_w > p.p2_wheel_speed_min_rad_s
                        and p.p2_gear_hold_min_s < t_s < p.p2_gear_hold_max_s)
            if pr.state == _IDLE:
                if cond:
                    self._start(pr, inp.t_s, gear, gear_raw, shift)
            elif pr.state == _ACTIVE:
                self._advance(pr, inp.t_s, cond, gear, gear_raw, shift)
            elif not cond:
                pr.state = _IDLE
            if pr.kind == "period1" and pr.state == _ACTIVE and not w_w > p.p1_wheel_speed_min_rad_s:
                self._spoil(pr, "standstill")
        return l_used

    # ------------------------------------------------------------- samples
    def _table_gear(self, gear_raw: float, shift: float) -> int:
        """The locked table gear 1..n, or 0 (neutral, between gears, shifting, unknown)."""
        if shift >= 0.5:
            return 0
        g = int(gear_raw)
        if g != gear_raw or not 1 <= g <= len(self._overall_ratios):
            return 0
        return g

    @staticmethod
    def _gear_reason(gear_t0: int, gear: int, gear_raw: float, shift: float) -> str | None:
        """Why this sample's transmission state spoils a period begun in ``gear_t0``, or None."""
        if shift >= 0.5 or gear_raw == GEAR_BETWEEN:
            return "shift"
        if gear == 0:
            return "no_gear"
        if gear != gear_t0:
            return "gear_change"
        return None

    # ------------------------------------------------------------- periods
    def _w_rel(self, ratio: float) -> float:
        """Filtered output shaft twist rate at the wheel, w_s/(i_t i_f) - w_w, at mid-tick."""
        return self._f_ws.mid / ratio - self._f_ww.mid

    def _inertia_nm(self) -> float:
        """J_e dw_e + J_mc dw_m (N7) at mid-tick, from the filtered derivatives."""
        d = self.driveline
        return d.J_e_kgm2 * self._f_we.slope + d.J_mc_kgm2 * self._f_wm.slope

    @staticmethod
    def _spoil(pr: _Period, reason: str) -> None:
        """Mark the open period discarded; the first reason found is the one reported."""
        if pr.reason == ACCEPTED:
            pr.reason = reason

    def _start(self, pr: _Period, t_s: float, gear: int, gear_raw: float, shift: float) -> None:
        """t0: snapshot the filtered signals and restart the shaft integral (N10)."""
        pr.state = _ACTIVE
        pr.t_start_s = t_s
        pr.n_ticks = 0
        pr.reason = ACCEPTED
        pr.twist_rad = 0.0
        pr.gear = gear
        pr.ratio = self._overall_ratios[gear - 1] if gear else 1.0
        reason = self._gear_reason(gear, gear, gear_raw, shift)
        if reason is not None:
            self._spoil(pr, reason)
        if self._valid_ticks < self._settle_ticks or self._gear_hold_ticks < self._settle_ticks:
            self._spoil(pr, "unsettled")
        pr.T_e_nom0_nm = self._f_te.mid
        pr.T_m0_nm = self._f_tm.mid
        pr.inertia0_nm = self._inertia_nm()
        pr.w_rel0_rad_s = self._w_rel(pr.ratio)

    def _advance(self, pr: _Period, t_s: float, cond: bool, gear: int, gear_raw: float,
                 shift: float) -> None:
        """One tick inside a period: checks, shaft integral, end or cut."""
        if pr.reason == ACCEPTED:
            reason = self._gear_reason(pr.gear, gear, gear_raw, shift)
            if reason is not None:
                self._spoil(pr, reason)
            else:
                # N10, integral restarted at t0: mid-tick to mid-tick is the midpoint rule
                # on the filtered twist rate of the previous tick
                pr.twist_rad += (self._f_ws.y_prev / pr.ratio - self._f_ww.y_prev) * self.dt_s
        pr.n_ticks += 1
        if pr.kind == "period1" and pr.n_ticks > self._p1_max_ticks:
            self._spoil(pr, "too_long")
            self._close(pr, t_s)
            pr.state = _BLOCKED
        elif not cond:
            self._close(pr, t_s)
            pr.state = _IDLE

    def _close(self, pr: _Period, t_s: float) -> None:
        """t1: backward change (N10, N11 corrected), gates, adaptation (N15-N16)."""
        p = self.params
        d = self.driveline
        dT_nom = dT_back = math.nan
        if pr.reason == ACCEPTED:
            # dT_e_nom = T_e_nom(t1) - T_e_nom(t0)
            dT_nom = self._f_te.mid - pr.T_e_nom0_nm
            # N10: dT_o = b_o d(w_rel) + k_o integral_{t0}^{t1} w_rel dt
            dT_o = (d.b_o_nm_s_per_rad * (self._w_rel(pr.ratio) - pr.w_rel0_rad_s)
                    + d.k_o_nm_per_rad * pr.twist_rad)
            # N11 (sign corrected from N7): dT_e = dT_o/(i_t i_f) - dT_m + d(J_e dw_e + J_mc dw_m)
            dT_back = (dT_o / pr.ratio - (self._f_tm.mid - pr.T_m0_nm)
                       + (self._inertia_nm() - pr.inertia0_nm))
            abs_nom = abs(dT_nom)
            if not abs_nom > p.dT_nom_min_nm:
                pr.reason = "small_change"
            else:
                # this period's own torque constant l_k (N12 with the backward change)
                l_period = abs(dT_back) / abs_nom
                if (dT_back * dT_nom <= 0.0 or l_period < p.l_min / p.ratio_gate
                        or l_period > p.l_max * p.ratio_gate):
                    pr.reason = "implausible"
                elif self._outlier(l_period):
                    pr.reason = "outlier"
                else:
                    self._adapt(dT_nom, dT_back, l_period)
        accepted = pr.reason == ACCEPTED
        if not accepted:
            self.n_discarded[pr.reason] += 1
        self.last_period = PeriodRecord(pr.kind, pr.t_start_s, t_s, pr.gear, dT_nom, dT_back,
                                        accepted, pr.reason)

    def _outlier(self, l_period: float) -> bool:
        """|l_k - l_avg| > outlier_rel l_avg once the average is established (module doc)."""
        p = self.params
        if (self.n_periods < p.outlier_min_periods
                or abs(l_period - self.l_avg) <= p.outlier_rel * self.l_avg):
            self._outliers_in_row = 0
            return False
        if self._outliers_in_row >= p.outlier_max_in_row:
            return False            # a long run: the average is stale, learn again
        self._outliers_in_row += 1
        return True

    def _adapt(self, dT_nom: float, dT_back: float, l_period: float) -> None:
        """Normalized gradient on the torque constant, projection, long-horizon average."""
        p = self.params
        abs_nom = abs(dT_nom)
        # N15: eps = |dT_e_back| - l_hat |dT_e_nom|
        eps = abs(dT_back) - self.l_hat * abs_nom
        # N16 (discrete, normalized): l_hat <- l_hat + mu |dT_e_nom| eps / (nu + dT_e_nom^2)
        l_new = self.l_hat + p.mu * abs_nom * eps / (p.nu_nm2 + dT_nom * dT_nom)
        # projection onto [l_min, l_max]
        self.l_hat = min(max(l_new, p.l_min), p.l_max)
        self.n_periods += 1
        # long-horizon average (N, section 3): this period's torque constant (N15 with
        # eps = 0), projected, into a running mean that turns exponential after avg_periods
        l_k = min(max(l_period, p.l_min), p.l_max)
        self.l_avg += (l_k - self.l_avg) / min(self.n_periods, p.avg_periods)

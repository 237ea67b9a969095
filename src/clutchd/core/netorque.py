"""Engine net torque compensation: the torque constant l (N paper, N7-N22; method.md 5).

The engine ECU's nominal (forward-model) net torque T_e_nom is off by a slowly varying
factor; clutchd learns the torque constant l with ``T_e = l * T_e_nom`` (N12) from the
*change* of the engine net torque over short application periods, estimated backward
from the output-shaft compliance model (N7, N10, N11), and from open-clutch engine
windows (the engine alone, module doc below), and hands ``l * T_e_nom`` to the clutch
torque observer (method.md 1): the two papers chain.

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
    l_k       (per period)                -          dT_e_back/dT_e_nom of one period
    L1, L2    L1_mm, L2_mm                mm         period 1 piston window (N21)
    a, b      p2_torque_min_nm, p2_wh...  Nm, rad/s  period 2 torque/wheel speed (N22)
    g_lo,g_hi p2_gear_hold_min/max_s      s          period 2 gear holding window (N22)
    t_s       gear_hold_s                 s          time since the gear last changed
    w0        2 pi deriv_filter_hz        rad/s      corner of the signal filter
    b_d       drag_nm_s_rad               Nm s/rad   viscous drag of the open pack
    x, y      (per window sample)         Nm         mid(T_e_nom); J_e dw_e/dt + b_d (w_e - w_m)
    z         (per window sample)         Nm/s       slope(T_e_nom), for the lag
    l_j, b_j  WindowRecord.l, .offset_nm  -, Nm      one window's fitted slope and intercept
    tau_j     WindowRecord.lag_s          s          T_e_nom's lag behind the speeds, fitted
    l_w, I_w  l_win, info_win             -          the windows' estimate and its information
    lambda_w  win_forgetting              -          the windows' forgetting factor, per window
    I_p       info_periods                -          the periods' information
    ========  ==========================  =========  ===================================

The paper's alpha, beta, gamma, delta of N22 are called a, b, g_lo, g_hi here because
alpha and beta are the TPTM's slope and shift in clutchd; the paper's nomenclature gives
gamma and delta in "mm", a typo for seconds (they bound a holding time). Information is
the inverse variance of an estimate of l (l is dimensionless, so is I).

Departures from the printed paper, and why

* N11 prints ``dT_e = dT_o/(i_t i_f) - d(T_m + J_e dw_e + J_mc dw_m)``. Summing N1 and N5
  gives N7 with ``+J_e dw_e + J_mc dw_m``; the printed inertia terms have the wrong
  sign. clutchd uses ``dT_e = dT_o/(i_t i_f) - dT_m + J_e d(dw_e) + J_mc d(dw_m)``.
* N10 integrates the twist rate from 0: the shaft angle then drifts without bound. Only
  changes are needed, so the integral is restarted at the start t0 of each period.
* N15 rectifies: ``eps = |dT_e_back| - l_hat |dT_e_nom|`` (and clutchd discarded a period
  whose backward change had the other sign than the nominal one). clutchd uses
  ``eps = sign(dT_e_nom) dT_e_back - l_hat |dT_e_nom|`` and keeps such periods (they
  pass the same symmetric gates as any other). Why: dT_e_back carries the
  noise of N10's twist integral, which random-walks where the speed noise is white
  (about 20-30 Nm at the engine over one second in 3rd-4th gear); |.| folds the noise's
  negative half up, and discarding the opposite-sign periods truncates it, both an
  upward bias that grows as the torque change shrinks towards the noise: on periods of
  16.7 Nm true change (dT_e_nom 25 Nm at c = 1.5) with 20 Nm of noise the rectified
  mean of l_k is 1.30 l, with the opposite signs discarded 1.47 l, the signed one l
  within 0.6 % (tests/core/test_netorque.py): where the speed noise is white, c = 1.5
  (more small changes pass dT_nom_min_nm) ended further off than c = 0.7. On the drive
  scenario (angle sensors: no period changes sign, none is cut by a gate) period 1 alone
  gives the figures of before to the third decimal (seeds 0-2, 600 s). For the
  same reason l_k = dT_e_back/dT_e_nom is signed, the plausibility gate is symmetric
  about the running average (``|l_k - l_avg| > l_gate_width``, no longer the absolute
  ``[l_min/gate, l_max*gate]``, which cut the low side at l_min/2 and the high side at
  2 l_max), and l_avg, not each l_k, is projected onto [l_min, l_max] (clipping each l_k
  at l_min would bias the same way). ``l_gate_width >= l_max - l_min``: no l inside the
  bounds can be locked out, wherever the average stands.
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
  False, out of range, a speed step no vehicle can make; for period 1 also the piston
  position missing), the gear is not a table gear or changes, a shift is active, it
  began before the filters settled after missing data or a gear change, period 1 lasts
  longer than ``period1_max_s`` or sees the wheel speed at or below
  ``p1_wheel_speed_min_rad_s`` (standstill: the brakes hold the shaft and the wheel
  speed sensors drop out; an engine clutch slipping there, or an actuator dropping out
  and grabbing again, is not the paper's engagement), ``|dT_e_nom|`` is not above
  ``dT_nom_min_nm``, the measured ratio is implausible (``|l_k - l_avg| >
  l_gate_width``), or it is an outlier: once ``outlier_min_periods`` periods are
  averaged, ``|l_k - l_avg| > outlier_rel * l_avg``. A run of ``outlier_max_in_row``
  outliers means the average is stale (a changed engine or ECU): from then on periods
  are learned from again until one agrees with the average, so the gate cannot lock l
  out. The gate is for gross errors (a glitching ECU or sensor), not noise: one period's
  l_k scatters by about 25 % rms on the virtual vehicle's drive cycle, so the default
  0.75 sits at 3 sigma; a narrower gate cuts into that scatter and drags l_avg towards
  its early value.
* Long-horizon average (N, section 3: "the torque constant should be averaged over a long
  period of time ... while the estimated and nominal engine net torque data are
  accumulated"): each accepted period measures its own torque constant
  ``l_k = dT_e_back/dT_e_nom`` (N15 with eps = 0), and
  ``l_avg += (l_k - l_avg) / min(n_periods, avg_periods)``, projected onto the bounds:
  a running mean that turns into an exponential average over ``avg_periods`` periods,
  restorable from (l_avg, n_periods). Averaging l_k rather than l_hat keeps l_hat's
  start-up transient out of the average. ``observer_uses`` says which of l_hat
  ("instantaneous") or l_avg ("averaged", default) is the periods' estimate
  (``l_periods``).
* Period 2's torque condition ``T_e > a`` uses the compensated torque ``l * T_e_nom``
  (the paper's T_e), with the l the observer uses.
* Open-clutch engine windows (a third kind beside N21/N22, method.md 5's change-based
  idea on the engine alone; the papers have none). With the engine clutch open and the
  engine running, N1 with the open pack's drag is
  ``J_e dw_e/dt + b_d (w_e - w_m) = T_e = l T_e_nom + b``: nothing unknown but l and the
  map's offset b, no shaft, no gear, no motor torque. Every engine start's run-up (the
  speed controller's torque rising and falling as it catches the motor) and every
  fuel-cut run-down after a release is such a window. A window is a maximal run of
  valid ticks with an open request (request valid), the clutch open (``d_a < L1``, or,
  with the piston position missing, the measured pressure below ``win_press_max_bar``)
  and ``w_e > win_eng_speed_min_rad_s`` (above firing: the starter is off), its samples
  counted once that has held ``filter_settle_s`` (the filters' memory of the cranking,
  when the starter's torque broke the relation, is then below 1e-3), cut at
  ``win_max_s`` into several. Each sample is ``x = mid(T_e_nom)``, ``z = slope(T_e_nom)``,
  ``y = J_e slope(w_e) + b_d (mid(w_e) - mid(w_m))``, the same filtered signals at the
  same instant as the periods (like for like: H cancels); per window an ordinary least
  squares fit of ``y = l_j x + m_j z + b_j`` (``lagged_line_fit``, from running sums:
  nothing stored per tick), the intercept absorbing the map's offset. The z term is a
  lag: the parser moves the speeds to the tick instant and holds the torque of the same
  frame (bus/dbcmap.py), so T_e_nom reaches the tick ``tau_j = m_j/l_j`` older than w_e
  (6.3 +- 2.9 ms on the drive); fitted without it, l_j comes out 1.1 % low on the drive
  (run-ups: the torque rises and falls within 0.5 s) and moves by 2.5 % per tick of
  misalignment. Its variance ``s^2 C_zz/det``, from the residuals, assumes white
  residuals; they are H's output, which carries about one independent value per ``4/w0``
  s (white noise through H: ``(integral h)^2 / integral h^2 = 4/w0``), so it is scaled
  by ``4/(w0 dt)`` (12.7 ticks at 5 Hz, 10 ms) and floored at ``win_l_sd_min`` (the
  map's relative error, J_e, the drag model: none of them is in the residuals). A
  window is discarded (and counted) with fewer than ``win_min_samples`` samples or a
  standard deviation of x not above ``win_spread_min_nm`` (the virtual engine reports
  0 Nm with the fuel off, so its fuel-cut run-downs spread 0.0-0.3 Nm; its run-ups
  5.0-5.6 Nm at c = 0.7), and is implausible without a fit (x and z collinear: a pure
  ramp of T_e_nom) or with ``|l_j - l_w| > l_gate_width``, ``|b_j| >
  win_intercept_max_nm`` or ``|tau_j| > win_lag_max_s``. Accepted windows are combined
  by their information, a scalar recursive least squares over windows
  (``information_update``): ``I_w <- lambda_w I_w + I_j``, ``l_w += (I_j/I_w)(l_j -
  l_w)``, then I_w bounded above by ``win_info_max`` (below it is bounded by the newest
  window's own, since it forgets only when a window comes) and l_w projected onto
  [l_min, l_max]. (l_w, I_w, n_windows) are learned values. The papers' period 1 sees
  the engine torque through the shaft, the motor and both inertias; a window sees it
  through J_e alone, so J_e's error enters l_w one to one (l_w measures l J_e/J_e,true:
  drive-hard's vehicles 0-2, J_e drawn +-5 %, give l_j c 1.014-1.022, 0.964-0.967,
  1.045-1.050 for J_e/J_e,true 1.016, 0.960, 1.050). Drive scenario, 600 s, seed
  0, c = 0.7 and 1.5: 18 windows accepted (two engine starts per 63 s cycle), l_j c
  0.98-1.02, following the engine map's 2 % relative error (173 s period,
  sim/engine.py) within 0.3 % rms (mean +0.2 %); l_w c 1.005 / 1.004 at the end.
* Neutral windows (a fourth kind, not in the papers). With the transmission in neutral
  (GearActual 0: its clutch open) engine, engine clutch and motor are free of the wheels,
  and N1 plus the motor's balance ``J_m dw_m/dt = T_ec + T_m`` give, whatever the engine
  clutch does, ``J_e dw_e/dt + J_m dw_m/dt - T_m = l T_e_nom + b``: the clutch torque
  cancels, and the motor's torque, known to about 1 Nm (its offset goes into b), measures
  the engine's through both inertias. Idle slip engagements in neutral (the vehicle held)
  are such windows: the engine's speed controller answers the clutch's load, so T_e_nom
  spreads over tens of Nm where no period of the papers can run. A window is a maximal run
  of valid ticks with GearActual 0, no shift, a valid request that is not open (an open
  clutch is the windows' kind above, whose samples these would repeat) and the engine
  firing; samples, fit, gates and information are the windows' (``y = J_e slope(w_e) + J_m
  slope(w_m) - mid(T_m)``), into the same (l_w, I_w). What it leans on: J_m, and the
  motor's torque gain (a gain error g of the MCU moves l by about g - 1, since T_m is
  about -T_e while slipping).
* The torque constant handed on (``torque_constant``, ``step``) is the information-
  weighted mean of the kinds that run (``periods``): the periods' estimate l_periods with
  ``I_p = n_eff / (period_l_sd_rel l_periods)^2``, n_eff = min(n_periods, avg_periods)
  for l_avg (a mean of that many periods), min(n_periods, (2 - mu)/mu) for l_hat (the
  normalized gradient's stationary variance is mu/(2 - mu) of one period's), and the
  windows' (l_w, I_w). With no information from either it is l_periods (as before); with
  only the periods configured it is exactly their estimate. One period's l_k scatters
  by 5-16 % on the drive (``period_l_sd_rel`` 0.08), one window's l_j (its standard
  error) by 1-3 %: a window weighs as much as 10-60 periods, and once both have run a
  while the handed-on l is about 94 % the windows'.

numpy is used once, at construction (``discretize.zoh``); per tick the estimator does
scalar math on floats, allocating nothing but a ``PeriodRecord`` or ``WindowRecord``
when a period or window closes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from clutchd.core.discretize import ticks_covering, zoh
from clutchd.params import param, require, table
from clutchd.core.types import GEAR_NEUTRAL, MODE_REQ_OPEN, TickInputs

# GearActual on the bus: 15 = between gears (bus.md, TCU_1).
GEAR_BETWEEN = 15

# The kinds of application period (NetTorqueParams.periods).
PERIOD1 = "period1"      # N21: the engine clutch engaging or disengaging
PERIOD2 = "period2"      # N22: a held gear with the engine pulling
WINDOWS = "windows"      # open-clutch engine windows (module doc)
NEUTRAL = "neutral"      # neutral windows: engine and motor free together (module doc)
KINDS: tuple[str, ...] = (PERIOD1, PERIOD2, WINDOWS, NEUTRAL)
WINDOW_KINDS: tuple[str, ...] = (WINDOWS, NEUTRAL)
Kind = Literal["period1", "period2", "windows", "neutral"]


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
    """Application periods, open-clutch windows and the torque constant (N11-N22, method.md 5)."""

    periods: tuple[Kind, ...] = table(
        (PERIOD1, WINDOWS, NEUTRAL),
        doc="kinds learned from: period1 (N21), period2 (N22), windows (open-clutch engine windows), "
            "neutral (the transmission in neutral, the clutch not open)")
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
    l_min: float = param(0.5, 0.01, 10.0, "-", "lower bound of every estimate of l")
    l_max: float = param(2.0, 0.01, 10.0, "-", "upper bound of every estimate of l")
    l_gate_width: float = param(
        2.0, 0.0, 100.0, "-",
        "a period (window) whose own l is farther than this from l_avg (l_win) is implausible; "
        "at least l_max - l_min")
    avg_periods: int = param(20, 1, 100000, "periods", "horizon of the long-horizon average l_avg")
    outlier_rel: float = param(0.75, 0.0, 100.0, "-",
                               "a period with |l_k - l_avg| above this times l_avg is an outlier")
    outlier_min_periods: int = param(10, 0, 100000, "periods",
                                     "the outlier gate acts once this many periods are averaged")
    outlier_max_in_row: int = param(5, 1, 100000, "periods",
                                    "after this many outliers in a row the average is stale: "
                                    "periods are learned from again until one agrees with it")
    observer_uses: Literal["instantaneous", "averaged"] = param(
        "averaged", doc="the periods' estimate l_periods: l_hat or l_avg")
    period_l_sd_rel: float = param(0.08, 1e-4, 10.0, "-",
                                   "scatter of one period's l_k relative to l: the periods' "
                                   "information is n_eff / (this * l_periods)^2")
    w_m_weight: float = param(0.0, 0.0, 1.0, "-",
                              "share k_m of the motor speed in the shaft input speed of N10, "
                              "w_s = (1 - k_m) w_t + k_m w_m (transmission clutch locked; "
                              "0: N10 as printed, see the module doc)")
    win_eng_speed_min_rad_s: float = param(62.8, 0.0, None, "rad/s",
                                           "windows: engine speed above this (600 rpm: firing, "
                                           "the starter off)")
    win_press_max_bar: float = param(0.5, 0.0, 100.0, "bar",
                                     "windows: with the piston position missing the clutch is open "
                                     "below this measured pressure (nominal touch point 1.0 bar)")
    win_max_s: float = param(3.0, 0.05, 60.0, "s", "a longer window is cut into several")
    win_min_samples: int = param(30, 3, 100000, "ticks", "a window with fewer samples is discarded")
    win_spread_min_nm: float = param(3.0, 0.0, 1000.0, "Nm",
                                     "a window whose filtered T_e_nom has a standard deviation not "
                                     "above this is discarded")
    win_intercept_max_nm: float = param(30.0, 0.0, 1000.0, "Nm",
                                        "a window whose fitted offset b is larger is implausible")
    win_lag_max_s: float = param(0.05, 0.0, 10.0, "s",
                                 "a window whose fitted lag of T_e_nom is larger is implausible")
    win_l_sd_min: float = param(0.01, 1e-6, 10.0, "-",
                                "floor of one window's standard error of l (errors its residuals "
                                "do not show)")
    win_forgetting: float = param(0.98, 0.5, 1.0, "-",
                                  "forgetting factor of the windows' information, per window")
    win_info_max: float = param(1e6, 1.0, 1e12, "-", "upper bound of the windows' information")
    deriv_filter_hz: float = param(5.0, 0.1, 100.0, "Hz",
                                   "w0/(2 pi) of the w0^2/(s+w0)^2 filter on every signal")
    filter_settle_s: float = param(0.3, 0.0, 10.0, "s",
                                   "valid data and gear hold needed before a period may start, a "
                                   "window's condition held before its samples count")
    speed_abs_max_rad_s: float = param(1500.0, 1.0, None, "rad/s", "larger |speed| is garbage")
    speed_step_max_rad_s2: float = param(3000.0, 1.0, None, "rad/s^2",
                                         "larger tick-to-tick speed change is garbage")
    torque_abs_max_nm: float = param(1000.0, 1.0, None, "Nm", "larger |torque| is garbage")

    def __post_init__(self) -> None:
        require(all(k in KINDS for k in self.periods) and len(set(self.periods)) == len(self.periods),
                f"periods: each of {', '.join(KINDS)} at most once, got {list(self.periods)!r}")
        require(self.observer_uses in ("instantaneous", "averaged"),
                f"observer_uses: must be instantaneous or averaged, got {self.observer_uses!r}")
        require(self.L1_mm < self.L2_mm, f"L1_mm ({self.L1_mm}) must be < L2_mm ({self.L2_mm})")
        require(self.p2_gear_hold_min_s < self.p2_gear_hold_max_s,
                "p2_gear_hold_min_s must be < p2_gear_hold_max_s")
        require(0.0 < self.mu < 2.0, f"mu: must satisfy 0 < mu < 2, got {self.mu}")
        require(self.l_min < self.l_max, f"l_min ({self.l_min}) must be < l_max ({self.l_max})")
        require(self.l_gate_width >= self.l_max - self.l_min,
                f"l_gate_width ({self.l_gate_width}) must be >= l_max - l_min "
                f"({self.l_max - self.l_min}): else a true l within the bounds can be locked out")


@dataclass(frozen=True)
class PeriodRecord:
    """One closed application period, accepted or discarded."""

    kind: str            # PERIOD1 | PERIOD2
    t_start_s: float     # t0: first tick inside the period
    t_end_s: float       # t1: first tick outside it (or where it was cut)
    gear: int            # gear at t0, 0 when none
    dT_e_nom_nm: float   # filtered T_e_nom(t1) - T_e_nom(t0); NaN when not computed
    dT_e_back_nm: float  # backward estimate of the change (N11 corrected); NaN when not computed
    accepted: bool
    reason: str          # "accepted" or one of DISCARD_REASONS


@dataclass(frozen=True)
class WindowRecord:
    """One closed window (open-clutch or neutral), accepted or discarded."""

    kind: str            # WINDOWS | NEUTRAL
    t_start_s: float     # first sample
    t_end_s: float       # last sample
    n_samples: int
    spread_nm: float     # standard deviation of the filtered T_e_nom; NaN when not computed
    l: float             # fitted slope l_j; NaN when not computed
    offset_nm: float     # fitted intercept b_j (the map's offset); NaN when not computed
    lag_s: float         # fitted lag tau_j: T_e_nom this much older than the speeds; NaN when not computed
    l_sd: float          # its standard error (scaled, floored); NaN when not computed
    accepted: bool
    reason: str          # "accepted" or one of WINDOW_DISCARD_REASONS


DISCARD_REASONS: tuple[str, ...] = (
    "invalid_data",   # a sample inside was missing, non-finite, out of range or a jump
    "unsettled",      # began within filter_settle_s of missing data or a gear change
    "no_gear",        # neutral or a gear outside the ratio table
    "shift",          # shift active or "between gears" inside
    "gear_change",    # the gear differs from the one at t0
    "too_long",       # period 1 longer than period1_max_s
    "standstill",     # period 1 with the wheel speed at or below p1_wheel_speed_min_rad_s inside
    "small_change",   # |dT_e_nom| not above dT_nom_min_nm
    "implausible",    # l_k farther than l_gate_width from l_avg
    "outlier",        # l_k far from the running average l_avg
)
WINDOW_DISCARD_REASONS: tuple[str, ...] = (
    "few_samples",    # fewer than win_min_samples samples
    "no_spread",      # the filtered T_e_nom's standard deviation not above win_spread_min_nm
    "implausible",    # no fit, l_j farther than l_gate_width from l_win, |b_j| or |tau_j| above its bound
)
ACCEPTED = "accepted"


def lagged_line_fit(n: int, sx: float, sz: float, sy: float, sxx: float, sxz: float, szz: float,
                    sxy: float, szy: float, syy: float) -> tuple[float, float, float, float]:
    """Ordinary least squares ``y = l x + m z + b`` from the sums of n samples (x, z, y and their
    products, taken about any origin), z the derivative of x: ``l x + m z = l x(t + tau)`` to
    first order, ``tau = m/l`` (x tau older than y). Returns (l, m, b about that origin,
    variance of l for white residuals); NaN where x and z do not span two dimensions."""
    # centred sums: C_ab = S_ab - S_a S_b / n
    cxx = sxx - sx * sx / n
    cxz = sxz - sx * sz / n
    czz = szz - sz * sz / n
    cxy = sxy - sx * sy / n
    czy = szy - sz * sy / n
    cyy = syy - sy * sy / n
    det = cxx * czz - cxz * cxz
    if not det > 0.0:
        return math.nan, math.nan, math.nan, math.nan
    # normal equations [C_xx C_xz; C_xz C_zz] [l; m] = [C_xy; C_zy]
    slope = (czz * cxy - cxz * czy) / det
    m = (cxx * czy - cxz * cxy) / det
    # residual variance s^2 = (C_yy - l C_xy - m C_zy)/(n - 3); var(l) = s^2 C_zz / det
    s2 = max(cyy - slope * cxy - m * czy, 0.0) / (n - 3)
    return slope, m, (sy - slope * sx - m * sz) / n, s2 * czz / det


def information_update(l_est: float, info: float, l_new: float, info_new: float,
                       forgetting: float) -> tuple[float, float]:
    """Scalar recursive least squares over measurements of l (information form):
    ``I <- lambda I + I_j``, ``l <- l + (I_j / I)(l_j - l)``; bounds are the caller's."""
    info = forgetting * info + info_new
    return l_est + info_new / info * (l_new - l_est), info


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


class _Window:
    """The window of one kind being gathered: running least-squares sums (scalar slots, reused).

    x and y are summed about the window's first sample (x0, y0), so S_xx - S_x^2/n loses
    no digits to a large mean; z (a derivative) has none."""

    __slots__ = ("kind", "held_ticks", "n", "t_start_s", "t_last_s", "x0", "y0",
                 "sx", "sz", "sy", "sxx", "sxz", "szz", "sxy", "szy", "syy")

    def __init__(self, kind: str) -> None:
        self.kind = kind
        self.held_ticks = 0          # consecutive ticks the window's condition has held
        self.t_start_s = self.t_last_s = self.x0 = self.y0 = 0.0
        self.clear()

    def clear(self) -> None:
        """No samples (none open): the next one opens a window."""
        self.n = 0
        self.sx = self.sz = self.sy = self.sxx = self.sxz = self.szz = self.sxy = self.szy = self.syy = 0.0

    def add(self, t_s: float, x: float, z: float, y: float) -> None:
        if self.n == 0:
            self.t_start_s = t_s
            self.x0, self.y0 = x, y
        dx = x - self.x0
        dy = y - self.y0
        self.n += 1
        self.t_last_s = t_s
        self.sx += dx
        self.sz += z
        self.sy += dy
        self.sxx += dx * dx
        self.sxz += dx * z
        self.szz += z * z
        self.sxy += dx * dy
        self.szy += z * dy
        self.syy += dy * dy


class NetTorqueEstimator:
    """Learns the torque constant over application periods and open-clutch windows; ``step``
    returns the l to use.

    ``NetTorqueEstimator(params, driveline, dt_s, l_hat, l_avg, n_periods, l_win, info_win,
    n_windows, drag_nm_s_rad=b_d)``: the learned values are passed in (restored state),
    the estimates clamped to ``[l_min, l_max]`` (non-finite ones fall back to 1), the
    information to ``[0, win_info_max]``. Attributes after each step: ``l_hat``, ``l_avg``
    (the periods', module doc), ``n_periods`` (accepted periods, both period kinds),
    ``l_win``, ``info_win``, ``n_windows`` (the windows'), ``n_accepted`` (kind -> count
    since construction), ``n_discarded`` (kind -> reason -> count), ``last_period``
    (``PeriodRecord`` or None), ``last_window`` (``WindowRecord`` or None),
    ``est_eng_torque_nm`` (``l * T_e_nom``, NaN when T_e_nom is missing), ``active`` (a
    period is open). ``step`` never raises.
    """

    def __init__(self, params: NetTorqueParams, driveline: DrivelineParams, dt_s: float,
                 l_hat: float = 1.0, l_avg: float = 1.0, n_periods: int = 0, l_win: float = 1.0,
                 info_win: float = 0.0, n_windows: int = 0, drag_nm_s_rad: float = 0.0) -> None:
        require(math.isfinite(dt_s) and dt_s > 0.0, f"dt_s must be finite and > 0, got {dt_s}")
        self.params = params
        self.driveline = driveline
        self.dt_s = dt_s
        self.l_hat = self._project(l_hat)
        self.l_avg = self._project(l_avg)
        self.n_periods = _restored_count(n_periods)
        self.l_win = self._project(l_win)
        self.info_win = min(max(info_win, 0.0), params.win_info_max) if math.isfinite(info_win) else 0.0
        self.n_windows = _restored_count(n_windows)
        p = params
        self.n_accepted: dict[str, int] = {k: 0 for k in p.periods}
        self.n_discarded: dict[str, dict[str, int]] = {
            k: dict.fromkeys(WINDOW_DISCARD_REASONS if k in WINDOW_KINDS else DISCARD_REASONS, 0)
            for k in p.periods}
        self.last_period: PeriodRecord | None = None
        self.last_window: WindowRecord | None = None
        self.est_eng_torque_nm = math.nan

        self._use_avg = p.observer_uses == "averaged"
        self._periods = tuple(_Period(k) for k in (PERIOD1, PERIOD2) if k in p.periods)
        self._windows = tuple(_Window(k) for k in WINDOW_KINDS if k in p.periods)
        self._drag_nm_s_rad = drag_nm_s_rad
        # periods the periods' estimate is worth at most (module doc: the combination)
        self._period_n_eff = p.avg_periods if self._use_avg else (2.0 - p.mu) / p.mu
        self._settle_ticks = ticks_covering(p.filter_settle_s, dt_s)
        self._p1_max_ticks = ticks_covering(p.period1_max_s, dt_s)
        self._win_max_ticks = ticks_covering(p.win_max_s, dt_s)
        self._speed_step_max = p.speed_step_max_rad_s2 * dt_s
        # i_t i_f per gear, index = gear - 1
        self._overall_ratios = tuple(i_t * driveline.final_drive_ratio
                                     for i_t in driveline.gear_ratios)
        w0 = 2.0 * math.pi * p.deriv_filter_hz
        # ticks per independent residual of a window's fit: 4/w0 s (module doc)
        self._win_corr_ticks = max(4.0 / (w0 * dt_s), 1.0)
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
        self._l_used = 1.0
        self._combine()

    @property
    def torque_constant(self) -> float:
        """The l the observer uses: the information-weighted mean of the kinds' estimates."""
        return self._l_used

    @property
    def l_periods(self) -> float:
        """The periods' estimate: l_avg ("averaged") or l_hat ("instantaneous")."""
        return self.l_avg if self._use_avg else self.l_hat

    @property
    def info_periods(self) -> float:
        """I_p = n_eff / (period_l_sd_rel l_periods)^2 (module doc); 0 with no period kind."""
        if not self._periods:
            return 0.0
        sd = self.params.period_l_sd_rel * self.l_periods
        return min(self.n_periods, self._period_n_eff) / (sd * sd)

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

    def _combine(self) -> None:
        """The torque constant handed on: periods and windows weighted by their information."""
        info_p = self.info_periods
        info_w = self.info_win if self._windows else 0.0
        total = info_p + info_w
        self._l_used = ((info_p * self.l_periods + info_w * self.l_win) / total if total > 0.0
                        else self.l_periods)

    # ------------------------------------------------------------------ tick
    def step(self, inp: TickInputs) -> float:
        """One tick: sample checks, filters, gear holding time, periods, windows; returns l."""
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

        l_used = self._l_used   # torque_constant
        self.est_eng_torque_nm = l_used * T_e_nom if math.isfinite(T_e_nom) else math.nan

        # sample checks: the shell says valid, finite, in range, no impossible speed step
        # (abs() of NaN compares False, so "abs(x) <= max" also rejects NaN); the piston
        # position is period 1's own (below)
        vmax = p.speed_abs_max_rad_s
        tmax = p.torque_abs_max_nm
        step_max = self._speed_step_max
        if (inp.measurements_valid and math.isfinite(gear_raw) and math.isfinite(shift)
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
            if not valid or (pr.kind == PERIOD1 and not math.isfinite(d_a)):
                # Condition unknown: an open period stays open, spoiled; nothing starts.
                if pr.state == _ACTIVE:
                    self._spoil(pr, "invalid_data")
                    self._advance(pr, inp.t_s, True, 0, gear_raw, shift)
                continue
            if pr.kind == PERIOD1:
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
            if pr.kind == PERIOD1 and pr.state == _ACTIVE and not w_w > p.p1_wheel_speed_min_rad_s:
                self._spoil(pr, "standstill")

        # windows: the engine firing, a valid request, and
        firing = valid and inp.request_valid and w_e > p.win_eng_speed_min_rad_s
        for win in self._windows:
            if win.kind == WINDOWS:
                # the engine alone: an open request, the clutch open (piston below L1, or the
                # measured pressure below win_press_max_bar where the position is missing)
                cond = (firing and inp.clutch_mode_req == MODE_REQ_OPEN
                        and (d_a < p.L1_mm if math.isfinite(d_a) else inp.piston_press_bar < p.win_press_max_bar))
            else:
                # engine and motor free together: the transmission in neutral, the clutch
                # not open (an open one is the windows' kind)
                cond = (firing and gear_raw == GEAR_NEUTRAL and shift < 0.5
                        and inp.clutch_mode_req != MODE_REQ_OPEN)
            if cond:
                win.held_ticks += 1
                if win.held_ticks > self._settle_ticks:
                    self._window_sample(win, inp.t_s)
            else:
                win.held_ticks = 0
                if win.n:
                    self._close_window(win)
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
        if pr.kind == PERIOD1 and pr.n_ticks > self._p1_max_ticks:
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
            if not abs(dT_nom) > p.dT_nom_min_nm:
                pr.reason = "small_change"
            else:
                # this period's own torque constant l_k (N12 with the backward change), signed
                l_period = dT_back / dT_nom
                if not abs(l_period - self.l_avg) <= p.l_gate_width:
                    pr.reason = "implausible"
                elif self._outlier(l_period):
                    pr.reason = "outlier"
                else:
                    self._adapt(dT_nom, dT_back, l_period)
        self._count(pr.kind, pr.reason)
        self.last_period = PeriodRecord(pr.kind, pr.t_start_s, t_s, pr.gear, dT_nom, dT_back,
                                        pr.reason == ACCEPTED, pr.reason)

    def _count(self, kind: str, reason: str) -> None:
        if reason == ACCEPTED:
            self.n_accepted[kind] += 1
        else:
            self.n_discarded[kind][reason] += 1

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
        # N15 without the rectification (module doc): eps = sign(dT_e_nom) dT_e_back - l_hat |dT_e_nom|
        eps = math.copysign(1.0, dT_nom) * dT_back - self.l_hat * abs_nom
        # N16 (discrete, normalized): l_hat <- l_hat + mu |dT_e_nom| eps / (nu + dT_e_nom^2)
        l_new = self.l_hat + p.mu * abs_nom * eps / (p.nu_nm2 + dT_nom * dT_nom)
        # projection onto [l_min, l_max]
        self.l_hat = min(max(l_new, p.l_min), p.l_max)
        self.n_periods += 1
        # long-horizon average (N, section 3): this period's torque constant (N15 with
        # eps = 0) into a running mean that turns exponential after avg_periods, projected
        l_avg = self.l_avg + (l_period - self.l_avg) / min(self.n_periods, p.avg_periods)
        self.l_avg = min(max(l_avg, p.l_min), p.l_max)
        self._combine()

    # ------------------------------------------------------------- windows
    def _window_sample(self, win: _Window, t_s: float) -> None:
        """One sample x = mid(T_e_nom), z = slope(T_e_nom) and y, cut at win_max_s: the engine
        alone, y = J_e slope(w_e) + b_d (mid(w_e) - mid(w_m)); in neutral, both inertias,
        y = J_e slope(w_e) + J_m slope(w_m) - mid(T_m)."""
        f_we = self._f_we
        f_te = self._f_te
        d = self.driveline
        if win.kind == WINDOWS:
            y = d.J_e_kgm2 * f_we.slope + self._drag_nm_s_rad * (f_we.mid - self._f_wm.mid)
        else:
            y = d.J_e_kgm2 * f_we.slope + d.J_m_kgm2 * self._f_wm.slope - self._f_tm.mid
        win.add(t_s, f_te.mid, f_te.slope, y)
        if win.n >= self._win_max_ticks:
            self._close_window(win)

    def _close_window(self, win: _Window) -> None:
        """A window's end: sample count and spread, line fit, gates, information update."""
        p = self.params
        n = win.n
        spread = l_fit = offset = lag = l_sd = math.nan
        if n < p.win_min_samples:
            reason = "few_samples"
        else:
            spread = math.sqrt(max(win.sxx - win.sx * win.sx / n, 0.0) / n)
            if not spread > p.win_spread_min_nm:
                reason = "no_spread"
            else:
                l_fit, m, offset, var_white = lagged_line_fit(n, win.sx, win.sz, win.sy, win.sxx, win.sxz,
                                                              win.szz, win.sxy, win.szy, win.syy)
                # the intercept about the origin, not about the first sample; the torque's lag
                offset += win.y0 - l_fit * win.x0
                lag = m / l_fit if l_fit != 0.0 else math.nan
                # the residuals are H's output: var(l) scaled by the ticks per independent one
                l_sd = max(math.sqrt(var_white * self._win_corr_ticks), p.win_l_sd_min)
                if not (abs(l_fit - self.l_win) <= p.l_gate_width and abs(offset) <= p.win_intercept_max_nm
                        and abs(lag) <= p.win_lag_max_s):
                    reason = "implausible"
                else:
                    reason = ACCEPTED
                    l_win, info = information_update(self.l_win, self.info_win, l_fit, 1.0 / (l_sd * l_sd),
                                                     p.win_forgetting)
                    # bounded information, projected estimate
                    self.info_win = min(info, p.win_info_max)
                    self.l_win = min(max(l_win, p.l_min), p.l_max)
                    self.n_windows += 1
                    self._combine()
        self._count(win.kind, reason)
        self.last_window = WindowRecord(win.kind, win.t_start_s, win.t_last_s, n, spread, l_fit, offset, lag, l_sd,
                                        reason == ACCEPTED, reason)
        win.clear()


def _restored_count(value: int) -> int:
    """A restored count: a non-negative int, else 0."""
    return value if isinstance(value, int) and value > 0 else 0

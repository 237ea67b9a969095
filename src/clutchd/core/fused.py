"""Clutch torque from both inertias: a Kalman filter over engine and motor (not in the papers).

Symbols and units (method.md driveline, W1-W2):

    w_e, w_m   engine and motor speed                         rad/s   (states, measured)
    T_ec       engine clutch torque                           Nm      (state)
    d_e        engine torque error: true T_e - l T_e_nom       Nm      (state: the ECU's map error)
    d_m        motor-side torque: the MCU's torque error in
               neutral, that plus the transmission's load in gear  Nm (state)
    u_e        l T_e_nom, the compensated engine torque       Nm      (input)
    T_m        the MCU's motor torque                          Nm      (input)
    J_e, J_m   engine-side and motor-side inertias             kg m^2  (DrivelineParams)

The model, each torque a random walk driven by white noise (intensities in ``FusedParams``):

    J_e dw_e/dt = u_e - T_ec + d_e          (W1, with the ECU's error made a state)
    J_m dw_m/dt = T_ec + T_m + d_m          (W2 with T_c and the MCU's error lumped in d_m)
    dT_ec/dt = n_T,   dd_e/dt = n_e,   dd_m/dt = n_m

discretized exactly (ZOH, ``discretize.zoh``; process noise by Van Loan's method), measured
through z = [w_e, w_m], and, with the clutch open, the pseudo-measurement T_ec = b (w_e - w_m)
(the pack's drag, ``TptmParams.drag_nm_s_rad``).

What each side can see decides which states a tick updates (its *mode*); the rest are held:

    clutch open           everything: T_ec is pinned by the drag, so d_e (engine running) and
                          d_m are learned, the engine map's offset and the MCU's
    slip, neutral         T_ec from both sides, d_e; d_m held (learned while open): the motor
                          side, a small inertia and a torque known to ~1 Nm, carries T_ec
    slip or lock in gear  T_ec from the engine side with d_e held; d_m is the gear's load
                          (large process noise), so the motor side adds nothing

Each mode's gain is the steady state of its Riccati recursion, computed once at start-up; the
tick is a prediction and a correction in scalar floats, no numpy, no allocation.

Departure from W8-W13: the paper estimates T_ec from the engine side alone, through a fixed
second-order filter; its error is the engine ECU's map error, which no bandwidth removes.
Here that error is a state, learned where the clutch is open or the motor side sees T_ec.
``FusedResponse`` is the filter's own response from the true T_ec to T_ec_hat in the mode of
each tick (the error recursion on a noiseless plant), which the TPTM adapters put their model
through, as they do with the paper observer's ``ObserverFilter`` (method.md 3).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from clutchd.core.discretize import expm, zoh
from clutchd.params import param

RAD_S_PER_RPM = math.pi / 30.0
N_STATES = 5
W_E, W_M, T_EC, D_E, D_M = range(N_STATES)
RICCATI_TOL = 1e-13          # relative change of the doubling iteration that ends it
RICCATI_MAX_DOUBLINGS = 100  # each doubles the horizon: 2^100 ticks


@dataclass(frozen=True)
class FusedParams:
    """Noise model of the fused estimator (``control.observer.fused``).

    Defaults: the shipped virtual vehicle's sensors (sim/sensors.py) with a margin for crank
    ripple, and the ECU's slow map error (a few Nm over a minute). T_ec's walk against the
    speed noises sets the bandwidth: faster lets the speed noise through, slower lags the
    ramps. Swept closed loop (estimate RMS during slip, Nm; the paper's observer beside it in
    the same run): in gear (idle-slip 200 s, paper 3.01) by walk 60 / 30 / 15 / 8 / 4 Nm/sqrt(s):
    4.18 / 2.33 / 1.56 / 1.62 / 2.33; in neutral (idle-slip-hard 300 s, seed 1, white / angle
    noise, paper 3.05) by (walk, sigma_m): (15, 0.5) 0.86 / 1.04, (15, 1.0) 0.65 / 0.74,
    (10, 1.0) 0.51 / 0.56, (10, 1.5) 0.48 / 0.51 (in gear 1.53), (8, 1.5) 0.46 / 0.47 (in gear
    1.62). Chosen (10, 1.5): w_m's sigma then holds more than the resolver's 0.5 rpm, the motor
    side's model error too (the speed loop's torque between MCU frames). Only seed 1 was used
    to choose; benchmarks/vehicles.py measures over drawn vehicles (seeds 1-10, 1500 s): white
    noise 0.50-0.51 Nm, angle 0.53-0.54, with the MCU's gain error 0.57-1.08 (the paper's
    observer on the same runs 3.00-3.11).
    """

    eng_speed_sigma_rpm: float = param(3.0, 0.01, 1000.0, "rpm", "w_e measurement noise, ripple included")
    mot_speed_sigma_rpm: float = param(1.5, 0.01, 1000.0, "rpm",
                                       "w_m measurement noise, with what the motor side's model misses")
    eng_torque_sigma_nm: float = param(2.0, 0.0, 1000.0, "Nm",
                                       "white torque noise on the engine side per tick (combustion, T_e_nom)")
    mot_torque_sigma_nm: float = param(0.5, 0.0, 1000.0, "Nm", "white torque noise on the motor side per tick")
    clutch_torque_walk_nm: float = param(10.0, 0.01, 1e5, "Nm/sqrt(s)", "T_ec's random walk")
    eng_error_walk_nm: float = param(0.5, 0.0, 1e4, "Nm/sqrt(s)", "d_e's random walk (the map error drifts)")
    mot_bias_walk_nm: float = param(0.05, 0.0, 1e4, "Nm/sqrt(s)", "d_m's random walk in neutral")
    mot_load_walk_nm: float = param(2000.0, 0.0, 1e6, "Nm/sqrt(s)", "d_m's random walk in gear (the load)")
    drag_sigma_nm: float = param(0.5, 0.001, 1000.0, "Nm", "T_ec = drag with the clutch open, per tick")
    open_settle_s: float = param(0.3, 0.0, 10.0, "s",
                                 "the clutch counts as open this long after an open request below the touch point")
    engine_running_rpm: float = param(400.0, 0.0, 5000.0, "rpm", "d_e is learned only above this engine speed")


@dataclass(frozen=True)
class ModeGain:
    """One mode's steady-state gain: rows per state, columns per measurement (w_e, w_m, drag)."""

    k: tuple[tuple[float, float, float], ...]
    uses_drag: bool


MODE_OPEN, MODE_NEUTRAL, MODE_RUNNING = 4, 2, 1     # a mode's key: the sum of its flags
N_MODES = 8


def estimated_states(open_clutch: bool, neutral: bool, engine_running: bool) -> tuple[int, ...]:
    """The states a mode updates (module doc); the others are held."""
    states = [W_E, W_M, T_EC]
    if engine_running and (open_clutch or neutral):
        states.append(D_E)
    if open_clutch or not neutral:
        states.append(D_M)
    return tuple(states)


def prior_covariance(a: np.ndarray, c: np.ndarray, q: np.ndarray, r: np.ndarray) -> np.ndarray:
    """The steady prior covariance P- of x+ = A x + w, z = C x + v: the filter's Riccati equation

        P = A P A^T - A P C^T (C P C^T + R)^-1 C P A^T + Q

    by the structured doubling algorithm (the dual of the control DARE: A -> A^T, B -> C^T),
    which converges quadratically where plain iteration needs ~ the slowest time constant in
    ticks (minutes here)."""
    n = a.shape[0]
    a_k, g_k, h_k = a.T.copy(), c.T @ np.linalg.inv(r) @ c, q.copy()
    for _ in range(RICCATI_MAX_DOUBLINGS):
        # W = I + G H;  A+ = A W^-1 A;  G+ = G + A W^-1 G A^T;  H+ = H + A^T H W^-1 A
        w_inv = np.linalg.inv(np.eye(n) + g_k @ h_k)
        a_next = a_k @ w_inv @ a_k
        g_next = g_k + a_k @ w_inv @ g_k @ a_k.T
        h_next = h_k + a_k.T @ h_k @ w_inv @ a_k
        done = np.max(np.abs(h_next - h_k)) <= RICCATI_TOL * max(1.0, float(np.max(np.abs(h_next))))
        a_k, g_k, h_k = a_next, g_next, 0.5 * (h_next + h_next.T)
        if done:
            return h_k
    raise ValueError("fused estimator: the Riccati equation did not converge (check the noise parameters)")


class FusedModel:
    """The discrete model and every mode's steady-state gain, computed once."""

    def __init__(self, params: FusedParams, j_e_kgm2: float, j_m_kgm2: float, dt_s: float) -> None:
        self.params = params
        self.dt_s = dt_s
        a = np.zeros((N_STATES, N_STATES))
        a[W_E, T_EC], a[W_E, D_E] = -1.0 / j_e_kgm2, 1.0 / j_e_kgm2
        a[W_M, T_EC], a[W_M, D_M] = 1.0 / j_m_kgm2, 1.0 / j_m_kgm2
        b = np.zeros((N_STATES, 2))
        b[W_E, 0], b[W_M, 1] = 1.0 / j_e_kgm2, 1.0 / j_m_kgm2
        self.ad, self.bd = zoh(a, b, dt_s)
        p = params
        # per-tick white torque noise of sigma held over dt: intensity sigma^2 dt
        torque_noise = (p.eng_torque_sigma_nm ** 2 * dt_s, p.mot_torque_sigma_nm ** 2 * dt_s)
        # R: the speed sensors' variances; the drag pseudo-measurement's
        self.r = np.diag([(p.eng_speed_sigma_rpm * RAD_S_PER_RPM) ** 2,
                          (p.mot_speed_sigma_rpm * RAD_S_PER_RPM) ** 2, p.drag_sigma_nm ** 2])
        self.gains: dict[int, ModeGain] = {}
        for key in range(N_MODES):
            open_clutch, neutral, running = bool(key & MODE_OPEN), bool(key & MODE_NEUTRAL), bool(key & MODE_RUNNING)
            walk_m = p.mot_bias_walk_nm if neutral else p.mot_load_walk_nm
            # continuous intensities: torque noise on the speeds (through 1/J), walks on the torques
            qc = np.diag([torque_noise[0] / j_e_kgm2 ** 2, torque_noise[1] / j_m_kgm2 ** 2,
                          p.clutch_torque_walk_nm ** 2, p.eng_error_walk_nm ** 2, walk_m ** 2])
            self.gains[key] = self._steady_gain(a, qc, estimated_states(open_clutch, neutral, running),
                                                open_clutch)

    def _steady_gain(self, a: np.ndarray, qc: np.ndarray, states: tuple[int, ...], uses_drag: bool) -> ModeGain:
        dt = self.dt_s
        # Van Loan: expm([[-A, Qc], [0, A^T]] dt) = [[., Ad^-1 Qd], [0, Ad^T]]
        n = N_STATES
        m = np.zeros((2 * n, 2 * n))
        m[:n, :n], m[:n, n:], m[n:, n:] = -a, qc, a.T
        e = expm(m * dt)
        ad = e[n:, n:].T
        qd = ad @ e[:n, n:]
        qd = 0.5 * (qd + qd.T)
        s = list(states)
        rows = [0, 1, 2] if uses_drag else [0, 1]
        c_full = np.zeros((3, n))
        c_full[0, W_E], c_full[1, W_M], c_full[2, T_EC] = 1.0, 1.0, 1.0
        a_s, q_s = ad[np.ix_(s, s)], qd[np.ix_(s, s)]
        c_s, r_s = c_full[np.ix_(rows, s)], self.r[np.ix_(rows, rows)]
        p_pred = prior_covariance(a_s, c_s, q_s, r_s)
        # K = P- C^T (C P- C^T + R)^-1
        k = p_pred @ c_s.T @ np.linalg.inv(c_s @ p_pred @ c_s.T + r_s)
        full = [[0.0, 0.0, 0.0] for _ in range(n)]
        for i, state in enumerate(s):
            for j, row in enumerate(rows):
                full[state][row] = float(k[i, j])
        return ModeGain(tuple(tuple(r) for r in full), uses_drag)


class FusedEstimator:
    """``step(u_e, T_m, w_e, w_m, drag, open, neutral, valid) -> T_ec_hat``; holds on invalid data.

    Restarts like the paper's observer (``ObserverParams.reinit_after_s``, ``settle_s``): after
    a gap the speeds restart from the measurements and T_ec_hat from the engine side's
    quasi-static value u_e + d_e; the learned d_e and d_m are kept.
    """

    __slots__ = ("model", "w_e", "w_m", "t_ec", "d_e", "d_m", "gain", "settled", "_gains", "coefficients",
                 "_running_rad_s", "_open_ticks", "_open_settle_ticks", "_gap_ticks", "_reinit_ticks",
                 "_settle_ticks", "_since_start", "_initialised", "motor_ok", "both_sides",
                 "_speed_max", "_torque_max")

    def __init__(self, model: FusedModel, reinit_after_s: float, settle_s: float, speed_abs_max_rad_s: float,
                 torque_abs_max_nm: float) -> None:
        self.model = model
        dt = model.dt_s
        ad, bd = model.ad, model.bd
        # x+ = Ad x + Bd u, with Ad's structure (module doc): only these entries are not 0 or 1
        self.coefficients = (float(ad[W_E, T_EC]), float(ad[W_E, D_E]), float(bd[W_E, 0]),
                             float(ad[W_M, T_EC]), float(ad[W_M, D_M]), float(bd[W_M, 1]))
        self._gains = tuple(model.gains[key] for key in range(N_MODES))
        self.gain = self._gains[MODE_RUNNING]
        self._running_rad_s = model.params.engine_running_rpm * RAD_S_PER_RPM
        self._open_settle_ticks = round(model.params.open_settle_s / dt)
        self._open_ticks = 0
        self._reinit_ticks = round(reinit_after_s / dt)
        self._settle_ticks = round(settle_s / dt)
        self._speed_max, self._torque_max = speed_abs_max_rad_s, torque_abs_max_nm
        self.w_e = self.w_m = self.t_ec = self.d_e = self.d_m = 0.0
        self.settled = False
        self._gap_ticks = 0
        self._since_start = 0
        self._initialised = False
        self.motor_ok = False            # the last valid tick used the motor side
        self.both_sides = False          # this tick's T_ec came from both sides (slipping in neutral)

    def step(self, u_e: float, t_m: float, w_e: float, w_m: float, drag_nm: float, open_request: bool,
             neutral: bool, valid: bool) -> float:
        """One tick; ``open_request``: the clutch commanded open (below its touch point).

        Without a usable motor side (w_m or T_m missing, as on a bus that does not carry them)
        the tick is the engine side's alone: the in-gear gain on the w_e residual, w_m and d_m
        held."""
        smax, tmax = self._speed_max, self._torque_max
        # abs() of NaN compares False: one test rejects NaN, inf and implausible values
        if not (valid and abs(w_e) <= smax and abs(u_e) <= tmax and abs(drag_nm) <= tmax):
            self._gap_ticks += 1
            self._open_ticks = 0
            self.settled = self.both_sides = False
            return self.t_ec
        motor_ok = abs(w_m) <= smax and abs(t_m) <= tmax
        if not self._initialised or self._gap_ticks > self._reinit_ticks:
            # the engine side's quasi-static value (acceleration unknown, taken as 0)
            self.t_ec = u_e + self.d_e
            self._since_start = 0
            self._initialised = True
        # after a gap, or the motor side back: start the speeds' states on the measurements
        if self._gap_ticks or not self.motor_ok and motor_ok:
            self.w_e = w_e
            if motor_ok:
                self.w_m = w_m
            self._gap_ticks = 0
        self.motor_ok = motor_ok
        self._open_ticks = self._open_ticks + 1 if open_request else 0
        open_clutch = self._open_ticks > self._open_settle_ticks
        self.both_sides = neutral and motor_ok and not open_clutch
        g = self.gain = self._gains[(MODE_OPEN if open_clutch else 0)
                                    | (MODE_NEUTRAL if neutral and motor_ok else 0)
                                    | (MODE_RUNNING if w_e > self._running_rad_s else 0)]
        a_et, a_ed, b_e, a_mt, a_md, b_m = self.coefficients
        t_ec, d_e, d_m = self.t_ec, self.d_e, self.d_m
        # prediction x- = Ad x + Bd u (torques are random walks: held)
        we = self.w_e + a_et * t_ec + a_ed * d_e + b_e * u_e
        # innovations nu = z - C x-
        n1 = w_e - we
        n3 = drag_nm - t_ec if g.uses_drag else 0.0
        k0, k1, k2, k3, k4 = g.k
        if motor_ok:
            wm = self.w_m + a_mt * t_ec + a_md * d_m + b_m * t_m
            n2 = w_m - wm
            # correction of the motor side's states (x = x- + K nu)
            self.w_m = wm + k1[0] * n1 + k1[1] * n2 + k1[2] * n3
            self.d_m = d_m + k4[0] * n1 + k4[1] * n2 + k4[2] * n3
        else:
            n2 = 0.0
        # correction x = x- + K nu
        self.w_e = we + k0[0] * n1 + k0[1] * n2 + k0[2] * n3
        self.t_ec = t_ec + k2[0] * n1 + k2[1] * n2 + k2[2] * n3
        self.d_e = d_e + k3[0] * n1 + k3[1] * n2 + k3[2] * n3
        self._since_start += 1
        self.settled = self._since_start >= self._settle_ticks
        return self.t_ec


class FusedResponse:
    """The estimator's response from the true T_ec to T_ec_hat, in the estimator's mode of each tick.

    The estimation error on a noiseless plant driven by T_ec alone: with e = x - x_hat,

        e_{k+1} = (I - K C)(Ad e_k + G (T_{k+1} - T_k)),     T_ec_hat = T_ec - e[T_ec]

    (G: the unit on T_ec), which the adapters use as the paper observer's ``ObserverFilter``.
    """

    __slots__ = ("_est", "_c", "e0", "e1", "e2", "e3", "e4", "_u_prev")

    def __init__(self, estimator: FusedEstimator) -> None:
        self._est = estimator
        self._c = estimator.coefficients
        self.e0 = self.e1 = self.e2 = self.e3 = self.e4 = 0.0
        self._u_prev = 0.0

    def step(self, u: float) -> float:
        a_et, a_ed, _, a_mt, a_md, _ = self._c
        # Ad e + G du: T_ec's error grows by its change, the speeds' by the torques' errors
        e2 = self.e2 + u - self._u_prev
        self._u_prev = u
        e3, e4 = self.e3, self.e4
        p0 = self.e0 + a_et * e2 + a_ed * e3
        est = self._est
        g = est.gain
        p2 = e2 if g.uses_drag else 0.0
        k0, k1, k2, k3, k4 = g.k
        if est.motor_ok:
            p1 = self.e1 + a_mt * e2 + a_md * e4
            # (I - K C): less the correction the estimator makes on these residuals
            self.e1 = p1 - (k1[0] * p0 + k1[1] * p1 + k1[2] * p2)
            self.e4 = e4 - (k4[0] * p0 + k4[1] * p1 + k4[2] * p2)
        else:
            p1 = 0.0
        self.e0 = p0 - (k0[0] * p0 + k0[1] * p1 + k0[2] * p2)
        self.e2 = e2 - (k2[0] * p0 + k2[1] * p1 + k2[2] * p2)
        self.e3 = e3 - (k3[0] * p0 + k3[1] * p1 + k3[2] * p2)
        return u - self.e2

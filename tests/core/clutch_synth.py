"""Synthetic slip engagements for the core's tests: the truth, with its own simple code.

Nothing here uses clutchd's observer, maps or actuator model, so estimator and
truth cannot agree by construction. The rig is

    p_t (held per 10 ms tick) -> dead time -> valve play h (optional) -> first-order lag -> p_act
    T_c = alpha * f_true(p_act - beta) * sign(w_e - w_m)      (true TPTM, own interpolation)
    J_e dw_e/dt = T_e - T_c                                     (engine inertia, Euler substeps)
    T_e: an idle-speed PI controller acting continuously; T_e and w_e are sampled
         at the tick like an engine ECU's reports

``run_engagements`` drives the core's observer, detector and adapters with it (open
loop, prescribed pressure ramps); ``run_controller`` closes the loop through the whole
``Controller`` (its p_t drives the rig).
"""

from __future__ import annotations

import math
import random
from collections import deque
from dataclasses import dataclass

from clutchd.core.controller import Controller, ControllerParams
from clutchd.core.observer import ClutchTorqueObserver, ObserverFilter, ObserverParams
from clutchd.core.packtemp import PackThermalParams
from clutchd.core.slip import SlipDetector, SlipParams
from clutchd.core.tptm import MonotoneMap, TptmAdaptation, TptmParams
from clutchd.core.types import MODE_REQ_OPEN, MODE_REQ_SLIP, TickInputs

DT_S = 0.01
RIG_THERMAL = PackThermalParams(friction_per_k=0.0)   # the rig's clutch does not heat: no friction prediction
J_E_KGM2 = 0.18
IDLE_RAD_S = 800.0 * 2.0 * math.pi / 60.0

# DESIGN.md's nominal TPTM table, used as the *shape* of the true map
TRUE_P_BAR = (0.0, 1.0, 1.25, 1.5, 2.0, 2.5, 3.0, 4.0, 5.0, 6.0, 8.0, 10.0)
TRUE_T_NM = (0.0, 0.0, 4.0, 10.0, 26.0, 44.0, 63.0, 102.0, 142.0, 182.0, 262.0, 342.0)


def true_shape_nm(p_bar: float) -> float:
    """Linear interpolation of the true table; 0 below it, last slope above it."""
    if p_bar <= TRUE_P_BAR[0]:
        return 0.0
    for i in range(1, len(TRUE_P_BAR)):
        if p_bar <= TRUE_P_BAR[i] or i == len(TRUE_P_BAR) - 1:
            x0, x1 = TRUE_P_BAR[i - 1], TRUE_P_BAR[i]
            y0, y1 = TRUE_T_NM[i - 1], TRUE_T_NM[i]
            return y0 + (y1 - y0) * (p_bar - x0) / (x1 - x0)
    raise AssertionError("unreachable")


class EngineClutchRig:
    """Engine at idle slipping against a motor at constant speed, clutch from the true map."""

    def __init__(self, delay_s: float = 0.02, lag_s: float = 0.06, substeps: int = 10,
                 w_m_rad_s: float = 0.0, kp: float = 3.0, ki: float = 40.0, play_bar: float = 0.0,
                 drag_nm_s_rad: float = 0.0) -> None:
        self.h = DT_S / substeps
        self.drag_nm_s_rad = drag_nm_s_rad
        self.half_play = 0.5 * play_bar
        self.valve = 0.0
        self.substeps = substeps
        self.delay = deque([0.0] * round(delay_s / self.h))
        self.lag_decay = math.exp(-self.h / lag_s)
        self.kp, self.ki = kp, ki
        self.w_m = w_m_rad_s
        self.w_e = IDLE_RAD_S
        self.integral_nm = 0.0
        self.p_act = 0.0
        self.t_c = 0.0
        self.t_e = 0.0

    def sample(self) -> tuple[float, float]:
        """(T_e, w_e) sampled now, as the engine ECU reports them."""
        return self.t_e, self.w_e

    def advance(self, p_t_bar: float, alpha: float, beta: float) -> None:
        """Integrate one tick with p_t held; the idle controller acts continuously."""
        h = self.h
        for _ in range(self.substeps):
            self.delay.append(p_t_bar)
            delayed = self.delay.popleft()
            # play: the valve follows the command only beyond +-h/2 (h/2 below it rising, above it falling)
            self.valve = min(max(self.valve, delayed - self.half_play), delayed + self.half_play)
            self.p_act = self.valve + (self.p_act - self.valve) * self.lag_decay
            sign = 1.0 if self.w_e >= self.w_m else -1.0
            self.t_c = alpha * true_shape_nm(self.p_act - beta) * sign + self.drag_nm_s_rad * (self.w_e - self.w_m)
            err = IDLE_RAD_S - self.w_e
            self.integral_nm += self.ki * err * h
            self.t_e = self.kp * err + self.integral_nm
            self.w_e += h * (self.t_e - self.t_c) / J_E_KGM2


OPEN_TICKS = 40   # 0.4 s open after each engagement: longer than the detector's hold-off


def ramp_profile(p_start: float, p_peak: float, ramp_s: float, hold_s: float) -> list[float]:
    """Jump to p_start, linear ramp to p_peak, hold, linear release to 0 in 0.2 s, then open."""
    n_ramp = round(ramp_s / DT_S)
    ticks = [p_start + (p_peak - p_start) * (k + 1) / n_ramp for k in range(n_ramp)]
    ticks += [p_peak] * round(hold_s / DT_S)
    ticks += [p_peak * (1.0 - (k + 1) / 20) for k in range(20)]
    return ticks + [0.0] * OPEN_TICKS


PROFILE_A = ramp_profile(0.8, 3.0, 0.8, 0.3)
# a different pressure coverage: fast to 2.2 bar, then slowly to 4.0 bar
PROFILE_B = [0.8 + 1.4 * (k + 1) / 15 for k in range(15)] + [2.2 + 1.8 * (k + 1) / 80 for k in range(80)] + \
    [4.0] * 20 + [4.0 * (1.0 - (k + 1) / 20) for k in range(20)] + [0.0] * OPEN_TICKS


@dataclass
class Pipeline:
    """The core's estimation chain as the controller composes it (observer -> detector -> adapters)."""

    observer: ClutchTorqueObserver
    detector: SlipDetector
    adaptation: TptmAdaptation

    @classmethod
    def build(cls, tptm: TptmParams, observer: ObserverParams = ObserverParams(),
              slip: SlipParams = SlipParams()) -> "Pipeline":
        obs = ClutchTorqueObserver(observer, J_E_KGM2, DT_S)
        fn = MonotoneMap(tptm.pressure_bar, tptm.torque_nm, "tptm")
        r = tptm.rls
        adaptation = TptmAdaptation(tptm, fn, lambda: ObserverFilter(obs.coeffs), DT_S, 1.0, 0.0, fn.x_floor, fn.x_floor, 0, 0,
                                    (1.0, 0.0), ((r.p0_alpha, 0.0), (0.0, r.p0_beta_bar2)))
        return cls(obs, SlipDetector(slip, DT_S), adaptation)


@dataclass
class EngagementResult:
    independent: tuple[float, float]     # (alpha, beta) at the end of the engagement
    rls: tuple[float, float]
    truth: tuple[float, float]
    rls_worst_error: tuple[float, float]  # max |alpha err|, |beta err| over the engagement's ticks
    rls_p: tuple[float, float, float]     # P11, P12, P22 at the end of the engagement


SPEED_LSB_RAD_S = 0.25 * 2.0 * math.pi / 60.0   # EMS_1.EngSpeed resolution (bus.md): 0.25 rpm


def run_engagements(pipeline: Pipeline, truths: list[tuple[float, float]], profiles: list[list[float]],
                    seed: int, torque_noise_nm: float = 0.0, estimate_noise_nm: float = 0.0,
                    outlier_prob: float = 0.0, outlier_nm: float = 0.0,
                    rig: EngineClutchRig | None = None, torque_factors: list[float] | None = None,
                    on_engagement=None) -> list[EngagementResult]:
    """One engagement per (truth, profile); returns the estimates after each engagement.

    ``torque_noise_nm``: white noise (1 sigma) on the engine torque signal the
    observer uses; the speed is quantized to the bus resolution. ``estimate_noise_nm``:
    white noise added to the observer's output, and outliers of +-``outlier_nm`` with
    probability ``outlier_prob`` per tick (a harsher test of the adapters alone).
    ``torque_factors``: per engagement, the engine ECU reports that times its torque (a wrong
    engine map, c). ``on_engagement(k)``: called after engagement k (0-based) has run.
    """
    rng = random.Random(seed)
    rig = rig or EngineClutchRig()
    obs, det, ad = pipeline.observer, pipeline.detector, pipeline.adaptation
    p_applied = 0.0
    results = []
    for _ in range(OPEN_TICKS):   # warm-up: the observer settles before the first engagement
        t_e, w_e = rig.sample()
        obs.step(t_e, w_e, True)
        ad.step(0.0, 0.0, False)
        rig.advance(0.0, *truths[0])
    for k, ((alpha, beta), profile) in enumerate(zip(truths, profiles)):
        worst_a = worst_b = 0.0
        factor = torque_factors[k] if torque_factors else 1.0
        for p_t in profile:
            t_e, w_e = rig.sample()
            t_e = factor * t_e + rng.gauss(0.0, torque_noise_nm)
            w_e = round(w_e / SPEED_LSB_RAD_S) * SPEED_LSB_RAD_S
            t_hat = obs.step(t_e, w_e, True)
            t_hat += rng.gauss(0.0, estimate_noise_nm)
            if outlier_prob and rng.random() < outlier_prob:
                t_hat += rng.choice((-1.0, 1.0)) * outlier_nm
            data_ok = det.step(p_applied, w_e - rig.w_m, t_hat, obs.settled)
            if det.ended:
                ad.end_engagement()
            ad.step(p_applied, det.torque_nm, data_ok)
            worst_a = max(worst_a, abs(ad.rls.alpha - alpha))
            worst_b = max(worst_b, abs(ad.rls.beta - beta))
            rig.advance(p_t, alpha, beta)
            p_applied = p_t
        results.append(EngagementResult((ad.independent.alpha, ad.independent.beta), (ad.rls.alpha, ad.rls.beta),
                                        (alpha, beta), (worst_a, worst_b), (ad.rls.p11, ad.rls.p12, ad.rls.p22)))
        if on_engagement is not None:
            on_engagement(k)
    return results


def rig_params(observer: str = ObserverParams().method, **tptm) -> ControllerParams:
    """The controller's parameters for the rig (``tptm``: TptmParams fields; ``observer``: the
    estimate used, ObserverParams.method): its clutch neither heats nor drags (unless the rig is
    built with a drag)."""
    return ControllerParams(pack_thermal=RIG_THERMAL, observer=ObserverParams(method=observer),
                            tptm=TptmParams(**{"drag_nm_s_rad": 0.0, **tptm}))


def request_profile(peak_nm: float, ramp_s: float, hold_s: float) -> list[tuple[int, float]]:
    """Hybrid controller requests: (mode, torque) per tick; slip ramp to peak, hold, then open."""
    n_ramp = round(ramp_s / DT_S)
    ticks = [(MODE_REQ_SLIP, peak_nm * (k + 1) / n_ramp) for k in range(n_ramp)]
    ticks += [(MODE_REQ_SLIP, peak_nm)] * round(hold_s / DT_S)
    return ticks + [(MODE_REQ_OPEN, 0.0)] * (OPEN_TICKS + 20)


@dataclass
class ClosedLoopRecord:
    requested_nm: float       # at the end of the hold
    achieved_nm: float        # true clutch torque at the end of the hold
    alpha_beta: tuple[float, float]
    learned_ticks: list[int]  # ticks of the request profile where the selected adapter learned


def run_controller(controller: Controller, truth: tuple[float, float], requests: list[tuple[int, float]],
                   n_engagements: int, seed: int, torque_noise_nm: float = 0.0,
                   rig: EngineClutchRig | None = None, command_delivered: bool = True,
                   applied_factor: float = 1.0, dead_ticks: range = range(0),
                   torque_offset_nm: float = 0.0) -> list[ClosedLoopRecord]:
    """The whole controller in closed loop with the rig: ``applied_factor`` x its p_t drives
    the clutch; ``command_delivered`` is what the shell tells it about its commands; the
    engine ECU reports its torque ``torque_offset_nm`` off the true one. In the
    ticks ``dead_ticks`` of each request profile the bus is dead: no valid measurements, the
    commands not delivered, the actuator de-energised on its timeout (p 0)."""
    rng = random.Random(seed)
    rig = rig or EngineClutchRig()
    inp = TickInputs()
    inp.request_valid = True
    inp.mot_speed_rad_s = rig.w_m
    records = []
    hold_end = max(k for k, (mode, _) in enumerate(requests) if mode == MODE_REQ_SLIP)
    for _ in range(n_engagements):
        learned = []
        for k, (mode, torque) in enumerate(requests):
            dead = k in dead_ticks
            inp.measurements_valid = not dead
            inp.command_delivered = command_delivered and not dead
            t_e, w_e = rig.sample()
            inp.eng_torque_nom_nm = t_e + torque_offset_nm + rng.gauss(0.0, torque_noise_nm)
            inp.eng_speed_rad_s = round(w_e / SPEED_LSB_RAD_S) * SPEED_LSB_RAD_S
            inp.clutch_mode_req = mode
            inp.clutch_torque_req_nm = torque
            out = controller.step(inp)
            if out.adapt_active:
                learned.append(k)
            rig.advance(0.0 if dead else applied_factor * out.target_pressure_bar, *truth)
            inp.t_s += DT_S
            if k == hold_end:
                records.append(ClosedLoopRecord(torque, rig.t_c, (out.slope_gain, out.parallel_shift_bar), learned))
    return records

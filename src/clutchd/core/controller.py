"""One control tick of clutchd, in a fixed order, over the core's pieces.

    1. sample      read each input of ``TickInputs`` once
    2. validity    measurements valid? request valid and usable?
    3. net torque  torque constant l (N7-N22, netorque.py): T_e = l * T_e_nom
    4. observer    T_ec_hat: the paper's from T_e and w_e (W8-W13, observer.py) and the fused one
                   from both inertias (fused.py); ``ObserverParams.method`` says which is used,
                   the other is reported beside it
    5. detection   slip-engagement conditions and events (W14-W16, slip.py) on T_ec_hat
                   less the pack's drag; the engine side checked against the motor side
                   (crosscheck.py) where both see the clutch
    6. adaptation  actuator/observer-aligned TPTM adapters (W17-W36, tptm.py), on those
                   samples less the map's zero (tptm.OpenClutchZero, learned while released)
    7. feedforward p_t and c_t from the torque request less the drag (W37-W39 corrected,
                   feedforward.py)
    8. outputs     fill the one ``TickOutputs``

Invalid measurements freeze estimation and adaptation (observer, detector and
adapters hold; the actuator model keeps following p_t), the feedforward goes on.
An invalid request (or an unusable one: unknown mode, missing or implausible
torque in slip mode) ramps p_t to the fallback pressure (CTRL_FALLBACK).

The TPTM adapters learn only where the clutch has been released
(SlipDetector.released) since the last fault: measurements invalid, or clutchd's
command not acting (not delivered, or within ``command_holdoff_s`` after; in a
replay of a log with CCU_1, a tick without a fresh one). An engagement that begins
after a fault without a release in between (out of a lock transient, an observer
restart, an actuator that acted on its timeout) says nothing reliable about the
map; a release seen during the hold-off does not count.

Detection and adaptation use the p_t commanded on the previous tick: that is
the command acting on the clutch during the interval that ends at this sample.

``step`` is deterministic, does no I/O, never raises and never outputs a
non-finite value; the output gate (gate.py) is applied by the shell.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from clutchd.core.crosscheck import CrossCheck, CrossCheckParams
from clutchd.core.discretize import ticks_covering
from clutchd.core.feedforward import Feedforward, FallbackParams, FeedforwardParams
from clutchd.core.fused import FusedEstimator, FusedModel, FusedResponse
from clutchd.core.gate import GateParams
from clutchd.core.learned import LEARNED_STATE_VERSION, LearnedState, config_key
from clutchd.core.netorque import DrivelineParams, NetTorqueEstimator, NetTorqueParams
from clutchd.core.observer import ClutchTorqueObserver, ObserverFilter, ObserverParams
from clutchd.core.packtemp import PackTemperature, PackThermalParams
from clutchd.core.slip import SlipDetector, SlipParams
from clutchd.core.tptm import MonotoneMap, OpenClutchZero, TptmAdaptation, TptmParams
from clutchd.core.types import GEAR_NEUTRAL, MODE_REQ_LOCK, MODE_REQ_OPEN, MODE_REQ_SLIP, TickInputs, TickOutputs
from clutchd.params import require

ENGAGEMENT_COUNT_WRAP = 65536     # CCU_2.EngagementCount is 16 bits and wraps


@dataclass(frozen=True)
class ControllerParams:
    """Every parameter of the control core, one section per piece."""

    observer: ObserverParams = ObserverParams()
    crosscheck: CrossCheckParams = CrossCheckParams()
    slip: SlipParams = SlipParams()
    tptm: TptmParams = TptmParams()
    pack_thermal: PackThermalParams = PackThermalParams()
    feedforward: FeedforwardParams = FeedforwardParams()
    gate: GateParams = GateParams()
    fallback: FallbackParams = FallbackParams()
    netorque: NetTorqueParams = NetTorqueParams()
    driveline: DrivelineParams = DrivelineParams()

    def __post_init__(self) -> None:
        f = self.feedforward
        require(f.p_min_bar <= self.fallback.pressure_bar <= f.p_max_bar,
                "fallback.pressure_bar must lie in [feedforward.p_min_bar, feedforward.p_max_bar]")
        require(self.gate.p_min_bar <= f.p_min_bar and f.p_max_bar <= self.gate.p_max_bar,
                "feedforward pressure limits must lie within the gate's")


class Controller:
    """The functional core: ``step(inp) -> out`` once per tick of ``dt_s``."""

    __slots__ = ("params", "dt_s", "netorque", "observer", "fused", "_use_fused", "crosscheck", "detector", "zero",
                 "pack", "adaptation", "feedforward", "out", "_config_key", "_l_min", "_l_max", "_torque_req_max", "_l_used", "_est_eng_torque",
                 "_p_applied_max", "_oil_min", "_oil_max", "_holdoff_ticks", "_since_delivered", "_from_release",
                 "_applied_seen", "_drag_nm_s_rad", "_drag_nm")

    def __init__(self, params: ControllerParams, dt_s: float, learned: LearnedState | None = None) -> None:
        require(dt_s > 0.0, f"dt_s must be > 0, got {dt_s}")
        self._config_key = config_key(params)
        state = learned if learned is not None else LearnedState.nominal(params)
        problem = state.problem(params)
        require(problem is None and state.config_key == self._config_key,
                f"learned state does not fit this configuration: {problem or 'config_key mismatch'}")
        self.params = params
        self.dt_s = dt_s
        self.netorque = NetTorqueEstimator(params.netorque, params.driveline, dt_s,
                                           state.l_hat, state.l_avg, state.n_periods, state.l_win, state.info_win,
                                           state.n_windows, drag_nm_s_rad=params.tptm.drag_nm_s_rad)
        obs, line = params.observer, params.driveline
        self.observer = ClutchTorqueObserver(obs, line.J_e_kgm2, dt_s)
        self.fused = FusedEstimator(FusedModel(obs.fused, line.J_e_kgm2, line.J_m_kgm2, dt_s), obs.reinit_after_s,
                                    obs.settle_s, obs.speed_abs_max_rad_s, obs.torque_abs_max_nm)
        self._use_fused = obs.method == "fused"
        fused, coeffs = self.fused, self.observer.coeffs
        make_filter = (lambda: FusedResponse(fused)) if self._use_fused else (lambda: ObserverFilter(coeffs))
        self.crosscheck = CrossCheck(params.crosscheck, coeffs, dt_s)
        self.detector = SlipDetector(params.slip, dt_s, state.engagements)
        self.zero = OpenClutchZero(params.tptm, dt_s)
        self.pack = PackTemperature(params.pack_thermal, params.tptm.temp_ref_degc, dt_s)
        fn = MonotoneMap(params.tptm.pressure_bar, params.tptm.torque_nm, "tptm")
        self.adaptation = TptmAdaptation(params.tptm, fn, make_filter, dt_s, state.alpha, state.beta_bar,
                                         state.lambda_bar, state.delta_bar, state.n_delta, state.m_lambda,
                                         state.rls_x, state.rls_p)
        self.feedforward = Feedforward(params.feedforward, params.fallback, fn, dt_s)
        self._l_min, self._l_max = params.netorque.l_min, params.netorque.l_max
        self._torque_req_max = params.feedforward.torque_abs_max_nm
        self._p_applied_max = params.gate.p_max_bar
        self._oil_min, self._oil_max = params.tptm.oil_temp_min_degc, params.tptm.oil_temp_max_degc
        self._drag_nm_s_rad = params.tptm.drag_nm_s_rad
        self._drag_nm = 0.0              # the pack's drag at the last valid slip
        self._holdoff_ticks = ticks_covering(params.tptm.command_holdoff_s, dt_s)
        self._since_delivered = 0        # ticks with clutchd's command on the bus, up to the hold-off
        self._from_release = False       # a released clutch since the last fault (module doc)
        self._applied_seen = False       # an applied target pressure has come with the inputs (replay)
        self._l_used = self.netorque.torque_constant
        self._est_eng_torque = 0.0
        self.out = TickOutputs()
        self._write_outputs(frozen=True)

    def step(self, inp: TickInputs) -> TickOutputs:
        # 1. sample: every input read once
        w_e = inp.eng_speed_rad_s
        w_m = inp.mot_speed_rad_s
        t_e_nom = inp.eng_torque_nom_nm
        mode_req = inp.clutch_mode_req
        torque_req = inp.clutch_torque_req_nm
        # p_t acting on the clutch since the last sample: commanded last tick, or, in an
        # open-loop replay of a log with CCU_1 frames, the one that was on the bus
        p_applied = inp.applied_target_pressure_bar
        if 0.0 <= p_applied <= self._p_applied_max:
            self._applied_seen = True
            applied_known = True
        else:
            # NaN: clutchd's own command, unless the log has carried the command and now has
            # none fresh: then the actuator was on its own timeout, like a send that failed
            p_applied = self.feedforward.p_bar
            applied_known = not self._applied_seen

        # 2. validity
        measurements_ok = inp.measurements_valid is True
        # the clutch acted on clutchd's command (TptmParams.command_holdoff_s): else the samples
        # say nothing about the map from clutchd's p_t, and must not teach it
        if inp.command_delivered is not True or not applied_known:
            self._since_delivered = 0
        elif self._since_delivered <= self._holdoff_ticks:
            self._since_delivered += 1
        commanded = self._since_delivered > self._holdoff_ticks
        request_ok = inp.request_valid is True and (
            mode_req == MODE_REQ_OPEN or mode_req == MODE_REQ_LOCK
            or (mode_req == MODE_REQ_SLIP and abs(torque_req) <= self._torque_req_max))

        # oil temperature: only a believable one (NaN: the consumers keep the last)
        oil_temp = inp.oil_temp_degc
        if not self._oil_min <= oil_temp <= self._oil_max:
            oil_temp = math.nan

        # 3. net torque: T_e = l * T_e_nom (N7-N22); a non-finite l (never expected) keeps the last one
        l_used = self.netorque.step(inp)
        if self._l_min <= l_used <= self._l_max:
            self._l_used = l_used
        else:
            l_used = self._l_used
        t_e = l_used * t_e_nom
        if math.isfinite(t_e):
            self._est_eng_torque = t_e

        # the pack's drag b (w_e - w_m), oil shear at any pressure, is not the map's torque
        # (nor an engagement's); a non-finite slip has none
        slip_rad_s = w_e - w_m
        drag_nm = self._drag_nm_s_rad * slip_rad_s
        drag_nm = drag_nm if math.isfinite(drag_nm) else 0.0

        # 4. clutch torque: the paper's observer (W8-W9, exact ZOH) and the fused filter; both
        # hold on invalid data. The fused one sees the clutch open on an open request with the
        # command below the touch point, and the gearbox in neutral only when TCU_1 says so
        observer = self.observer
        t_ec_paper = observer.step(t_e, w_e, measurements_ok)
        adaptation = self.adaptation
        open_request = (request_ok and mode_req == MODE_REQ_OPEN
                        and p_applied < adaptation.touch_point_bar())
        t_ec_fused = self.fused.step(t_e, inp.mot_torque_nm, w_e, w_m, drag_nm, open_request,
                                     inp.gear == GEAR_NEUTRAL, measurements_ok)
        if self._use_fused:
            t_ec_hat, settled = t_ec_fused, self.fused.settled
        else:
            t_ec_hat, settled = t_ec_paper, observer.settled

        if measurements_ok:
            # 5. slip-engagement detection (W14-W16), torque signed by the slip direction
            detector = self.detector
            self._drag_nm = abs(drag_nm)
            data_ok = detector.step(p_applied, slip_rad_s, t_ec_hat - drag_nm, settled)
            self._from_release = commanded and (self._from_release or detector.released)
            # the engine side against the motor side where both see the clutch (crosscheck.py);
            # while they disagree, no sample whose estimate leans on the engine side is learned
            fused = self.fused
            both_sides = fused.both_sides and fused.settled and observer.settled and detector.engaged
            doubt = self.crosscheck.step(t_ec_paper, t_ec_fused, both_sides)
            data_ok = data_ok and not (doubt and not (self._use_fused and fused.both_sides))
            # 6. adaptation (W17-W36): close the finished engagement first (W27-W28), then this tick's data
            if detector.ended:
                adaptation.end_engagement()
            # the map's zero: T_ec_hat less the drag with the clutch released on an open request
            self.zero.step(detector.released and mode_req == MODE_REQ_OPEN and request_ok, detector.torque_nm,
                           detector.slip_direction)
            torque = self.zero.correct(detector.torque_nm, detector.direction)
            # the pack's heat: the torque it transmits times the slip
            factor = self.pack.step(((torque if detector.engaged else 0.0) + self._drag_nm) * abs(slip_rad_s),
                                    oil_temp)
            adaptation.step(p_applied, torque, data_ok and self._from_release, oil_temp, factor)
        else:
            self._from_release = False
            # frozen: no detection, no adaptation; the actuator model still follows p_t, the pack cools
            adaptation.step(p_applied, 0.0, False, oil_temp, self.pack.step(0.0, oil_temp))

        # 7. feedforward (W37-W39 corrected), rate-limited; fallback on an invalid request
        self.feedforward.step(request_ok, mode_req, torque_req, adaptation.alpha, adaptation.beta,
                              adaptation.touch_point_bar(), adaptation.actuator.half_play_bar, self._drag_nm)

        # 8. outputs
        self._write_outputs(frozen=not measurements_ok)
        return self.out

    def _write_outputs(self, frozen: bool) -> None:
        out = self.out
        ff = self.feedforward
        detector = self.detector
        adaptation = self.adaptation
        out.target_pressure_bar = ff.p_bar
        out.target_current_ma = ff.current_ma
        out.ctrl_mode = ff.ctrl_mode
        paper, fused = self.observer.t_ec_hat_nm, self.fused.t_ec
        out.est_clutch_torque_nm = fused if self._use_fused else paper
        out.est_clutch_torque_paper_nm = paper
        out.est_clutch_torque_fused_nm = fused
        out.est_eng_torque_nm = self._est_eng_torque
        out.slip_engaged = detector.engaged
        out.adapt_active = adaptation.active
        out.engagement_count = detector.count % ENGAGEMENT_COUNT_WRAP
        out.slope_gain = adaptation.alpha
        out.parallel_shift_bar = adaptation.beta
        out.torque_constant = self._l_used
        out.estimation_frozen = frozen
        out.estimates_disagree = self.crosscheck.disagree
        out.period_count = self.netorque.n_periods

    def learned_state(self) -> LearnedState:
        """Snapshot of the learned values for persistence (method.md 6)."""
        adaptation = self.adaptation
        ind, rls = adaptation.independent, adaptation.rls
        net = self.netorque
        # alpha and the pressures at TptmParams.temp_ref_degc (packtemp.py, TptmParams.touch_point_per_k_bar)
        beta = adaptation.beta_at_reference(ind.beta)
        return LearnedState(version=LEARNED_STATE_VERSION, config_key=self._config_key, alpha=ind.alpha,
                            beta_bar=beta, lambda_bar=ind.lambda_n + beta,
                            delta_bar=adaptation.at_reference(ind.delta_bar), n_delta=ind.n_delta,
                            m_lambda=ind.m_lambda, rls_x=(rls.alpha, adaptation.beta_at_reference(rls.beta)),
                            rls_p=((rls.p11, rls.p12), (rls.p12, rls.p22)), l_hat=net.l_hat, l_avg=net.l_avg,
                            n_periods=net.n_periods, engagements=self.detector.count, l_win=net.l_win,
                            info_win=net.info_win, n_windows=net.n_windows)

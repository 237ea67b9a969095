"""Controller.step: the tick in order, validity handling, closed-loop behaviour, no non-finite output."""

import math

import pytest
from clutch_synth import (DT_S, IDLE_RAD_S, EngineClutchRig, request_profile, rig_params, run_controller,
                          true_shape_nm)
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from clutchd.core.controller import Controller, ControllerParams
from clutchd.core.slip import SlipParams
from clutchd.core.tptm import TptmParams
from clutchd.core.types import (CTRL_FALLBACK, CTRL_LOCKED, CTRL_OPEN, CTRL_TORQUE, INPUT_SIGNAL_NAMES,
                                MODE_REQ_LOCK, MODE_REQ_OPEN, MODE_REQ_SLIP, OUTPUT_SIGNAL_NAMES, TickInputs)

PARAMS = ControllerParams()


def engaged_inputs(torque_req: float = 40.0) -> TickInputs:
    inp = TickInputs(eng_speed_rad_s=IDLE_RAD_S, mot_speed_rad_s=0.0, eng_torque_nom_nm=torque_req,
                     clutch_torque_req_nm=torque_req, clutch_mode_req=MODE_REQ_SLIP)
    inp.measurements_valid = inp.request_valid = True
    return inp


@pytest.mark.parametrize("method", ["independent", "rls"])
def test_closed_loop_torque_tracking_improves_to_within_2_percent(method):
    """Clutch 20 % stronger, touch point 0.2 bar earlier than nominal: the feedforward learns it."""
    controller = Controller(rig_params(method=method), DT_S)
    truth = (1.2, -0.2)
    # with the nominal maps this clutch would give 29 % too much torque
    p_nominal = controller.feedforward.fn.inverse(60.0)
    assert truth[0] * true_shape_nm(p_nominal - truth[1]) > 1.25 * 60.0
    records = run_controller(controller, truth, request_profile(60.0, 0.8, 0.4), 12, seed=4, torque_noise_nm=2.0)
    for record in records[9:]:
        assert abs(record.achieved_nm / record.requested_nm - 1.0) <= 0.02, record
    assert controller.detector.count == 12
    assert controller.learned_state().problem(controller.params) is None


@pytest.mark.parametrize("method", ["independent", "rls"])
@pytest.mark.parametrize("offset_nm", [2.0, -2.0])
def test_the_engine_torque_offset_is_the_maps_zero_not_its_shift(method, offset_nm):
    """An engine ECU reporting 2 Nm too much (or too little) puts that offset into the paper
    observer's T_ec_hat. Measured as the zero while the clutch is released between engagements and
    subtracted, it leaves the learned map and the tracking as with an exact torque; without the zero
    (time constant 0) the offset is learned as a shift and the hold misses its request by over 5 %."""
    truth = (1.1, 0.1)
    requests = request_profile(30.0, 0.8, 1.0) + [(MODE_REQ_OPEN, 0.0)] * 250
    achieved = {}
    for tau_s in (1.0, 0.0):
        controller = Controller(rig_params("paper", method=method, zero_time_constant_s=tau_s), DT_S)
        records = run_controller(controller, truth, requests, 12, seed=4, torque_noise_nm=2.0,
                                 torque_offset_nm=offset_nm)
        achieved[tau_s] = records[-1].achieved_nm / records[-1].requested_nm - 1.0
        if tau_s:
            assert controller.zero.zero_nm == pytest.approx(offset_nm, abs=0.1)
            alpha, beta = controller.adaptation.alpha, controller.adaptation.beta
            assert abs(alpha / truth[0] - 1.0) <= 0.02 and abs(beta - truth[1]) <= 0.03, (alpha, beta)
    assert abs(achieved[1.0]) <= 0.02
    assert abs(achieved[0.0]) > 0.05


@pytest.mark.parametrize("method", ["independent", "rls"])
@pytest.mark.parametrize("offset_nm", [2.0, -2.0])
def test_the_fused_estimate_learns_the_engine_torque_offset_while_the_clutch_is_open(method, offset_nm):
    """The fused filter carries the engine ECU's error as a state, pinned while the clutch is open
    (T_ec = the drag): the offset is learned there, not by the map's zero, and the map and the
    tracking come out as with an exact torque even with the zero switched off (alpha within the
    HIL's 3 %: one torque level leaves alpha and beta correlated, the hold is what shows)."""
    truth = (1.1, 0.1)
    requests = request_profile(30.0, 0.8, 1.0) + [(MODE_REQ_OPEN, 0.0)] * 250
    for tau_s in (1.0, 0.0):
        controller = Controller(rig_params("fused", method=method, zero_time_constant_s=tau_s), DT_S)
        records = run_controller(controller, truth, requests, 12, seed=4, torque_noise_nm=2.0,
                                 torque_offset_nm=offset_nm)
        # T_e_nom = T_e + offset, so the engine torque error d_e = T_e - l T_e_nom = -offset
        assert controller.fused.d_e == pytest.approx(-offset_nm, abs=0.2)
        assert abs(controller.zero.zero_nm) <= 0.2
        alpha, beta = controller.adaptation.alpha, controller.adaptation.beta
        assert abs(alpha / truth[0] - 1.0) <= 0.03 and abs(beta - truth[1]) <= 0.03, (alpha, beta)
        assert abs(records[-1].achieved_nm / records[-1].requested_nm - 1.0) <= 0.02


@pytest.mark.parametrize("method", ["independent", "rls"])
def test_the_packs_drag_is_neither_learned_nor_added_to_the_request(method):
    """A pack dragging 0.03 Nm s/rad transmits 2.5 Nm at idle slip without pressure. Taken off
    the samples and off the request, the hold gets its 30 Nm; without the drag model (0) the
    map still comes out right (the zero takes the drag in), but every hold carries the drag on
    top of its request."""
    truth = (1.1, 0.1)
    drag_nm_s_rad = 0.03
    requests = request_profile(30.0, 0.8, 1.0) + [(MODE_REQ_OPEN, 0.0)] * 250
    achieved = {}
    for modelled in (drag_nm_s_rad, 0.0):
        controller = Controller(rig_params(method=method, drag_nm_s_rad=modelled), DT_S)
        rig = EngineClutchRig(drag_nm_s_rad=drag_nm_s_rad)
        records = run_controller(controller, truth, requests, 12, seed=4, torque_noise_nm=2.0, rig=rig)
        achieved[modelled] = records[-1].achieved_nm - records[-1].requested_nm
        alpha, beta = controller.adaptation.alpha, controller.adaptation.beta
        assert abs(alpha / truth[0] - 1.0) <= 0.03 and abs(beta - truth[1]) <= 0.03, (modelled, alpha, beta)
    drag_nm = drag_nm_s_rad * IDLE_RAD_S
    assert abs(achieved[drag_nm_s_rad]) <= 0.02 * 30.0, achieved
    assert achieved[0.0] == pytest.approx(drag_nm, abs=0.02 * 30.0), achieved


@pytest.mark.parametrize("method", ["independent", "rls"])
def test_a_draggy_pack_released_is_not_an_engagement(method):
    """0.08 Nm s/rad: 6.7 Nm of drag at idle slip, above the detector's c4 (5 Nm). Were the drag
    detected as torque, the clutch would never read as released and nothing would be learned;
    taken off before the detection, every engagement is learned from and the hold gets its
    request."""
    drag_nm_s_rad = 0.08
    assert drag_nm_s_rad * IDLE_RAD_S > SlipParams().c4_nm
    requests = request_profile(30.0, 0.8, 1.0) + [(MODE_REQ_OPEN, 0.0)] * 250
    controller = Controller(rig_params(method=method, drag_nm_s_rad=drag_nm_s_rad), DT_S)
    rig = EngineClutchRig(drag_nm_s_rad=drag_nm_s_rad)
    records = run_controller(controller, (1.1, 0.1), requests, 12, seed=4, torque_noise_nm=2.0, rig=rig)
    # from the second on: the first ramp starts at t = 0, before any release has been seen (the
    # controller's rule; an estimate that lags, as the paper observer's, may read one in its ramp)
    assert all(record.learned_ticks for record in records[1:])
    assert abs(records[-1].achieved_nm / records[-1].requested_nm - 1.0) <= 0.02, records[-1]


@pytest.mark.parametrize("method", ["independent", "rls"])
def test_the_drag_follows_the_slip_when_the_motor_runs_faster(method):
    """Motor at twice the idle speed: the slip, the torque and the drag are negative, and the hold
    still gets its request (in magnitude) with the drag modelled."""
    drag_nm_s_rad = 0.03
    requests = request_profile(30.0, 0.8, 1.0) + [(MODE_REQ_OPEN, 0.0)] * 250
    controller = Controller(rig_params(method=method, drag_nm_s_rad=drag_nm_s_rad), DT_S)
    rig = EngineClutchRig(drag_nm_s_rad=drag_nm_s_rad, w_m_rad_s=2.0 * IDLE_RAD_S)
    records = run_controller(controller, (1.1, 0.1), requests, 12, seed=4, torque_noise_nm=2.0, rig=rig)
    assert records[-1].achieved_nm < 0.0
    assert abs(-records[-1].achieved_nm / records[-1].requested_nm - 1.0) <= 0.02, records[-1]
    assert abs(controller.zero.zero_nm) <= 0.2


@pytest.mark.parametrize("method", ["independent", "rls"])
@pytest.mark.parametrize("drag_nm_s_rad", [0.0, TptmParams().drag_nm_s_rad])
@pytest.mark.parametrize("speed", ["eng_speed_rad_s", "mot_speed_rad_s"])
def test_an_infinite_speed_marked_valid_does_not_end_the_learning(method, drag_nm_s_rad, speed):
    """One tick of an infinite speed with the measurements marked valid (a shell's validity
    check gone wrong): the drag, the zero and the pack stay finite, and the next engagements
    are learned from as before."""
    controller = Controller(rig_params(method=method, drag_nm_s_rad=drag_nm_s_rad), DT_S)
    # released long enough that the zero is measured when the bad tick comes
    run_controller(controller, (1.1, -0.1), request_profile(40.0, 0.8, 0.4) + [(MODE_REQ_OPEN, 0.0)] * 200, 1,
                   seed=1)
    inp = TickInputs()
    inp.measurements_valid = inp.request_valid = True
    inp.clutch_mode_req, inp.eng_speed_rad_s, inp.eng_torque_nom_nm = MODE_REQ_OPEN, IDLE_RAD_S, 0.0
    setattr(inp, speed, math.inf)
    for name in OUTPUT_SIGNAL_NAMES:
        assert math.isfinite(getattr(controller.step(inp), name)), name
    records = run_controller(controller, (1.1, -0.1), request_profile(40.0, 0.8, 0.4), 5, seed=2)
    assert math.isfinite(controller.zero.zero_nm) and math.isfinite(controller.pack.factor)
    assert all(record.learned_ticks for record in records)


@pytest.mark.parametrize("method", ["independent", "rls"])
def test_learning_switched_off_keeps_the_map_as_loaded(method):
    """learn false: 3 engagements against a clutch 20 % stronger and 0.2 bar shifted leave alpha
    and beta nominal (the same engagements learned move them), and the hold misses by the map's
    error."""
    truth = (1.2, -0.2)
    for learn in (False, True):
        controller = Controller(rig_params(method=method, learn=learn), DT_S)
        records = run_controller(controller, truth, request_profile(40.0, 0.8, 0.4), 3, seed=2)
        moved = (controller.adaptation.alpha - 1.0, controller.adaptation.beta)
        if learn:
            assert abs(moved[0]) > 0.05 or abs(moved[1]) > 0.1
        else:
            assert moved == (0.0, 0.0) and not any(record.learned_ticks for record in records)
            assert records[-1].achieved_nm > 1.25 * 40.0


@pytest.mark.parametrize("method", ["independent", "rls"])
def test_nothing_is_learned_while_the_commands_do_not_reach_the_bus(method):
    """Commands lost on the way (sends failing, another node on clutchd's IDs): the clutch acts
    on something else than clutchd's p_t (here 70 % of it), so its torque contradicts the map
    from p_t. Those ticks must leave alpha and beta as they were; the same ticks reported as
    delivered (a chain that really lost 30 %) are learned from."""
    moved = {}
    for delivered in (False, True):
        controller = Controller(rig_params(method=method), DT_S)
        truth = (1.0, 0.0)
        run_controller(controller, truth, request_profile(40.0, 0.8, 0.4), 3, seed=2)
        before = (controller.adaptation.alpha, controller.adaptation.beta)
        run_controller(controller, truth, request_profile(40.0, 0.8, 0.4), 3, seed=3,
                       command_delivered=delivered, applied_factor=0.7)
        assert controller.detector.count == 6
        moved[delivered] = (controller.adaptation.alpha - before[0], controller.adaptation.beta - before[1])
    assert moved[False] == (0.0, 0.0)
    assert abs(moved[True][0]) > 0.05 or abs(moved[True][1]) > 0.1


@pytest.mark.parametrize("method", ["independent", "rls"])
def test_an_engagement_resumed_after_a_dead_bus_teaches_nothing(method):
    """A dead bus inside a slip hold (soak run 40 had one before a slip engagement): the actuator
    opens on its timeout, the observer restarts, and when the bus returns the clutch grabs again
    out of a transient the map does not describe. Only an engagement entered from a released
    clutch with valid data since is learned from: nothing more in this one, the next one again."""
    controller = Controller(rig_params(method=method), DT_S)
    requests = request_profile(40.0, 0.8, 2.0)             # ramp ticks 0-79, hold 80-279
    dead = range(100, 130)
    truth = (1.1, -0.1)
    run_controller(controller, truth, requests, 1, seed=4)   # ends released
    faulted, after = run_controller(controller, truth, requests, 1, seed=5, dead_ticks=dead) + \
        run_controller(controller, truth, requests, 1, seed=6)
    # the grab after the dead bus is an engagement of its own (the restarted observer is not
    # settled for longer than the detector's hold-off), entered from no release
    assert controller.detector.count == 4
    assert faulted.learned_ticks and max(faulted.learned_ticks) < dead.start
    # the same hold without the dead bus is learned from to its end; and so is the next engagement
    assert max(after.learned_ticks) > dead.stop + 100


def test_step_returns_the_same_outputs_object():
    controller = Controller(PARAMS, DT_S)
    out = controller.step(engaged_inputs())
    assert controller.step(engaged_inputs()) is out


def test_invalid_request_ramps_to_fallback_at_the_configured_rate():
    controller = Controller(PARAMS, DT_S)
    inp = engaged_inputs(142.0)                # 5 bar nominal
    inp.measurements_valid = False             # no adaptation: the nominal map applies
    for _ in range(100):
        controller.step(inp)
    assert controller.out.target_pressure_bar == pytest.approx(5.0, abs=0.05)
    inp.request_valid = False
    pressures = [controller.step(inp).target_pressure_bar for _ in range(150)]
    assert controller.out.ctrl_mode == CTRL_FALLBACK
    steps = [a - b for a, b in zip(pressures, pressures[1:])]
    assert max(steps) == pytest.approx(PARAMS.fallback.rate_bar_s * DT_S)
    assert pressures[-1] == PARAMS.fallback.pressure_bar


@pytest.mark.parametrize("mode, torque", [(math.nan, 40.0), (7.0, 40.0), (MODE_REQ_SLIP, math.nan),
                                          (MODE_REQ_SLIP, 1e6)])
def test_unusable_request_is_treated_as_invalid(mode, torque):
    controller = Controller(PARAMS, DT_S)
    inp = engaged_inputs()
    inp.clutch_mode_req, inp.clutch_torque_req_nm = mode, torque
    assert controller.step(inp).ctrl_mode == CTRL_FALLBACK


def test_modes_follow_the_request():
    controller = Controller(PARAMS, DT_S)
    inp = engaged_inputs()
    assert controller.step(inp).ctrl_mode == CTRL_TORQUE
    inp.clutch_mode_req = MODE_REQ_LOCK
    for _ in range(100):
        controller.step(inp)
    assert controller.out.ctrl_mode == CTRL_LOCKED
    assert controller.out.target_pressure_bar == PARAMS.feedforward.p_lock_bar
    inp.clutch_mode_req = MODE_REQ_OPEN
    for _ in range(100):
        controller.step(inp)
    assert controller.out.ctrl_mode == CTRL_OPEN and controller.out.target_pressure_bar == 0.0
    assert controller.out.target_current_ma == 0.0


def test_invalid_measurements_freeze_estimation_but_not_the_feedforward():
    controller = Controller(rig_params(), DT_S)
    rig = EngineClutchRig()
    run_controller(controller, (1.2, -0.2), request_profile(60.0, 0.8, 0.4), 3, seed=1, rig=rig)
    frozen = controller.learned_state()
    t_hat = controller.out.est_clutch_torque_nm
    inp = engaged_inputs(80.0)
    inp.measurements_valid = False
    for k in range(200):
        inp.eng_speed_rad_s = IDLE_RAD_S - 0.2 * k       # whatever the sensors say now
        inp.eng_torque_nom_nm = 300.0
        out = controller.step(inp)
        assert out.estimation_frozen and not out.adapt_active
    assert controller.learned_state() == frozen
    assert out.est_clutch_torque_nm == t_hat
    # the feedforward went on, with the learned map
    assert out.ctrl_mode == CTRL_TORQUE
    expected = controller.feedforward.fn.inverse(80.0 / out.slope_gain) + out.parallel_shift_bar
    assert out.target_pressure_bar == pytest.approx(expected)


def test_engine_torque_for_the_observer_is_the_compensated_one():
    controller = Controller(PARAMS, DT_S)
    out = controller.step(engaged_inputs(50.0))
    assert out.est_eng_torque_nm == pytest.approx(controller.netorque.torque_constant * 50.0)
    assert out.torque_constant == controller.netorque.torque_constant


ANY_FLOAT = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([math.nan, math.inf, -math.inf, 0.0, -0.0, 1e308, -1e308, 5e-324]),
    st.floats(-2000.0, 2000.0),
)
MODE = st.one_of(st.sampled_from([MODE_REQ_OPEN, MODE_REQ_SLIP, MODE_REQ_LOCK]), ANY_FLOAT)
TICK = st.fixed_dictionaries({name: MODE if name == "clutch_mode_req" else ANY_FLOAT for name in INPUT_SIGNAL_NAMES})
TICKS = st.lists(st.tuples(TICK, st.booleans(), st.booleans()), min_size=1, max_size=60)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(TICKS, st.sampled_from(["independent", "rls"]), st.sampled_from([0.0, TptmParams().drag_nm_s_rad]))
def test_no_nan_or_inf_leaves_step_and_learned_values_stay_in_bounds(ticks, method, drag_nm_s_rad):
    params = rig_params(method=method, drag_nm_s_rad=drag_nm_s_rad)
    controller = Controller(params, DT_S)
    # start mid-engagement so every path (detection, both adapters) is live when garbage arrives
    run_controller(controller, (1.1, -0.1), request_profile(50.0, 0.6, 0.2)[:70], 1, seed=0)
    inp = TickInputs()
    for values, meas_valid, req_valid in ticks:
        for name, value in values.items():
            setattr(inp, name, value)
        inp.measurements_valid, inp.request_valid = meas_valid, req_valid
        out = controller.step(inp)
        for name in OUTPUT_SIGNAL_NAMES:
            value = getattr(out, name)
            assert math.isfinite(value), (name, value)
        assert params.gate.p_min_bar <= out.target_pressure_bar <= params.gate.p_max_bar
    assert controller.learned_state().problem(params) is None
    assert math.isfinite(controller.zero.zero_nm) and math.isfinite(controller.zero.rate_nm_s)

"""Learned values (method.md 6): versioned, keyed to the configuration, never out of bounds."""

import json
import math

import pytest

from clutchd.core.controller import Controller, ControllerParams
from clutchd.core.learned import LEARNED_STATE_VERSION, LearnedState, config_key
from clutchd.core.tptm import TptmParams
from clutchd.core.types import MODE_REQ_OPEN, TickInputs

PARAMS = ControllerParams()


def learned_dict(**changes) -> dict:
    d = LearnedState.nominal(PARAMS).to_dict()
    d.update(alpha=1.1, beta_bar=-0.1, lambda_bar=0.9, rls_x=[1.05, -0.12], l_hat=1.2, l_avg=1.15,
             n_periods=7, engagements=33, m_lambda=2, delta_bar=0.93, n_delta=12)
    d.update(changes)
    return d


def test_nominal_state_is_within_bounds_and_json_round_trips():
    nominal = LearnedState.nominal(PARAMS)
    assert nominal.problem(PARAMS) is None
    assert (nominal.alpha, nominal.beta_bar, nominal.l_hat) == (1.0, 0.0, 1.0)
    text = json.dumps(nominal.to_dict())
    state, problem = LearnedState.from_dict(json.loads(text), PARAMS)
    assert problem is None and state == nominal


def test_a_learned_state_round_trips():
    state, problem = LearnedState.from_dict(json.loads(json.dumps(learned_dict())), PARAMS)
    assert problem is None
    assert state.alpha == 1.1 and state.rls_x == (1.05, -0.12) and state.engagements == 33
    assert state.to_dict() == learned_dict()


@pytest.mark.parametrize("d, reason", [
    ("not a dict", "corrupt"),
    ([1, 2], "corrupt"),
    ({k: v for k, v in learned_dict().items() if k != "alpha"}, "alpha"),
    (learned_dict(version=LEARNED_STATE_VERSION + 1), "version"),
    (learned_dict(config_key="0123456789abcdef"), "config_key"),
    (learned_dict(alpha=math.nan), "alpha"),
    (learned_dict(alpha="1.1"), "alpha"),
    (learned_dict(alpha=True), "alpha"),
    (learned_dict(alpha=PARAMS.tptm.alpha_max + 0.01), "alpha"),
    (learned_dict(beta_bar=PARAMS.tptm.beta_min_bar - 0.01, lambda_bar=1.0 + PARAMS.tptm.beta_min_bar - 0.01),
     "beta_bar"),
    (learned_dict(lambda_bar=1.3), "lambda_bar"),
    (learned_dict(rls_x=[1.0]), "rls_x"),
    (learned_dict(rls_x=[1.0, 5.0]), "rls beta"),
    (learned_dict(rls_p=[[0.04, 0.01], [0.0, 0.09]]), "symmetric"),
    (learned_dict(rls_p=[[0.04, 0.06], [0.06, 0.09]]), "correlation"),
    (learned_dict(rls_p=[[20.0, 0.0], [0.0, 0.09]]), "rls_p[0][0]"),
    (learned_dict(rls_p="eye"), "rls_p"),
    (learned_dict(l_hat=PARAMS.netorque.l_max * 2), "l_hat"),
    (learned_dict(l_avg=-math.inf), "l_avg"),
    (learned_dict(engagements=-1), "engagements"),
    (learned_dict(n_periods=2.5), "n_periods"),
    (learned_dict(version=0), "version 0 is not"),
    ({k: v for k, v in learned_dict().items() if k != "l_win"}, "l_win"),
    (learned_dict(l_win=PARAMS.netorque.l_max + 0.1), "l_win"),
    (learned_dict(info_win=-1.0), "info_win"),
    (learned_dict(info_win=PARAMS.netorque.win_info_max * 2), "info_win"),
    (learned_dict(info_win=math.inf), "info_win"),
    (learned_dict(n_windows=-1), "n_windows"),
])
def test_corrupt_mismatched_or_out_of_bounds_state_gives_nominal_and_a_reason(d, reason):
    state, problem = LearnedState.from_dict(d, PARAMS)
    assert state == LearnedState.nominal(PARAMS)
    assert problem is not None and reason in problem and "\n" not in problem


def test_a_version_1_file_keeps_what_the_clutch_learned_with_no_window_learned():
    d = {k: v for k, v in learned_dict(version=1, alpha=1.1, l_hat=1.2, l_avg=1.2).items()
         if k not in ("l_win", "info_win", "n_windows")}
    state, problem = LearnedState.from_dict(d, PARAMS)
    assert problem is None
    assert (state.alpha, state.l_hat, state.l_avg) == (1.1, 1.2, 1.2)
    assert (state.l_win, state.info_win, state.n_windows) == (1.0, 0.0, 0)
    assert state.version == LEARNED_STATE_VERSION


def test_the_windows_torque_constant_round_trips():
    d = learned_dict(l_win=1.37, info_win=2.5e4, n_windows=12)
    state, problem = LearnedState.from_dict(json.loads(json.dumps(d)), PARAMS)
    assert problem is None
    assert (state.l_win, state.info_win, state.n_windows) == (1.37, 2.5e4, 12)
    assert state.to_dict() == d
    nominal = LearnedState.nominal(PARAMS)
    assert (nominal.l_win, nominal.info_win, nominal.n_windows) == (1.0, 0.0, 0)


def test_config_key_follows_maps_and_bounds():
    other_map = ControllerParams(tptm=TptmParams(torque_nm=(0.0, 0.0, 5.0, 10.0, 26.0, 44.0, 63.0, 102.0, 142.0,
                                                           182.0, 262.0, 342.0)))
    other_bounds = ControllerParams(tptm=TptmParams(alpha_max=1.8))
    other_tuning = ControllerParams(tptm=TptmParams(method="rls"))
    assert config_key(other_map) != config_key(PARAMS)
    assert config_key(other_bounds) != config_key(PARAMS)
    assert config_key(other_tuning) == config_key(PARAMS)     # learned values stay valid across tuning
    state, problem = LearnedState.from_dict(learned_dict(), other_map)
    assert problem is not None and "config_key" in problem


def test_controller_starts_from_a_restored_state_and_snapshots_it():
    state, _ = LearnedState.from_dict(learned_dict(), PARAMS)
    controller = Controller(PARAMS, 0.01, state)
    snapshot = controller.learned_state()
    assert snapshot == state
    assert controller.out.slope_gain == 1.1 and controller.out.parallel_shift_bar == -0.1


def test_controller_refuses_a_state_that_does_not_fit():
    state, _ = LearnedState.from_dict(learned_dict(), PARAMS)
    with pytest.raises(ValueError):
        Controller(ControllerParams(tptm=TptmParams(alpha_max=1.05)), 0.01, state)


def test_beta_follows_the_oil_temperature_and_is_persisted_at_the_reference():
    """The touch point's nominal oil temperature sensitivity moves beta_hat (both adapters) with the
    measured oil temperature; the learned state keeps the values at temp_ref_degc, so a restart at
    another temperature starts from the same clutch."""
    controller = Controller(PARAMS, 0.01)
    inp = TickInputs(eng_speed_rad_s=84.0, mot_speed_rad_s=0.0, clutch_mode_req=MODE_REQ_OPEN,
                     measurements_valid=True, request_valid=True, oil_temp_degc=60.0)
    controller.step(inp)
    shift = PARAMS.tptm.touch_point_per_k_bar * (60.0 - PARAMS.tptm.temp_ref_degc)
    assert controller.adaptation.independent.beta == pytest.approx(shift, abs=1e-12)
    assert controller.adaptation.rls.beta == pytest.approx(shift, abs=1e-12)
    assert controller.out.parallel_shift_bar == pytest.approx(shift, abs=1e-12)
    state = controller.learned_state()
    assert state.beta_bar == pytest.approx(0.0, abs=1e-12) and state.rls_x[1] == pytest.approx(0.0, abs=1e-12)
    # an unbelievable temperature moves nothing
    inp.oil_temp_degc = 1e6
    controller.step(inp)
    assert controller.adaptation.independent.beta == pytest.approx(shift, abs=1e-12)

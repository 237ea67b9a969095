"""Ground truth: alpha/beta are the chain target pressure -> torque, exactly."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest

from clutchd.sim.clutch import ClutchParams
from clutchd.sim.plant import InitialState, Plant, PlantParams
from clutchd.sim.tables import Table
from clutchd.sim.truth import EngagementCounter, NominalTptmParams, TptmTruth, TruthParams

NOMINAL = NominalTptmParams()
F_N = Table(NOMINAL.pressure_bar, NOMINAL.torque_nm)


def slipping_plant(clutch: ClutchParams) -> Plant:
    """Engine held at idle by hand, vehicle braked, a pack too heavy to warm measurably."""
    p = PlantParams()
    p = replace(p, clutch=replace(clutch, drag_nm_s_rad=0.0),
                thermal=replace(p.thermal, pack_heat_capacity_j_k=1e6, oil_init_degc=60.0, pack_init_degc=60.0,
                                ambient_degc=60.0),
                initial=InitialState(engine_running=True))
    plant = Plant(p)
    plant.brake_torque_nm = 3000.0
    return plant


def settle(plant: Plant, p_target_bar: float) -> None:
    plant.actuator.command(plant.t_s, p_target_bar)
    for _ in range(100):     # 1 s >> dead time + 5 lag time constants
        plant.w_e = 800.0 * math.pi / 30.0
        plant.advance(10)


@pytest.mark.parametrize("gain, kiss", [(1.0, 1.0), (0.85, 1.3), (1.25, 0.7)])
def test_truth_alpha_beta_reproduce_the_settled_target_to_torque_chain(gain, kiss):
    plant = slipping_plant(ClutchParams(friction_gain_ref=gain, kiss_ref_bar=kiss, temp_ref_degc=60.0))
    truth = TptmTruth(NOMINAL, plant.params.clutch.pack_dp_bar, plant.params.clutch.pack_torque_nm, 0.0)
    act, pack = plant.actuator, plant.pack
    alpha = truth.alpha(pack.friction_gain)
    beta = truth.beta_bar(pack.kiss_bar, act.play_bar)
    assert alpha == pytest.approx(gain, rel=1e-3)
    assert beta == pytest.approx(kiss - 1.0 + act.play_bar / 2, rel=1e-3)
    assert beta - (pack.kiss_bar - truth.lambda_n_bar) == pytest.approx(act.play_bar / 2)
    for p_t, branch in ((1.8, 1), (2.4, 1), (3.5, 1), (5.0, 1), (4.0, -1), (2.6, -1)):
        settle(plant, p_t)
        # truth of the state now (the pack warms a few mK per step)
        alpha = truth.alpha(pack.friction_gain)
        beta = truth.beta_bar(pack.kiss_bar, act.play_bar)
        # rising branch: T = alpha f_n(p_t - beta); falling: the play's offset flips sign
        expected = alpha * F_N(p_t - beta + (0.0 if branch > 0 else act.play_bar))
        assert plant.clutch_torque_nm == pytest.approx(expected, rel=1e-6)


def test_truth_scale_of_a_proportional_pack_curve():
    clutch = ClutchParams()
    doubled = tuple(2.0 * t for t in clutch.pack_torque_nm)
    truth = TptmTruth(NOMINAL, clutch.pack_dp_bar, doubled, 0.0)
    assert truth.alpha(1.0) == pytest.approx(2.0)


def test_truth_refuses_a_pack_curve_of_another_shape():
    clutch = ClutchParams()
    bent = clutch.pack_torque_nm[:3] + tuple(t * 1.1 for t in clutch.pack_torque_nm[3:])
    with pytest.raises(ValueError, match="shape"):
        TptmTruth(NOMINAL, clutch.pack_dp_bar, bent, 0.0)


def test_beta_of_a_current_driven_actuator_includes_the_cpm_offset():
    clutch = ClutchParams()
    truth = TptmTruth(NOMINAL, clutch.pack_dp_bar, clutch.pack_torque_nm, cpm_offset_bar=0.2)
    assert truth.beta_bar(1.0, 0.1) == pytest.approx(0.05 - 0.2)


def test_nominal_intercept():
    assert NOMINAL.intercept_bar == 1.0


def test_engagement_counter_has_hysteresis():
    counter = EngagementCounter(TruthParams(engage_threshold_nm=3.0, release_threshold_nm=1.0))
    for cap in (0.0, 2.0, 3.5, 2.0, 3.5, 0.5, 0.9, 2.9, 3.1, 0.0):
        counter.update(cap)
    assert (counter.engagements, counter.disengagements, counter.engaged) == (2, 2, False)

"""Vehicles drawn per seed: reproducible, within their spreads, and what the truth describes."""

from __future__ import annotations

from dataclasses import fields

import pytest

from clutchd.sim.ecus import VirtualVehicle
from clutchd.sim.scenario import VariationParams, load_scenario, scenario_with
from clutchd.sim.variation import DRAWS, describe_vehicle, draw_vehicle

SPREADS = VariationParams(inertia_rel=0.05, shaft_rel=0.2, actuator_delay_rel=0.2, actuator_lag_rel=0.2,
                          play_rel=0.2, touch_point_bar=0.1, friction_rel=0.08, mot_torque_offset_nm=1.0,
                          mot_torque_gain_rel=0.1)


def varied(seed: int, spreads: VariationParams = SPREADS):
    return scenario_with(load_scenario("idle-slip"), seed=seed, variation=spreads)


def test_every_spread_draws_something():
    assert {spread for _, spread, _ in DRAWS} == {f.name for f in fields(VariationParams)}


def test_same_seed_same_vehicle_other_seed_other_vehicle():
    first, again, other = (describe_vehicle(draw_vehicle(varied(s))) for s in (4, 4, 5))
    assert first == again
    nominal = describe_vehicle(varied(4))
    for path, _, _ in DRAWS:
        assert first[path] != other[path] and first[path] != nominal[path], path


@pytest.mark.parametrize("seed", range(1, 21))
def test_drawn_values_lie_within_their_spreads(seed):
    sc = varied(seed)
    nominal, drawn = describe_vehicle(sc), describe_vehicle(draw_vehicle(sc))
    for path, spread_name, relative in DRAWS:
        spread = getattr(SPREADS, spread_name)
        if isinstance(nominal[path], tuple):     # a table: every entry by the same factor
            factors = {round(d / n, 12) for d, n in zip(drawn[path], nominal[path])}
            assert len(factors) == 1, path
            assert abs(factors.pop() - 1.0) <= spread, path
        elif relative:
            assert abs(drawn[path] / nominal[path] - 1.0) <= spread, path
        else:
            assert abs(drawn[path] - nominal[path]) <= spread, path


def test_zero_spread_keeps_the_scenario_and_a_zero_spread_its_field():
    sc = load_scenario("idle-slip")
    assert draw_vehicle(sc) is sc
    only_friction = describe_vehicle(draw_vehicle(varied(4, VariationParams(friction_rel=0.08))))
    nominal = describe_vehicle(varied(4))
    assert only_friction["plant.clutch.friction_gain_ref"] != nominal["plant.clutch.friction_gain_ref"]
    assert {k: v for k, v in only_friction.items() if k != "plant.clutch.friction_gain_ref"} == \
        {k: v for k, v in nominal.items() if k != "plant.clutch.friction_gain_ref"}
    # each value has its own draw: switching another spread on leaves it as it was
    all_on = describe_vehicle(draw_vehicle(varied(4)))
    assert all_on["plant.clutch.friction_gain_ref"] == only_friction["plant.clutch.friction_gain_ref"]


def test_the_vehicle_and_its_truth_are_the_drawn_ones():
    sc = varied(7)
    vv = VirtualVehicle(sc)
    drawn = vv.describe()
    assert drawn == describe_vehicle(draw_vehicle(sc)) and vv.scenario == draw_vehicle(sc)
    assert vv.plant.J_m == drawn["plant.motor.inertia_kg_m2"]
    assert vv.plant.actuator.params.dead_time_s == drawn["plant.actuator.dead_time_s"]
    vv.step_to(0.0)                 # the first truth row: the vehicle as built
    row = vv.truth.last()
    # idle-slip starts at the reference temperature (40 degC): alpha = friction gain (the pack
    # curve is f_n's shape at scale 1), beta = touch point - lambda_n + half the play at 40 degC
    play = vv.plant.actuator.play_bar
    assert row["alpha"] == pytest.approx(drawn["plant.clutch.friction_gain_ref"], rel=1e-9)
    assert row["beta_touch_bar"] == pytest.approx(drawn["plant.clutch.kiss_ref_bar"] - 1.0, abs=1e-9)
    assert row["beta_bar"] == pytest.approx(row["beta_touch_bar"] + play / 2, abs=1e-12)
    nominal_play = VirtualVehicle(scenario_with(sc, variation=VariationParams())).plant.actuator.play_bar
    assert play / nominal_play == pytest.approx(drawn["plant.actuator.play_width_bar"][0]
                                                / sc.plant.actuator.play_width_bar[0], rel=1e-9)


def test_a_draw_outside_a_fields_bounds_is_refused():
    # the engine inertia at its lower bound: every vehicle drawn below it is refused
    sc = scenario_with(varied(1), **{"plant.engine.inertia_kg_m2": 0.01})
    refused = 0
    for seed in range(1, 11):
        try:
            draw_vehicle(scenario_with(sc, seed=seed))
        except ValueError as exc:
            assert "plant.engine.inertia_kg_m2" in str(exc) and "bounds" in str(exc)
            refused += 1
    assert 0 < refused < 10


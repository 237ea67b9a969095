"""Vehicles drawn per seed: the scenario's vehicle with its parts spread as in a fleet.

``draw_vehicle(scenario)`` returns the scenario with the fields of ``DRAWS`` replaced
by values drawn uniformly around the configured nominal x_n, with the spread s of the
``scenario.variation`` field named beside each (``VariationParams``):

    relative   x = x_n (1 + s u)          (a table: every entry times the same factor)
    absolute   x = x_n + s u,             u ~ U(-1, 1)

from one RNG seeded with the scenario seed and "variation", one u per row of ``DRAWS``
in its order, whatever the spreads (a spread of 0 keeps the nominal): so vehicle N's
inertias stay the same when, say, the friction spread is switched on. All spreads 0:
no draw, the scenario itself. The drawn scenario is validated again (every section's
rules, and each drawn value against its field's bounds).

``VirtualVehicle`` applies it once when built, so its plant, its ECUs and its truth
(alpha from the drawn friction, beta from the drawn touch point and play) are those
of the drawn vehicle; ``describe_vehicle`` lists the drawn values for reports.
"""

from __future__ import annotations

import random
from dataclasses import fields
from functools import reduce
from typing import Any

from clutchd.params import require
from clutchd.sim.scenario import Scenario, VariationParams, scenario_with

RELATIVE = True
ABSOLUTE = False

# (drawn field of the scenario, spread field of VariationParams, relative or absolute)
DRAWS: tuple[tuple[str, str, bool], ...] = (
    ("plant.engine.inertia_kg_m2", "inertia_rel", RELATIVE),
    ("plant.motor.inertia_kg_m2", "inertia_rel", RELATIVE),
    ("plant.transmission.input_inertia_kg_m2", "inertia_rel", RELATIVE),
    ("plant.vehicle.shaft_stiffness_nm_rad", "shaft_rel", RELATIVE),
    ("plant.vehicle.shaft_damping_nm_s_rad", "shaft_rel", RELATIVE),
    ("plant.actuator.dead_time_s", "actuator_delay_rel", RELATIVE),
    ("plant.actuator.lag_time_constant_s", "actuator_lag_rel", RELATIVE),
    ("plant.actuator.play_width_bar", "play_rel", RELATIVE),
    ("plant.clutch.kiss_ref_bar", "touch_point_bar", ABSOLUTE),
    ("plant.clutch.friction_gain_ref", "friction_rel", RELATIVE),
    ("sensors.mot_torque_offset_nm", "mot_torque_offset_nm", ABSOLUTE),
    ("plant.motor.torque_report_gain", "mot_torque_gain_rel", RELATIVE),
)


def _get(scenario: Scenario, path: str) -> Any:
    return reduce(getattr, path.split("."), scenario)


def _drawn(nominal: Any, spread: float, relative: bool, u: float) -> Any:
    if relative:
        factor = 1.0 + spread * u
        return tuple(x * factor for x in nominal) if isinstance(nominal, tuple) else nominal * factor
    return nominal + spread * u


def _check_bounds(scenario: Scenario, path: str) -> None:
    """The drawn value(s) of ``path`` within the ``param`` bounds of its field."""
    *owner_path, name = path.split(".")
    owner = reduce(getattr, owner_path, scenario)
    meta = next(f.metadata for f in fields(owner) if f.name == name)
    lo, hi = meta.get("lo"), meta.get("hi")
    value = getattr(owner, name)
    for x in value if isinstance(value, tuple) else (value,):
        require((lo is None or x >= lo) and (hi is None or x <= hi),
                f"variation: drawn {path} = {x:.6g} is outside its bounds [{lo}, {hi}]")


def draw_vehicle(scenario: Scenario) -> Scenario:
    """The vehicle of ``scenario.seed`` (module docstring); raises ``ValueError`` if a drawn
    value breaks a rule or bound of its section."""
    spreads = scenario.variation
    if spreads == VariationParams():
        return scenario
    rng = random.Random(f"{scenario.seed}:variation")
    changes = {}
    for path, spread_name, relative in DRAWS:
        u = rng.uniform(-1.0, 1.0)
        changes[path] = _drawn(_get(scenario, path), getattr(spreads, spread_name), relative, u)
    drawn = scenario_with(scenario, **changes)
    for path in changes:
        _check_bounds(drawn, path)
    return drawn


def describe_vehicle(scenario: Scenario) -> dict[str, Any]:
    """The seed and the value of every field ``draw_vehicle`` draws, by dotted path."""
    return {"seed": scenario.seed, **{path: _get(scenario, path) for path, _, _ in DRAWS}}

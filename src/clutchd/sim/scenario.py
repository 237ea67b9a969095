"""Scenarios as data: a YAML file -> one frozen ``Scenario`` (every field has a default).

A scenario names the hybrid controller's programme (``kind``), the true plant
(any ``PlantParams`` field can be overridden), the engine ECU's torque error
(``engine_ecu.torque_factor`` = c), sensor noise, frame timing, a seed and the
spread of the vehicles drawn per seed (``variation``, ``variation.draw_vehicle``:
vehicle N is ``scenario_with(sc, seed=N)``). Every feature that makes the
vehicle harder than the shipped idle-slip and drive ones is off by default.
Shipped ones live in ``clutchd/sim/scenarios/`` and are found by name
(``load_scenario("idle-slip")``); any other argument is a path to a user's file.
Unknown keys and out-of-range values are rejected with file, line and key path
(``clutchd.configload``).

Schema (nesting = dataclasses; see each class for units and bounds):

    name, kind (idle-slip | drive), duration_s, seed
    plant:      dt_s, engine, motor, clutch, thermal, actuator, piston,
                transmission, vehicle, initial          (plant.PlantParams)
                engine.cylinders (crank ripple order), vehicle.backlash_rad (driveline
                lash at the output shaft twist, 0 = none)
    engine_ecu: idle_speed_rpm, torque_factor, map_error_*, PI gains  (engine.EngineEcuParams)
    sensors:    noise sigmas; {eng,mot,trans_in,wheel}_speed_noise: angle | white;
                crank_ripple_rpm, crank_ripple_rpm_per_nm (EngSpeed ripple);
                mot_torque_offset_nm, mot_torque_offset_drift_nm,
                mot_torque_offset_period_s (MotTorque offset)   (sensors.SensorParams)
    restbus:    e2e, jitter_s, loss_probability, timing.<FRAME>.{offset_s, clock_ppm}
    truth:      nominal (f_n tables), engagement thresholds  (truth.TruthParams)
    idle_slip:  blocks.<name>.{start_s, count, interval_s, ramp_up_s, hold_s,
                ramp_down_s, torque_nm[]}, brake_torque_nm, engine_load_feedforward,
                neutral, motor_speed_rpm, motor_speed_kp_nm_s_rad, motor_speed_ki_nm_rad,
                motor_integrator_nm                     (hcu.IdleSlipParams)
    drive:      cycle.<name>.{duration_s, speed_kph, mode}, repeat, driver and
                transition settings; the cycle repeats until duration_s   (hcu.DriveParams)
    variation:  inertia_rel, shaft_rel, actuator_delay_rel, actuator_lag_rel, play_rel,
                touch_point_bar, friction_rel, mot_torque_offset_nm,
                mot_torque_gain_rel                     (VariationParams)
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Any, Literal

from clutchd.configload import load_dataclass
from clutchd.params import param, require
from clutchd.sim.engine import EngineEcuParams
from clutchd.sim.hcu import DriveParams, IdleSlipParams
from clutchd.sim.plant import PlantParams
from clutchd.sim.sensors import RestbusParams, SensorParams
from clutchd.sim.truth import TruthParams


@dataclass(frozen=True)
class VariationParams:
    """Spreads of the vehicle drawn per seed (``variation.draw_vehicle``), all 0: no draw.

    Each value is drawn uniformly in [nominal - spread, nominal + spread] (``*_rel``:
    spread = nominal x that fraction) around the scenario's configured nominal, once,
    when the ``VirtualVehicle`` is built; the truth describes the drawn vehicle.
    Production spreads: inertias a few %, shaft stiffness and damping ~20 %, actuator
    dead time, lag and hysteresis ~20 %, touch point ~0.1 bar, friction ~8 %.
    """

    inertia_rel: float = param(0.0, 0.0, 0.5, "", "J_e, J_m, J_c (each drawn)")
    shaft_rel: float = param(0.0, 0.0, 0.5, "", "k_o and b_o of the output shaft (each drawn)")
    actuator_delay_rel: float = param(0.0, 0.0, 0.5, "", "actuator.dead_time_s")
    actuator_lag_rel: float = param(0.0, 0.0, 0.5, "", "actuator.lag_time_constant_s")
    play_rel: float = param(0.0, 0.0, 0.5, "", "actuator.play_width_bar, the whole table by one factor")
    touch_point_bar: float = param(0.0, 0.0, 0.5, "bar", "clutch.kiss_ref_bar")
    friction_rel: float = param(0.0, 0.0, 0.5, "", "clutch.friction_gain_ref")
    mot_torque_offset_nm: float = param(0.0, 0.0, 20.0, "Nm", "sensors.mot_torque_offset_nm")
    mot_torque_gain_rel: float = param(0.0, 0.0, 0.5, "", "motor.torque_report_gain")


@dataclass(frozen=True)
class Scenario:
    name: str = "idle-slip"
    kind: Literal["idle-slip", "drive"] = "idle-slip"
    duration_s: float = param(400.0, 0.01, 1e7, "s")
    seed: int = param(1, 0, None)
    plant: PlantParams = field(default_factory=PlantParams)
    engine_ecu: EngineEcuParams = field(default_factory=EngineEcuParams)
    sensors: SensorParams = field(default_factory=SensorParams)
    restbus: RestbusParams = field(default_factory=RestbusParams)
    truth: TruthParams = field(default_factory=TruthParams)
    idle_slip: IdleSlipParams = field(default_factory=IdleSlipParams)
    drive: DriveParams = field(default_factory=DriveParams)
    variation: VariationParams = field(default_factory=VariationParams)

    def __post_init__(self) -> None:
        ini = self.plant.initial
        if self.kind == "idle-slip":
            require(ini.engine_running and ini.vehicle_speed_kph == 0.0,
                    "idle-slip: plant.initial must have the engine running and the vehicle stopped")
        else:
            require(len(self.drive.cycle) >= 1, "drive: drive.cycle needs at least one segment")
            require(not ini.engine_running, "drive: the cycle starts in EV, plant.initial.engine_running false")
        require(self.plant.dt_s <= 0.1 * self.restbus.period_s,
                "plant.dt_s must be at most a tenth of restbus.period_s")


SCENARIO_DIR = "scenarios"


def builtin_scenarios() -> list[str]:
    """Names of the shipped scenarios."""
    folder = resources.files("clutchd.sim") / SCENARIO_DIR
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".yaml"))


def load_scenario(name_or_path: str | Path) -> Scenario:
    """A shipped scenario by name, else a YAML file; raises ``ConfigError`` on bad input."""
    path = Path(name_or_path)
    if isinstance(name_or_path, str) and name_or_path in builtin_scenarios():
        path = Path(str(resources.files("clutchd.sim") / SCENARIO_DIR / f"{name_or_path}.yaml"))
    return load_dataclass(Scenario, path)


def scenario_with(scenario: Scenario, **changes: Any) -> Scenario:
    """A copy with fields replaced by dotted path, e.g.
    ``scenario_with(sc, **{"engine_ecu.torque_factor": 0.7, "duration_s": 60.0})``
    (validation runs again, as for a loaded file)."""
    for dotted, value in changes.items():
        scenario = _replace_path(scenario, dotted.split("."), value)
    return scenario


def _replace_path(obj: Any, path: list[str], value: Any) -> Any:
    if len(path) == 1:
        return replace(obj, **{path[0]: value})
    return replace(obj, **{path[0]: _replace_path(getattr(obj, path[0]), path[1:], value)})

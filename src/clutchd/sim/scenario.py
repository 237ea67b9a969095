"""Scenarios as data: a YAML file -> one frozen ``Scenario`` (every field has a default).

A scenario names the hybrid controller's programme (``kind``), the true plant
(any ``PlantParams`` field can be overridden), the engine ECU's torque error
(``engine_ecu.torque_factor`` = c), sensor noise, frame timing and a seed.
Shipped ones live in ``clutchd/sim/scenarios/`` and are found by name
(``load_scenario("idle-slip")``); any other argument is a path to a user's file.
Unknown keys and out-of-range values are rejected with file, line and key path
(``clutchd.configload``).

Schema (nesting = dataclasses; see each class for units and bounds):

    name, kind (idle-slip | drive), duration_s, seed
    plant:      dt_s, engine, motor, clutch, thermal, actuator, piston,
                transmission, vehicle, initial          (plant.PlantParams)
    engine_ecu: idle_speed_rpm, torque_factor, map_error_*, PI gains  (engine.EngineEcuParams)
    sensors:    noise sigmas                            (sensors.SensorParams)
    restbus:    e2e, jitter_s, loss_probability, timing.<FRAME>.{offset_s, clock_ppm}
    truth:      nominal (f_n tables), engagement thresholds  (truth.TruthParams)
    idle_slip:  blocks.<name>.{start_s, count, interval_s, ramp_up_s, hold_s,
                ramp_down_s, torque_nm[]}, brake_torque_nm, engine_load_feedforward
    drive:      cycle.<name>.{duration_s, speed_kph, mode}, repeat, driver and
                transition settings; the cycle repeats until duration_s   (hcu.DriveParams)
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

"""A synthetic test fleet from the virtual vehicle: candump logs written by the closed loop.

Each vehicle is the shipped ``drive`` scenario on a shortened cycle (two slip
engagements and a few net-torque periods per cycle), drawn per seed with the
sim's ``variation`` (``VehicleSpec.seed``), with clutchd in the loop
(``hil.closed_loop``) and its bus recorded by ``hil.CandumpRecorder``, the code
path of the demo and the HIL tests. A vehicle's logs are consecutive days of it:
the touch-point wear the plant accumulated in log k is where log k+1 starts
(``clutch.wear_initial_bar``), each log stamped one day after the previous one.
"""

from __future__ import annotations

from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

DAY_S = 86400.0
EPOCH_S = 1.7e9                     # the first log's first stamp (Unix time, as a live candump)
CYCLE = {                           # one cycle of 28 s: EV launch, engine start, hand-back, again
    "stop": {"duration_s": 1.0, "speed_kph": 0.0, "mode": "ev"},
    "ev_launch": {"duration_s": 5.0, "speed_kph": 30.0, "mode": "ev"},
    "hev_accel": {"duration_s": 8.0, "speed_kph": 60.0, "mode": "hev"},
    "ev_cruise": {"duration_s": 4.0, "speed_kph": 55.0, "mode": "ev"},
    "hev_accel2": {"duration_s": 6.0, "speed_kph": 65.0, "mode": "hev"},
    "ev_coast_stop": {"duration_s": 4.0, "speed_kph": 0.0, "mode": "ev"},
}
PISTON_PRELOAD_BAR = 0.1            # the shipped vehicle's: 0.3 bar
KISS_MIN_BAR = 0.15                 # the lowest touch point (shipped: 0.4 bar)
VARIATION = {"inertia_rel": 0.03, "shaft_rel": 0.1, "actuator_delay_rel": 0.1, "actuator_lag_rel": 0.1,
             "play_rel": 0.1, "touch_point_bar": 0.05, "friction_rel": 0.04}


@dataclass(frozen=True)
class VehicleSpec:
    vehicle_id: str
    seed: int
    wear_bar_per_mj: float = 0.0     # touch-point wear (0: none)
    torque_factor: float = 1.0       # c: the engine ECU reports c x the true torque


def scenario(spec: VehicleSpec, duration_s: float, wear_initial_bar: float):
    from clutchd.sim.hcu import Segment
    from clutchd.sim.scenario import VariationParams, load_scenario, scenario_with

    sc = load_scenario("drive")
    cycle = {name: Segment(**seg) for name, seg in CYCLE.items()}
    return scenario_with(sc, **{
        "duration_s": duration_s, "seed": spec.seed, "drive.cycle": cycle,
        "variation": VariationParams(**VARIATION),
        "engine_ecu.torque_factor": spec.torque_factor,
        # room for the touch point to fall: a softer return spring than the shipped vehicle's
        "plant.piston.preload_bar": PISTON_PRELOAD_BAR, "plant.clutch.kiss_min_bar": KISS_MIN_BAR,
        "plant.clutch.wear_bar_per_mj": spec.wear_bar_per_mj,
        "plant.clutch.wear_initial_bar": wear_initial_bar})


def write_vehicle(spec: VehicleSpec, folder: str, n_logs: int, duration_s: float, cfg: Any = None) -> list[str]:
    """``n_logs`` candump logs of ``spec`` in ``folder``/<vehicle id>/ (consecutive days); clutchd in
    the loop runs ``cfg`` (None: the embedded config)."""
    from clutchd import hil

    out = Path(folder) / spec.vehicle_id
    out.mkdir(parents=True, exist_ok=True)
    wear_bar = 0.0
    paths = []
    for k in range(n_logs):
        path = out / f"day{k + 1:02d}.log"
        recorder = hil.CandumpRecorder(path, "can0", time_offset_s=EPOCH_S + k * DAY_S)
        try:
            result = hil.closed_loop(scenario(spec, duration_s, wear_bar), cfg, record=recorder)
        finally:
            recorder.close()
        wear_bar = result.vehicle.plant.pack.wear_bar
        paths.append(str(path))
    return paths


def write_fleet(specs: list[VehicleSpec], folder: str | Path, n_logs: int, duration_s: float,
                jobs: int = 2) -> dict[str, list[str]]:
    """Every vehicle's logs, vehicles in ``jobs`` processes; {vehicle id: its logs in order}.
    The config is loaded once, here, and handed to every closed loop."""
    from clutchd import config as config_mod

    cfg = config_mod.load(None)
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        futures = {s.vehicle_id: pool.submit(write_vehicle, s, str(folder), n_logs, duration_s, cfg)
                   for s in specs}
        return {v: f.result() for v, f in futures.items()}

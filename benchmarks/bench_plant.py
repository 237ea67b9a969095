"""Speed of the virtual vehicle alone: simulated seconds per wall-clock second.

    python benchmarks/bench_plant.py [scenario] [duration_s]

Three figures on the idle-slip scenario (default 400 s), clutch commanded by
the sim's open-loop stand-in (``clutchd.sim.standin``), no daemon:

  plant        the 1 ms driveline integration alone (Plant.advance)
  vehicle      plant + every ECU's control task + truth rows, no frames
  restbus      the same plus frame building (DBC encoding, E2E) for all six
               ECU frames and CCU_1 decoding/E2E check of the stand-in's commands

Goal: the plant alone >= 200x real time (the >= 50x goal is for plant +
daemon together, measured with the daemon by the lead's benchmark).
"""

from __future__ import annotations

import sys
import time
from importlib import resources

from clutchd.bus.codec import FrameCodec, load_database
from clutchd.bus.e2e import Protection
from clutchd.sim.ecus import TxFrame, VirtualVehicle, Wire
from clutchd.sim.plant import Plant
from clutchd.sim.scenario import load_scenario, scenario_with
from clutchd.sim.standin import NominalFeedforward, run_open_loop

GOAL_PLANT_X = 200.0


def bench_plant(scenario, duration_s: float) -> float:
    plant = Plant(scenario.plant)
    plant.brake_torque_nm = 3000.0
    plant.actuator.command(0.0, 2.5)           # a slipping clutch: the common idle-slip case
    n = round(duration_s / scenario.plant.dt_s)
    t0 = time.perf_counter()
    for _ in range(n // 10):
        plant.advance(10)
    return duration_s / (time.perf_counter() - t0)


def bench_vehicle(scenario, duration_s: float) -> float:
    vv = VirtualVehicle(scenario)
    t0 = time.perf_counter()
    run_open_loop(vv, duration_s)
    return duration_s / (time.perf_counter() - t0)


def bench_restbus(scenario, duration_s: float) -> float:
    wire = Wire.from_dbc()
    vv = VirtualVehicle(scenario, wire)
    db, _ = load_database([str(resources.files("clutchd") / "data" / "clutchd.dbc")])
    msg = db.get_message_by_name("CCU_1")
    sender = TxFrame(FrameCodec(msg, ("TargetPistonPress", "TargetSolCurrent", "CtrlMode")),
                     Protection.from_message(msg), msg.frame_id)
    standin = NominalFeedforward()
    n = round(duration_s / 0.01)
    sent = 0
    t0 = time.perf_counter()
    for k in range(1, n + 1):
        t = k * 0.01
        vv.step_to(t)
        sent += len(vv.frames_due())
        p_t = standin.pressure_bar(vv.cmd.clutch_torque_req_nm, vv.cmd.clutch_mode_req)
        vv.on_frame(t, sender.frame_id, sender.build((p_t, 0.0, 1.0)))
    el = time.perf_counter() - t0
    assert sent > 5 * n and vv.counters["cmd_frames"] == n
    return duration_s / el


def main() -> None:
    name = sys.argv[1] if len(sys.argv) > 1 else "idle-slip"
    scenario = load_scenario(name)
    duration_s = float(sys.argv[2]) if len(sys.argv) > 2 else scenario.duration_s
    scenario = scenario_with(scenario, duration_s=duration_s)
    print(f"scenario {name}, {duration_s:.0f} s simulated, plant step {scenario.plant.dt_s * 1e3:g} ms")
    plant_x = bench_plant(scenario, duration_s)
    print(f"plant    {plant_x:8.0f} x real time   (goal >= {GOAL_PLANT_X:.0f}x: "
          f"{'met' if plant_x >= GOAL_PLANT_X else 'NOT met'})")
    print(f"vehicle  {bench_vehicle(scenario, duration_s):8.0f} x real time   (plant + ECU tasks + truth)")
    print(f"restbus  {bench_restbus(scenario, duration_s):8.0f} x real time   (+ frames, E2E, CCU_1 rx; "
          f"the 50x goal is plant + daemon)")


if __name__ == "__main__":
    main()

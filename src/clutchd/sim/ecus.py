"""The restbus: every ECU clutchd talks to, around one ``Plant``, with no I/O.

``VirtualVehicle(scenario, wire)`` owns the plant and the ECUs and runs them
on one simulated time line. It is built from the vehicle of the scenario's seed
(``variation.draw_vehicle``: the scenario itself unless it has a ``variation``
section); ``.scenario`` is that drawn one, ``describe()`` its drawn values:

    step_to(t_s)     advance to t_s: every ECU task due on the way runs at its own
                     time (the plant integrated up to it first), truth is recorded
                     every 10 ms
    frames_due()     the frames whose transmit time has come: (arbitration_id,
                     data, timestamp_s), in timestamp order
    on_frame(t_s, arbitration_id, data)
                     a frame from clutchd: CCU_1 (E2E-checked like a real actuator
                     ECU) sets the actuator target; others are counted and ignored
    command_clutch(t_s, pressure_bar, current_ma)
                     the same command without a frame (stand-in controllers, tests)

ECUs and what their 10 ms task does (bus.md frames, DBC signal names):

    EMS_1  engine ECU      engine state machine, idle/speed/torque control;
                           EngSpeed (+ crank ripple), EngTorqueNom (= c T_e (1+e_rel) + e_abs), EngAirFlow
    MCU_1  motor inverter  applies the HCU's torque within its limits; MotSpeed,
                           MotTorque (gain, drifting offset: ``sensors.py``)
    TCU_1  transmission    shift schedule and sequence (or neutral); TransInSpeed (w_c), GearActual,
                           ShiftActive
    ESC_1  brakes          applies the brake torque; WheelSpeed
    ECA_1  clutch actuator CCU_1 timeout -> target 0; PistonPos, PistonPress, OilTemp
    HCU_1  hybrid ctrl     scenario programme (``hcu.py``); ClutchTorqueReq, ClutchModeReq

Each task runs at the plant step at or after its clock's instant, so what it
samples and what it commands are the plant's at that instant (a task between two
steps would read the state of the step before and act from the one after, a
sub-millisecond skew that the shaft-twist integral of the net-torque estimate
turns into torque). It adds the sensor noise; the frame is encoded at the DBC's
resolution and clamped to its range, protected (counter + CRC-8/J1850,
``clutchd.bus.e2e``) and sent after a random queueing delay; a few frames are lost
(their counter still advances). Each ECU's clock runs at its own small ppm error,
so frame phases slide (by whole plant steps).
Without a ``Wire`` the ECUs still control the vehicle but build no frames
(plant-only runs, benchmarks).
"""

from __future__ import annotations

import heapq
import math
import random
from collections.abc import Callable, Sequence
from importlib import resources
from typing import Any

from clutchd.bus.codec import FrameCodec, load_database
from clutchd.bus.e2e import (COUNTER_MODULO, E2E_COUNTER_JUMP, E2E_COUNTER_REPEAT, E2E_CRC_ERROR, NO_COUNTER,
                             Protection)
from clutchd.sim.driveline import Tcu
from clutchd.sim.engine import ENGINE_RUNNING, RPM_PER_RAD_S, EngineEcu
from clutchd.sim.hcu import DriveHcu, HcuCommands, IdleSlipHcu
from clutchd.sim.plant import Plant
from clutchd.sim.scenario import Scenario
from clutchd.sim.sensors import CrankRipple, DriftingOffset, EcuTiming, speed_noise
from clutchd.sim.truth import EngagementCounter, TptmTruth, TruthLog
from clutchd.sim.variation import describe_vehicle, draw_vehicle

# Payload signals each ECU fills, in the order its task returns them (bus.md names).
TX_SIGNALS: dict[str, tuple[str, ...]] = {
    "EMS_1": ("EngSpeed", "EngTorqueNom", "EngAirFlow"),
    "MCU_1": ("MotSpeed", "MotTorque"),
    "TCU_1": ("TransInSpeed", "GearActual", "ShiftActive"),
    "ESC_1": ("WheelSpeed",),
    "ECA_1": ("PistonPos", "PistonPress", "OilTemp"),
    "HCU_1": ("ClutchTorqueReq", "ClutchModeReq"),
}
COMMAND_FRAME = "CCU_1"
COMMAND_SIGNALS = ("TargetPistonPress", "TargetSolCurrent")
TRUTH_PERIOD_S = 0.01
STEP_ROUNDING = 1e-9   # t/dt of a time on the step grid may come out a hair below the integer


class TxFrame:
    """One frame an ECU sends: codec, E2E protection and its counter, compiled once.

    ``build(values) -> payload``: the values clamped to the DBC ranges, encoded (quantized),
    counter + CRC applied; generated once as straight-line code for the frame's signals."""

    __slots__ = ("frame_id", "codec", "protection", "counter", "ranges", "build")

    def __init__(self, codec: FrameCodec, protection: Protection | None, frame_id: int) -> None:
        self.frame_id = frame_id
        self.codec = codec
        self.protection = protection
        self.counter = 0
        self.ranges = codec.ranges
        namespace: dict[str, Any] = {"frame": self, "encode": codec.encode,
                                     "protect": protection.protect if protection is not None else None}
        clamped = []
        for n, (lo, hi) in enumerate(self.ranges):
            namespace[f"lo{n}"], namespace[f"hi{n}"] = lo, hi
            clamped.append(f"(lo{n} if v{n} < lo{n} else (hi{n} if v{n} > hi{n} else v{n}))")
        names = "".join(f"v{n}, " for n in range(len(self.ranges))) or "() "
        source = [f"def build(values):\n    {names}= values\n    data = encode([{', '.join(clamped)}])\n"]
        if protection is not None:
            source.append("    data = protect(data, frame.counter)\n")
        source.append(f"    frame.counter = (frame.counter + 1) % {COUNTER_MODULO}\n    return data\n")
        exec(compile("".join(source), "<TxFrame.build>", "exec"), namespace)
        self.build: Callable[[Sequence[float]], bytes] = namespace["build"]


class Wire:
    """The DBC side of the restbus: one ``TxFrame`` per ECU frame, the CCU_1 decoder."""

    def __init__(self, tx: dict[str, TxFrame], rx_codec: FrameCodec, rx_protection: Protection | None,
                 rx_id: int) -> None:
        self.tx = tx
        self.rx_codec = rx_codec
        self.rx_protection = rx_protection
        self.rx_id = rx_id

    @classmethod
    def from_dbc(cls, files: Sequence[str] | None = None, e2e: bool = True) -> Wire:
        """Compile from DBC files (default: clutchd's own ``clutchd.dbc``)."""
        if files is None:
            files = [str(resources.files("clutchd") / "data" / "clutchd.dbc")]
        db, _ = load_database(list(files), strict=True)
        tx = {}
        for name, signals in TX_SIGNALS.items():
            msg = db.get_message_by_name(name)
            tx[name] = TxFrame(FrameCodec(msg, signals), Protection.from_message(msg) if e2e else None,
                               msg.frame_id)
        cmd = db.get_message_by_name(COMMAND_FRAME)
        rx_names = COMMAND_SIGNALS + ((f"{COMMAND_FRAME}_Counter", f"{COMMAND_FRAME}_CRC") if e2e else ())
        return cls(tx, FrameCodec(cmd, rx_names), Protection.from_message(cmd) if e2e else None,
                   cmd.frame_id)


class _Task:
    """A periodic ECU task on its own (slightly wrong) clock."""

    __slots__ = ("name", "run", "frame", "period_s", "offset_s", "step_s", "k")

    def __init__(self, name: str, run, frame: TxFrame | None, period_s: float, timing: EcuTiming,
                 step_s: float) -> None:
        self.name = name
        self.run = run
        self.frame = frame
        self.period_s = period_s * (1.0 + timing.clock_ppm * 1e-6)
        self.offset_s = timing.offset_s
        self.step_s = step_s
        self.k = 0

    def next_step(self) -> int:
        """Index of the plant step the next run happens at (its time: index x step_s)."""
        # released by the ECU's clock, run at the plant step at or after it: the values it
        # samples and the commands it sets are the plant's at that instant, not a step before
        return math.ceil((self.offset_s + self.k * self.period_s) / self.step_s - STEP_ROUNDING)


class VirtualVehicle:
    """Plant + ECUs + truth (module docstring)."""

    def __init__(self, scenario: Scenario, wire: Wire | None = None) -> None:
        sc = draw_vehicle(scenario)
        self.scenario = sc
        self.wire = wire
        seed = sc.seed
        self.plant = plant = Plant(sc.plant)
        self.ems = EngineEcu(sc.plant.engine, sc.engine_ecu, random.Random(f"{seed}:EMS_map"),
                             sc.plant.initial.engine_running)
        self.tcu = Tcu(sc.plant.transmission, sc.plant.initial.gear)
        self.cmd = HcuCommands()
        if sc.kind == "idle-slip":
            self.hcu = IdleSlipHcu(sc.idle_slip)
            if sc.idle_slip.neutral:
                self.tcu.select_neutral(plant)
        else:
            self.hcu = DriveHcu(sc.drive, sc.plant.vehicle.mass_kg, sc.plant.vehicle.wheel_radius_m, plant)
        self.sensors = sc.sensors
        self.truth = TruthLog()
        self._tptm = TptmTruth(sc.truth.nominal, sc.plant.clutch.pack_dp_bar, sc.plant.clutch.pack_torque_nm,
                               sc.plant.actuator.cpm_offset_bar if sc.plant.actuator.command_source == "current"
                               else 0.0)
        self._engagements = EngagementCounter(sc.truth)
        self._torque_constant = 1.0 / sc.engine_ecu.torque_factor
        self._bus_rng = random.Random(f"{seed}:bus")
        rb = sc.restbus
        self._period_s = rb.period_s
        self._jitter_s = rb.jitter_s
        self._loss = rb.loss_probability
        runs = {"EMS_1": self._ems_task, "MCU_1": self._mcu_task, "TCU_1": self._tcu_task,
                "ESC_1": self._esc_task, "ECA_1": self._eca_task, "HCU_1": self._hcu_task}
        self._rng = {name: random.Random(f"{seed}:{name}") for name in runs}
        sn = self.sensors
        self._eng_speed_noise = speed_noise(sn.eng_speed_noise, sn.eng_speed_rpm, self._rng["EMS_1"],
                                            f"{seed}:EMS_1:white")
        self._mot_speed_noise = speed_noise(sn.mot_speed_noise, sn.mot_speed_rpm, self._rng["MCU_1"],
                                            f"{seed}:MCU_1:white")
        self._trans_in_speed_noise = speed_noise(sn.trans_in_speed_noise, sn.trans_in_speed_rpm,
                                                 self._rng["TCU_1"], f"{seed}:TCU_1:white")
        self._wheel_speed_noise = speed_noise(sn.wheel_speed_noise, sn.wheel_speed_rpm, self._rng["ESC_1"],
                                              f"{seed}:ESC_1:white")
        self._crank_ripple = CrankRipple(sn.crank_ripple_rpm, sn.crank_ripple_rpm_per_nm,
                                         sc.plant.engine.firings_per_rev, plant.w_e)
        self._mot_torque_offset = DriftingOffset(sn.mot_torque_offset_nm, sn.mot_torque_offset_drift_nm,
                                                 sn.mot_torque_offset_period_s,
                                                 random.Random(f"{seed}:MCU_1:offset"))
        self._tasks = [_Task(name, run, wire.tx[name] if wire else None, rb.period_s,
                             rb.timing.get(name, EcuTiming()), plant.dt_s) for name, run in runs.items()]
        self._tasks.append(_Task("truth", self._truth_task, None, TRUTH_PERIOD_S, EcuTiming(), plant.dt_s))
        # (plant step index, task): an integer index, so that the plant is advanced to exactly
        # that step however long the run (a time on the grid divided by the step drifts)
        self._events = [(task.next_step(), i) for i, task in enumerate(self._tasks)]
        heapq.heapify(self._events)
        self.t_s = 0.0
        self._pending: list[tuple[float, int, bytes]] = []
        # actuator ECU receive state
        self.target_pressure_bar = 0.0
        self._last_rx_s = -math.inf
        self._last_rx_counter = NO_COUNTER
        self._timed_out = True
        self.counters = {"frames_sent": 0, "frames_lost": 0, "cmd_frames": 0, "cmd_crc_errors": 0,
                         "cmd_counter_repeats": 0, "cmd_counter_jumps": 0, "cmd_bad_length": 0,
                         "cmd_timeouts": 0, "other_frames": 0}

    @property
    def done(self) -> bool:
        return self.t_s >= self.scenario.duration_s

    def describe(self) -> dict[str, Any]:
        """The drawn vehicle: its seed and every drawn value by dotted path (``variation.py``)."""
        return describe_vehicle(self.scenario)

    # -- time line
    def next_event_s(self) -> float:
        """When something next happens on the bus side: an ECU task or a queued frame."""
        t_next = self._events[0][0] * self.plant.dt_s
        if self._pending:
            t_next = min(t_next, min(p[0] for p in self._pending))
        return t_next

    def step_to(self, t_s: float) -> None:
        """Run every task due at or before ``t_s`` in time order, then integrate to ``t_s``."""
        events, tasks, plant = self._events, self._tasks, self.plant
        dt_s = plant.dt_s
        last_step = int(t_s / dt_s + STEP_ROUNDING)
        while events[0][0] <= last_step:
            step, i = heapq.heappop(events)
            task = tasks[i]
            plant.advance(step - plant.n_steps)
            t_task = step * dt_s
            values = task.run(t_task)
            if values is not None and task.frame is not None:
                self._transmit(task.frame, t_task, values)
            task.k += 1
            heapq.heappush(events, (task.next_step(), i))
        plant.advance(last_step - plant.n_steps)
        self.t_s = t_s

    def _transmit(self, frame: TxFrame, t_task: float, values: Sequence[float]) -> None:
        data = frame.build(values)
        if self._bus_rng.random() < self._loss:
            self.counters["frames_lost"] += 1
            return
        self.counters["frames_sent"] += 1
        self._pending.append((t_task + self._bus_rng.uniform(0.0, self._jitter_s), frame.frame_id, data))

    def frames_due(self) -> list[tuple[int, bytes, float]]:
        """Frames whose transmit time is at or before the current time, oldest first."""
        if not self._pending:
            return []
        self._pending.sort()
        t = self.t_s
        n = 0
        while n < len(self._pending) and self._pending[n][0] <= t:
            n += 1
        due, self._pending = self._pending[:n], self._pending[n:]
        return [(fid, data, ts) for ts, fid, data in due]

    # -- clutchd -> actuator ECU
    def on_frame(self, t_s: float, arbitration_id: int, data: bytes) -> None:
        """A frame from clutchd (CCU_1 drives the actuator; others are only counted)."""
        wire = self.wire
        if wire is None or arbitration_id != wire.rx_id:
            self.counters["other_frames"] += 1
            return
        if len(data) != wire.rx_codec.length:
            self.counters["cmd_bad_length"] += 1
            return
        values = wire.rx_codec.decode(data)
        if wire.rx_protection is not None:
            counter, crc = int(values[2]), int(values[3])
            result = wire.rx_protection.check(data, counter, crc, self._last_rx_counter)
            if result == E2E_CRC_ERROR:
                self.counters["cmd_crc_errors"] += 1
                return
            if result == E2E_COUNTER_REPEAT:
                self.counters["cmd_counter_repeats"] += 1
                return
            if result == E2E_COUNTER_JUMP:
                self.counters["cmd_counter_jumps"] += 1
            self._last_rx_counter = counter
        self.counters["cmd_frames"] += 1
        self.command_clutch(t_s, values[0], values[1])

    def command_clutch(self, t_s: float, pressure_bar: float, current_ma: float) -> None:
        """A clutch command as the actuator ECU receives it (after its dead time it acts)."""
        act = self.plant.actuator
        self.target_pressure_bar = pressure_bar
        self._last_rx_s = t_s
        self._timed_out = False
        act.command(t_s, act.target_from_frame(pressure_bar, current_ma))

    # -- ECU tasks: control first, then (with a wire) the sampled frame values
    def _ems_task(self, t: float):
        plant, ems = self.plant, self.ems
        plant.t_ind_req_nm, plant.hsg_torque_nm = ems.task(self._period_s, plant.w_e)
        torque_nom = ems.report_torque(t, plant.eng_torque_nm)
        if self.wire is None:
            return None
        rng, s = self._rng["EMS_1"], self.sensors
        rpm = plant.w_e * RPM_PER_RAD_S
        ripple = self._crank_ripple.sample(t, plant.w_e, plant.eng_torque_nm, ems.state == ENGINE_RUNNING)
        if rpm > 0.0:
            rpm += self._eng_speed_noise.draw() + ripple
        air = plant.params.engine.air_flow_kg_h(plant.t_ind_nm, plant.w_e) * (1.0 + rng.gauss(0.0, s.air_flow_rel))
        return (rpm, torque_nom, air)

    def _mcu_task(self, t: float):
        plant = self.plant
        motor = plant.params.motor
        plant.motor_torque_nm = motor.limit_nm(self.cmd.motor_torque_nm, plant.w_m)
        if self.wire is None:
            return None
        rng, s = self._rng["MCU_1"], self.sensors
        return (plant.w_m * RPM_PER_RAD_S + self._mot_speed_noise.draw(),
                motor.torque_report_gain * plant.motor_torque_nm + self._mot_torque_offset.at(t)
                + rng.gauss(0.0, s.mot_torque_nm))

    def _tcu_task(self, t: float):
        plant, tcu = self.plant, self.tcu
        tcu.task(self._period_s, plant.vehicle_speed_kph, self.cmd.shift_inhibit, plant)
        if self.wire is None:
            return None
        return (plant.w_c * RPM_PER_RAD_S + self._trans_in_speed_noise.draw(),
                tcu.gear_signal, 1.0 if tcu.shift_active else 0.0)

    def _esc_task(self, t: float):
        plant = self.plant
        plant.brake_torque_nm = min(max(self.cmd.brake_torque_nm, 0.0), plant.params.vehicle.max_brake_torque_nm)
        if self.wire is None:
            return None
        s = self.sensors
        rpm = abs(plant.w_w) * RPM_PER_RAD_S
        noise = self._wheel_speed_noise.draw()    # every task: the sequence does not depend on dropouts
        rpm = rpm + noise if rpm >= s.wheel_speed_dropout_rpm else 0.0
        return (rpm,)

    def _eca_task(self, t: float):
        act = self.plant.actuator
        if not self._timed_out and t - self._last_rx_s > act.params.command_timeout_s:
            # no valid command: the actuator ECU de-energises the valve (normally open clutch)
            self._timed_out = True
            self.counters["cmd_timeouts"] += 1
            act.command(t, 0.0)
        if self.wire is None:
            return None
        rng, s, plant = self._rng["ECA_1"], self.sensors, self.plant
        return (plant.piston_position_mm() + rng.gauss(0.0, s.piston_pos_mm),
                act.p_actual_bar + rng.gauss(0.0, s.piston_press_bar),
                plant.pack.oil_temp_degc + rng.gauss(0.0, s.oil_temp_degc))

    def _hcu_task(self, t: float):
        self.hcu.task(t, self._period_s, self.plant, self.ems, self.tcu, self.cmd)
        if self.wire is None:
            return None
        return (self.cmd.clutch_torque_req_nm, float(self.cmd.clutch_mode_req))

    def _truth_task(self, t: float):
        plant, pack, act = self.plant, self.plant.pack, self.plant.actuator
        cap = plant.clutch_capacity_nm
        eng = self._engagements
        eng.update(cap)
        tcu = self.tcu
        self.truth.append((
            t, plant.clutch_torque_nm, cap, self._tptm.alpha(pack.friction_gain),
            self._tptm.beta_bar(pack.kiss_bar, act.play_bar), pack.kiss_bar - self._tptm.lambda_n_bar,
            act.play_bar, act.offset_bar, self._torque_constant,
            1.0 if plant.ec_locked else 0.0, 1.0 if eng.engaged else 0.0,
            float(eng.engagements), float(eng.disengagements), plant.w_e - plant.w_m,
            plant.w_e, plant.w_m, plant.w_c, plant.w_w,
            plant.eng_torque_nm, self.ems.last_nominal_torque_nm, plant.motor_torque_nm, plant.output_torque_nm,
            self.target_pressure_bar, act.p_cmd_bar, act.p_actual_bar, plant.piston_position_mm(),
            pack.pack_temp_degc, pack.oil_temp_degc,
            float(tcu.gear_signal), 1.0 if tcu.shift_active else 0.0, plant.vehicle_speed_kph,
            self.cmd.clutch_torque_req_nm, float(self.cmd.clutch_mode_req),
        ))
        return None

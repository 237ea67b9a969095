"""InputParser on python-can's virtual bus: E2E drops and counts, validity, staleness, units."""

from __future__ import annotations

import dataclasses
import math
import struct

import can
import pytest

from ecu_helpers import CLUTCHD_DBC, REPO, Ecu
from clutchd.bus.codec import load_database
from clutchd.bus.dbcmap import FrameConfig, InputMap, InputsMapping, MappingConfig, compile_plan
from clutchd.bus.parser import InputParser, ValidityParams
from clutchd.bus.transport import Receiver, open_bus
from clutchd.core.types import TickInputs

RPM = 2 * math.pi / 60
PERIOD_S = 0.010
GOOD = {
    "EMS_1": {"EngSpeed": 1500.0, "EngTorqueNom": 80.0, "EngAirFlow": 40.0},
    "MCU_1": {"MotSpeed": -1200.5, "MotTorque": 20.0},
    "TCU_1": {"TransInSpeed": 1500.0, "GearActual": 2, "ShiftActive": 0},
    "ESC_1": {"WheelSpeed": 300.0},
    "ECA_1": {"PistonPos": 5.5, "PistonPress": 3.0, "OilTemp": 80},
    "HCU_1": {"ClutchTorqueReq": 50.0, "ClutchModeReq": 1},
}


class Clutchd:
    """clutchd's receive side: open_bus + Receiver(poll) + InputParser, sampled like a tick."""

    def __init__(self, can_kwargs, plan, validity=ValidityParams()) -> None:
        self.parser = InputParser(plan, validity)
        self.bus = open_bus(can_kwargs, self.parser.filters())
        self.receiver = Receiver(self.bus, self._on_frame, mode="poll")
        self.inp = TickInputs()

    def _on_frame(self, t_s, key, data, is_error_frame) -> None:
        if not is_error_frame:
            self.parser.update(t_s, key, data)

    def tick(self, t_s: float) -> TickInputs:
        self.receiver.drain()
        self.parser.snapshot(t_s, self.inp)
        return self.inp

    def count(self, name: str) -> int:
        return self.parser.counters()[name]


@pytest.fixture
def clutchd(can_kwargs, plan):
    node = Clutchd(can_kwargs, plan)
    yield node
    node.bus.shutdown()


def send_cycle(ecu, bus, t_s, frames=GOOD, **kw) -> None:
    for frame, values in frames.items():
        bus.send(ecu.message(frame, values, t_s=t_s, **kw))


def test_good_frames_become_si_inputs(ecu, ecu_bus, clutchd):
    for k in range(3):
        send_cycle(ecu, ecu_bus, k * PERIOD_S)
    inp = clutchd.tick(3 * PERIOD_S)
    assert inp.eng_speed_rad_s == pytest.approx(1500 * RPM)
    assert inp.eng_torque_nom_nm == pytest.approx(80.0)
    assert inp.mot_speed_rad_s == pytest.approx(-1200.5 * RPM)
    assert inp.trans_in_speed_rad_s == pytest.approx(1500 * RPM)
    assert (inp.gear, inp.shift_active, inp.clutch_mode_req) == (2, 0, 1)
    assert inp.wheel_speed_rad_s == pytest.approx(300 * RPM)
    assert inp.piston_pos_mm == pytest.approx(5.5)
    assert inp.piston_press_bar == pytest.approx(3.0)
    assert inp.oil_temp_degc == 80
    assert inp.clutch_torque_req_nm == pytest.approx(50.0)
    assert inp.measurements_valid and inp.request_valid
    assert inp.t_s == 3 * PERIOD_S
    counters = clutchd.parser.counters()
    assert counters["EMS_1.received"] == 3
    bad = [k for k, v in counters.items() if v and not k.endswith("received")]
    assert bad == []


def test_bad_crc_is_dropped_and_counted(ecu, ecu_bus, clutchd):
    ecu_bus.send(ecu.message("EMS_1", {"EngSpeed": 1000.0}, t_s=0.0))
    ecu_bus.send(ecu.message("EMS_1", {"EngSpeed": 2000.0}, t_s=0.01, corrupt_crc=True))
    send_cycle(ecu, ecu_bus, 0.01, {k: v for k, v in GOOD.items() if k != "EMS_1"})
    inp = clutchd.tick(0.02)
    assert clutchd.count("EMS_1.crc_error") == 1
    assert inp.eng_speed_rad_s == pytest.approx(1000 * RPM)   # the bad frame's 2000 rpm never arrives
    assert inp.measurements_valid                            # one bad frame does not flip validity


def test_repeated_counter_is_dropped_jump_is_kept(ecu, ecu_bus, clutchd):
    ecu_bus.send(ecu.message("EMS_1", {"EngSpeed": 1000.0}, t_s=0.00, counter=3))
    ecu_bus.send(ecu.message("EMS_1", {"EngSpeed": 1100.0}, t_s=0.01, counter=3))  # frozen sender
    inp = clutchd.tick(0.01)
    assert clutchd.count("EMS_1.counter_repeat") == 1
    assert inp.eng_speed_rad_s == pytest.approx(1000 * RPM)
    ecu_bus.send(ecu.message("EMS_1", {"EngSpeed": 1200.0}, t_s=0.02, counter=7))  # 3 frames lost
    inp = clutchd.tick(0.02)
    assert clutchd.count("EMS_1.counter_jump") == 1
    assert inp.eng_speed_rad_s == pytest.approx(1200 * RPM)
    ecu_bus.send(ecu.message("EMS_1", {"EngSpeed": 1300.0}, t_s=0.03, counter=8))
    clutchd.tick(0.03)
    assert clutchd.count("EMS_1.counter_jump") == 1
    assert clutchd.count("EMS_1.crc_error") == 0


def test_wrong_dlc_is_dropped_and_counted(ecu, ecu_bus, clutchd):
    ecu_bus.send(ecu.message("EMS_1", {"EngSpeed": 1000.0}, t_s=0.0))
    short = ecu.payload("EMS_1", {"EngSpeed": 3000.0})[:7]
    ecu_bus.send(can.Message(timestamp=0.01, arbitration_id=0x100, is_extended_id=False, data=short))
    inp = clutchd.tick(0.01)
    assert clutchd.count("EMS_1.wrong_dlc") == 1
    assert inp.eng_speed_rad_s == pytest.approx(1000 * RPM)


def test_out_of_range_value_is_nan_and_counted(ecu, ecu_bus, clutchd):
    send_cycle(ecu, ecu_bus, 0.0)
    inp = clutchd.tick(0.0)
    assert inp.request_valid
    # ClutchModeReq is 0..2 in a 2-bit field: raw 3 is outside the DBC range
    ecu_bus.send(ecu.message("HCU_1", {"ClutchTorqueReq": 60.0, "ClutchModeReq": 3}, t_s=0.01))
    inp = clutchd.tick(0.01)
    assert clutchd.count("HCU_1.out_of_range") == 1
    assert math.isnan(inp.clutch_mode_req)
    assert inp.clutch_torque_req_nm == pytest.approx(60.0)     # the rest of the frame is kept
    assert not inp.request_valid and inp.measurements_valid


def test_non_finite_float_signal_is_nan_and_counted(can_kwargs, ecu_bus):
    db, _ = load_database([str(CLUTCHD_DBC), str(REPO / "tests/bus/data/field_like.dbc")])
    mapping = MappingConfig(inputs=dataclasses.replace(
        InputsMapping(), eng_speed=InputMap("FLOATS.F32Le", required=True)))
    node = Clutchd(can_kwargs, compile_plan(db, mapping))
    try:
        def floats(value: float, t_s: float) -> can.Message:
            data = struct.pack("<f", value) + bytes(4)
            return can.Message(timestamp=t_s, arbitration_id=2, is_extended_id=False, data=data)

        ecu_bus.send(floats(150.0, 0.0))
        ecu = Ecu(db)
        send_cycle(ecu, ecu_bus, 0.0, {k: v for k, v in GOOD.items() if k != "EMS_1"})
        send_cycle(ecu, ecu_bus, 0.0, {"EMS_1": GOOD["EMS_1"]})
        inp = node.tick(0.0)
        assert inp.eng_speed_rad_s == 150.0 and inp.measurements_valid
        ecu_bus.send(floats(math.nan, 0.01))
        ecu_bus.send(floats(math.inf, 0.02))
        inp = node.tick(0.02)
        assert node.count("FLOATS.non_finite") == 2
        assert math.isnan(inp.eng_speed_rad_s) and not inp.measurements_valid
    finally:
        node.bus.shutdown()


def test_stale_frames_give_nan_and_invalid(ecu, ecu_bus, clutchd, plan):
    timeout_s = ValidityParams().timeout_periods * PERIOD_S
    for k in range(5):
        send_cycle(ecu, ecu_bus, k * PERIOD_S)
    last = 4 * PERIOD_S
    inp = clutchd.tick(last + timeout_s)                  # exactly the timeout old: still fresh
    assert inp.measurements_valid and inp.request_valid
    inp = clutchd.tick(last + timeout_s + 1e-3)           # older than the timeout
    assert not inp.measurements_valid and not inp.request_valid
    for name in ("eng_speed_rad_s", "mot_speed_rad_s", "clutch_torque_req_nm", "piston_pos_mm"):
        assert math.isnan(getattr(inp, name)), name
    assert set(clutchd.parser.frame_status(last + timeout_s + 1e-3).values()) == {"stale"}
    # only the hybrid controller goes silent: the request is invalid, the measurements are not
    t_s = last + timeout_s + 0.05
    for k in range(12):
        send_cycle(ecu, ecu_bus, t_s + k * PERIOD_S, {f: v for f, v in GOOD.items() if f != "HCU_1"})
    inp = clutchd.tick(t_s + 11 * PERIOD_S)
    assert inp.measurements_valid and not inp.request_valid
    assert math.isnan(inp.clutch_mode_req) and math.isfinite(inp.eng_speed_rad_s)


def test_never_received_is_nan():
    db, _ = load_database([str(CLUTCHD_DBC)])
    inp = TickInputs(eng_speed_rad_s=1.0)
    InputParser(compile_plan(db, MappingConfig())).snapshot(0.0, inp)
    assert math.isnan(inp.eng_speed_rad_s) and not inp.measurements_valid and not inp.request_valid


def test_leaky_bucket(ecu, ecu_bus, clutchd):
    v = ValidityParams()
    run = math.ceil(v.trip_level / v.bad_frame_weight)        # bad frames in a row that trip it
    t = [0.0]

    def frame(bad: bool) -> TickInputs:
        ecu_bus.send(ecu.message("EMS_1", GOOD["EMS_1"], t_s=t[0], corrupt_crc=bad))
        send_cycle(ecu, ecu_bus, t[0], {f: x for f, x in GOOD.items() if f != "EMS_1"})
        inp = clutchd.tick(t[0])
        t[0] += PERIOD_S
        return inp

    for _ in range(3):
        assert frame(False).measurements_valid
    # scattered bad frames (one in three) never trip it
    for _ in range(10):
        assert frame(True).measurements_valid
        assert frame(False).measurements_valid
        assert frame(False).measurements_valid
    # a run does, although the last good frame is still fresh
    for i in range(run):
        inp = frame(True)
        assert inp.measurements_valid == (i < run - 1), i
    assert math.isnan(inp.eng_speed_rad_s)
    assert clutchd.parser.frame_status(t[0])["EMS_1"] == "invalid"
    assert clutchd.count("EMS_1.invalidated") == 1
    # recovery: the bucket drains by good frames down to recover_level
    level = min(run * v.bad_frame_weight, v.bucket_max)   # the scattered ones drained to 0
    needed = math.ceil((level - v.recover_level) / v.good_frame_drain)
    for i in range(needed):
        inp = frame(False)
        assert inp.measurements_valid == (i == needed - 1), i
    assert inp.eng_speed_rad_s == pytest.approx(1500 * RPM)


def test_foreign_frames_do_not_stall_the_drain(ecu, ecu_bus, clutchd):
    """Interleaved frames of IDs clutchd does not map: all mapped frames still arrive in one drain."""
    for k in range(5):
        ecu_bus.send(can.Message(arbitration_id=0x7FF, is_extended_id=False, data=bytes(8)))
        ecu_bus.send(can.Message(arbitration_id=0x100, is_extended_id=True, data=bytes(8)))
        send_cycle(ecu, ecu_bus, k * PERIOD_S)
    inp = clutchd.tick(5 * PERIOD_S)
    assert clutchd.count("EMS_1.received") == 5 and clutchd.count("HCU_1.received") == 5
    assert clutchd.count("unknown_id") == 10                 # the 29-bit 0x100 is not EMS_1
    assert inp.measurements_valid


def test_filters_are_the_mapped_ids(plan):
    filters = InputParser(plan).filters()
    assert filters == [{"can_id": i, "can_mask": 0x7FF, "extended": False}
                       for i in (0x100, 0x110, 0x120, 0x130, 0x140, 0x150)]


def test_update_never_raises(plan):
    parser = InputParser(plan)
    parser.update(0.0, 0x100, None)            # not bytes
    parser.update(0.0, [1], b"")               # unhashable id
    parser.update(math.nan, 0x100, bytes(8))   # bad CRC with a NaN time
    counters = parser.counters()
    assert counters["malformed"] == 2 and counters["EMS_1.crc_error"] == 1


def test_custom_timeout_overrides_the_cycle_time(ecu, can_kwargs, ecu_bus):
    db, _ = load_database([str(CLUTCHD_DBC)])
    frames = dict(MappingConfig().frames, EMS_1=FrameConfig(e2e="j1850", timeout_s=0.5))
    node = Clutchd(can_kwargs, compile_plan(db, MappingConfig(frames=frames)))
    try:
        send_cycle(ecu, ecu_bus, 0.0)
        inp = node.tick(0.3)
        assert math.isfinite(inp.eng_speed_rad_s) and math.isnan(inp.mot_speed_rad_s)
    finally:
        node.bus.shutdown()


# ------------------------------------------------------------ sampling at the tick

ESC_PHASE_S = 0.0041          # ESC_1's task phase in the virtual vehicle (sim/sensors.py)
RAMP_RPM_S = 400.0            # wheel speed ramp (13 m/s^2 at r_w = 0.317 m: beyond any braking)
WHEEL_LSB_RPM = 0.05          # ESC_1.WheelSpeed resolution (bus.md)
TIS_LSB_RPM = 0.25            # TCU_1.TransInSpeed resolution


def _extrapolating(can_kwargs, db_files=(CLUTCHD_DBC,), **inputs) -> Clutchd:
    db, _ = load_database([str(f) for f in db_files])
    mapping = MappingConfig(inputs=dataclasses.replace(InputsMapping(), **inputs))
    return Clutchd(can_kwargs, compile_plan(db, mapping))


def _wheel_ramp(t_s: float) -> float:
    return 300.0 + RAMP_RPM_S * t_s


def test_continuous_speed_received_at_a_phase_is_sampled_at_the_tick(ecu, can_kwargs, ecu_bus):
    """A ramp on ESC_1 (extrapolated) and the same ramp on TCU_1 (latest value), 5.9 ms old."""
    node = _extrapolating(can_kwargs, wheel_speed=InputMap("ESC_1.WheelSpeed", unit="rpm", extrapolate=True),
                          trans_in_speed=InputMap("TCU_1.TransInSpeed", unit="rpm", extrapolate=False))
    try:
        worst_aligned = worst_latest = 0.0
        for k in range(20):
            t_frame = k * PERIOD_S + ESC_PHASE_S
            ecu_bus.send(ecu.message("ESC_1", {"WheelSpeed": _wheel_ramp(t_frame)}, t_s=t_frame))
            ecu_bus.send(ecu.message("TCU_1", {"TransInSpeed": _wheel_ramp(t_frame), "GearActual": 2,
                                               "ShiftActive": 0}, t_s=t_frame))
            t_tick = (k + 1) * PERIOD_S
            inp = node.tick(t_tick)
            if k >= 1:   # a slope needs two frames
                worst_aligned = max(worst_aligned, abs(inp.wheel_speed_rad_s / RPM - _wheel_ramp(t_tick)))
                worst_latest = max(worst_latest, abs(inp.trans_in_speed_rad_s / RPM - _wheel_ramp(t_tick)))
        lag_rpm = RAMP_RPM_S * (PERIOD_S - ESC_PHASE_S)
        # quantization: +-LSB/2 on each frame, extrapolated 0.59 periods: at most 1.1 LSB
        assert worst_aligned <= 1.2 * WHEEL_LSB_RPM
        assert worst_latest == pytest.approx(lag_rpm, abs=TIS_LSB_RPM)     # 2.36 rpm behind
    finally:
        node.bus.shutdown()


def test_two_frames_in_a_burst_give_no_slope(ecu, can_kwargs, ecu_bus):
    """One quantization step between frames 0.2 ms apart would be a 250 rpm/s slope: held."""
    node = _extrapolating(can_kwargs, wheel_speed=InputMap("ESC_1.WheelSpeed", unit="rpm", extrapolate=True))
    try:
        for k, (t_frame, rpm) in enumerate(((0.0099, 300.0), (0.0199, 300.0), (0.0201, 300.0 + WHEEL_LSB_RPM))):
            ecu_bus.send(ecu.message("ESC_1", {"WheelSpeed": rpm}, t_s=t_frame))
            if k < 2:
                node.tick((k + 1) * PERIOD_S)
        inp = node.tick(3 * PERIOD_S)
        assert inp.wheel_speed_rad_s / RPM == pytest.approx(300.0 + WHEEL_LSB_RPM, abs=1e-6)
    finally:
        node.bus.shutdown()


def test_extrapolation_stops_at_its_horizon_and_stale_is_still_nan(ecu, can_kwargs, ecu_bus):
    node = _extrapolating(can_kwargs, wheel_speed=InputMap("ESC_1.WheelSpeed", unit="rpm",
                                                           extrapolate=True))
    try:
        for k in range(3):
            send_cycle(ecu, ecu_bus, k * PERIOD_S, dict(GOOD, ESC_1={"WheelSpeed": _wheel_ramp(k * PERIOD_S)}))
            node.tick(k * PERIOD_S)
        last = 2 * PERIOD_S
        horizon_s = MappingConfig().extrapolate_max_periods * PERIOD_S
        inp = node.tick(last + 0.5 * horizon_s)
        assert inp.wheel_speed_rad_s / RPM == pytest.approx(_wheel_ramp(last + 0.5 * horizon_s), abs=0.01)
        for late_s in (horizon_s, 3 * horizon_s):     # held at the horizon: no runaway ramp
            inp = node.tick(last + late_s)
            assert inp.wheel_speed_rad_s / RPM == pytest.approx(_wheel_ramp(last + horizon_s), abs=0.01)
        timeout_s = ValidityParams().timeout_periods * PERIOD_S
        inp = node.tick(last + timeout_s + 1e-3)
        assert math.isnan(inp.wheel_speed_rad_s) and math.isnan(inp.eng_speed_rad_s)
        assert not inp.measurements_valid
        # a frame after the silence has no slope (its predecessor is a timeout old): held
        t_back = last + timeout_s + 0.05
        send_cycle(ecu, ecu_bus, t_back, dict(GOOD, ESC_1={"WheelSpeed": 500.0}))
        inp = node.tick(t_back + 0.5 * PERIOD_S)
        assert inp.wheel_speed_rad_s / RPM == pytest.approx(500.0)
    finally:
        node.bus.shutdown()


def test_extrapolated_nan_stays_nan_and_a_value_after_it_is_held(can_kwargs, ecu_bus):
    node = _extrapolating(can_kwargs, (CLUTCHD_DBC, REPO / "tests/bus/data/field_like.dbc"),
                          wheel_speed=InputMap("FLOATS.F32Le", extrapolate=True))
    try:
        def floats(value: float, t_s: float) -> None:
            ecu_bus.send(can.Message(timestamp=t_s, arbitration_id=2, is_extended_id=False,
                                     data=struct.pack("<f", value) + bytes(4)))

        floats(10.0, 0.000)
        assert node.tick(0.005).wheel_speed_rad_s == 10.0                  # one frame: no slope
        floats(10.5, 0.010)
        assert node.tick(0.015).wheel_speed_rad_s == pytest.approx(10.75)
        floats(math.nan, 0.020)
        assert math.isnan(node.tick(0.025).wheel_speed_rad_s)
        floats(11.5, 0.030)
        assert node.tick(0.035).wheel_speed_rad_s == pytest.approx(11.5)   # no slope across a NaN
        floats(12.0, 0.040)
        assert node.tick(0.045).wheel_speed_rad_s == pytest.approx(12.25)
    finally:
        node.bus.shutdown()


def test_one_signal_cannot_be_both_continuous_and_latest(db):
    from clutchd.bus.dbcmap import MappingError
    mapping = MappingConfig(inputs=dataclasses.replace(
        InputsMapping(), trans_in_speed=InputMap("MCU_1.MotSpeed", unit="rpm", extrapolate=False)))
    with pytest.raises(MappingError, match=r"^mapping.inputs.trans_in_speed.extrapolate: MCU_1.MotSpeed"):
        compile_plan(db, mapping)

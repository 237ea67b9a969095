"""compile_plan: defaults fit clutchd.dbc; every mistake is a MappingError naming its config key."""

from __future__ import annotations

import dataclasses
import math

import pytest

from ecu_helpers import CLUTCHD_DBC, REAL_DATA, REPO, TOYOTA_DBCS
from clutchd.bus.codec import load_database
from clutchd.bus.dbcmap import (
    INPUTS,
    OUTPUTS,
    FrameConfig,
    InputMap,
    InputsMapping,
    MappingConfig,
    MappingError,
    OutputMap,
    OutputsMapping,
    compile_plan,
)
from clutchd.bus.parser import InputParser, ValidityParams
from clutchd.core.types import INPUT_SIGNAL_NAMES, OUTPUT_SIGNAL_NAMES, TickInputs

FIELD_LIKE_DBC = REPO / "tests" / "bus" / "data" / "field_like.dbc"
RPM = 2 * math.pi / 60


def _inputs(**maps: InputMap) -> MappingConfig:
    return MappingConfig(inputs=dataclasses.replace(InputsMapping(), **maps))


def _outputs(**maps: OutputMap) -> MappingConfig:
    return MappingConfig(outputs=dataclasses.replace(OutputsMapping(), **maps))


def _error(db, mapping) -> str:
    with pytest.raises(MappingError) as info:
        compile_plan(db, mapping)
    return str(info.value)


def test_logical_names_are_the_tick_field_stems():
    assert [f.name for f in dataclasses.fields(InputsMapping)] == list(INPUTS)
    assert sorted(a for a, _ in INPUTS.values()) == sorted(INPUT_SIGNAL_NAMES)
    for f in dataclasses.fields(OutputsMapping):
        assert OUTPUTS[f.name][0] in OUTPUT_SIGNAL_NAMES


def test_defaults_map_every_input_and_output_of_clutchd_dbc(plan):
    assert {r.name for r in plan.inputs} == set(INPUTS)
    assert plan.unmapped_inputs == ()
    assert {f.name for f in plan.rx_frames} == {"EMS_1", "MCU_1", "TCU_1", "ESC_1", "ECA_1", "HCU_1"}
    assert {f.name: f.slow for f in plan.tx_frames} == {"CCU_1": False, "CCU_2": False, "CCU_3": True}
    assert all(f.protection is not None for f in plan.rx_frames + plan.tx_frames)
    assert plan.tx_keys == {0x200, 0x210, 0x220}
    routes = {r.name: r for r in plan.inputs}
    assert routes["eng_speed"].factor == pytest.approx(RPM)
    assert routes["oil_temp"].factor == 1.0 and routes["oil_temp"].offset == 0.0
    assert {n for n, r in routes.items() if r.required} == {
        "eng_speed", "eng_torque_nom", "mot_speed", "clutch_torque_req", "clutch_mode_req"}
    assert {n for n, r in routes.items() if r.request} == {"clutch_torque_req", "clutch_mode_req"}


def test_missing_signal_names_the_key(db):
    msg = _error(db, _inputs(eng_speed=InputMap("EMS_1.EngSpeedX", unit="rpm", required=True)))
    assert msg.startswith("mapping.inputs.eng_speed.signal: EMS_1.EngSpeedX is not in the DBC")
    msg = _error(db, _inputs(eng_speed=InputMap("EMS_9.EngSpeed", unit="rpm")))
    assert msg.startswith("mapping.inputs.eng_speed.signal: EMS_9.EngSpeed is not in the DBC")
    msg = _error(db, _inputs(wheel_speed=InputMap(signals=("ESC_1.WheelSpeed", "ESC_1.Nope"))))
    assert msg.startswith("mapping.inputs.wheel_speed.signals[1]: ESC_1.Nope is not in the DBC")
    msg = _error(db, _inputs(gear=InputMap("TCU_1GearActual")))
    assert msg.startswith("mapping.inputs.gear.signal: 'TCU_1GearActual' is not MESSAGE.SIGNAL")
    msg = _error(db, _outputs(target_pressure=OutputMap("CCU_1.Nope")))
    assert msg.startswith("mapping.outputs.target_pressure.signal: CCU_1.Nope is not in the DBC")


def test_bad_units_name_the_key(db):
    msg = _error(db, _inputs(eng_speed=InputMap("EMS_1.EngSpeed", unit="furlong/fortnight")))
    assert msg.startswith("mapping.inputs.eng_speed.unit: unknown unit 'furlong/fortnight'")
    # contradicts the DBC's own unit
    msg = _error(db, _inputs(eng_speed=InputMap("EMS_1.EngSpeed", unit="rad/s")))
    assert msg.startswith("mapping.inputs.eng_speed.unit: 'rad/s' contradicts the DBC unit 'rpm'")
    # a speed cannot become a pressure
    msg = _error(db, _inputs(piston_press=InputMap("EMS_1.EngSpeed")))
    assert msg.startswith("mapping.inputs.piston_press.unit: 'rpm' (angular_speed) cannot be converted to 'bar'")
    msg = _error(db, _outputs(target_current=OutputMap("CCU_1.TargetSolCurrent", unit="bar")))
    assert msg.startswith("mapping.outputs.target_current.unit: 'bar' contradicts the DBC unit 'mA'")


def test_required_input_unmapped(db):
    msg = _error(db, _inputs(eng_torque_nom=InputMap(required=True)))
    assert msg.startswith("mapping.inputs.eng_torque_nom.signal: required input is not mapped")
    plan = compile_plan(db, dataclasses.replace(_inputs(eng_torque_nom=InputMap(required=True),
                                                        oil_temp=InputMap()), allow_unmapped=True))
    assert plan.unmapped_required == ("eng_torque_nom",)
    assert set(plan.unmapped_inputs) == {"eng_torque_nom", "oil_temp"}


def test_frame_settings_name_the_key(db):
    frames = dict(MappingConfig().frames, EMS_9=FrameConfig())
    assert _error(db, MappingConfig(frames=frames)).startswith("mapping.frames.EMS_9: no message EMS_9")
    frames = dict(MappingConfig().frames, EMS_1=FrameConfig(e2e="j1850", counter_signal="Alive"))
    assert _error(db, MappingConfig(frames=frames)).startswith(
        "mapping.frames.EMS_1.counter_signal: EMS_1 has no signal Alive")
    frames = dict(MappingConfig().frames, HCU_1=FrameConfig(e2e="j1850", crc_signal="ClutchTorqueReq"))
    assert _error(db, MappingConfig(frames=frames)).startswith("mapping.frames.HCU_1.crc_signal:")


def test_slow_and_fast_outputs_cannot_share_a_frame(db):
    msg = _error(db, _outputs(slope_gain=OutputMap("CCU_1.TargetSolCurrent"),
                              target_current=OutputMap()))
    assert msg.startswith("mapping.outputs: CCU_1 mixes")


def test_field_dbc_without_cycle_time_needs_a_timeout():
    db, _ = load_database([str(CLUTCHD_DBC), str(FIELD_LIKE_DBC)])
    mapping = _inputs(wheel_speed=InputMap("SHORT.Speed", unit="km/h"))
    assert _error(db, mapping).startswith("mapping.frames.SHORT.timeout_s: SHORT has no GenMsgCycleTime")
    mapping = dataclasses.replace(mapping, frames=dict(mapping.frames, SHORT=FrameConfig(timeout_s=0.2)))
    plan = compile_plan(db, mapping)
    route = next(r for r in plan.inputs if r.name == "wheel_speed")
    # km/h at the wheel -> rad/s: w_w = v / 3.6 / r_w
    assert route.factor == pytest.approx(1 / 3.6 / mapping.wheel_radius_m)
    # only the wheel speed may be a vehicle speed
    mapping = dataclasses.replace(mapping, inputs=dataclasses.replace(
        mapping.inputs, eng_speed=InputMap("SHORT.Speed", required=True)))
    assert _error(db, mapping).startswith("mapping.inputs.eng_speed.unit: 'km/h'")


def test_units_of_field_dbcs():
    db, _ = load_database([str(CLUTCHD_DBC), str(FIELD_LIKE_DBC)])
    ext = dict(MappingConfig().frames, EXT_PT=FrameConfig(timeout_s=0.1))
    # "1/min" is rpm; the DBC's unit is taken when the mapping gives none
    plan = compile_plan(db, MappingConfig(frames=ext, inputs=dataclasses.replace(
        InputsMapping(), eng_speed=InputMap("EXT_PT.EngSpeedExt", required=True))))
    assert next(r for r in plan.inputs if r.name == "eng_speed").factor == pytest.approx(RPM)
    # no unit in the DBC and none given for a dimensioned input
    msg = _error(db, MappingConfig(frames=ext, inputs=dataclasses.replace(
        InputsMapping(), eng_speed=InputMap("EXT_PT.NoUnit", required=True))))
    assert msg.startswith("mapping.inputs.eng_speed.unit: EXT_PT.NoUnit has no unit in the DBC")
    # an unknown DBC unit is trusted to the mapping's
    plan = compile_plan(db, MappingConfig(frames=ext, inputs=dataclasses.replace(
        InputsMapping(), piston_pos=InputMap("EXT_PT.OddUnit", unit="um"))))
    assert next(r for r in plan.inputs if r.name == "piston_pos").factor == pytest.approx(1e-3)
    assert _error(db, MappingConfig(frames=ext, inputs=dataclasses.replace(
        InputsMapping(), piston_pos=InputMap("EXT_PT.OddUnit")))).startswith(
        "mapping.inputs.piston_pos.unit: the DBC unit 'furlong' of EXT_PT.OddUnit is unknown")


TOYOTA_LOG = REAL_DATA / "rav4-2017-example1.log"


@pytest.mark.skipif(not TOYOTA_LOG.exists() or not all(p.exists() for p in TOYOTA_DBCS),
                    reason="field data absent")
def test_toyota_mapping_on_the_real_log():
    """Engine speed and torque and the wheel speeds of a real RAV4 through a production-style mapping."""
    db, problems = load_database([str(CLUTCHD_DBC)] + [str(p) for p in TOYOTA_DBCS])
    assert len(problems) == 1  # the known lenient Toyota file
    frames = {n: FrameConfig(timeout_s=0.2) for n in ("ENGINE_RPM", "GAS_PEDAL", "WHEEL_SPEEDS")}
    mapping = MappingConfig(
        inputs=InputsMapping(
            eng_speed=InputMap("ENGINE_RPM.RPM", required=True),
            eng_torque_nom=InputMap("GAS_PEDAL.ETQREAL", unit="Nm", required=True),
            mot_speed=InputMap(required=True),
            mot_torque=InputMap(), trans_in_speed=InputMap(), gear=InputMap(), shift_active=InputMap(),
            wheel_speed=InputMap(signals=tuple(f"WHEEL_SPEEDS.WHEEL_SPEED_{w}" for w in ("FL", "FR", "RL", "RR"))),
            piston_pos=InputMap(), piston_press=InputMap(), oil_temp=InputMap(),
            clutch_torque_req=InputMap(required=True), clutch_mode_req=InputMap(required=True)),
        frames=frames, allow_unmapped=True)
    plan = compile_plan(db, mapping)
    parser = InputParser(plan)
    inp = TickInputs()
    speeds_rpm = []
    with TOYOTA_LOG.open() as log:
        for n, line in enumerate(log):
            if n > 40000:
                break
            stamp, iface, frame = line.split()
            if iface != "can0":
                continue
            ident, _, payload = frame.partition("#")
            t_s = float(stamp.strip("()"))
            parser.update(t_s, int(ident, 16), bytes.fromhex(payload))
            if n % 1000 == 999:
                parser.snapshot(t_s, inp)
                speeds_rpm.append(inp.eng_speed_rad_s / RPM)
                assert math.isfinite(inp.eng_torque_nom_nm) and -100 < inp.eng_torque_nom_nm < 400
                v_kmh = inp.wheel_speed_rad_s * 3.6 * mapping.wheel_radius_m
                assert 0 <= v_kmh < 150
                # required motor speed and request unmapped -> never valid
                assert not inp.measurements_valid and not inp.request_valid
                assert math.isnan(inp.mot_speed_rad_s)
    # README: engine speed in the log runs from about 1110 to 2545 rpm
    assert speeds_rpm and all(1000 < s < 2700 for s in speeds_rpm)
    counters = parser.counters()
    assert counters["ENGINE_RPM.received"] > 500 and counters["ENGINE_RPM.wrong_dlc"] == 0
    assert counters["unknown_id"] > 0


def test_config_rules():
    with pytest.raises(ValueError, match="either signal or signals"):
        InputMap("ESC_1.WheelSpeed", signals=("ESC_1.WheelSpeed",))
    with pytest.raises(ValueError, match="recover_level < trip_level <= bucket_max"):
        ValidityParams(trip_level=20, bucket_max=10)
    with pytest.raises(dataclasses.FrozenInstanceError):
        MappingConfig().wheel_radius_m = 0.3


def test_e2e_signals_cannot_be_outputs(db):
    msg = _error(db, _outputs(ctrl_mode=OutputMap("CCU_1.CCU_1_Counter")))
    assert msg.startswith("mapping.outputs.ctrl_mode.signal: CCU_1.CCU_1_Counter is the frame's E2E")

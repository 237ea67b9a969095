"""OutputPacker: clutchd's frames carry the outputs, E2E that receivers accept, and a range guard."""

from __future__ import annotations

import dataclasses
import math

import pytest

from ecu_helpers import reference_crc8_j1850
from clutchd.bus.dbcmap import InputMap, InputsMapping, MappingConfig, compile_plan
from clutchd.bus.packer import OutputPacker
from clutchd.bus.parser import InputParser
from clutchd.bus.transport import Receiver, Transmitter, open_bus
from clutchd.core.types import CTRL_TORQUE, TickInputs, TickOutputs


def _decode(db, key, data):
    return db.get_message_by_frame_id(key).decode(data, decode_choices=False)


def test_frames_carry_the_outputs(db, plan):
    out = TickOutputs(target_pressure_bar=3.21, target_current_ma=412.3, ctrl_mode=CTRL_TORQUE,
                      est_clutch_torque_nm=-55.5, est_eng_torque_nm=120.1, slip_engaged=True,
                      adapt_active=False, engagement_count=1234, slope_gain=1.2345,
                      parallel_shift_bar=-0.123, torque_constant=0.9876)
    packer = OutputPacker(plan)
    fast = dict(packer.pack_fast(out))
    slow = dict(packer.pack_slow(out))
    assert sorted(fast) == [0x200, 0x210] and sorted(slow) == [0x220]
    ccu1, ccu2, ccu3 = (_decode(db, 0x200, fast[0x200]), _decode(db, 0x210, fast[0x210]),
                        _decode(db, 0x220, slow[0x220]))
    assert ccu1["TargetPistonPress"] == pytest.approx(3.21)
    assert ccu1["TargetSolCurrent"] == pytest.approx(412.3)
    assert ccu1["CtrlMode"] == CTRL_TORQUE
    assert ccu2["EstClutchTorque"] == pytest.approx(-55.5)
    assert ccu2["EstEngTorque"] == pytest.approx(120.1)
    assert (ccu2["SlipEngaged"], ccu2["AdaptActive"], ccu2["EngagementCount"]) == (1, 0, 1234)
    assert ccu3["SlopeGain"] == pytest.approx(1.2345)
    assert ccu3["ParallelShift"] == pytest.approx(-0.123)
    assert ccu3["TorqueConstant"] == pytest.approx(0.9876)
    assert {k: v for k, v in packer.counters().items() if not k.endswith("packed")} == {
        f"{f}.{c}": 0 for f in ("CCU_1", "CCU_2", "CCU_3") for c in ("non_finite", "clamped")}


def test_counter_and_crc_follow_bus_md(db, plan):
    packer = OutputPacker(plan)
    out = TickOutputs()
    counters = []
    for _ in range(20):
        for key, data in packer.pack_fast(out):
            decoded = _decode(db, key, data)
            name = db.get_message_by_frame_id(key).name
            zeroed = data[:7] + b"\x00"
            assert decoded[f"{name}_CRC"] == reference_crc8_j1850(key.to_bytes(2, "little") + zeroed)
            if key == 0x200:
                counters.append(decoded[f"{name}_Counter"])
    assert counters == [k % 16 for k in range(20)]


def test_range_guard_clamps_wraps_and_replaces_non_finite(db, plan):
    packer = OutputPacker(plan)
    out = TickOutputs(target_pressure_bar=1000.0, target_current_ma=-5.0,
                      est_clutch_torque_nm=math.nan, est_eng_torque_nm=math.inf,
                      engagement_count=65536 + 5)
    fast = dict(packer.pack_fast(out))
    ccu1, ccu2 = _decode(db, 0x200, fast[0x200]), _decode(db, 0x210, fast[0x210])
    assert ccu1["TargetPistonPress"] == pytest.approx(655.35)
    assert ccu1["TargetSolCurrent"] == 0
    assert ccu2["EstClutchTorque"] == 0 and ccu2["EstEngTorque"] == 0   # safe value: 0 in range
    assert ccu2["EngagementCount"] == 5                                  # wraps, not clamped
    counters = packer.counters()
    assert counters["CCU_1.clamped"] == 2 and counters["CCU_2.non_finite"] == 2
    assert counters["CCU_2.clamped"] == 0


def _loopback_mapping() -> MappingConfig:
    """Read clutchd's own frames back as inputs (units fit), nothing else mapped."""
    none = {f.name: InputMap() for f in dataclasses.fields(InputsMapping)}
    none.update(
        piston_press=InputMap("CCU_1.TargetPistonPress"),
        gear=InputMap("CCU_1.CtrlMode"),
        eng_torque_nom=InputMap("CCU_2.EstEngTorque"),
        clutch_torque_req=InputMap("CCU_2.EstClutchTorque"),
        shift_active=InputMap("CCU_2.SlipEngaged"),
        oil_temp=InputMap("CCU_2.EngagementCount", unit="degC"),
        clutch_mode_req=InputMap("CCU_3.SlopeGain"))
    return MappingConfig(inputs=InputsMapping(**none))


def test_packed_frames_pass_the_receive_check_on_a_virtual_bus(db, plan, can_kwargs):
    """clutchd -> virtual bus -> a receiver of clutchd's frames: no CRC/counter complaint, values intact."""
    reader = InputParser(compile_plan(db, _loopback_mapping()))
    rx_bus = open_bus(can_kwargs, reader.filters())
    tx_bus = open_bus(can_kwargs, None)
    try:
        receiver = Receiver(rx_bus, lambda t, k, d, e: reader.update(t, k, d), mode="poll")
        transmitter = Transmitter(tx_bus, plan.tx_keys, clock=lambda: t_s)
        packer = OutputPacker(plan)
        inp = TickInputs()
        for tick in range(40):
            t_s = tick * 0.01
            out = TickOutputs(target_pressure_bar=0.1 * tick, ctrl_mode=tick % 4,
                              est_clutch_torque_nm=-3 * tick, est_eng_torque_nm=7.5 * tick,
                              slip_engaged=tick % 2 == 1, engagement_count=tick, slope_gain=1 + tick / 100)
            frames = packer.pack_fast(out) + (packer.pack_slow(out) if tick % 10 == 0 else [])
            assert all(transmitter.send(key, data) for key, data in frames)
            receiver.drain()
            reader.snapshot(t_s, inp)
            assert inp.piston_press_bar == pytest.approx(0.1 * tick)
            assert inp.gear == tick % 4
            assert inp.clutch_torque_req_nm == pytest.approx(-3 * tick)
            assert inp.eng_torque_nom_nm == pytest.approx(7.5 * tick)
            assert inp.shift_active == tick % 2
            assert inp.oil_temp_degc == tick
            assert inp.clutch_mode_req == pytest.approx(1 + (tick - tick % 10) / 100)
        counters = reader.counters()
        assert counters["CCU_1.received"] == 40 and counters["CCU_3.received"] == 4
        assert sum(v for k, v in counters.items() if not k.endswith("received")) == 0
        assert transmitter.sent == 84
    finally:
        rx_bus.shutdown()
        tx_bus.shutdown()

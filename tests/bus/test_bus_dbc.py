"""dbc/clutchd.dbc is exactly shared/notes/bus.md, loads strictly, and every signal round-trips."""

from __future__ import annotations

import logging
import math
import warnings

import cantools
import pytest

from clutchd.bus.codec import FrameCodec
from ecu_helpers import CLUTCHD_DBC

# bus.md, transcribed: frame -> (ID, sender node, period ms, {signal: (unit, min, max, resolution)})
# unit None = dimensionless (no unit in the DBC).
BUS_MD = {
    "EMS_1": (0x100, "EMS", 10, {
        "EngSpeed": ("rpm", 0, 16383.75, 0.25),
        "EngTorqueNom": ("Nm", -3276.8, 3276.7, 0.1),
        "EngAirFlow": ("kg/h", 0, 655.35, 0.01)}),
    "MCU_1": (0x110, "MCU", 10, {
        "MotSpeed": ("rpm", -16384, 16383.5, 0.5),
        "MotTorque": ("Nm", -3276.8, 3276.7, 0.1)}),
    "TCU_1": (0x120, "TCU", 10, {
        "TransInSpeed": ("rpm", 0, 16383.75, 0.25),
        "GearActual": (None, 0, 15, 1),
        "ShiftActive": (None, 0, 1, 1)}),
    "ESC_1": (0x130, "ESC", 10, {
        "WheelSpeed": ("rpm", 0, 3276.75, 0.05)}),
    "ECA_1": (0x140, "ECA", 10, {
        "PistonPos": ("mm", 0, 65.535, 0.001),
        "PistonPress": ("bar", 0, 655.35, 0.01),
        "OilTemp": ("degC", -40, 215, 1)}),
    "HCU_1": (0x150, "HCU", 10, {
        "ClutchTorqueReq": ("Nm", -3276.8, 3276.7, 0.1),
        "ClutchModeReq": (None, 0, 2, 1)}),
    "CCU_1": (0x200, "CCU", 10, {
        "TargetPistonPress": ("bar", 0, 655.35, 0.01),
        "TargetSolCurrent": ("mA", 0, 6553.5, 0.1),
        "CtrlMode": (None, 0, 3, 1)}),
    "CCU_2": (0x210, "CCU", 10, {
        "EstClutchTorque": ("Nm", -3276.8, 3276.7, 0.1),
        "EstEngTorque": ("Nm", -3276.8, 3276.7, 0.1),
        "SlipEngaged": (None, 0, 1, 1),
        "AdaptActive": (None, 0, 1, 1),
        "EngagementCount": (None, 0, 65535, 1),
        "FaultFlags": (None, 0, 3, 1)}),   # clutchd's addition in CCU_2's free bits 50-51
    "CCU_3": (0x220, "CCU", 100, {
        "SlopeGain": (None, 0, 6.5535, 0.0001),
        "ParallelShift": ("bar", -32.768, 32.767, 0.001),
        "TorqueConstant": (None, 0, 6.5535, 0.0001)}),
}
# Enumerations whose named values do not fill the field (the rest is out of range).
ENUMS = {"GearActual", "ClutchModeReq", "CtrlMode"}
VALUE_TABLES = {
    "GearActual": {0, 1, 2, 3, 4, 5, 6, 7, 8, 15},
    "ClutchModeReq": {0, 1, 2},
    "CtrlMode": {0, 1, 2, 3},
    "FaultFlags": {0, 1, 2, 3},
}


def _load_strict():
    return cantools.database.load_file(str(CLUTCHD_DBC), database_format="dbc", strict=True)


def test_loads_strictly_without_warnings(caplog):
    caplog.set_level(logging.DEBUG)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        db = _load_strict()
    noisy = [r for r in caplog.records if r.levelno >= logging.WARNING]
    assert noisy == []
    assert sorted(m.name for m in db.messages) == sorted(BUS_MD)
    assert {n.name for n in db.nodes} == {"EMS", "MCU", "TCU", "ESC", "ECA", "HCU", "CCU"}


@pytest.mark.parametrize("frame", sorted(BUS_MD))
def test_frame_is_bus_md(frame):
    frame_id, sender, period_ms, spec = BUS_MD[frame]
    message = _load_strict().get_message_by_name(frame)
    assert message.frame_id == frame_id
    assert not message.is_extended_frame
    assert message.length == 8
    assert message.senders == [sender]
    assert message.cycle_time == period_ms
    expected = set(spec) | {f"{frame}_Counter", f"{frame}_CRC"}
    assert {s.name for s in message.signals} == expected
    for signal in message.signals:
        assert signal.byte_order == "little_endian", signal.name
        assert not signal.conversion.is_float
    by_name = {s.name: s for s in message.signals}
    counter, crc = by_name[f"{frame}_Counter"], by_name[f"{frame}_CRC"]
    assert (counter.length, counter.is_signed, counter.conversion.scale, counter.conversion.offset) == (4, False, 1, 0)
    assert (crc.length, crc.is_signed, crc.conversion.scale, crc.conversion.offset) == (8, False, 1, 0)
    for name, (unit, lo, hi, resolution) in spec.items():
        signal = by_name[name]
        assert signal.unit == unit, name
        assert signal.minimum == lo and signal.maximum == hi, name
        assert signal.conversion.scale == resolution, name
        # the raw field holds exactly [lo, hi] (enumerations: at least)
        raw_lo = -(1 << (signal.length - 1)) if signal.is_signed else 0
        raw_hi = (1 << (signal.length - 1)) - 1 if signal.is_signed else (1 << signal.length) - 1
        field = (raw_lo * resolution + signal.conversion.offset, raw_hi * resolution + signal.conversion.offset)
        if name in ENUMS:
            assert field[0] <= lo and hi <= field[1], name
        else:
            assert field == pytest.approx((lo, hi), abs=resolution * 1e-6), name
        if name in VALUE_TABLES:
            assert set(signal.choices) == VALUE_TABLES[name]


def _round_trip_cases():
    db = _load_strict()
    for message in db.messages:
        for signal in message.signals:
            lo, hi, step = signal.minimum, signal.maximum, signal.conversion.scale
            for value in (lo, lo + step, hi - step, hi):
                yield pytest.param(message.name, signal.name, value, id=f"{signal.name}={value:g}")


@pytest.mark.parametrize("frame,name,value", list(_round_trip_cases()))
def test_signal_round_trips_at_range_ends(frame, name, value):
    message = _load_strict().get_message_by_name(frame)
    step = next(s for s in message.signals if s.name == name).conversion.scale
    others = {s.name: (s.minimum if s.minimum > 0 else 0) for s in message.signals}
    others[name] = value
    codec = FrameCodec(message)
    ours = codec.encode([others[n] for n in codec.names])
    theirs = message.encode(others, strict=True)
    assert ours == theirs
    decoded_ours = codec.decode(ours)[codec.names.index(name)]
    decoded_theirs = message.decode(theirs, decode_choices=False)[name]
    assert decoded_ours == decoded_theirs
    assert math.isclose(decoded_ours, value, abs_tol=step * 1e-6)

"""FrameCodec equals cantools' own decode/encode; load_database merges and falls back once."""

from __future__ import annotations

import logging
import math

import cantools
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ecu_helpers import CLUTCHD_DBC, REPO, TOYOTA_DBCS
from clutchd.bus.codec import BitField, FrameCodec, load_database

FIELD_LIKE_DBC = REPO / "tests" / "bus" / "data" / "field_like.dbc"
toyota = pytest.mark.skipif(not all(p.exists() for p in TOYOTA_DBCS), reason="field DBCs absent")


def _comparable(db) -> list:
    """Messages cantools itself can code: not multiplexed, no overlapping signals."""
    out = []
    for message in db.messages:
        if message.is_multiplexed():
            continue
        masks = [BitField(s, message.length).bits_le((1 << s.length) - 1) for s in message.signals]
        if any(a & b for i, a in enumerate(masks) for b in masks[i + 1:]):
            continue
        out.append(message)
    return out


def _same(a: float, b: float) -> bool:
    return (math.isnan(a) and math.isnan(b)) or a == b


def _check_decode(message, data: bytes) -> None:
    codec = FrameCodec(message)
    theirs = message.decode(data, decode_choices=False)
    ours = dict(zip(codec.names, codec.decode(data)))
    assert set(ours) == set(theirs)
    for name, value in theirs.items():
        assert _same(ours[name], value), (message.name, name, ours[name], value)


def _raw_strategy(signal):
    if signal.conversion.is_float:
        return st.floats(allow_nan=False, allow_infinity=False, width=signal.length)
    if signal.is_signed:
        return st.integers(-(1 << (signal.length - 1)), (1 << (signal.length - 1)) - 1)
    return st.integers(0, (1 << signal.length) - 1)


def _check_encode(message, data) -> None:
    codec = FrameCodec(message)
    raws = {s.name: data.draw(_raw_strategy(s), label=s.name) for s in message.signals}
    physical = {s.name: s.conversion.raw_to_scaled(raws[s.name], False) for s in message.signals}
    if not all(math.isfinite(v) for v in physical.values()):
        return
    theirs = message.encode(physical, scaling=True, padding=False, strict=False)
    ours = codec.encode([physical[n] for n in codec.names])
    assert ours == theirs, message.name
    _check_decode(message, ours)


def _check_decode_and_encode(message, data) -> None:
    """Both directions against cantools on random payloads and values of ``message``."""
    _check_decode(message, data.draw(st.binary(min_size=message.length, max_size=message.length)))
    _check_encode(message, data)


def _messages(paths, strict=True):
    db, _ = load_database([str(p) for p in paths], strict=strict)
    return _comparable(db)


CLUTCHD_MESSAGES = _messages([CLUTCHD_DBC])
FIELD_LIKE_MESSAGES = _messages([FIELD_LIKE_DBC])
SETTINGS = settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@SETTINGS
@given(st.data())
def test_decode_equals_cantools_on_clutchd_dbc(data):
    message = data.draw(st.sampled_from(CLUTCHD_MESSAGES))
    _check_decode(message, data.draw(st.binary(min_size=message.length, max_size=message.length)))


@SETTINGS
@given(st.data())
def test_encode_equals_cantools_on_clutchd_dbc(data):
    _check_encode(data.draw(st.sampled_from(CLUTCHD_MESSAGES)), data)


@SETTINGS
@given(st.data())
def test_decode_and_encode_equal_cantools_on_mixed_byte_orders_and_floats(data):
    """Motorola signed fields crossing bytes, Intel at odd offsets, float32/64 both orders, 5-byte frames."""
    _check_decode_and_encode(data.draw(st.sampled_from(FIELD_LIKE_MESSAGES)), data)


@toyota
def test_decode_and_encode_equal_cantools_on_toyota_dbcs():
    messages = _messages(TOYOTA_DBCS, strict=False)
    names = {m.name for m in messages}
    assert {"ENGINE_RPM", "GAS_PEDAL", "WHEEL_SPEEDS"} <= names

    @SETTINGS
    @given(st.data())
    def check(data):
        message = data.draw(st.sampled_from(messages))
        _check_decode(message, data.draw(st.binary(min_size=message.length, max_size=message.length)))
        _check_encode(message, data)

    check()
    # every message at least at the bit patterns that exercise sign and field edges
    for message in messages:
        for fill in (0x00, 0xFF, 0x55, 0xAA, 0x80):
            _check_decode(message, bytes([fill]) * message.length)


@toyota
def test_big_endian_signed_toyota_signals_decode_known_values():
    """ETQREAL (signed, 0.03125 Nm) and RPM (signed, 0.78125 rpm) are Motorola: check by hand."""
    db, _ = load_database([str(p) for p in TOYOTA_DBCS], strict=False)
    gas = db.get_message_by_name("GAS_PEDAL")
    codec = FrameCodec(gas, ["ETQREAL"])
    # ETQREAL: start 31 = byte 3 MSB, 16 bits -> bytes 3 (high) and 4 (low); raw -2 = 0xFFFE
    data = bytes([0, 0, 0, 0xFF, 0xFE, 0, 0, 0])
    assert codec.decode(data) == [-2 * 0.03125]
    rpm = FrameCodec(db.get_message_by_name("ENGINE_RPM"), ["RPM"])
    # RPM: start 7 = byte 0 MSB -> bytes 0 (high), 1 (low); raw 0x0800 = 2048 -> 1600 rpm
    assert rpm.decode(bytes([0x08, 0x00, 0, 0, 0, 0, 0, 0])) == [1600.0]
    assert rpm.decode(bytes([0x80, 0x00, 0, 0, 0, 0, 0, 0])) == [-32768 * 0.78125]


def test_encode_rejects_non_finite_and_overflow():
    message = cantools.database.load_file(str(CLUTCHD_DBC)).get_message_by_name("EMS_1")
    codec = FrameCodec(message, ["EngSpeed"])
    with pytest.raises(ValueError, match="non-finite"):
        codec.encode([math.nan])
    with pytest.raises(ValueError, match="does not fit"):
        codec.encode([16383.75 + 0.25])
    with pytest.raises(ValueError, match="does not fit"):
        codec.encode([-0.25])
    assert codec.decode(codec.encode([16383.75])) == [16383.75]


@toyota
def test_load_database_falls_back_once_and_merges(caplog):
    caplog.set_level(logging.WARNING)
    db, problems = load_database([str(p) for p in TOYOTA_DBCS], strict=True)
    assert len(problems) == 1
    assert "_toyota_2017.dbc" in problems[0] and "PCS_HUD" in problems[0]
    assert len(db.messages) == 58
    db_lenient, problems_lenient = load_database([str(p) for p in TOYOTA_DBCS], strict=False)
    assert problems_lenient == []
    assert len(db_lenient.messages) == 58
    assert [r for r in caplog.records if r.levelno >= logging.WARNING] == []


def test_load_database_lists_replaced_messages(caplog):
    caplog.set_level(logging.WARNING)
    db, problems = load_database([str(CLUTCHD_DBC), str(CLUTCHD_DBC)], strict=True)
    assert len(db.messages) == 9
    assert len(problems) == 9 and all("replaces" in p for p in problems)
    assert [r for r in caplog.records if r.levelno >= logging.WARNING] == []


def test_load_database_raises_on_unreadable(tmp_path):
    bad = tmp_path / "bad.dbc"
    bad.write_text("BO_ this is not a DBC\n")
    with pytest.raises(cantools.database.UnsupportedDatabaseFormatError):
        load_database([str(bad)], strict=True)


# Whole-byte Intel fields of every struct width, signed and unsigned, sub-byte fields sharing
# a byte, a signed byte next to them, a 64-bit field, a field across a byte border, and a
# 7-byte frame: the generated decoder takes some from struct.unpack and some from the integer.
STRUCT_LAYOUTS_DBC = """\
VERSION ""
BS_:
BU_: PT GW
BO_ 10 WIDTHS: 8 PT
 SG_ S32 : 0|32@1- (0.001,5) [0|0] "" GW
 SG_ U16 : 32|16@1+ (1,0) [0|0] "" GW
 SG_ S8 : 48|8@1- (1,0) [0|0] "" GW
 SG_ Low3 : 56|3@1+ (1,0) [0|0] "" GW
 SG_ Mid2 : 59|2@1- (3,-1) [0|0] "" GW
 SG_ Top3 : 61|3@1+ (1,0) [0|0] "" GW
BO_ 11 WIDE: 8 PT
 SG_ U64 : 0|64@1+ (1,0) [0|0] "" GW
BO_ 12 ACROSS: 7 PT
 SG_ U32 : 16|32@1+ (0.5,0) [0|0] "" GW
 SG_ Across : 4|8@1- (1,0) [0|0] "" GW
 SG_ Last : 48|8@1+ (1,0) [0|0] "" GW
"""
STRUCT_LAYOUT_MESSAGES = _comparable(cantools.database.load_string(STRUCT_LAYOUTS_DBC, database_format="dbc"))


def test_struct_layouts_take_the_whole_byte_fields_from_struct():
    """The struct path really carries these fields (else the integer path would hide its loss)."""
    from clutchd.bus.codec import BitField, _Field, _struct_layout

    def layout(message):
        fields = [_Field(BitField(sig, message.length), 0, 1, 0, 0) for sig in message.signals]
        fmt, _, by_struct = _struct_layout(fields, message.length)
        return fmt, sorted(message.signals[i].name for i in by_struct)

    widths, wide, across = STRUCT_LAYOUT_MESSAGES
    fmt, from_struct = layout(widths)
    assert fmt.startswith("<") and set("IHBB") <= set(fmt.upper())
    assert from_struct == ["Low3", "Mid2", "S32", "S8", "Top3", "U16"]
    assert layout(wide) == ("<Q", ["U64"])
    _, from_struct = layout(across)
    assert "U32" in from_struct and "Across" not in from_struct       # across a byte border


@SETTINGS
@given(st.data())
def test_decode_equals_cantools_on_struct_extracted_fields(data):
    _check_decode_and_encode(data.draw(st.sampled_from(STRUCT_LAYOUT_MESSAGES)), data)

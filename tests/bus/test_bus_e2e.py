"""CRC-8/SAE-J1850 and the counter/CRC protection of bus.md."""

from __future__ import annotations

import cantools
from cantools.database.can import Message, Signal
from hypothesis import given, settings
from hypothesis import strategies as st

from ecu_helpers import CLUTCHD_DBC, reference_crc8_j1850
from clutchd.bus.e2e import (
    E2E_COUNTER_JUMP,
    E2E_COUNTER_REPEAT,
    E2E_CRC_ERROR,
    E2E_OK,
    NO_COUNTER,
    Protection,
    crc8_j1850,
)

DB = cantools.database.load_file(str(CLUTCHD_DBC))


def test_check_value():
    assert crc8_j1850(b"123456789") == 0x4B
    assert reference_crc8_j1850(b"123456789") == 0x4B


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=64))
def test_table_equals_bitwise_definition(data):
    assert crc8_j1850(data) == reference_crc8_j1850(data)


@settings(max_examples=200, deadline=None)
@given(st.sampled_from([m.name for m in DB.messages]), st.binary(min_size=8, max_size=8),
       st.integers(0, 15))
def test_protect_matches_bus_md_by_hand(frame, payload, counter):
    """CRC over ID (2 bytes LE) + payload with the CRC byte zeroed; counter in its field."""
    message = DB.get_message_by_name(frame)
    protection = Protection.from_message(message)
    data = protection.protect(payload, counter)
    decoded = message.decode(data, decode_choices=False)
    assert decoded[f"{frame}_Counter"] == counter
    zeroed = data[:7] + b"\x00"  # clutchd.dbc: <FRAME>_CRC is byte 7
    assert decoded[f"{frame}_CRC"] == reference_crc8_j1850(message.frame_id.to_bytes(2, "little") + zeroed)
    # every other bit is the caller's
    keep = ~((0xF << 52) | (0xFF << 56)) & (2**64 - 1)
    assert int.from_bytes(data, "little") & keep == int.from_bytes(payload, "little") & keep


def test_check_classifies_crc_repeat_jump():
    message = DB.get_message_by_name("EMS_1")
    protection = Protection.from_message(message)
    payload = bytes(range(8))

    def fields(data):
        d = message.decode(data, decode_choices=False)
        return d["EMS_1_Counter"], d["EMS_1_CRC"]

    good = protection.protect(payload, 7)
    assert protection.check(good, *fields(good), NO_COUNTER) == E2E_OK
    assert protection.check(good, *fields(good), 6) == E2E_OK
    assert protection.check(good, *fields(good), 7) == E2E_COUNTER_REPEAT
    assert protection.check(good, *fields(good), 4) == E2E_COUNTER_JUMP
    wrap = protection.protect(payload, 0)
    assert protection.check(wrap, *fields(wrap), 15) == E2E_OK
    flipped = bytes([good[0] ^ 0x01]) + good[1:]
    assert protection.check(flipped, *fields(flipped), 6) == E2E_CRC_ERROR
    # the same payload under another frame ID has another CRC
    other = Protection.from_message(DB.get_message_by_name("MCU_1"))
    assert other.compute_crc(good) != protection.compute_crc(good)


def _layout(length: int, crc_start: int, crc_order: str, frame_id: int) -> Message | None:
    """A cantools message with an 8-bit CRC at ``crc_start`` and a 4-bit counter beside it,
    or None where they do not fit or overlap."""
    crc = Signal(name="F_CRC", start=crc_start, length=8, byte_order=crc_order)
    for counter_start in range(0, 8 * length - 3):
        counter = Signal(name="F_Counter", start=counter_start, length=4, byte_order="little_endian")
        try:
            message = Message(frame_id=frame_id, name="F", length=length, signals=[crc, counter], strict=True)
        except cantools.database.Error:
            continue
        return message
    return None


@settings(max_examples=300, deadline=None)
@given(st.integers(2, 8), st.integers(0, 63), st.sampled_from(["little_endian", "big_endian"]),
       st.integers(0, 0x7FF), st.data())
def test_word_table_crc_equals_bitwise_definition_for_any_layout(length, crc_start, crc_order, frame_id, data):
    """The 16-bit-word tables (CRC field masked inside them) give bus.md's CRC for every
    frame length and CRC position, Intel or Motorola, odd lengths included."""
    message = _layout(length, crc_start, crc_order, frame_id)
    if message is None:
        return
    protection = Protection.from_message(message)
    payload = data.draw(st.binary(min_size=length, max_size=length))
    # the CRC field's bits, as cantools places them
    crc_bits = int.from_bytes(message.encode({"F_CRC": 0xFF, "F_Counter": 0}, padding=False), "little")
    zeroed = (int.from_bytes(payload, "little") & ~crc_bits).to_bytes(length, "little")
    expected = reference_crc8_j1850(frame_id.to_bytes(2, "little") + zeroed)
    assert protection.compute_crc(payload) == expected
    protected = protection.protect(payload, 9)
    received = message.decode(protected, decode_choices=False)
    assert received["F_Counter"] == 9
    assert received["F_CRC"] == protection.compute_crc(protected)
    assert protection.check(protected, 9, received["F_CRC"], 8) == E2E_OK

"""can.Message built without its __init__ (bus/message.py): the same message python-can builds."""

import copy

import can
import pytest

from clutchd.bus.message import message, received_copy


def _slots() -> set[str]:
    names = set()
    for cls in can.Message.__mro__:
        names.update(getattr(cls, "__slots__", ()))
    return names - {"__weakref__", "__dict__"}


def _same(got: can.Message, reference: can.Message) -> None:
    for name in _slots():   # an attribute left unset raises here: python-can added one
        assert getattr(got, name) == getattr(reference, name), name
        assert type(getattr(got, name)) is type(getattr(reference, name)), name


@pytest.mark.parametrize("extended, data", [(False, b"\x01\x02\x03\x04\x05\x06\x07\x08"), (True, b""),
                                            (False, bytearray(b"\xff\x00"))])
def test_message_is_what_python_can_builds(extended, data):
    reference = can.Message(timestamp=3.25, arbitration_id=0x1ABCDE if extended else 0x123,
                            is_extended_id=extended, data=data, check=True)
    _same(message(3.25, reference.arbitration_id, extended, data), reference)


def test_a_received_copy_has_every_attribute_of_the_sent_frame():
    sent = can.Message(timestamp=12.5, arbitration_id=0x1ABCDE, is_extended_id=True, data=b"\x01\x02\x03",
                       is_fd=True, bitrate_switch=True, error_state_indicator=True, channel="elsewhere")
    reference = copy.copy(sent)
    reference.channel, reference.is_rx = "demo", True
    got = received_copy(sent, "demo")
    _same(got, reference)
    sent.data[0] = 0x55                        # the copy has its own buffer
    assert got.data[0] == 0x01

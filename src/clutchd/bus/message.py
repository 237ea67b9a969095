"""``can.Message`` built without ``Message.__init__``, for the per-frame paths.

``Message.__init__`` checks and converts every argument: about 1 us a frame, three
times the cost of setting its attributes. clutchd's own frames (payloads it packed,
copies of frames already built) need neither; ``tests/bus/test_message.py`` checks
that every attribute of python-can's ``Message`` is set, so a python-can that adds
one fails there, not on a bus.
"""

from __future__ import annotations

import can

_new_message = can.Message.__new__


def message(timestamp: float, arbitration_id: int, is_extended_id: bool, data: bytes | bytearray,
            channel: str | None = None, is_rx: bool = True, is_remote_frame: bool = False,
            is_error_frame: bool = False, dlc: int | None = None, is_fd: bool = False,
            bitrate_switch: bool = False, error_state_indicator: bool = False) -> can.Message:
    """The ``can.Message(..., check=False)`` of these arguments (``dlc`` defaults to len(data))."""
    msg = _new_message(can.Message)
    msg.timestamp = timestamp
    msg.arbitration_id = arbitration_id
    msg.is_extended_id = is_extended_id
    msg.is_remote_frame = is_remote_frame
    msg.is_error_frame = is_error_frame
    msg.channel = channel
    msg.data = bytearray(data)
    msg.dlc = len(data) if dlc is None else dlc
    msg.is_fd = is_fd
    msg.is_rx = is_rx
    msg.bitrate_switch = bitrate_switch
    msg.error_state_indicator = error_state_indicator
    return msg


def received_copy(msg: can.Message, channel: str) -> can.Message:
    """``msg`` as a receiver on ``channel`` sees it (its own data buffer)."""
    return message(msg.timestamp, msg.arbitration_id, msg.is_extended_id, msg.data, channel, True,
                   msg.is_remote_frame, msg.is_error_frame, msg.dlc, msg.is_fd, msg.bitrate_switch,
                   msg.error_state_indicator)

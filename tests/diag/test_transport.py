"""diag/transport.py on python-can's virtual bus: the functional request ID only listens (no flow
control, ISO 15765-2 9.6.2: functional requests are single frames) and a request longer than a
single frame on it is dropped and counted; the physical ID segments as usual."""

from __future__ import annotations

import asyncio
import itertools
import threading
import time

import can
import pytest

from clutchd.diag.transport import IsoTpEndpoint

_channels = itertools.count()
SETTLE_S = 0.3


@pytest.fixture
def rig(cfg):
    channel = f"diag-tp-{next(_channels)}"
    server_bus = can.Bus(interface="virtual", channel=channel)
    tester = can.Bus(interface="virtual", channel=channel)
    loop = asyncio.new_event_loop()
    thread = threading.Thread(target=loop.run_forever, name="tp-loop", daemon=True)
    thread.start()
    got: list[tuple[bytes, bool]] = []
    endpoint = IsoTpEndpoint(server_bus, cfg.diag)
    endpoint.start(loop, lambda request, functional: got.append((request, functional)))
    try:
        yield endpoint, tester, got, cfg.diag
    finally:
        endpoint.stop()
        loop.call_soon_threadsafe(loop.stop)
        thread.join(2.0)
        loop.close()
        tester.shutdown()
        server_bus.shutdown()


def _send(bus, can_id: int, data: bytes) -> None:
    bus.send(can.Message(arbitration_id=can_id, is_extended_id=False, data=data))


def _frames_on(bus, can_id: int, for_s: float = SETTLE_S) -> list[bytes]:
    out, t_end = [], time.monotonic() + for_s
    while time.monotonic() < t_end:
        m = bus.recv(0.02)
        if m is not None and m.arbitration_id == can_id:
            out.append(bytes(m.data))
    return out


# a 10-byte ReadDataByIdentifier (four DIDs and a byte): a first frame and one consecutive frame
LONG = bytes([0x22, 0xF1, 0x95, 0x01, 0x00, 0x01, 0x01, 0x01, 0x02, 0x01])
FIRST = bytes([0x10, len(LONG)]) + LONG[:6]
CONSECUTIVE = bytes([0x21]) + LONG[6:] + bytes([0xCC] * 3)


def test_functional_first_frame_gets_no_flow_control_and_is_dropped(rig):
    endpoint, tester, got, diag = rig
    _send(tester, diag.functional_id, FIRST)
    assert _frames_on(tester, diag.response_id) == []           # no flow control, nothing sent
    _send(tester, diag.functional_id, CONSECUTIVE)               # the rest, without flow control
    assert _frames_on(tester, diag.response_id) == []
    assert got == []                                             # not handed to the server
    assert endpoint.functional_dropped == 1 and endpoint.received == 0
    _send(tester, diag.functional_id, bytes([0x02, 0x3E, 0x00]) + bytes(5))    # a single frame
    deadline = time.monotonic() + 2.0
    while not got and time.monotonic() < deadline:
        time.sleep(0.01)
    assert got == [(bytes([0x3E, 0x00]), True)]


def test_physical_first_frame_gets_flow_control_and_is_received(rig):
    endpoint, tester, got, diag = rig
    _send(tester, diag.request_id, FIRST)
    fc = _frames_on(tester, diag.response_id)
    assert len(fc) == 1 and fc[0][0] >> 4 == 0x3                  # flow control (ContinueToSend)
    _send(tester, diag.request_id, CONSECUTIVE)
    deadline = time.monotonic() + 2.0
    while not got and time.monotonic() < deadline:
        time.sleep(0.01)
    assert got == [(LONG, False)] and endpoint.functional_dropped == 0

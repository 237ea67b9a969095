"""clutchd's in-process loopback bus: what a receiver gets is the frame that was sent."""

import can


def test_peers_receive_a_copy_the_sender_may_reuse():
    a = can.Bus(interface="clutchd_loopback", channel="test-loopback-copy")
    b = can.Bus(interface="clutchd_loopback", channel="test-loopback-copy")
    try:
        msg = can.Message(arbitration_id=0x123, is_extended_id=False, data=b"\xAA" * 8, timestamp=1.0)
        a.send(msg)
        msg.data[0], msg.timestamp = 0x55, 2.0     # the sender reuses its message
        a.send(msg)
        first, second = b.recv(), b.recv()
        assert (first.data[0], first.timestamp, second.data[0], second.timestamp) == (0xAA, 1.0, 0x55, 2.0)
        assert first.is_rx and first.channel == "test-loopback-copy"
        assert a.recv() is None                    # no echo of its own frames by default
    finally:
        a.shutdown()
        b.shutdown()

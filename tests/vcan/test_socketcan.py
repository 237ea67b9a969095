"""python-can's socketcan interface and can-utils on a real vcan0.

What clutchd relies on from SocketCAN, checked on the kernel's own vcan driver (not python-can's
``virtual`` bus): frames arrive once and in order, receive filters are applied by the kernel,
candump logs and canplayer replays round-trip through python-can's log reader.
"""

import collections
import random
import signal
import socket
import struct
import subprocess

import can
import pytest
from vcan_hil import candump_log_line, wait_for_output

pytestmark = pytest.mark.vcan

CHANNEL = "vcan0"
# Frames sent before the receiver drains: far below what one socket's default receive buffer
# (net.core.rmem_default, ~200 kB = a few hundred CAN skbs) holds, so no loss is allowed.
WINDOW_FRAMES = 64
RECV_TIMEOUT_S = 5.0
# Quiet time after which a bus counts as drained.
QUIET_S = 0.2
PROCESS_TIMEOUT_S = 30.0
CAN_EFF_FLAG = 0x80000000
STD_ID_BITS = 11
EXT_ID_BITS = 29
MAX_DLC = 8


def frame_key(msg):
    """What identifies a classic CAN frame on the bus (timestamps and channel aside)."""
    data = b"" if msg.is_remote_frame else bytes(msg.data)
    return (msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame, msg.dlc, data)


def varied_frames(count, seed):
    """Standard and extended IDs, DLC 0-8, some remote frames; reproducible from seed."""
    rng = random.Random(seed)
    frames = []
    for _ in range(count):
        extended = rng.random() < 0.5
        remote = rng.random() < 0.05
        dlc = rng.randint(0, MAX_DLC)
        frames.append(can.Message(
            arbitration_id=rng.getrandbits(EXT_ID_BITS if extended else STD_ID_BITS),
            is_extended_id=extended,
            is_remote_frame=remote,
            dlc=dlc,
            data=None if remote else rng.randbytes(dlc),
        ))
    return frames


def drain(bus, quiet_s=QUIET_S):
    """Everything the bus has queued, until nothing arrives for quiet_s."""
    received = []
    while (msg := bus.recv(timeout=quiet_s)) is not None:
        received.append(msg)
    return received


def assert_same_frames(received, expected):
    """Same frames, same order; names the first difference instead of dumping both lists."""
    got = [frame_key(m) for m in received]
    want = [frame_key(m) for m in expected]
    first = next((i for i, (g, w) in enumerate(zip(got, want)) if g != w), min(len(got), len(want)))
    assert got == want, (
        f"{len(got)} frames received, {len(want)} expected; first difference at #{first}: "
        f"got {got[first] if first < len(got) else None}, "
        f"expected {want[first] if first < len(want) else None}"
    )


def send_and_receive(tx, rx, frames):
    """Send frames in windows, receiving each window before the next; returns what rx got."""
    received = []
    for start in range(0, len(frames), WINDOW_FRAMES):
        window = frames[start:start + WINDOW_FRAMES]
        for frame in window:
            tx.send(frame)
        for _ in window:
            msg = rx.recv(timeout=RECV_TIMEOUT_S)
            if msg is None:
                return received
            received.append(msg)
    return received


def test_ten_thousand_frames_arrive_once_and_in_order(open_bus):
    frames = varied_frames(10_000, seed=1)
    tx, rx = open_bus(), open_bus()

    received = send_and_receive(tx, rx, frames)

    assert_same_frames(received, frames)
    assert all(m.channel == CHANNEL for m in received)
    # The kernel flags frames sent by another socket of this host (MSG_DONTROUTE), and python-can
    # reports them as is_rx=False: in HIL runs a receiver must not drop frames on is_rx.
    assert not any(m.is_rx for m in received)
    assert rx.recv(timeout=QUIET_S) is None, "a frame arrived twice or from nowhere"


def test_vcan1_is_a_separate_bus(open_bus):
    frames = varied_frames(100, seed=2)
    tx, rx0 = open_bus(), open_bus()
    rx1 = open_bus(channel="vcan1")

    received = send_and_receive(tx, rx0, frames)

    assert_same_frames(received, frames)
    assert rx1.recv(timeout=QUIET_S) is None


# Kernel receive filters: one standard ID, and a block of 256 extended IDs (a UDS-style range).
FILTER_STD_ID = 0x123
FILTER_EXT_BASE = 0x18DAF100
FILTER_EXT_MASK = 0x1FFFFF00
FILTERS = [
    {"can_id": FILTER_STD_ID, "can_mask": 0x7FF, "extended": False},
    {"can_id": FILTER_EXT_BASE, "can_mask": FILTER_EXT_MASK, "extended": True},
]
# The same filters as struct can_filter[] in the kernel: "extended" sets CAN_EFF_FLAG in the
# mask (standard and extended IDs are told apart) and, for extended, in the ID.
KERNEL_FILTERS = struct.pack(
    "=4I",
    FILTER_STD_ID, 0x7FF | CAN_EFF_FLAG,
    FILTER_EXT_BASE | CAN_EFF_FLAG, FILTER_EXT_MASK | CAN_EFF_FLAG,
)
FLOOD_MIN_FRAMES = 1000
WANTED_ROUNDS = 300


def passes_filters(key):
    arbitration_id, extended = key[0], key[1]
    if extended:
        return arbitration_id & FILTER_EXT_MASK == FILTER_EXT_BASE
    return arbitration_id == FILTER_STD_ID


def parse_cangen_verbose(text):
    """Frames from `cangen -v` lines such as '  vcan0  239#12.D2.70' or '  vcan0  000B39A1#'."""
    keys = []
    for line in text.splitlines():
        _, frame = line.split()
        ident, data = frame.split("#", 1)
        payload = bytes.fromhex(data.replace(".", ""))
        keys.append((int(ident, 16), len(ident) == 8, False, len(payload), payload))
    return keys


def test_kernel_filters_pass_only_matching_ids_under_cangen_flood(open_bus, can_tool, tmp_path):
    filtered = open_bus(can_filters=FILTERS)
    tx, probe = open_bus(), open_bus()
    assert filtered.socket.getsockopt(
        socket.SOL_CAN_RAW, socket.CAN_RAW_FILTER, len(KERNEL_FILTERS)) == KERNEL_FILTERS

    flood_logs = [tmp_path / "std.txt", tmp_path / "ext.txt"]
    with flood_logs[0].open("w") as std_log, flood_logs[1].open("w") as ext_log:
        floods = [
            can_tool(["cangen", CHANNEL, "-g", "0", "-v"], stdout=std_log),
            can_tool(["cangen", CHANNEL, "-g", "0", "-v", "-e"], stdout=ext_log),
        ]
    assert probe.recv(timeout=RECV_TIMEOUT_S) is not None, "cangen sent nothing"
    probe.shutdown()

    wanted, received = [], []
    for i in range(WANTED_ROUNDS):
        payload = i.to_bytes(2, "little")
        round_wanted = [
            can.Message(arbitration_id=FILTER_STD_ID, is_extended_id=False, data=payload),
            can.Message(arbitration_id=FILTER_EXT_BASE | (i & 0xFF), data=payload),
        ]
        decoys = [
            can.Message(arbitration_id=FILTER_STD_ID + 1, is_extended_id=False, data=payload),
            can.Message(arbitration_id=FILTER_STD_ID, is_extended_id=True, data=payload),
            can.Message(arbitration_id=(FILTER_EXT_BASE + 0x100) | (i & 0xFF), data=payload),
        ]
        for msg in round_wanted + decoys:
            tx.send(msg)
        wanted += round_wanted
        while (msg := filtered.recv(timeout=0)) is not None:
            received.append(msg)
    for flood in floods:
        flood.send_signal(signal.SIGTERM)  # cangen stops, flushes its -v output, exits 0
        assert flood.wait(timeout=PROCESS_TIMEOUT_S) == 0
    received += drain(filtered)

    flooded = [key for log in flood_logs for key in parse_cangen_verbose(log.read_text())]
    assert len(flooded) >= FLOOD_MIN_FRAMES
    want = [frame_key(m) for m in wanted]
    got = [frame_key(m) for m in received]
    # All of ours, in order...
    wanted_set = set(want)
    assert [key for key in got if key in wanted_set] == want
    # ...and nothing but frames that pass the filters: ours plus cangen's random hits.
    assert collections.Counter(got) == collections.Counter(
        want + [key for key in flooded if passes_filters(key)])


# candump's log stores the kernel's receive timestamp in microseconds; python-can's socketcan
# bus reads the same timestamp in nanoseconds (SO_TIMESTAMPNS) as a float. Truncation to 1 us
# plus float resolution at ~1.8e9 s (0.24 us) bounds the difference.
LOG_TIMESTAMP_TOLERANCE_S = 1.5e-6


def test_candump_log_reads_back_identical_with_canutils_log_reader(open_bus, can_tool, tmp_path):
    frames = varied_frames(300, seed=3)
    tx, rx = open_bus(), open_bus()
    candump = can_tool(["candump", "-l", "-n", str(len(frames)), CHANNEL],
                       cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    # candump binds its socket before it announces the log file.
    wait_for_output(candump.stderr, b"Enabling Logfile", PROCESS_TIMEOUT_S)

    received = send_and_receive(tx, rx, frames)
    assert candump.wait(timeout=PROCESS_TIMEOUT_S) == 0  # exits after -n frames

    assert_same_frames(received, frames)
    (log_path,) = tmp_path.glob("candump-*.log")
    logged = list(can.CanutilsLogReader(log_path))
    assert_same_frames(logged, frames)
    assert all(m.channel == CHANNEL for m in logged)
    worst_s = max(abs(log.timestamp - live.timestamp) for log, live in zip(logged, received))
    assert worst_s < LOG_TIMESTAMP_TOLERANCE_S


REPLAY_SPACING_S = 0.001


def test_canplayer_replays_a_candump_log_onto_vcan0(open_bus, can_tool, tmp_path):
    # A vehicle's can0 log, interleaved with can1 traffic that must not be replayed.
    frames = varied_frames(300, seed=4)
    other_bus = varied_frames(100, seed=5)
    log_path = tmp_path / "drive.log"
    start_s = 1_700_000_000.0
    with log_path.open("w") as log:
        for i, frame in enumerate(frames):
            timestamp_s = start_s + i * REPLAY_SPACING_S
            log.write(candump_log_line(timestamp_s, "can0", frame))
            if i < len(other_bus):
                log.write(candump_log_line(timestamp_s, "can1", other_bus[i]))
    rx = open_bus()

    player = can_tool(["canplayer", "-I", str(log_path), f"{CHANNEL}=can0"])
    received = []
    while len(received) < len(frames) and (msg := rx.recv(timeout=RECV_TIMEOUT_S)) is not None:
        received.append(msg)
    assert player.wait(timeout=PROCESS_TIMEOUT_S) == 0
    received += drain(rx)

    assert_same_frames(received, frames)
    # The log says what we meant: python-can's reader sees the same can0 frames in it.
    logged_can0 = [m for m in can.CanutilsLogReader(log_path) if m.channel == "can0"]
    assert_same_frames(logged_can0, frames)

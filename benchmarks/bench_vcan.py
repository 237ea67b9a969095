"""clutchd's CPU per received frame on real SocketCAN, next to python-can's bare receive loop.

    tools/vcan-vm -- python benchmarks/bench_vcan.py [--seconds 20] [--rate 2000]

Needs vcan0 (a host that has it, or the VM above). In one run, on vcan0:
  sender   this process: the virtual vehicle's six frames (idle-slip-short, valid E2E), cycled,
           in bursts every 7.77 ms at --rate frames/s
  clutchd  `clutchd run --bus socketcan:vcan0`: kernel filters on its six IDs, receiving
           through the asyncio loop (add_reader), ticking every 10 ms
  bare     python-can alone: can.Bus(socketcan, one filter passing the same frames) and
           `while True: bus.recv()` in a process of its own
Each receiver's CPU is read from /proc/PID/stat, first over a quiet window (no frames: clutchd's
ticks alone), then over --seconds with frames. clutchd's cost per frame is its CPU with frames
minus its quiet CPU for as long, over the frames its filters passed (the kernel's count,
/proc/net/can/rcvlist_fil); the bare loop's is its CPU over the frames it received.

No goal: inside the VM every guest syscall is a ptrace round trip on the host and process CPU
is the guest kernel's account of it, so the absolute figures are not those of a vehicle
computer. The ratio of clutchd to the bare loop, measured side by side, is the figure to watch.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import can

from clutchd.sim.ecus import VirtualVehicle, Wire
from clutchd.sim.scenario import load_scenario

CHANNEL = "vcan0"
INPUT_IDS = (0x100, 0x110, 0x120, 0x130, 0x140, 0x150)  # EMS_1 .. HCU_1, what clutchd receives
CCU_1_ID = 0x200
# one filter passing 0x100-0x17F: the same frames as clutchd's six, told apart in rcvlist_fil
BARE_FILTER = {"can_id": 0x100, "can_mask": 0x780, "extended": False}
# Process CPU in the VM is sampled by the guest's 100 Hz tick (CONFIG_TICK_CPU_ACCOUNTING): bursts
# on a period that is not a multiple of 10 ms fall at every phase of it, so the sampling of the
# receivers' work on them is unbiased (clutchd's own 10 ms ticks are locked to it, but that bias
# is the same with and without frames and cancels out of the per-frame figure).
BURST_PERIOD_S = 0.00777
QUIET_S = 5.0
TICK_S = 0.01            # clutchd's loop.period_s
START_TIMEOUT_S = 30.0
FRAME_POOL_S = 10.0      # vehicle time of frames generated once, then cycled
BARE_LOOP = """
import sys, can
bus = can.Bus(interface="socketcan", channel=sys.argv[1], can_filters=[eval(sys.argv[2])])
n = 0
try:
    while True:
        if bus.recv() is not None:
            n += 1
except KeyboardInterrupt:
    print(n)
finally:
    bus.shutdown()
"""


def cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def filter_matches(mask: int) -> int:
    """Frames passed by the receive filters on INPUT_IDS with this mask (/proc/net/can)."""
    total = 0
    for line in Path("/proc/net/can/rcvlist_fil").read_text().splitlines():
        f = line.split()
        if len(f) == 7 and f[0] == CHANNEL and int(f[1], 16) in INPUT_IDS and int(f[2], 16) & 0x7FF == mask:
            total += int(f[5])
    return total


def vehicle_frames() -> list[tuple[int, bytes]]:
    vv = VirtualVehicle(load_scenario("idle-slip-short"), Wire.from_dbc())
    frames: list[tuple[int, bytes]] = []
    t = 0.0
    while t < FRAME_POOL_S:
        t += vv.scenario.restbus.period_s
        vv.step_to(t)
        frames += [(fid, data) for fid, data, _ in vv.frames_due()]
    return frames


def send(bus: can.BusABC, frames: list[tuple[int, bytes]], rate: float, seconds: float) -> int:
    per_burst = max(1, round(rate * BURST_PERIOD_S))
    msg = can.Message(is_extended_id=False, dlc=8)
    n, i = 0, 0
    t0 = time.monotonic()
    for k in range(round(seconds / BURST_PERIOD_S)):
        for _ in range(per_burst):
            msg.arbitration_id, msg.data = frames[i]
            bus.send(msg)
            i = (i + 1) % len(frames)
            n += 1
        delay = t0 + (k + 1) * BURST_PERIOD_S - time.monotonic()
        if delay > 0:
            time.sleep(delay)
    return n


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="window with frames (default %(default)s)")
    ap.add_argument("--rate", type=float, default=2000.0, help="frames/s sent (default %(default)s)")
    args = ap.parse_args()
    if not os.path.isdir(f"/sys/class/net/{CHANNEL}"):
        print(f"no {CHANNEL} here: run it as tools/vcan-vm -- {sys.executable} {' '.join(sys.argv)}")
        return 1
    frames = vehicle_frames()
    # its log goes nowhere: a late-tick warning written to the VM's serial console costs more
    # CPU than the tick
    clutchd = subprocess.Popen([sys.executable, "-m", "clutchd", "--log-level", "ERROR", "run", "--bus",
                                f"socketcan:{CHANNEL}"], stderr=subprocess.DEVNULL)
    bare = subprocess.Popen([sys.executable, "-c", BARE_LOOP, CHANNEL, repr(BARE_FILTER)], stdout=subprocess.PIPE,
                            text=True)
    tx = can.Bus(interface="socketcan", channel=CHANNEL,
                 can_filters=[{"can_id": CCU_1_ID, "can_mask": 0x7FF, "extended": False}])
    try:
        if tx.recv(timeout=START_TIMEOUT_S) is None:
            print("clutchd sent no CCU_1")
            return 1
        tx.set_filters([{"can_id": 0, "can_mask": 0x7FF, "extended": True}])  # receive nothing
        c0, b0, t0 = cpu_s(clutchd.pid), cpu_s(bare.pid), time.monotonic()
        time.sleep(QUIET_S)
        c1, b1, t1 = cpu_s(clutchd.pid), cpu_s(bare.pid), time.monotonic()
        m1 = filter_matches(0x7FF)
        sent = send(tx, frames, args.rate, args.seconds)
        time.sleep(10 * TICK_S)  # let both drain
        c2, b2, t2 = cpu_s(clutchd.pid), cpu_s(bare.pid), time.monotonic()
        got_clutchd = filter_matches(0x7FF) - m1
    finally:
        tx.shutdown()
        clutchd.send_signal(signal.SIGTERM)
        bare.send_signal(signal.SIGINT)
        clutchd.wait()
    got_bare = int(bare.communicate()[0].strip() or 0)
    quiet_rate = (c1 - c0) / (t1 - t0)
    clutchd_us = (c2 - c1 - quiet_rate * (t2 - t1)) / got_clutchd * 1e6
    bare_us = (b2 - b1 - (b1 - b0) / (t1 - t0) * (t2 - t1)) / got_bare * 1e6
    ticks = (t1 - t0) / TICK_S
    print(f"SocketCAN {CHANNEL}: {sent} frames sent in {t2 - t1:.1f} s ({sent / (t2 - t1):.0f}/s), "
          f"in bursts every {BURST_PERIOD_S * 1e3:.2f} ms")
    print(f"  clutchd quiet (ticks only)   {quiet_rate * 100:6.1f} % CPU, {(c1 - c0) / ticks * 1e6:6.0f} us per tick")
    print(f"  clutchd per received frame   {clutchd_us:6.1f} us   ({got_clutchd} frames through its filters)")
    print(f"  python-can bare recv loop    {bare_us:6.1f} us   ({got_bare} frames)")
    print(f"  clutchd / bare               {clutchd_us / bare_us:6.2f}x")
    print("  (no goal: CPU time inside the VM is not representative of a vehicle computer)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

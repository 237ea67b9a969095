"""clutchd sessions on vcan0 (separate processes, real time) and their logs -> ``clutchd.metrics``.

A two-process session leaves three files: the virtual vehicle's ground truth (``clutchd sim
--truth``, a row every 10 ms), the frames the vehicle sent and received (``clutchd sim --record``,
candump format) and clutchd's status line on stderr. clutchd's estimates come off the bus, as any
other ECU would see them: CCU_2.EstClutchTorque every 10 ms, CCU_3.SlopeGain / ParallelShift /
TorqueConstant every 100 ms, decoded with cantools (not with clutchd's own codec).

Truth rows and clutchd's frames are on one clock (the record's and the truth's stamps are both
the vehicle process's monotonic clock moved to Unix time by one offset). Each truth row at time t
is paired with the first frame stamped after t: the first clutchd tick after t saw the frames the
vehicle sent at t, so the pairing is off by less than one tick plus the vehicle's receive delay.
"""

from __future__ import annotations

import ast
import math
import os
import re
import select
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import can
import cantools
import numpy as np
import yaml

from clutchd import metrics
from clutchd.sim.scenario import SCENARIO_DIR
from clutchd.sim.truth import NominalTptmParams

CHANNEL = "vcan0"
BUS = f"socketcan:{CHANNEL}"
SCENARIO = "idle-slip-short"
INPUT_IDS = (0x100, 0x110, 0x120, 0x130, 0x140, 0x150)   # EMS_1 .. HCU_1 (bus.md)
CCU_1_ID, CCU_2_ID, CCU_3_ID = 0x200, 0x210, 0x220
CLUTCHD_IDS = (CCU_1_ID, CCU_2_ID, CCU_3_ID)
# the `clutchd run` status line logged at shutdown
STATUS_RE = re.compile(r"stopped: ticks=(\d+) skipped=(\d+) late_p99=([\d.]+)ms late_max=([\d.]+)ms")
# clutchd starts (imports ~1-2 s in the VM) and sends its first CCU_1 within this
START_TIMEOUT_S = 30.0
# a process asked to stop has this long to exit
STOP_TIMEOUT_S = 30.0
# clutchd's own limit, so that it never outlives a failed test
RUN_LIMIT_S = 300.0
# the real-time scenario (45 s) plus start-up, with room for a slow VM
SIM_TIMEOUT_S = 120.0
# Floods of unrelated IDs: a standard ID nobody uses, and clutchd's EMS_1 number as an
# extended ID, which only the kernel's check of the IDE flag keeps out of clutchd's socket.
FLOOD_IDS = (("-I", "7A0"), ("-e", "-I", "100"))
# Each in bursts of 64 frames every 10 ms (the VM's sleeps overshoot: ~4000 frames/s each, the
# full load of a 500 kbit/s bus, clutchd's in systemd/80-can0.network; together that of a
# 1 Mbit/s bus). vcan has no bitrate and would take more, but an unbounded flooder leaves the
# VM no idle time, and the host's real-time throttling (tools/vcan-vm runs the VM SCHED_RR)
# then stops the whole VM for 50 ms every second: skipped ticks from the host, not from
# clutchd's receive path (measured: 15000 frames/s, +6 % of ticks skipped).
FLOOD_PACE = ("-g", "10", "-c", "64")
# Nice value of the flooders inside the VM. The guest has one CPU: a burst at clutchd's
# priority would delay clutchd's and the vehicle's wake-ups, whatever clutchd filters.
FLOOD_NICE = 19


def clutchd_argv(*args):
    """``python -m clutchd ARGS`` with this interpreter (the venv the tests run in)."""
    return [sys.executable, "-m", "clutchd", *map(str, args)]


def wait_for_output(stream, needle, timeout_s):
    """Read an unbuffered binary pipe until ``needle`` appears; raises on EOF or timeout."""
    deadline = time.monotonic() + timeout_s
    seen = b""
    while needle not in seen:
        ready, _, _ = select.select([stream], [], [], max(deadline - time.monotonic(), 0))
        chunk = os.read(stream.fileno(), 4096) if ready else b""
        if not chunk:
            raise AssertionError(f"no {needle!r} within {timeout_s} s (EOF or timeout); got {seen!r}")
        seen += chunk


def candump_log_line(timestamp_s, log_channel, msg):
    """One line of a `candump -l` log, e.g. '(1700000000.001000) can0 123#11223344'."""
    ident = f"{msg.arbitration_id:08X}" if msg.is_extended_id else f"{msg.arbitration_id:03X}"
    data = f"R{msg.dlc or ''}" if msg.is_remote_frame else msg.data.hex().upper()
    return f"({timestamp_s:.6f}) {log_channel} {ident}#{data}\n"


def wait_for_frame(arbitration_id, timeout_s=START_TIMEOUT_S):
    """Block until a frame with ``arbitration_id`` is on vcan0 (e.g. clutchd's first CCU_1)."""
    bus = can.Bus(interface="socketcan", channel=CHANNEL,
                  can_filters=[{"can_id": arbitration_id, "can_mask": 0x7FF, "extended": False}])
    try:
        msg = bus.recv(timeout=timeout_s)
    finally:
        bus.shutdown()
    assert msg is not None, f"no frame 0x{arbitration_id:X} on {CHANNEL} within {timeout_s} s"


class Processes:
    """Started processes; ``stop`` ends one with a signal, ``close`` kills whatever is left."""

    def __init__(self):
        self.running = []

    def start(self, argv, **kwargs):
        process = subprocess.Popen(argv, **kwargs)
        self.running.append(process)
        return process

    def stop(self, process, sig):
        process.send_signal(sig)
        return process.wait(timeout=STOP_TIMEOUT_S)

    def close(self):
        for process in self.running:
            if process.poll() is None:
                process.kill()
            process.wait()


def start_clutchd(procs, out_dir, config=None):
    """``clutchd run`` on vcan0 from nominal learned values, stderr to ``out_dir/clutchd.err``;
    returns once it has sent its first CCU_1."""
    args = ["run", "--bus", BUS, "--state", out_dir / "learned.json", "--duration", RUN_LIMIT_S]
    if config is not None:
        args += ["--config", config]
    with open(out_dir / "clutchd.err", "wb") as err:
        process = procs.start(clutchd_argv(*args), stdout=subprocess.DEVNULL, stderr=err)
    wait_for_frame(CCU_1_ID)
    return process


def stop_clutchd(procs, process, out_dir):
    """SIGTERM (it saves its learned values and logs its final status line); its stderr."""
    assert procs.stop(process, signal.SIGTERM) == 0
    return (out_dir / "clutchd.err").read_text()


def start_candump(procs, out_dir, *filters):
    """``candump -l vcan0[,filters]`` in ``out_dir``; returns once its socket is bound."""
    spec = ",".join((CHANNEL,) + filters)
    process = procs.start(["candump", "-l", spec], cwd=out_dir, stdout=subprocess.DEVNULL,
                          stderr=subprocess.PIPE)
    wait_for_output(process.stderr, b"Enabling Logfile", START_TIMEOUT_S)
    return process


def stop_candump(procs, process, out_dir):
    """SIGINT: candump flushes its log and exits 0; the log's path."""
    assert procs.stop(process, signal.SIGINT) == 0
    (log,) = Path(out_dir).glob("candump-*.log")
    return log


def rcvlist_matches(ids):
    """Frames the kernel's receive filters on vcan0 passed, summed over the filters on ``ids``
    (/proc/net/can/rcvlist_fil: one row per filter of every socket, with its match count)."""
    total, filters = 0, 0
    for line in Path("/proc/net/can/rcvlist_fil").read_text().splitlines():
        fields = line.split()
        if len(fields) == 7 and fields[0] == CHANNEL and int(fields[1], 16) & 0x1FFFFFFF in ids:
            total += int(fields[5])
            filters += 1
    return filters, total


def tx_packets():
    return int(Path(f"/sys/class/net/{CHANNEL}/statistics/tx_packets").read_text())


def write_sim_config(path):
    """The vehicle's can: section: vcan0, with kernel filters for clutchd's frames only (it
    records CCU_2/CCU_3 and acts on CCU_1), so a flood costs it no more than clutchd."""
    filters = "".join(f"    - {{can_id: 0x{i:X}, can_mask: 0x7FF, extended: false}}\n" for i in CLUTCHD_IDS)
    path.write_text(f"can:\n  interface: socketcan\n  channel: {CHANNEL}\n  can_filters:\n{filters}")
    return path


@dataclass
class Run:
    """One two-process session: files, figures and what the kernel and the vehicle counted."""

    dir: Path
    truth: Path
    record: Path
    candump_log: Path | None
    clutchd_stderr: str
    sim_counters: dict
    filters_on_inputs: int        # receive filters on clutchd's input IDs (all clutchd's)
    filter_matches: int           # frames they passed
    inputs_sent: int              # frames the vehicle sent on those IDs (its record)
    bus_frames: int               # frames on vcan0 while the vehicle ran
    session_s: float              # how long the vehicle ran (wall time)

    @property
    def flood_frames(self):
        """Frames on vcan0 that were neither the vehicle's nor clutchd's."""
        return self.bus_frames - sum(1 for _ in open(self.record))

    def session(self):
        return session(self.truth, self.record, self.clutchd_stderr)


def neutral_scenario(path):
    """``SCENARIO`` with the transmission in neutral (the motor held at 0 rpm by the HCU): where
    both sides of the clutch see it and the engine's torque constant can be learned at idle."""
    text = (resources.files("clutchd.sim") / SCENARIO_DIR / f"{SCENARIO}.yaml").read_text()
    sc = yaml.safe_load(text)
    sc["name"] = f"{SCENARIO}-neutral"
    sc["idle_slip"].update(neutral=True, motor_speed_rpm=0.0)
    path.write_text(yaml.safe_dump(sc, sort_keys=False))
    return path


def run_two_process(out_dir, candump=False, flood=False, scenario=SCENARIO, torque_factor=None):
    """clutchd and the virtual vehicle as separate processes on vcan0, in real time, the
    scenario to its end; optionally candump -l recording everything, cangen flooding, the
    engine ECU's torque ``torque_factor`` times the truth."""
    out_dir = Path(out_dir)
    procs = Processes()
    try:
        dump = start_candump(procs, out_dir) if candump else None
        clutchd = start_clutchd(procs, out_dir)
        floods = [procs.start(["cangen", CHANNEL, *FLOOD_PACE, "-L", "8", *ids], stdout=subprocess.DEVNULL,
                              preexec_fn=lambda: os.nice(FLOOD_NICE)) for ids in (FLOOD_IDS if flood else ())]
        truth, record = out_dir / "truth.csv", out_dir / "vehicle.log"
        sim_argv = clutchd_argv("sim", "--scenario", scenario, "--config", write_sim_config(out_dir / "sim.yaml"),
                                "--record", record, "--truth", truth,
                                *(("--torque-factor", torque_factor) if torque_factor is not None else ()))
        packets0, t0 = tx_packets(), time.monotonic()
        sim = procs.start(sim_argv, stdout=subprocess.PIPE, text=True)
        sim_out, _ = sim.communicate(timeout=SIM_TIMEOUT_S)
        packets1, t1 = tx_packets(), time.monotonic()
        assert sim.returncode == 0, sim_out
        n_filters, matches = rcvlist_matches(INPUT_IDS)
        for process in floods:
            assert process.poll() is None, "a flooder stopped early"
            procs.stop(process, signal.SIGTERM)  # cangen -g exits 1 when a signal ends its sleep
        stderr = stop_clutchd(procs, clutchd, out_dir)
        log = stop_candump(procs, dump, out_dir) if dump else None
    finally:
        procs.close()
    counters = ast.literal_eval(sim_out[sim_out.index("{"):sim_out.rindex("}") + 1])
    sent = read_log(record, INPUT_IDS)
    return Run(out_dir, truth, record, log, stderr, counters, n_filters, matches,
               sum(len(d) for _, d in sent.values()), packets1 - packets0, t1 - t0)


def database():
    return cantools.database.load_file(str(resources.files("clutchd") / "data" / "clutchd.dbc"))


def read_log(path, ids=None):
    """{arbitration_id: (stamps array, [data, ...])} of a candump -l log, for ``ids`` (all if None)."""
    out: dict[int, tuple[list, list]] = {}
    for msg in can.CanutilsLogReader(str(path)):
        if ids is not None and msg.arbitration_id not in ids:
            continue
        stamps, datas = out.setdefault(msg.arbitration_id, ([], []))
        stamps.append(msg.timestamp)
        datas.append(bytes(msg.data))
    return {k: (np.asarray(s), d) for k, (s, d) in out.items()}


def decode(db, frame_id, datas, signal):
    message = db.get_message_by_frame_id(frame_id)
    return np.array([message.decode(d, decode_choices=False)[signal] for d in datas], dtype=float)


def load_truth(path):
    """{column: array} of a ``clutchd sim --truth`` CSV."""
    with open(path) as f:
        names = f.readline().strip().split(",")
    table = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    return {name: table[:, i] for i, name in enumerate(names)}


def first_after(stamps, values, t):
    """For each time in ``t``: the value of the first frame stamped after it (the last one beyond)."""
    idx = np.minimum(np.searchsorted(stamps, t, side="right"), len(stamps) - 1)
    return values[idx]


@dataclass(frozen=True)
class Session:
    """What one two-process session produced, for the assertions."""

    aligned: metrics.Aligned
    ccu2_stamps: np.ndarray
    est_nm: np.ndarray           # CCU_2.EstClutchTorque per frame
    ticks: int
    skipped: int
    late_p99_ms: float
    late_max_ms: float


def status(stderr_text):
    """(ticks, skipped, late_p99_ms, late_max_ms) from clutchd's final status line."""
    m = STATUS_RE.search(stderr_text)
    assert m, f"no final status line in clutchd's output:\n{stderr_text[-2000:]}"
    return int(m[1]), int(m[2]), float(m[3]), float(m[4])


def session(truth_path, record_path, clutchd_stderr):
    truth = load_truth(truth_path)
    db = database()
    frames = read_log(record_path, (CCU_2_ID, CCU_3_ID))
    assert CCU_2_ID in frames and CCU_3_ID in frames, "clutchd's CCU_2/CCU_3 never reached the vehicle"
    t2, d2 = frames[CCU_2_ID]
    t3, d3 = frames[CCU_3_ID]
    est = decode(db, CCU_2_ID, d2, "EstClutchTorque")
    t = truth["t_s"]
    aligned = metrics.Aligned(
        t_s=t - t[0], est_nm=first_after(t2, est, t), true_nm=truth["clutch_torque_nm"],
        # only the estimate in use reaches the bus (CCU_2.EstClutchTorque)
        est_paper_nm=np.full(len(t), np.nan), est_fused_nm=np.full(len(t), np.nan),
        req_nm=truth["clutch_torque_req_nm"], mode_req=truth["clutch_mode_req"], locked=truth["locked"],
        engagement=truth["engagement_index"],
        slip_engaged=first_after(t2, decode(db, CCU_2_ID, d2, "SlipEngaged"), t),
        alpha_hat=first_after(t3, decode(db, CCU_3_ID, d3, "SlopeGain"), t),
        beta_hat=first_after(t3, decode(db, CCU_3_ID, d3, "ParallelShift"), t),
        l_hat=first_after(t3, decode(db, CCU_3_ID, d3, "TorqueConstant"), t),
        alpha_true=truth["alpha"], beta_true=truth["beta_bar"], l_true=truth["torque_constant"])
    return Session(aligned, t2, est, *status(clutchd_stderr))


def tptm_torque_error_nm(alpha_hat, beta_hat, alpha, beta, torques_nm):
    """RMS over ``torques_nm`` of the learned map's error at the pressure that truly gives each.

    The true map is alpha f_n(p - beta), the learned one alpha_hat f_n(p - beta_hat) (W17, f_n
    the nominal TPTM the truth is defined against); at p = f_n^-1(T / alpha) + beta the plant
    transmits T and the learned map predicts alpha_hat f_n(p - beta_hat).
    """
    nominal = NominalTptmParams()
    p_bar, f_nm = np.asarray(nominal.pressure_bar), np.asarray(nominal.torque_nm)
    torques = np.asarray(torques_nm, dtype=float)
    positive = f_nm > 0.0  # invert on the strictly rising part (above the x-intercept)
    p_true = np.interp(torques / alpha, f_nm[positive], p_bar[positive]) + beta
    predicted = alpha_hat * np.interp(p_true - beta_hat, p_bar, f_nm)
    return float(np.sqrt(np.mean((predicted - torques) ** 2)))


def hold_torques_nm(a, engagements):
    """The request held in each of ``engagements`` (median over its hold)."""
    holds = metrics.holds(a)
    return [float(np.median(a.req_nm[holds & (a.engagement == n)])) for n in engagements]


def finite(x):
    return all(math.isfinite(v) for v in x)


def last_finite(x):
    """The last finite value of ``x`` (a frame's value on the truth grid, NaN before the first)."""
    x = np.asarray(x, dtype=float)
    return float(x[np.isfinite(x)][-1])

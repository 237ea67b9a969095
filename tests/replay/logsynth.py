"""Synthetic candump -l logs of clutchd's bus (bus.md), generated with numpy.

Every input frame of ``dbc/clutchd.dbc`` at 10 ms (EMS_1, MCU_1, TCU_1, ESC_1,
ECA_1, HCU_1) and optionally CCU_1, E2E-protected (counter + CRC-8/J1850), with
simple open-loop signals: the hybrid controller cycles open -> slip (torque
request ramp) -> lock every ``MODE_CYCLE_S``, the slip speed closes during the
slip phase, engine speed is a slow sine, engine torque too but zero while the
clutch is open, CCU_1 carries a target
pressure that follows the request. Nothing here is a model of the plant: the
logs exercise replay (timeline, parser, tap, CSV), not the estimator's physics.

Vectorised (payloads as uint64 bit fields, the CRC by table over all frames at
once, fixed-width lines built as one byte array) so that the one-hour log of
``benchmarks/bench_replay.py`` (2.5 million lines) takes seconds. The CRC table
is derived from ``clutchd.bus.e2e.crc8_j1850`` and the payloads are checked
against ``FrameCodec``/``Protection`` on a sample (``check_sample``).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from clutchd.bus.codec import FrameCodec, load_database
from clutchd.bus.e2e import Protection, crc8_j1850

DBC = Path(__file__).resolve().parents[2] / "dbc" / "clutchd.dbc"
PERIOD_US = 10_000
MODE_CYCLE_S = 12.0
START_S = 1_700_000_000          # 10 digits: every timestamp has the same width
# transmit offset of each frame inside its 10 ms period (fixed phases)
OFFSETS_US = {"EMS_1": 300, "MCU_1": 900, "TCU_1": 1500, "ESC_1": 2100, "ECA_1": 2700,
              "HCU_1": 3300, "CCU_1": 5000}
INPUT_FRAMES = ("EMS_1", "MCU_1", "TCU_1", "ESC_1", "ECA_1", "HCU_1")
GEAR = 3
RATIO_TO_WHEEL = 1.8 * 3.195      # 3rd gear x final drive (DESIGN.md nominal numbers)
LINE_BYTES = 46                  # "(SSSSSSSSSS.UUUUUU) can0 III#DDDDDDDDDDDDDDDD\n"
_HEX = np.frombuffer(b"0123456789ABCDEF", dtype=np.uint8)


def _crc_table() -> np.ndarray:
    # crc8_j1850([x ^ 0xFF]) = T[x] ^ 0xFF for the register table T (init 0xFF, xorout 0xFF)
    return np.array([crc8_j1850(bytes([x ^ 0xFF])) ^ 0xFF for x in range(256)], dtype=np.uint8)


def signals(t_s: np.ndarray) -> dict[str, dict[str, np.ndarray]]:
    """Physical values per frame and signal (DBC names and units) at times ``t_s``."""
    phase = np.mod(t_s, MODE_CYCLE_S) / MODE_CYCLE_S
    mode = np.where(phase < 0.25, 0, np.where(phase < 0.67, 1, 2))
    slip_frac = np.clip((phase - 0.25) / 0.42, 0.0, 1.0)
    torque_req = np.where(mode == 1, 80.0 * slip_frac, np.where(mode == 2, 120.0, 0.0))
    eng_rpm = 1500.0 + 300.0 * np.sin(2 * math.pi * t_s / 30.0)
    slip_rpm = np.where(mode == 0, 500.0, np.where(mode == 1, 500.0 * (1.0 - slip_frac), 0.0))
    mot_rpm = eng_rpm - slip_rpm
    # the engine loaded only through the clutch: no net torque while it is open (a released
    # clutch, from which the adapters learn, transmits nothing)
    eng_torque = np.where(mode == 0, 0.0, 60.0 + 20.0 * np.sin(2 * math.pi * t_s / 7.0))
    target_bar = np.where(mode == 1, 1.0 + 0.03 * torque_req, np.where(mode == 2, 10.0, 0.0))
    one = np.ones_like(t_s)
    return {
        "EMS_1": {"EngSpeed": eng_rpm, "EngTorqueNom": eng_torque, "EngAirFlow": 20.0 + 0.2 * eng_torque},
        "MCU_1": {"MotSpeed": mot_rpm, "MotTorque": 10.0 * one},
        "TCU_1": {"TransInSpeed": mot_rpm, "GearActual": GEAR * one, "ShiftActive": 0.0 * one},
        "ESC_1": {"WheelSpeed": mot_rpm / RATIO_TO_WHEEL},
        "ECA_1": {"PistonPos": 5.0 + 0.1 * target_bar, "PistonPress": target_bar, "OilTemp": 80.0 * one},
        "HCU_1": {"ClutchTorqueReq": torque_req, "ClutchModeReq": mode.astype(float)},
        "CCU_1": {"TargetPistonPress": target_bar, "TargetSolCurrent": 150.0 + 60.0 * target_bar,
                  "CtrlMode": mode.astype(float)},
    }


def _payloads(message, values: dict[str, np.ndarray], k: np.ndarray, table: np.ndarray) -> np.ndarray:
    """(n, 8) uint8 payloads of ``message`` (Intel signals), counter = k mod 16, CRC set."""
    x = np.zeros(len(k), dtype=np.uint64)
    for signal in message.signals:
        assert signal.byte_order == "little_endian", "clutchd.dbc is Intel only"
        if signal.name.endswith("_CRC"):
            crc_signal = signal
            continue
        if signal.name.endswith("_Counter"):
            raw = np.mod(k, 16).astype(np.int64)
        else:
            scale, offset = signal.conversion.scale, signal.conversion.offset
            lo = -(1 << (signal.length - 1)) if signal.is_signed else 0
            hi = (1 << (signal.length - 1)) - 1 if signal.is_signed else (1 << signal.length) - 1
            raw = np.clip(np.round((values[signal.name] - offset) / scale), lo, hi).astype(np.int64)
        raw = raw & ((1 << signal.length) - 1)     # two's complement in the field
        x |= raw.astype(np.uint64) << np.uint64(signal.start)
    data = x.astype("<u8").view(np.uint8).reshape(-1, 8)
    # CRC-8/J1850 over the ID as 2 LE bytes + the payload with the CRC bits zero (bus.md)
    state = np.full(len(k), 0xFF, dtype=np.uint8)
    for byte in (message.frame_id & 0xFF, message.frame_id >> 8):
        state = table[state ^ np.uint8(byte)]
    for i in range(8):
        state = table[state ^ data[:, i]]
    crc = (state ^ 0xFF).astype(np.uint64)
    x |= crc << np.uint64(crc_signal.start)
    return x.astype("<u8").view(np.uint8).reshape(-1, 8)


def _digits(values: np.ndarray, width: int) -> np.ndarray:
    """(n, width) ASCII decimal digits of non-negative integers."""
    powers = 10 ** np.arange(width - 1, -1, -1, dtype=np.int64)
    return ((values[:, None] // powers) % 10 + ord("0")).astype(np.uint8)


def _lines(t_us: np.ndarray, channel: bytes, frame_id: int, data: np.ndarray) -> np.ndarray:
    """(n, LINE_BYTES) candump -l lines: ``(S.U) chan III#HEX\\n``."""
    n = len(t_us)
    out = np.empty((n, LINE_BYTES), dtype=np.uint8)
    out[:, 0] = ord("(")
    out[:, 1:11] = _digits(t_us // 1_000_000, 10)
    out[:, 11] = ord(".")
    out[:, 12:18] = _digits(t_us % 1_000_000, 6)
    out[:, 18:21] = np.frombuffer(b") " + channel[:1], dtype=np.uint8)
    out[:, 21:24] = np.frombuffer(channel[1:4], dtype=np.uint8)
    out[:, 24] = ord(" ")
    out[:, 25:28] = np.frombuffer(f"{frame_id:03X}".encode(), dtype=np.uint8)
    out[:, 28] = ord("#")
    out[:, 29:45:2] = _HEX[data >> 4]
    out[:, 30:46:2] = _HEX[data & 0xF]
    out[:, 45] = ord("\n")
    return out


def synth_log(path: str | Path, duration_s: float, ccu1: bool = True, noise_channel: bool = False,
              start_s: int = START_S, seed: int = 0, offsets_us: dict[str, int] | None = None,
              frames: tuple[str, ...] = INPUT_FRAMES) -> int:
    """Write a candump -l log of ``duration_s`` on can0 (+ random payloads of the same IDs
    on can1 if ``noise_channel``); returns the number of lines. ``offsets_us``: transmit
    offsets per frame (default OFFSETS_US); ``frames``: the input frames to include."""
    offsets_us = OFFSETS_US if offsets_us is None else offsets_us
    db, _ = load_database([str(DBC)])
    table = _crc_table()
    n = int(round(duration_s * 1e6 / PERIOD_US))
    k = np.arange(n, dtype=np.int64)
    names = frames + (("CCU_1",) if ccu1 else ())
    values = signals(k * (PERIOD_US / 1e6))
    rng = np.random.default_rng(seed)
    blocks, times = [], []
    for name in names:
        message = db.get_message_by_name(name)
        t_us = start_s * 1_000_000 + k * PERIOD_US + offsets_us[name]
        blocks.append(_lines(t_us, b"can0", message.frame_id, _payloads(message, values[name], k, table)))
        times.append(t_us)
        if noise_channel:
            noise = rng.integers(0, 256, size=(n, 8), dtype=np.uint8)
            blocks.append(_lines(t_us + 50, b"can1", message.frame_id, noise))
            times.append(t_us + 50)
    lines = np.concatenate(blocks)
    order = np.argsort(np.concatenate(times), kind="stable")
    Path(path).write_bytes(lines[order].tobytes())
    return len(order)


def check_sample(path: str | Path, n: int = 200) -> None:
    """The first ``n`` lines decode with clutchd's codec and pass E2E (raises AssertionError)."""
    db, _ = load_database([str(DBC)])
    by_id = {m.frame_id: m for m in db.messages}
    last: dict[int, int] = {}
    with open(path, "rb") as f:
        for _, line in zip(range(n), f):
            _, channel, frame = line.split()
            if channel != b"can0":
                continue
            frame_id, _, hex_data = frame.partition(b"#")
            message = by_id[int(frame_id, 16)]
            data = bytes.fromhex(hex_data.decode())
            codec = FrameCodec(message)
            values = dict(zip(codec.names, codec.decode(data)))
            protection = Protection.from_message(message)
            counter = int(values[f"{message.name}_Counter"])
            assert protection.check(data, counter, int(values[f"{message.name}_CRC"]),
                                    last.get(message.frame_id, -1)) == 0, line
            last[message.frame_id] = counter

"""Helpers of the tests and benchmarks: paths, a reference CRC, an ECU encoder independent of
clutchd's codec, the inputs of a steady slip engagement, a clock set by hand."""

from __future__ import annotations

import itertools
import pathlib

import can
import cantools

REPO = pathlib.Path(__file__).resolve().parents[1]
CLUTCHD_DBC = REPO / "dbc" / "clutchd.dbc"
# shared/ lies beside the repository (read-only; absent on some machines: tests skip)
REAL_DATA = REPO.parent / "shared" / "data" / "real"
TOYOTA_DBCS = [REAL_DATA / n for n in ("_toyota_2017.dbc", "_toyota_adas_standard.dbc",
                                       "toyota_new_mc_pt.dbc")]

# A steady slip engagement at idle, as the ECUs report it (p_t ~ f_n^-1(40 Nm) ~ 2.4 bar).
STEADY = {
    "EMS_1": {"EngSpeed": 800.0, "EngTorqueNom": 40.0, "EngAirFlow": 12.0},
    "MCU_1": {"MotSpeed": 0.0, "MotTorque": 0.0},
    "TCU_1": {"TransInSpeed": 0.0, "GearActual": 0, "ShiftActive": 0},
    "ESC_1": {"WheelSpeed": 0.0},
    "ECA_1": {"PistonPos": 6.0, "PistonPress": 2.0, "OilTemp": 60},
    "HCU_1": {"ClutchTorqueReq": 40.0, "ClutchModeReq": 1},
}


class ManualClock:
    """A clock the caller sets (``t``); nothing sleeps on it: ticks are called directly."""

    real_time = False

    def __init__(self) -> None:
        self.t = 0.0

    def now(self) -> float:
        return self.t

    def frame_time(self, stamp_s: float) -> float:
        return self.t

    async def sleep_until(self, t_s: float) -> None:  # pragma: no cover - never awaited
        self.t = t_s


def reference_crc8_j1850(data: bytes) -> int:
    """Bit-by-bit CRC-8/SAE-J1850 straight from its definition (no table), for cross-checks."""
    crc = 0xFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ 0xFF


class Ecu:
    """Sends clutchd's input frames the way bus.md says, using cantools only (not clutchd's codec)."""

    def __init__(self, db: cantools.database.Database) -> None:
        self.db = db
        self.counters = {m.name: itertools.count() for m in db.messages}

    def payload(self, frame: str, values: dict[str, float], counter: int | None = None,
                corrupt_crc: bool = False) -> bytes:
        message = self.db.get_message_by_name(frame)
        if counter is None:
            counter = next(self.counters[frame]) % 16
        signals = {s.name: 0 for s in message.signals}
        signals.update(values)
        signals[f"{frame}_Counter"] = counter
        signals[f"{frame}_CRC"] = 0
        zeroed = message.encode(signals, strict=False)
        crc = reference_crc8_j1850(message.frame_id.to_bytes(2, "little") + zeroed)
        signals[f"{frame}_CRC"] = crc ^ 0x01 if corrupt_crc else crc
        return message.encode(signals, strict=False)

    def message(self, frame: str, values: dict[str, float], t_s: float = 0.0, **kw) -> can.Message:
        msg = self.db.get_message_by_name(frame)
        return can.Message(timestamp=t_s, arbitration_id=msg.frame_id, is_extended_id=False,
                           data=self.payload(frame, values, **kw))

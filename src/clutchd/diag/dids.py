"""clutchd's data identifiers (ISO 14229-1 11.2 ReadDataByIdentifier, Annex C): layout and codec.

Every numeric field is a big-endian integer ``raw = round(value / scale)`` (ISO
14229 transmits multi-byte values most significant byte first), saturated to its
range; a value that is not known (NaN) is sent as the field's "not available"
value: all ones for an unsigned field, the most negative for a signed one. One
table serves the server (``encode``) and the tester (``decode``), so both agree by
construction; the tests check values against independent expectations instead.

    DID     name                 fields (unit, resolution)
    0xF195  software_version     ASCII, 16 bytes, space padded (ISO 14229-1 C.1 systemSupplierECUSoftwareVersionNumber)
    0xF1A0  config_key           ASCII, 16 bytes: the key the learned values are bound to
    0x0100  alpha                u16, 0.0001            TPTM slope gain (W25-W36)
    0x0101  beta                 s16, 0.001 bar         TPTM parallel shift
    0x0102  torque_constant      u16, 0.0001            l, net-torque compensation (N15-N16)
    0x0103  lambda               u16, 0.001 bar         learned touch point (target pressure)
    0x0104  engagement_count     u32                    slip engagements learned from
    0x0105  learned_age          u32, 1 s               since the adaptation started from nominal
    0x0106  fault_counters       11 x u32               the STATUS line's fault counters (below)
    0x0110  live                 the live estimates and command (below)
    0x0120  inputs_snapshot      the inputs of a DTC's first occurrence (ReadDTCInformation 0x04)
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

from clutchd.bus.transport import LINK_BUS_OFF, LINK_CLOSED, LINK_FAILING, LINK_UP

NOT_AVAILABLE = math.nan


@dataclass(frozen=True)
class Field:
    name: str
    fmt: str            # struct code: B H I b h i
    scale: float = 1.0


@dataclass(frozen=True)
class Did:
    did: int
    name: str
    fields: tuple[Field, ...] = ()
    ascii_len: int = 0    # > 0: an ASCII string of this many bytes instead of fields

    @property
    def size(self) -> int:
        return self.ascii_len or struct.calcsize(">" + "".join(f.fmt for f in self.fields))


FAULT_COUNTER_FIELDS = ("send_errors", "recv_errors", "error_frames", "bus_off", "reopens", "rejected",
                        "counter_jumps", "clamped", "disagree", "late_ticks", "save_failed")

SNAPSHOT_FIELDS = (
    Field("eng_speed_rpm", "H", 0.25), Field("mot_speed_rpm", "h", 0.5),
    Field("eng_torque_nom_nm", "h", 0.1), Field("mot_torque_nm", "h", 0.1),
    Field("clutch_torque_req_nm", "h", 0.1), Field("clutch_mode_req", "B"),
    Field("oil_temp_degc", "h", 0.1), Field("target_pressure_bar", "H", 0.01),
    Field("ctrl_mode", "B"), Field("link_state", "B"),
)

DIDS: tuple[Did, ...] = (
    Did(0xF195, "software_version", ascii_len=16),
    Did(0xF1A0, "config_key", ascii_len=16),
    Did(0x0100, "alpha", (Field("alpha", "H", 0.0001),)),
    Did(0x0101, "beta", (Field("beta_bar", "h", 0.001),)),
    Did(0x0102, "torque_constant", (Field("l", "H", 0.0001),)),
    Did(0x0103, "lambda", (Field("lambda_bar", "H", 0.001),)),
    Did(0x0104, "engagement_count", (Field("engagements", "I"),)),
    Did(0x0105, "learned_age", (Field("age_s", "I"),)),
    Did(0x0106, "fault_counters", tuple(Field(n, "I") for n in FAULT_COUNTER_FIELDS)),
    Did(0x0110, "live", (Field("est_clutch_torque_nm", "h", 0.1), Field("est_eng_torque_nm", "h", 0.1),
                         Field("target_pressure_bar", "H", 0.01), Field("target_current_ma", "H", 0.1),
                         Field("ctrl_mode", "B"), Field("slip_engaged", "B"), Field("adapt_active", "B"),
                         Field("eng_speed_rpm", "H", 0.25), Field("mot_speed_rpm", "h", 0.5))),
    Did(0x0120, "inputs_snapshot", SNAPSHOT_FIELDS),
)
BY_ID = {d.did: d for d in DIDS}
BY_NAME = {d.name: d for d in DIDS}
SNAPSHOT_DID = 0x0120
LINK_STATE_CODES = {LINK_UP: 0, LINK_FAILING: 1, LINK_CLOSED: 2, LINK_BUS_OFF: 3}

_RANGES = {"B": (0, 0xFF), "H": (0, 0xFFFF), "I": (0, 0xFFFFFFFF),
           "b": (-0x80, 0x7F), "h": (-0x8000, 0x7FFF), "i": (-0x80000000, 0x7FFFFFFF)}


def _not_available(fmt: str) -> int:
    lo, hi = _RANGES[fmt]
    return hi if lo == 0 else lo


def encode(did: Did, values: dict) -> bytes:
    """The DID's bytes from physical ``values`` (a str for an ASCII DID)."""
    if did.ascii_len:
        text = str(values).encode("ascii", "replace")[:did.ascii_len]
        return text.ljust(did.ascii_len, b" ")
    raw = []
    for f in did.fields:
        v = values.get(f.name, NOT_AVAILABLE)
        if v is None or not math.isfinite(v):
            raw.append(_not_available(f.fmt))
            continue
        lo, hi = _RANGES[f.fmt]
        # saturate short of the "not available" value (the most negative / all ones)
        lo, hi = (lo + 1, hi) if lo < 0 else (lo, hi - 1)
        raw.append(min(max(round(v / f.scale), lo), hi))
    return struct.pack(">" + "".join(f.fmt for f in did.fields), *raw)


def decode(did: Did, data: bytes) -> dict | str:
    """Physical values (NaN where not available) from the DID's bytes; ValueError if the length is wrong."""
    if len(data) != did.size:
        raise ValueError(f"DID {did.did:#06x} {did.name}: expected {did.size} bytes, got {len(data)}")
    if did.ascii_len:
        return data.decode("ascii", "replace").rstrip(" ")
    raw = struct.unpack(">" + "".join(f.fmt for f in did.fields), data)
    return {f.name: (math.nan if r == _not_available(f.fmt) else r * f.scale) for f, r in zip(did.fields, raw)}

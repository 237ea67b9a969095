"""The fault memory: DTCs with the ISO 14229-1 (Annex D.2) status bits, stepped per tick.

A plain deterministic object: no bus, no clock, no file. The shell (diag/shell.py)
hands it, every tick, one test result per DTC (``FAILED``, ``PASSED`` or ``None``:
the test could not run this tick) with the tick time and a wall-clock stamp; it
starts an operation cycle at every start of clutchd (and at a soft ECUReset), and
saves ``to_dict()`` atomically with persist.py.

Status byte (ISO 14229-1:2020 D.2), per supported DTC:

    bit 0  0x01  testFailed                          the latest (debounced) result failed
    bit 1  0x02  testFailedThisOperationCycle
    bit 2  0x04  pendingDTC                          failed in this or the last completed cycle
    bit 3  0x08  confirmedDTC                        stored: failed (debounced) and not aged out
    bit 4  0x10  testNotCompletedSinceLastClear
    bit 5  0x20  testFailedSinceLastClear
    bit 6  0x40  testNotCompletedThisOperationCycle
    bit 7  0x80  warningIndicatorRequested           not supported (no lamp): never set

Debounce (counter based, as AUTOSAR Dem's): a failing tick raises the DTC's
counter by one, a passing tick resets it; the result is *failed* once the counter
reaches the DTC's threshold (``debounce_ticks`` for a state fault such as a link
that is down, ``event_debounce_ticks`` for an event such as a bad CRC). A failed
result confirms the DTC at once (the debounce is the confirmation), counts one
occurrence per passed -> failed transition, stamps the first and last occurrence
and, at the first occurrence, stores a snapshot of the inputs taken in the tick
the fault began (the first tick of its debounce: a link that is down has made the
inputs stale by the time it is confirmed).

Aging: at the start of a cycle a confirmed DTC whose test completed and never
failed in the cycle just ended ages one cycle (one that failed restarts the count);
after ``aging_cycles`` the record is dropped and its status reset to "passed"
(confirmed, pending and testFailedSinceLastClear cleared: ISO 14229-1 D.2 allows
resetting bit 5 at aging). The records (snapshot, counters) are bounded: beyond
``max_records`` the record of the oldest last occurrence not failing now is
displaced (its status bits stay; ISO 14229-1 D.3).
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

# ISO 14229-1 D.2 status bits
TF = 0x01       # testFailed
TFTOC = 0x02    # testFailedThisOperationCycle
PDTC = 0x04     # pendingDTC
CDTC = 0x08     # confirmedDTC
TNCSLC = 0x10   # testNotCompletedSinceLastClear
TFSLC = 0x20    # testFailedSinceLastClear
TNCTOC = 0x40   # testNotCompletedThisOperationCycle
WIR = 0x80      # warningIndicatorRequested (not supported)
STATUS_AVAILABILITY_MASK = TF | TFTOC | PDTC | CDTC | TNCSLC | TFSLC | TNCTOC
STATUS_AFTER_CLEAR = TNCSLC | TNCTOC      # ISO 14229-1 D.2: a cleared DTC, no test run since
GROUP_ALL_DTC = 0xFFFFFF                  # ClearDiagnosticInformation: every group

FAILED, PASSED = True, False
Kind = Literal["state", "event"]

FAULT_MEMORY_VERSION = 1
FAULT_MEMORY_KIND = "clutchd-fault-memory"


@dataclass(frozen=True)
class DtcDef:
    """One diagnostic trouble code: 3 bytes, SAE J2012 code (2 bytes) + failure type byte."""

    code: int
    name: str           # the monitor's name in ``step``'s results
    kind: Kind
    text: str


# J2012: U0001 high speed CAN bus, U0100 ECM, U0293 hybrid powertrain control module,
# U0400 invalid data received; P1Axx manufacturer's. Failure type bytes (J2012-DA):
# 0x00 no sub type, 0x46 calibration/parameter memory, 0x47 watchdog, 0x64 plausibility,
# 0x81 invalid serial data, 0x82 alive/sequence counter, 0x83 signal protection (CRC),
# 0x87 missing message, 0x88 bus off.
DTC_TABLE: tuple[DtcDef, ...] = (
    DtcDef(0xC00188, "bus_off", "state", "U0001-88 CAN controller bus-off"),
    DtcDef(0xC00100, "link", "state", "U0001-00 CAN link failing (interface down, TX queue full, "
                                      "bus reopened)"),
    DtcDef(0xC00181, "other_sender", "event", "U0001-81 another node sends on clutchd's IDs"),
    DtcDef(0xC10087, "measurements", "state", "U0100-87 measurements invalid (engine/motor frames "
                                              "missing or rejected)"),
    DtcDef(0xC29387, "request", "state", "U0293-87 hybrid controller's request lost or invalid"),
    DtcDef(0xC29364, "request_clamped", "event", "U0293-64 hybrid controller's request implausible "
                                                 "(clamped)"),
    DtcDef(0xC40083, "crc", "event", "U0400-83 received frame with a bad CRC (E2E)"),
    DtcDef(0xC40082, "counter", "event", "U0400-82 received frame with a repeated or jumping "
                                         "counter (E2E)"),
    DtcDef(0x1A0064, "disagree", "state", "P1A00-64 engine torque contradicted by the motor side"),
    DtcDef(0x1A0147, "late_tick", "event", "P1A01-47 control tick late (ticks skipped)"),
    DtcDef(0x1A0246, "save_failed", "event", "P1A02-46 saving the learned values failed"),
)


def table_key(table: Iterable[DtcDef]) -> str:
    """Hash of the DTC table: a file written for another table is not applied."""
    basis = ",".join(f"{d.code:06X}:{d.name}" for d in table)
    return hashlib.sha256(basis.encode()).hexdigest()[:16]


@dataclass(frozen=True)
class FaultMemoryParams:
    debounce_ticks: int = 10
    event_debounce_ticks: int = 1
    aging_cycles: int = 40
    max_records: int = 16

    @classmethod
    def from_config(cls, diag) -> "FaultMemoryParams":
        return cls(diag.debounce_ticks, diag.event_debounce_ticks, diag.aging_cycles, diag.max_records)


@dataclass
class DtcRecord:
    """What is stored of a DTC that failed: ISO 14229-1's snapshot and counters."""

    occurrences: int = 0
    first_s: float = math.nan        # wall clock (Unix s) of the first failed result
    last_s: float = math.nan         # ... of the latest
    aged_cycles: int = 0             # fault-free completed cycles since the last failure
    snapshot: dict[str, float | None] = field(default_factory=dict)


class FaultMemory:
    """Status bits for every DTC of ``table``, records for those that failed (module doc)."""

    def __init__(self, params: FaultMemoryParams, table: tuple[DtcDef, ...] = DTC_TABLE) -> None:
        self.params = params
        self.table = table
        self.by_code = {d.code: d for d in table}
        self.by_name = {d.name: d for d in table}
        self._threshold = {d.code: (params.debounce_ticks if d.kind == "state" else params.event_debounce_ticks)
                           for d in table}
        self.status: dict[int, int] = {d.code: STATUS_AFTER_CLEAR for d in table}
        self.records: dict[int, DtcRecord] = {}
        self._counter: dict[int, int] = {d.code: 0 for d in table}
        self._onset: dict[int, dict] = {}     # snapshot at the first tick of a debounce
        self.cycle = 0                    # operation cycles started
        # when the adaptation last started from nominal values (wall clock; NaN: not known),
        # kept here with the other diagnostic facts (ReadDataByIdentifier learned_age)
        self.adaptation_since_s = math.nan
        self.changes = 0                  # grows with every change worth saving
        self.displaced = 0                # records dropped to make room

    # ------------------------------------------------------------ per cycle, per tick

    def start_cycle(self) -> None:
        """A new operation cycle (ISO 14229-1 D.2): age, clear the this-cycle bits."""
        for code, status in self.status.items():
            completed = not status & TNCTOC
            failed = bool(status & TFTOC)
            if completed and not failed:
                status &= ~PDTC                   # passed a whole cycle: no longer pending
                record = self.records.get(code)
                if status & CDTC and record is not None:
                    record.aged_cycles += 1
                    if record.aged_cycles >= self.params.aging_cycles:
                        del self.records[code]
                        status &= ~(CDTC | TFSLC)
            elif failed and code in self.records:
                self.records[code].aged_cycles = 0
            self.status[code] = (status & ~TFTOC) | TNCTOC
            self._counter[code] = 0
        self.cycle += 1
        self.changes += 1

    def step(self, stamp_s: float, results: Mapping[str, bool | None],
             snapshot: Callable[[], dict[str, float | None]]) -> None:
        """One tick's test results by monitor name (``FAILED``/``PASSED``/None: not run).

        ``stamp_s``: the wall clock for the occurrence times; ``snapshot()`` is called
        only at a first occurrence (the inputs to store with it).
        """
        for name, result in results.items():
            if result is None:
                continue
            code = self.by_name[name].code
            status = self.status[code]
            if result is PASSED:
                self._counter[code] = 0
                new = status & ~(TF | TNCTOC | TNCSLC)
            else:
                n = self._counter[code] = min(self._counter[code] + 1, self._threshold[code])
                if n == 1 and not status & TF and code not in self.records:
                    self._onset[code] = dict(snapshot())
                if n < self._threshold[code]:
                    continue                          # pre-failed: not yet a result
                new = (status | TF | TFTOC | PDTC | CDTC | TFSLC) & ~(TNCTOC | TNCSLC)
                if not status & TF:
                    self._occurred(code, stamp_s, snapshot)
            if new != status:
                self.status[code] = new
                self.changes += 1

    def _occurred(self, code: int, stamp_s: float, snapshot: Callable[[], dict]) -> None:
        record = self.records.get(code)
        if record is None:
            self._make_room()
            onset = self._onset.pop(code, None)
            record = self.records[code] = DtcRecord(first_s=stamp_s,
                                                    snapshot=onset if onset is not None else dict(snapshot()))
        record.occurrences += 1
        record.last_s = stamp_s
        record.aged_cycles = 0

    def _make_room(self) -> None:
        while len(self.records) >= self.params.max_records:
            idle = [c for c in self.records if not self.status[c] & TF] or list(self.records)
            oldest = min(idle, key=lambda c: self.records[c].last_s)
            del self.records[oldest]
            self.displaced += 1

    # ------------------------------------------------------------ tester's requests

    def clear(self, group: int) -> int:
        """ClearDiagnosticInformation: ``GROUP_ALL_DTC`` or one DTC; how many were cleared.

        A cleared DTC's status is ``STATUS_AFTER_CLEAR`` and its record is gone (ISO
        14229-1 11.2). Raises KeyError for a group that is neither.
        """
        codes = list(self.status) if group == GROUP_ALL_DTC else [self.by_code[group].code]
        for code in codes:
            self.status[code] = STATUS_AFTER_CLEAR
            self.records.pop(code, None)
            self._counter[code] = 0
        self.changes += 1
        return len(codes)

    def matching(self, mask: int) -> list[tuple[int, int]]:
        """(DTC, status) of every DTC whose status has a bit of ``mask`` (in table order)."""
        mask &= STATUS_AVAILABILITY_MASK
        return [(d.code, self.status[d.code]) for d in self.table if self.status[d.code] & mask]

    # ------------------------------------------------------------ persistence

    def to_dict(self) -> dict[str, Any]:
        return {
            "version": FAULT_MEMORY_VERSION, "kind": FAULT_MEMORY_KIND, "table_key": table_key(self.table),
            "cycle": self.cycle, "adaptation_since_s": _json_num(self.adaptation_since_s),
            "status": {f"{c:06X}": s for c, s in self.status.items()},
            "records": {f"{c:06X}": {"occurrences": r.occurrences, "first_s": _json_num(r.first_s),
                                     "last_s": _json_num(r.last_s), "aged_cycles": r.aged_cycles,
                                     "snapshot": {k: _json_num(v) for k, v in r.snapshot.items()}}
                        for c, r in self.records.items()},
        }

    @classmethod
    def from_dict(cls, d: Any, params: FaultMemoryParams,
                  table: tuple[DtcDef, ...] = DTC_TABLE) -> tuple["FaultMemory", str | None]:
        """(memory, None) from a stored dict, or (an empty memory, one-line reason); never raises."""
        memory = cls(params, table)
        try:
            memory._restore(d)
        except (TypeError, ValueError, KeyError, AttributeError, OverflowError) as exc:
            return cls(params, table), f"corrupt fault memory: {type(exc).__name__}: {exc}"
        return memory, None

    def _restore(self, d: Any) -> None:
        if not isinstance(d, dict):
            raise TypeError(f"expected a mapping, got {type(d).__name__}")
        if d.get("kind") != FAULT_MEMORY_KIND or d.get("version") != FAULT_MEMORY_VERSION:
            raise ValueError(f"not a version {FAULT_MEMORY_VERSION} fault memory "
                             f"(kind {d.get('kind')!r}, version {d.get('version')!r})")
        if d.get("table_key") != table_key(self.table):
            raise ValueError(f"table_key {d.get('table_key')!r}: written for another DTC table")
        self.cycle = _count(d["cycle"], "cycle")
        self.adaptation_since_s = _stamp(d["adaptation_since_s"])
        status = d["status"]
        if not isinstance(status, dict) or set(status) != {f"{c:06X}" for c in self.status}:
            raise ValueError("status: expected one entry per DTC of the table")
        for key, value in status.items():
            value = _count(value, f"status.{key}")
            if value & ~STATUS_AVAILABILITY_MASK:
                raise ValueError(f"status.{key}: {value:#04x} has unsupported bits")
            self.status[int(key, 16)] = value
        records = d["records"]
        if not isinstance(records, dict) or len(records) > self.params.max_records:
            raise ValueError(f"records: expected at most {self.params.max_records}")
        for key, r in records.items():
            code = int(key, 16)
            if code not in self.by_code:
                raise ValueError(f"records.{key}: not a DTC of the table")
            snapshot = r["snapshot"]
            if not isinstance(snapshot, dict) or not all(
                    isinstance(k, str) and (v is None or _is_num(v)) for k, v in snapshot.items()):
                raise ValueError(f"records.{key}.snapshot: expected names and numbers")
            self.records[code] = DtcRecord(
                occurrences=_count(r["occurrences"], f"records.{key}.occurrences"),
                first_s=_stamp(r["first_s"]), last_s=_stamp(r["last_s"]),
                aged_cycles=_count(r["aged_cycles"], f"records.{key}.aged_cycles"),
                snapshot={k: (math.nan if v is None else float(v)) for k, v in snapshot.items()})


def _is_num(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _json_num(v: float) -> float | None:
    return v if math.isfinite(v) else None


def _stamp(v: Any) -> float:
    if v is None:
        return math.nan
    if not _is_num(v):
        raise ValueError(f"expected a time in s, got {v!r}")
    return float(v)


def _count(v: Any, name: str) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v < 0:
        raise ValueError(f"{name}: expected a non-negative integer, got {v!r}")
    return v

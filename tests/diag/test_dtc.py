"""The fault memory on its own (pure): ISO 14229-1 D.2 status bits, debounce, occurrences, aging,
clearing, bounded records, its dict form and corrupt dicts."""

from __future__ import annotations

import json
import math

import pytest

from clutchd.diag.dtc import (CDTC, DTC_TABLE, FAILED, GROUP_ALL_DTC, PASSED, PDTC, TF, TFSLC, TFTOC,
                              TNCSLC, TNCTOC, FaultMemory, FaultMemoryParams)

BUS_OFF = 0xC00188
CRC = 0xC40083
PARAMS = FaultMemoryParams(debounce_ticks=3, event_debounce_ticks=1, aging_cycles=2, max_records=16)
SNAP = {"eng_speed_rpm": 800.0, "oil_temp_degc": math.nan}


def fresh(params=PARAMS) -> FaultMemory:
    m = FaultMemory(params)
    m.start_cycle()
    return m


def step(m: FaultMemory, t: float, **results) -> None:
    m.step(t, results, lambda: SNAP)


def test_new_memory_every_dtc_not_completed():
    m = fresh()
    assert set(m.status) == {d.code for d in DTC_TABLE}
    assert all(s == TNCSLC | TNCTOC for s in m.status.values())       # 0x50
    assert m.matching(CDTC) == []
    assert len(m.matching(0xFF)) == len(DTC_TABLE)


def test_debounce_then_failed_then_passed():
    m = fresh()
    step(m, 1.0, bus_off=FAILED)
    step(m, 1.01, bus_off=FAILED)
    assert m.status[BUS_OFF] == TNCSLC | TNCTOC             # pre-failed: 2 of 3 ticks
    assert BUS_OFF not in m.records
    step(m, 1.02, bus_off=FAILED)
    assert m.status[BUS_OFF] == TF | TFTOC | PDTC | CDTC | TFSLC == 0x2F
    r = m.records[BUS_OFF]
    assert (r.occurrences, r.first_s, r.last_s) == (1, 1.02, 1.02)
    assert r.snapshot["eng_speed_rpm"] == 800.0
    step(m, 1.03, bus_off=PASSED)
    assert m.status[BUS_OFF] == TFTOC | PDTC | CDTC | TFSLC == 0x2E


def test_interrupted_fault_never_debounces():
    m = fresh()
    for i in range(20):
        step(m, i * 0.01, bus_off=FAILED if i % 3 != 2 else PASSED)   # 2 failing ticks, 1 passing
    assert m.status[BUS_OFF] == 0x00                          # completed, never failed
    assert BUS_OFF not in m.records


def test_occurrences_first_last_and_snapshot_of_first():
    m = fresh()
    calls = []

    def snap():
        calls.append(1)
        return {"n": float(len(calls))}

    for t in (1.0, 2.0, 3.0):
        m.step(t, {"crc": FAILED}, snap)
        m.step(t + 0.01, {"crc": PASSED}, snap)
    r = m.records[CRC]
    assert (r.occurrences, r.first_s, r.last_s) == (3, 1.0, 3.0)
    assert r.snapshot == {"n": 1.0} and len(calls) == 1     # the snapshot of the first occurrence only


def test_none_results_leave_the_test_not_completed():
    m = fresh()
    step(m, 1.0, bus_off=None)
    assert m.status[BUS_OFF] == TNCSLC | TNCTOC


def test_operation_cycles_pending_and_aging():
    m = fresh()
    for i in range(3):
        step(m, i, bus_off=FAILED)
    step(m, 4, bus_off=PASSED)
    m.start_cycle()                              # cycle 2: the failing cycle just ended
    assert m.status[BUS_OFF] == PDTC | CDTC | TFSLC | TNCTOC == 0x6C
    assert m.records[BUS_OFF].aged_cycles == 0
    step(m, 5, bus_off=PASSED)
    m.start_cycle()                              # cycle 3: one clean cycle ended
    assert m.status[BUS_OFF] == CDTC | TFSLC | TNCTOC       # no longer pending
    assert m.records[BUS_OFF].aged_cycles == 1
    m.start_cycle()                              # a cycle without the test completed does not age
    assert m.records[BUS_OFF].aged_cycles == 1
    step(m, 6, bus_off=PASSED)
    m.start_cycle()                              # second clean cycle: aged out (aging_cycles 2)
    assert BUS_OFF not in m.records
    assert m.status[BUS_OFF] == TNCTOC
    assert m.matching(CDTC) == []


def test_failure_restarts_aging():
    m = fresh()
    for i in range(3):
        step(m, i, bus_off=FAILED)
    step(m, 3, bus_off=PASSED)
    m.start_cycle()
    step(m, 4, bus_off=PASSED)
    m.start_cycle()
    assert m.records[BUS_OFF].aged_cycles == 1
    for i in range(3):
        step(m, 10 + i, bus_off=FAILED)
    assert m.records[BUS_OFF].occurrences == 2
    m.start_cycle()
    assert m.records[BUS_OFF].aged_cycles == 0


def test_clear_all_and_one():
    m = fresh()
    for i in range(3):
        step(m, i, bus_off=FAILED, crc=FAILED)
    assert m.clear(CRC) == 1
    assert m.status[CRC] == TNCSLC | TNCTOC and CRC not in m.records
    assert m.status[BUS_OFF] & CDTC
    assert m.clear(GROUP_ALL_DTC) == len(DTC_TABLE)
    assert m.records == {} and all(s == 0x50 for s in m.status.values())
    with pytest.raises(KeyError):
        m.clear(0x123456)


def test_records_bounded_oldest_inactive_displaced():
    m = fresh(FaultMemoryParams(debounce_ticks=1, event_debounce_ticks=1, aging_cycles=2, max_records=2))
    step(m, 1.0, crc=FAILED)
    step(m, 1.1, crc=PASSED)
    step(m, 2.0, bus_off=FAILED)                   # still failing
    step(m, 3.0, counter=FAILED)                   # a third: the oldest not failing (crc) goes
    assert set(m.records) == {BUS_OFF, 0xC40082}
    assert m.displaced == 1
    assert m.status[CRC] & CDTC                    # its status stays (ISO 14229-1 D.3)


def test_round_trip_through_json():
    m = fresh()
    for i in range(3):
        step(m, 100.0 + i, bus_off=FAILED)
    m.adaptation_since_s = 50.0
    data = json.loads(json.dumps(m.to_dict(), allow_nan=False))
    back, reason = FaultMemory.from_dict(data, PARAMS)
    assert reason is None
    assert back.status == m.status and back.cycle == m.cycle and back.adaptation_since_s == 50.0
    r = back.records[BUS_OFF]
    assert (r.occurrences, r.first_s) == (1, 102.0)
    assert r.snapshot["eng_speed_rpm"] == 800.0 and math.isnan(r.snapshot["oil_temp_degc"])


@pytest.mark.parametrize("mutate, why", [
    (lambda d: d.update(version=9), "version"),
    (lambda d: d.update(kind="learned"), "kind"),
    (lambda d: d.update(table_key="0" * 16), "table_key"),
    (lambda d: d["status"].update({"C00188": 0x80}), "unsupported bits"),
    (lambda d: d["status"].update({"C00188": -1}), "non-negative"),
    (lambda d: d["status"].pop("C00188"), "one entry per DTC"),
    (lambda d: d["records"].update({"123456": d["records"]["C00188"]}), "not a DTC"),
    (lambda d: d["records"]["C00188"].update(occurrences="3"), "occurrences"),
    (lambda d: d["records"]["C00188"].update(snapshot=[1, 2]), "snapshot"),
    (lambda d: d["records"]["C00188"].pop("first_s"), "first_s"),
    (lambda d: d.pop("cycle"), "cycle"),
])
def test_corrupt_dict_gives_empty_memory_and_reason(mutate, why):
    m = fresh()
    for i in range(3):
        step(m, i, bus_off=FAILED)
    data = json.loads(json.dumps(m.to_dict()))
    mutate(data)
    back, reason = FaultMemory.from_dict(data, PARAMS)
    assert reason is not None and why in reason
    assert back.records == {} and all(s == 0x50 for s in back.status.values())


def test_not_a_mapping():
    back, reason = FaultMemory.from_dict([1, 2], PARAMS)
    assert "expected a mapping" in reason and back.records == {}

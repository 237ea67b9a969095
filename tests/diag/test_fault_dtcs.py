"""Faults of the fault rig become DTCs: status bits, occurrences, first occurrence time, snapshot;
the fault memory survives a restart, a corrupt or partial file and a save killed midway, and
ages out over clean operation cycles. On the simulated clock (the stamps are simulated time)."""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import replace

import can
import pytest

from clutchd.core.types import CTRL_FALLBACK
from clutchd.diag import dids as did_table
from clutchd.diag.dtc import CDTC, PDTC, TF, TFSLC, TFTOC, TNCTOC, FaultMemoryParams
from clutchd.diag.store import load_fault_memory
from ecu_helpers import STEADY, Ecu
from sim_rig import run_diag

BUS_OFF, LINK, MEASUREMENTS, REQUEST, CRC, COUNTER = 0xC00188, 0xC00100, 0xC10087, 0xC29387, 0xC40083, 0xC40082
PERIOD_S = 0.01
DEBOUNCE = 10
FAULT_S = (1.5, 2.0)
UNTIL_S = 3.0
STORED_AND_PASSED = TFTOC | PDTC | CDTC | TFSLC        # 0x2E: failed this cycle, passed since


@pytest.fixture(scope="module")
def dcfg(cfg):
    return replace(cfg, diag=replace(cfg.diag, debounce_ticks=DEBOUNCE, aging_cycles=2, monitor_start_delay_s=0.5))


def confirmed(run) -> dict[int, int]:
    return {code: status for code, status in run.service.diag.fault_memory.matching(CDTC)}


def test_clean_run_stores_no_dtc(dcfg, plan, db):
    run = run_diag(dcfg, plan, db, UNTIL_S)
    memory = run.service.diag.fault_memory
    assert confirmed(run) == {}
    assert memory.records == {}
    assert all(s == 0x00 for s in memory.status.values())     # every test completed, passed


@pytest.mark.parametrize("kind, code", [("bus_off", BUS_OFF), ("down", LINK), ("enobufs", LINK)])
def test_bus_fault_becomes_a_dtc(dcfg, plan, db, kind, code):
    run = run_diag(dcfg, plan, db, UNTIL_S, [(kind, *FAULT_S)])
    memory = run.service.diag.fault_memory
    assert confirmed(run) == {code: STORED_AND_PASSED}
    record = memory.records[code]
    assert record.occurrences == 1
    # the link reacts within a tick or two, then the debounce: about 10 ticks after the start
    assert FAULT_S[0] + (DEBOUNCE - 1) * PERIOD_S <= record.first_s <= FAULT_S[0] + (DEBOUNCE + 3) * PERIOD_S
    assert record.last_s == record.first_s
    snap = record.snapshot
    assert snap["link_state"] == did_table.LINK_STATE_CODES["bus-off" if kind == "bus_off" else "failing"]
    assert snap["eng_speed_rpm"] == pytest.approx(800.0)
    assert snap["clutch_torque_req_nm"] == pytest.approx(40.0)
    assert snap["oil_temp_degc"] == pytest.approx(60.0)
    # the inputs went stale during the outage: that is the link's DTC, not another
    assert MEASUREMENTS not in memory.records and REQUEST not in memory.records


def test_bad_crc_frames_are_event_dtcs_counted_per_occurrence(dcfg, plan, db):
    ecu = Ecu(db)
    ems = db.get_message_by_name("EMS_1").frame_id
    bad_at = (1.0, 1.5, 2.0)

    def extra(t):
        if any(abs(t - b) < 1e-9 for b in bad_at):
            return [can.Message(arbitration_id=ems, is_extended_id=False,
                                data=ecu.payload("EMS_1", STEADY["EMS_1"], counter=5, corrupt_crc=True))]
        return []

    run = run_diag(dcfg, plan, db, UNTIL_S, extra=extra)
    memory = run.service.diag.fault_memory
    assert confirmed(run)[CRC] == STORED_AND_PASSED
    record = memory.records[CRC]
    assert record.occurrences == 3
    # each bad frame is seen at the tick of its period or the next
    assert 1.0 <= record.first_s <= 1.0 + 2 * PERIOD_S
    assert 2.0 <= record.last_s <= 2.0 + 2 * PERIOD_S
    assert record.snapshot["eng_speed_rpm"] == pytest.approx(800.0)
    assert run.service.parser.counters()["EMS_1.crc_error"] == 3


def test_lost_request_is_a_dtc_with_the_fallback_in_its_snapshot(dcfg, plan, db):
    def script(t, restbus, service):
        if FAULT_S[0] <= t < FAULT_S[1]:
            restbus.silent.add("HCU_1")
        else:
            restbus.silent.discard("HCU_1")

    run = run_diag(dcfg, plan, db, UNTIL_S, script=script)
    memory = run.service.diag.fault_memory
    assert confirmed(run) == {REQUEST: STORED_AND_PASSED}
    record = memory.records[REQUEST]
    timeout_s = dcfg.validity.timeout_periods * PERIOD_S
    # stale after the timeout, then debounced
    assert FAULT_S[0] + timeout_s + (DEBOUNCE - 2) * PERIOD_S <= record.first_s <= \
        FAULT_S[0] + timeout_s + (DEBOUNCE + 2) * PERIOD_S
    assert math.isnan(record.snapshot["clutch_torque_req_nm"])    # the request was not known
    assert record.snapshot["ctrl_mode"] == CTRL_FALLBACK
    assert record.snapshot["link_state"] == did_table.LINK_STATE_CODES["up"]


def test_fault_memory_survives_restarts_and_ages_out(dcfg, plan, db, tmp_path):
    path = tmp_path / "learned.json.dtc.json"
    params = FaultMemoryParams.from_config(dcfg.diag)
    run_diag(dcfg, plan, db, UNTIL_S, [("bus_off", *FAULT_S)], fault_memory_path=path)
    data = json.loads(path.read_text())
    assert data["status"]["C00188"] == STORED_AND_PASSED and data["records"]["C00188"]["occurrences"] == 1
    first_s = data["records"]["C00188"]["first_s"]

    statuses = []
    for _ in range(3):                               # three clean operation cycles
        memory, reason = load_fault_memory(path, params)
        assert reason is None
        run = run_diag(dcfg, plan, db, 1.0, fault_memory=memory, fault_memory_path=path)
        m = run.service.diag.fault_memory
        statuses.append((m.status[BUS_OFF], BUS_OFF in m.records and m.records[BUS_OFF].first_s))
    # cycle 2: still pending (the last cycle failed), confirmed, the first occurrence kept
    assert statuses[0] == (PDTC | CDTC | TFSLC, first_s)
    # cycle 3: one clean cycle ended: no longer pending, aging 1 of 2
    assert statuses[1] == (CDTC | TFSLC, first_s)
    # cycle 4: two clean cycles ended: aged out, no trace
    assert statuses[2] == (0x00, False)
    memory, _ = load_fault_memory(path, params)
    assert memory.matching(CDTC) == [] and memory.records == {} and memory.cycle == 4


def test_a_fault_at_the_stop_is_still_failed_at_the_next_start(dcfg, plan, db, tmp_path):
    path = tmp_path / "faults.json"
    params = FaultMemoryParams.from_config(dcfg.diag)
    run_diag(dcfg, plan, db, 2.0, [("bus_off", 1.5, 5.0)], fault_memory_path=path)
    memory, _ = load_fault_memory(path, params)
    assert memory.status[BUS_OFF] == TF | TFTOC | PDTC | CDTC | TFSLC
    memory.start_cycle()
    assert memory.status[BUS_OFF] == TF | PDTC | CDTC | TFSLC | TNCTOC


@pytest.mark.parametrize("content", [b"{not json", b'{"version": 1, "kind": "clutchd-fault-memory"', b"",
                                     b'{"version": 1}', b"[1, 2, 3]"])
def test_corrupt_or_partial_file_means_empty_memory_and_file_kept_aside(dcfg, tmp_path, content):
    path = tmp_path / "faults.json"
    path.write_bytes(content)
    memory, reason = load_fault_memory(path, FaultMemoryParams.from_config(dcfg.diag))
    assert reason is not None and "kept as" in reason
    assert memory.records == {} and memory.cycle == 0
    assert not path.exists()
    kept = list(tmp_path.glob("faults.json.bad-*"))
    assert len(kept) == 1 and kept[0].read_bytes() == content


def test_save_killed_midway_leaves_the_old_file(dcfg, plan, db, tmp_path):
    """A kill -9 during the save leaves the old file and a temporary one (persist.save_atomic):
    the old file is read, the temporary removed."""
    path = tmp_path / "faults.json"
    params = FaultMemoryParams.from_config(dcfg.diag)
    run_diag(dcfg, plan, db, UNTIL_S, [("bus_off", *FAULT_S)], fault_memory_path=path)
    good = path.read_bytes()
    torn = tmp_path / ".faults.json.abc123.tmp"
    torn.write_bytes(good[: len(good) // 2])
    memory, reason = load_fault_memory(path, params)
    assert reason is None and memory.status[BUS_OFF] == STORED_AND_PASSED
    assert not torn.exists() and path.read_bytes() == good


def test_save_is_atomic_and_readable_only_as_a_whole(dcfg, plan, db, tmp_path):
    path = tmp_path / "faults.json"
    run_diag(dcfg, plan, db, UNTIL_S, [("down", *FAULT_S)], fault_memory_path=path)
    assert [p.name for p in tmp_path.iterdir()] == ["faults.json"]     # no temporary left
    assert os.stat(path).st_size < 64 * 1024
    data = json.loads(path.read_text())
    assert data["kind"] == "clutchd-fault-memory" and data["records"]["C00100"]["occurrences"] == 1


def test_repeated_counter_while_steady_is_a_counter_dtc(dcfg, plan, db):
    ecu = Ecu(db)
    ems = db.get_message_by_name("EMS_1").frame_id

    def extra(t):
        k = round(t / PERIOD_S)
        if k == 150:      # the period's EMS_1 again, same counter: a frozen sender (dropped, counted)
            return [can.Message(arbitration_id=ems, is_extended_id=False,
                                data=ecu.payload("EMS_1", STEADY["EMS_1"], counter=k % 16))]
        return []

    run = run_diag(dcfg, plan, db, UNTIL_S, extra=extra)
    memory = run.service.diag.fault_memory
    assert run.service.parser.counters()["EMS_1.counter_repeat"] == 1
    assert confirmed(run) == {COUNTER: STORED_AND_PASSED}
    assert 1.5 <= memory.records[COUNTER].first_s <= 1.5 + 2 * PERIOD_S


def test_kill_9_during_saves_leaves_a_loadable_memory(dcfg, tmp_path):
    """A process saving the fault memory over and over, killed with SIGKILL at random instants:
    what is on disk is always a whole memory, one of those saved."""
    import random
    import signal
    import subprocess
    import sys

    path = tmp_path / "faults.json"
    params = FaultMemoryParams.from_config(dcfg.diag)
    script = f"""
import sys
from clutchd.diag.dtc import FaultMemory, FaultMemoryParams
from clutchd.diag.store import save_fault_memory
from pathlib import Path
m = FaultMemory(FaultMemoryParams(debounce_ticks=1, max_records={params.max_records}))
m.start_cycle()
path = Path({str(path)!r})
m.step(0.0, {{"bus_off": True}}, lambda: {{"k": 0.0}})
save_fault_memory(path, m.to_dict())
print("ready", flush=True)
k = 0
while True:
    k += 1
    m.step(float(k), {{"bus_off": k % 2 == 0}}, lambda: {{"k": float(k)}})
    save_fault_memory(path, m.to_dict())
"""
    rng = random.Random(17)
    kills = 12
    for _ in range(kills):
        proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE)
        assert proc.stdout.readline().strip() == b"ready"
        time.sleep(rng.uniform(0.005, 0.05))
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        memory, reason = load_fault_memory(path, params)
        assert reason is None, reason
        assert memory.records[BUS_OFF].occurrences >= 1
        assert memory.status[BUS_OFF] & CDTC
        assert not list(tmp_path.glob(".faults.json.*.tmp"))      # a killed save's temp removed
        assert not list(tmp_path.glob("faults.json.bad-*"))


def test_diag_disabled_runs_without_fault_memory(cfg, plan, db, tmp_path):
    off = replace(cfg, diag=replace(cfg.diag, enabled=False))
    run = run_diag(off, plan, db, 1.0, [("bus_off", 0.5, 0.7)], fault_memory_path=tmp_path / "f.json")
    assert run.service.diag is None
    assert "dtc_" not in run.service.status_line()
    assert not (tmp_path / "f.json").exists()
    assert len(run.ticks) == 100


def test_fast_path_changes_nothing(dcfg, plan, db):
    """The shell skips stepping an unchanged, settled fault memory: the memory after a run with
    faults of several kinds is the same as when it steps every tick."""
    ecu = Ecu(db)
    ems = db.get_message_by_name("EMS_1").frame_id

    def extra(t):
        if round(t / PERIOD_S) in (120, 121, 250):
            return [can.Message(arbitration_id=ems, is_extended_id=False,
                                data=ecu.payload("EMS_1", STEADY["EMS_1"], counter=3, corrupt_crc=True))]
        return []

    def slow(t, restbus, service):
        service.diag._settle_ticks = 10 ** 9
        if 2.2 <= t < 2.4:
            restbus.silent.add("HCU_1")
        else:
            restbus.silent.discard("HCU_1")

    def fast(t, restbus, service):
        if 2.2 <= t < 2.4:
            restbus.silent.add("HCU_1")
        else:
            restbus.silent.discard("HCU_1")

    schedule = [("bus_off", 0.8, 1.0), ("down", 1.6, 1.7)]
    a = run_diag(dcfg, plan, db, UNTIL_S, schedule, extra=extra, script=slow).service.diag.fault_memory
    b = run_diag(dcfg, plan, db, UNTIL_S, schedule, extra=extra, script=fast).service.diag.fault_memory
    assert set(dict(a.matching(CDTC))) == {BUS_OFF, LINK, CRC, REQUEST}
    da, db_ = a.to_dict(), b.to_dict()
    da.pop("adaptation_since_s"), db_.pop("adaptation_since_s")
    assert da == db_


def test_reset_adaptation_sends_ccu3_at_the_next_tick(dcfg, plan, db):
    """Between two CCU_3 slots (every 10 ticks) the reset's CCU_3 goes out at the next tick."""
    reset_at_k = 105

    def script(t, restbus, service):
        if round(t / PERIOD_S) == reset_at_k:
            service.reset_adaptation()

    run = run_diag(dcfg, plan, db, 1.5, script=script)
    ccu3_ticks = sorted(round(m.timestamp / PERIOD_S) for _, m in run.restbus.received if m.arbitration_id == 0x220)
    assert reset_at_k + 1 in ccu3_ticks                      # off its 10-tick slot
    assert [k for k in ccu3_ticks if k % 10] == [reset_at_k + 1]

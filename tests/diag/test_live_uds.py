"""udsoncan's client against a running clutchd over python-can's virtual bus (ISO-TP by can-isotp):
every service positive and negative with its NRC, faults read back as DTCs, clearing, reset of
the adaptation during a run, and the tester CLI."""

from __future__ import annotations

import json
import math
import time
from dataclasses import replace

import can
import pytest
from udsoncan.exceptions import NegativeResponseException

from clutchd import cli
from clutchd.core.learned import LearnedState, config_key
from clutchd.diag.dtc import CDTC
from clutchd.diag.uds import security_key
from ecu_helpers import STEADY
from live_rig import LiveVehicle, live_config, raw

REQUEST, CRC = 0xC29387, 0xC40083
OPEN = dict(STEADY, HCU_1={"ClutchTorqueReq": 0.0, "ClutchModeReq": 0})
WAIT_S = 3.0


@pytest.fixture
def lcfg(cfg):
    return live_config(cfg, monitor_start_delay_s=0.2, security_delay_s=1.0, s3_server_s=2.0)


def wait_for(cond, timeout_s: float = WAIT_S, what: str = "") -> None:
    t_end = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > t_end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


def nrc_of(call) -> int:
    with pytest.raises(NegativeResponseException) as info:
        call()
    return info.value.response.code


def clutch_open(v: LiveVehicle) -> bool:
    return v.on_loop(lambda s: s.diag.clutch_open())


def test_services_positive_and_negative_over_the_bus(lcfg, plan, db):
    with LiveVehicle(lcfg, plan, db, values=OPEN) as v, v.client() as c:
        # 0x10 both sessions, P2 / P2* as configured
        r = c.change_session(1)
        assert (r.service_data.session_echo, r.service_data.p2_server_max, r.service_data.p2_star_server_max) == \
            (1, 0.05, 5.0)
        assert c.change_session(3).service_data.session_echo == 3
        assert raw(c, "10 02") == "7f 10 12"
        assert raw(c, "10") == "7f 10 13"
        # 0x3E
        assert c.tester_present().positive
        assert raw(c, "3e 01") == "7f 3e 12"
        # unknown service, service not in this session
        assert raw(c, "2e f1 90 00") == "7f 2e 11"
        c.change_session(1)
        assert raw(c, "27 01") == "7f 27 7f"
        assert raw(c, "31 01 02 01") == "7f 31 7f"
        assert raw(c, "11 03") == "7f 11 7f"
        assert raw(c, "14 ff ff ff") == "7f 14 7f"
        # 0x22: values against the service's own
        values = c.read_data_by_identifier([0xF195, 0xF1A0, 0x0100, 0x0101, 0x0102, 0x0103, 0x0104,
                                            0x0105]).service_data.values
        assert values[0xF195] == "clutchd 0.1.0"
        assert values[0xF1A0] == config_key(lcfg.control)
        nominal = LearnedState.nominal(lcfg.control)
        assert values[0x0100]["alpha"] == pytest.approx(1.0)
        assert values[0x0101]["beta_bar"] == pytest.approx(0.0)
        assert values[0x0102]["l"] == pytest.approx(1.0)
        assert values[0x0103]["lambda_bar"] == pytest.approx(nominal.lambda_bar, abs=0.001)
        assert values[0x0104]["engagements"] == 0
        assert 0 <= values[0x0105]["age_s"] <= 30            # started from nominal just now
        live = c.read_data_by_identifier([0x0110]).service_data.values[0x0110]
        assert live["eng_speed_rpm"] == pytest.approx(800.0) and live["ctrl_mode"] == 0
        counters = c.read_data_by_identifier([0x0106]).service_data.values[0x0106]   # multi-frame
        assert counters["rejected"] == 0 and counters["bus_off"] == 0
        assert raw(c, "22 12 34") == "7f 22 31"
        assert raw(c, "22 01") == "7f 22 13"
        # 0x27: order, wrong keys, attempts, delay
        c.change_session(3)
        assert raw(c, "27 02 00 00 00 00") == "7f 27 24"
        assert raw(c, "27 05") == "7f 27 12"
        for expected in ("7f 27 35", "7f 27 35", "7f 27 36"):
            seed = bytes.fromhex(raw(c, "27 01").replace(" ", ""))[2:]
            bad = bytes(b ^ 0x55 for b in security_key(lcfg.diag.secret, seed))
            assert raw(c, "27 02 " + bad.hex()) == expected
        assert raw(c, "27 01") == "7f 27 37"
        # locked: every service that changes state refuses
        assert raw(c, "31 01 02 01") == "7f 31 33"
        assert raw(c, "14 ff ff ff") == "7f 14 33"
        assert raw(c, "11 03") == "7f 11 33"
        time.sleep(lcfg.diag.security_delay_s + 0.1)
        c.tester_present()
        assert c.unlock_security_access(1).positive
        assert raw(c, "27 01") == "67 01 00 00 00 00"        # unlocked: zero seed
        # 0x19
        n = c.get_number_of_dtc_by_status_mask(0x7F).service_data.dtc_count
        assert n == v.on_loop(lambda s: sum(1 for x in s.diag.fault_memory.status.values() if x & 0x7F))
        assert c.get_number_of_dtc_by_status_mask(0x80).service_data.dtc_count == 0   # no lamp
        assert raw(c, "19 0a") == "7f 19 12"
        assert raw(c, "19 04 12 34 56 01") == "7f 19 31"
        # 0x14, 0x31 request errors, 0x11
        assert raw(c, "14 12 34 56") == "7f 14 31"
        assert raw(c, "14 ff ff") == "7f 14 13"
        assert c.clear_dtc(0xFFFFFF).positive
        assert raw(c, "31 01 12 34") == "7f 31 31"
        assert raw(c, "31 02 02 01") == "7f 31 12"
        assert raw(c, "11 01") == "7f 11 12"
        cycle = v.on_loop(lambda s: s.diag.fault_memory.cycle)
        assert c.ecu_reset(3).positive
        assert v.on_loop(lambda s: (s.diag.server.session, s.diag.fault_memory.cycle)) == (1, cycle + 1)
        # S3: the extended session ends without requests
        c.change_session(3)
        time.sleep(lcfg.diag.s3_server_s + 0.3)
        assert raw(c, "27 01") == "7f 27 7f"
        assert v.on_loop(lambda s: s.diag.server.counters.s3_timeouts) == 1
    assert v.exit_code == 0


def test_injected_faults_read_back_as_dtcs_with_snapshot_then_cleared(lcfg, plan, db):
    with LiveVehicle(lcfg, plan, db) as v, v.client() as c:
        time.sleep(0.4)
        v.silent.add("HCU_1")                                 # the hybrid controller goes quiet
        v.corrupt.add("ESC_1")                                # and the brake ECU's CRCs go bad
        wait_for(lambda: v.on_loop(lambda s: s.diag.fault_memory.status[REQUEST] & 0x01), what="request DTC")
        dtcs = {d.id: d.status.get_byte_as_int() for d in c.get_dtc_by_status_mask(CDTC).service_data.dtcs}
        assert dtcs[REQUEST] == 0x2F                          # failed now, this cycle, pending, confirmed
        assert dtcs[CRC] == 0x2F
        ext = c.get_dtc_extended_data_by_dtc_number(REQUEST, 0xFF, data_size=4).service_data.dtcs[0]
        records = {r.record_number: int.from_bytes(r.raw_data, "big") for r in ext.extended_data}
        first_s = v.on_loop(lambda s: s.diag.fault_memory.records[REQUEST].first_s)
        assert records[0x01] == 1 and records[0x02] == 0
        assert records[0x10] == int(first_s) and abs(first_s - time.time()) < WAIT_S + 1
        snap = c.get_dtc_snapshot_by_dtc_number(REQUEST, record_number=1).service_data.dtcs[0]
        assert snap.status.get_byte_as_int() == 0x2F
        (record,) = snap.snapshots
        assert (record.record_number, record.did) == (1, 0x0120)
        assert record.data["eng_speed_rpm"] == pytest.approx(800.0)
        assert record.data["oil_temp_degc"] == pytest.approx(60.0)
        assert math.isnan(record.data["clutch_torque_req_nm"])       # the request was lost
        assert record.data["link_state"] == 0
        v.silent.clear()
        v.corrupt.clear()
        wait_for(lambda: not v.on_loop(lambda s: (s.diag.fault_memory.status[REQUEST]
                                                  | s.diag.fault_memory.status[CRC]) & 0x01),
                 what="request and CRC passing")
        dtcs = {d.id: d.status.get_byte_as_int() for d in c.get_dtc_by_status_mask(CDTC).service_data.dtcs}
        assert dtcs[REQUEST] == 0x2E and dtcs[CRC] == 0x2E    # passed again, stored
        c.change_session(3)
        c.unlock_security_access(1)
        c.clear_dtc(0xFFFFFF)
        # (a busy host may add a late tick's DTC at any moment: only the injected ones are checked)
        assert {d.id for d in c.get_dtc_by_status_mask(CDTC).service_data.dtcs} & {REQUEST, CRC} == set()
        time.sleep(0.1)
        statuses = {d.id: d.status.get_byte_as_int() for d in c.get_dtc_by_status_mask(0x7F).service_data.dtcs}
        assert REQUEST not in statuses and CRC not in statuses   # tested since the clear, passed: 0x00
        records = v.on_loop(lambda s: dict(s.diag.fault_memory.records))
        assert REQUEST not in records and CRC not in records


def test_reset_adaptation_during_a_run(cfg, lcfg, plan, db, tmp_path):
    state_path = tmp_path / "learned.json"
    learned = replace(LearnedState.nominal(cfg.control), alpha=1.3, rls_x=(1.3, 0.0), engagements=17)
    assert learned.problem(cfg.control) is None
    state_path.write_text(json.dumps(learned.to_dict()))
    pressures = {}

    def engaged_pressure(v):
        wait_for(lambda: v.on_loop(lambda s: s.last_outputs.ctrl_mode) == 1, what="torque control")
        time.sleep(0.5)
        return v.on_loop(lambda s: s.last_outputs.target_pressure_bar)

    with LiveVehicle(lcfg, plan, db) as ref:                  # the nominal map's pressure for 40 Nm
        pressures["nominal"] = engaged_pressure(ref)
    with LiveVehicle(lcfg, plan, db, state_path=state_path, learned=learned) as v, v.client() as c:
        pressures["learned"] = engaged_pressure(v)
        c.change_session(3)
        assert nrc_of(lambda: c.start_routine(0x0201)) == 0x33          # no security access
        c.unlock_security_access(1)
        assert nrc_of(lambda: c.start_routine(0x0201)) == 0x22          # engaged: refused
        assert c.read_data_by_identifier([0x0100]).service_data.values[0x0100]["alpha"] == pytest.approx(1.3)
        v.values["HCU_1"] = dict(OPEN["HCU_1"])                         # the clutch opens
        wait_for(lambda: clutch_open(v), what="clutch open")
        r = c.start_routine(0x0201)
        t_response = time.monotonic()   # the restbus stamps CCU_3 on this clock (MonotonicClock)
        assert (r.service_data.control_type_echo, r.service_data.routine_id_echo,
                r.service_data.routine_status_record) == (1, 0x0201, b"\x00")
        def slope_gains():
            return [(t, db.get_message_by_frame_id(0x220).decode(m.data)["SlopeGain"]) for t, m in v.ccu3]

        # CCU_3 carries alpha times the pack's temperature factor (oil at 60 degC): the factor is
        # the ratio of alpha on the bus to the learned alpha of the DID before the reset
        before = [a for t, a in slope_gains() if t < t_response - 0.05][-1]
        factor = before / 1.3
        assert factor == pytest.approx(1.0, abs=0.1)
        # CCU_3 at once with the nominal values (not at the next 100 ms slot): it arrives (at the
        # restbus's next 10 ms period) right after the response
        wait_for(lambda: any(a == pytest.approx(factor, abs=2e-4) for _, a in slope_gains()), what="CCU_3 nominal")
        t_nominal = next(t for t, a in slope_gains() if a == pytest.approx(factor, abs=2e-4))
        assert t_nominal - t_response < 0.1       # within a CCU_3 period (test_fault_dtcs: the next tick)
        values = c.read_data_by_identifier([0x0100, 0x0104, 0x0105]).service_data.values
        assert values[0x0100]["alpha"] == pytest.approx(1.0) and values[0x0104]["engagements"] == 0
        assert values[0x0105]["age_s"] <= 1
        assert v.on_loop(lambda s: s.controller.learned_state()) == LearnedState.nominal(cfg.control)
        # on disk: the nominal values, the old ones beside them
        wait_for(lambda: list(tmp_path.glob("learned.json.reset-*")), what="old file kept")
        (kept,) = tmp_path.glob("learned.json.reset-*")
        assert json.loads(kept.read_text())["alpha"] == 1.3
        wait_for(lambda: json.loads(state_path.read_text())["alpha"] == 1.0, what="nominal saved")
        assert json.loads(state_path.read_text()) == LearnedState.nominal(cfg.control).to_dict()
        v.values["HCU_1"] = dict(STEADY["HCU_1"])                       # the next engagement
        pressures["after"] = engaged_pressure(v)
    assert pressures["learned"] != pytest.approx(pressures["nominal"], abs=0.05)   # 1.3 made a difference
    assert pressures["after"] == pytest.approx(pressures["nominal"], abs=0.01)     # starts nominal
    assert json.loads(state_path.read_text())["alpha"] == pytest.approx(1.0, abs=0.05)


def test_functional_tester_present_and_suppressed_negatives(lcfg, plan, db):
    with LiveVehicle(lcfg, plan, db, values=OPEN) as v:
        bus = can.Bus(**lcfg.can)
        try:
            d = lcfg.diag
            bus.send(can.Message(arbitration_id=d.functional_id, is_extended_id=False,
                                 data=bytes([0x02, 0x3E, 0x00]) + bytes(5)))
            bus.send(can.Message(arbitration_id=d.functional_id, is_extended_id=False,
                                 data=bytes([0x02, 0x85, 0x01]) + bytes(5)))      # 0x11: suppressed
            got = []
            t_end = time.monotonic() + 1.0
            while time.monotonic() < t_end:
                m = bus.recv(0.05)
                if m is not None and m.arbitration_id == d.response_id:
                    got.append(bytes(m.data))
            assert [g[:3] for g in got] == [bytes([0x02, 0x7E, 0x00])]
            assert got[0][3:] == bytes([d.isotp_padding]) * 5                    # padded to 8
        finally:
            bus.shutdown()
        counters = v.on_loop(lambda s: s.diag.server.counters)
        assert counters.nrc == {0x11: 1} and counters.positive >= 1


def test_malformed_isotp_frames_are_counted_and_the_server_still_answers(lcfg, plan, db):
    with LiveVehicle(lcfg, plan, db, values=OPEN) as v, v.client() as c:
        bus = can.Bus(**lcfg.can)
        try:
            rid = lcfg.diag.request_id
            for data in (bytes([0x21, 1, 2, 3, 4, 5, 6, 7]),        # consecutive frame out of the blue
                         bytes([0x10, 0x20, 0x22, 1, 2, 3, 4, 5]),  # first frame, then nothing
                         bytes([0xF0] + [0] * 7),                    # invalid PCI
                         bytes([0x30, 0, 0] + [0] * 5)):             # flow control nobody asked for
                bus.send(can.Message(arbitration_id=rid, is_extended_id=False, data=data))
            time.sleep(0.2)
        finally:
            bus.shutdown()
        wait_for(lambda: v.on_loop(lambda s: s.diag.endpoint.isotp_errors) >= 2, what="ISO-TP errors")
        assert c.tester_present().positive
        assert c.read_data_by_identifier([0x0100]).service_data.values[0x0100]["alpha"] == pytest.approx(1.0)


def test_tester_cli(lcfg, plan, db, capsys, tmp_path):
    state_path = tmp_path / "learned.json"
    with LiveVehicle(lcfg, plan, db, state_path=state_path) as v:
        time.sleep(0.3)
        v.silent.add("HCU_1")
        wait_for(lambda: v.on_loop(lambda s: s.diag.fault_memory.status[REQUEST] & 0x08), what="DTC")
        bus = f"{lcfg.can['interface']}:{lcfg.can['channel']}"
        assert cli.main(["diag", "--bus", bus, "read-dtc", "--mask", "0x08", "--snapshot"]) == 0
        out = capsys.readouterr().out
        assert "C29387 status 0x2f [testFailed, testFailedThisOperationCycle, pendingDTC, confirmedDTC" in out
        assert "snapshot 1 DID 0x0120: eng_speed_rpm=800" in out
        first = v.on_loop(lambda s: s.diag.fault_memory.records[REQUEST].first_s)
        assert f"occurrences 1, fault-free cycles 0, first {time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime(first))}" in out
        assert cli.main(["diag", "--bus", bus, "read", "alpha", "0x0104"]) == 0
        out = capsys.readouterr().out
        assert "0x0100 alpha: alpha=1" in out and "0x0104 engagement_count: engagements=0" in out
        # a wrong secret: the key is refused
        assert cli.main(["diag", "--bus", bus, "--secret", "00" * 16, "reset-adaptation"]) == 1
        err = capsys.readouterr().err
        assert "NRC 0x35" in err
        # the request lost, the fallback ramps the pressure down: open, the reset is done
        wait_for(lambda: clutch_open(v), what="clutch open")
        assert cli.main(["diag", "--bus", bus, "reset-adaptation"]) == 0
        assert "adaptation reset" in capsys.readouterr().out
        assert v.on_loop(lambda s: s.diag.restarts) == 1
        v.silent.clear()                                     # the request is back: the DTC passes
        wait_for(lambda: not v.on_loop(lambda s: s.diag.fault_memory.status[REQUEST] & 0x01), what="passed")
        assert cli.main(["diag", "--bus", bus, "clear-dtc"]) == 0
        assert "DTCs cleared (group FFFFFF)" in capsys.readouterr().out
        records = v.on_loop(lambda s: dict(s.diag.fault_memory.records))
        assert REQUEST not in records                        # (a late tick of a busy host may be)
    assert cli.main(["diag", "--bus", bus, "--timeout", "0.3", "read", "alpha"]) == 1   # nobody there
    assert "no response" in capsys.readouterr().err

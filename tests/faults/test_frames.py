"""Bad frames into the real receive path: dropped or kept as bus.md says, counted, flagged, never
an exception or a non-finite output; a second sender on clutchd's own IDs silences clutchd.

Property test (hypothesis): arbitrary frames (any ID, 11/29 bit, 0-64 bytes, remote,
error, echoes), E2E-valid frames with arbitrary raw signal values, and frames on
clutchd's own IDs go through ``Receiver.deliver`` (as python-can hands them over)
into a Service that ticks in between.
"""

from __future__ import annotations

import dataclasses
import math

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import fault_table as table
from fault_rig import CCU_1, CCU_2, PERIOD_S, STEADY, ccu_field, episode, run_service
from ecu_helpers import CLUTCHD_DBC, REPO, Ecu, ManualClock
from clutchd.bus.codec import EXTENDED_FLAG, load_database
from clutchd.bus.dbcmap import InputMap, InputsMapping, MappingConfig, compile_plan
from clutchd.bus.loopback import LoopbackBus
from clutchd.bus.parser import InputParser
from clutchd.core.types import INPUT_SIGNAL_NAMES, OUTPUT_SIGNAL_NAMES, CTRL_FALLBACK, CTRL_TORQUE
from clutchd.service import FAULT_FLAG_BUS, FAULT_FLAG_DATA, Service


def _direct_service(cfg, plan, channel):
    clock = ManualClock()
    bus = LoopbackBus(channel)
    return Service(cfg, plan, bus, clock, rx_mode="poll"), clock, bus


# -------------------------------------------------------------------- property test

def _float_plan():
    """clutchd's plan with eng_speed on an IEEE float signal (FLOATS.F32Le), for NaN/inf."""
    db, _ = load_database([str(CLUTCHD_DBC), str(REPO / "tests/bus/data/field_like.dbc")])
    mapping = MappingConfig(inputs=dataclasses.replace(
        InputsMapping(), eng_speed=InputMap("FLOATS.F32Le", required=True)))
    return compile_plan(db, mapping)


PLAN_FLOAT = _float_plan()
RX = [(f.key, f) for f in PLAN_FLOAT.rx_frames]
OWN_IDS = sorted(PLAN_FLOAT.tx_keys)


@st.composite
def _arbitrary(draw) -> can.Message:
    extended = draw(st.booleans())
    arbitration_id = draw(st.integers(0, 0x1FFFFFFF if extended else 0x7FF))
    return can.Message(arbitration_id=arbitration_id, is_extended_id=extended,
                       data=draw(st.binary(max_size=64)), is_remote_frame=draw(st.booleans()),
                       is_error_frame=draw(st.booleans()), is_rx=draw(st.booleans()),
                       is_fd=True, check=False)


@st.composite
def _mapped(draw) -> can.Message:
    """A frame of a mapped ID with any payload, E2E-protected with any counter (CRC valid)
    half of the time, any length some of the time."""
    key, frame = draw(st.sampled_from(RX))
    data = draw(st.binary(min_size=frame.codec.length, max_size=frame.codec.length))
    if frame.protection is not None and draw(st.booleans()):
        data = frame.protection.protect(data, draw(st.integers(0, 15)))
    if draw(st.integers(0, 9)) == 0:
        data = data[: draw(st.integers(0, len(data)))]
    return can.Message(arbitration_id=key & 0x1FFFFFFF, is_extended_id=bool(key & EXTENDED_FLAG),
                       data=data, check=False)


@st.composite
def _own(draw) -> can.Message:
    return can.Message(arbitration_id=draw(st.sampled_from(OWN_IDS)), is_extended_id=False,
                       data=draw(st.binary(max_size=8)), is_rx=draw(st.booleans()), check=False)


FRAMES = st.lists(st.one_of(_arbitrary(), _mapped(), _own()), max_size=40)


@pytest.fixture(scope="module")
def fuzz_target(cfg):
    service, clock, bus = _direct_service(cfg, PLAN_FLOAT, "faults-property")
    yield service, clock
    bus.shutdown()


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(batches=st.lists(FRAMES, min_size=1, max_size=5))
def test_any_frames_never_raise_and_never_give_a_non_finite_output(fuzz_target, cfg, batches):
    service, clock = fuzz_target
    gate = cfg.control.gate
    request_max = cfg.validity.request_torque_abs_max_nm
    for batch in batches:
        for msg in batch:
            service.receiver.deliver(msg)
        clock.t += PERIOD_S
        service.tick(clock.t, round(clock.t / PERIOD_S))
        out, inp = service.last_outputs, service.inputs
        assert service.parser.malformed == 0             # the catch-all never fired
        for name in INPUT_SIGNAL_NAMES:
            assert not math.isinf(getattr(inp, name)), name       # finite or NaN (missing)
        assert math.isnan(inp.clutch_torque_req_nm) or abs(inp.clutch_torque_req_nm) <= request_max
        for name in OUTPUT_SIGNAL_NAMES:
            assert math.isfinite(getattr(out, name)), name
        assert gate.p_min_bar <= out.target_pressure_bar <= gate.p_max_bar
        assert 0 <= out.fault_flags <= FAULT_FLAG_BUS | FAULT_FLAG_DATA
    packer = service.pipeline.packer.counters()
    assert all(v == 0 for k, v in packer.items() if k.endswith("non_finite"))
    assert service.status_line().startswith("ticks=")


# -------------------------------------------------------------------- each bad frame, counted

def test_each_kind_of_bad_frame_is_dropped_or_kept_as_bus_md_says_and_counted(cfg, plan, db):
    ecu = Ecu(db)
    ems = db.get_message_by_name("EMS_1").frame_id
    hcu = db.get_message_by_name("HCU_1").frame_id
    good_hcu = STEADY["HCU_1"]
    t_bad = 1.0

    def extra(t):
        if abs(t - t_bad) > 1e-9:
            return []
        # after this period's good frames: one of each kind
        return [
            can.Message(arbitration_id=ems, is_extended_id=False,
                        data=ecu.payload("EMS_1", STEADY["EMS_1"], counter=3, corrupt_crc=True)),
            can.Message(arbitration_id=ems, is_extended_id=False, data=bytes(7)),              # DLC 7
            can.Message(arbitration_id=0x7A5, is_extended_id=False, data=bytes(8)),           # unknown
            can.Message(arbitration_id=ems, is_extended_id=True, data=bytes(8)),              # 29-bit
            can.Message(arbitration_id=hcu, is_extended_id=False,                             # mode 3
                        data=ecu.payload("HCU_1", dict(good_hcu, ClutchModeReq=3), counter=9)),
        ]

    run = run_service(cfg, plan, db, 2.0, extra=extra)
    c = run.service.parser.counters()
    assert c["EMS_1.crc_error"] == 1 and c["EMS_1.wrong_dlc"] == 1
    assert c["unknown_id"] == 2                                # 0x7A5 and the 29-bit 0x100
    assert c["HCU_1.out_of_range"] == 1
    # the injected HCU_1's counter 9 is out of the restbus's sequence: a jump (kept), and so is
    # the next good one after it
    assert c["HCU_1.counter_jump"] >= 1
    # scattered bad frames do not invalidate a frame (leaky bucket): still torque control after
    after = [mode for t, mode, *_ in run.ticks if t_bad + 0.05 <= t <= 2.0]
    assert set(after) == {CTRL_TORQUE}
    # the mode request out of range was NaN for the tick that sampled it: fallback there only
    fb = [t for t, mode, *_ in run.ticks if mode == CTRL_FALLBACK and t > 0.5]
    assert len(fb) == 1 and t_bad <= fb[0] <= t_bad + 2 * PERIOD_S, fb
    back = next(t for t, mode, *_ in run.ticks if t > fb[0] and mode == CTRL_TORQUE)
    # FaultFlags bit 1 (input) on the bus after it
    assert any(t_bad <= t <= t_bad + 0.2 and int(ccu_field(db, m, "FaultFlags")) & FAULT_FLAG_DATA
               for t, m in run.restbus.received if m.arbitration_id == CCU_2)
    assert "rejected=3" in run.service.status_line()
    table.record("bad_frames", table.Row(
        "bad frames: CRC, DLC, unknown/29-bit ID, out-of-range value (one each)", 5, 5,
        f"{round((fb[0] - t_bad) / PERIOD_S)} (1 tick, the out-of-range mode request)",
        f"{round((back - fb[0]) / PERIOD_S)}",
        f"crc_error=1, wrong_dlc=1, unknown_id=2, out_of_range=1, counter_jump="
        f"{c['HCU_1.counter_jump']}; CCU_2.FaultFlags bit 1"))


# -------------------------------------------------------------------- two controllers on one bus

def test_another_sender_on_clutchds_ids_is_detected_reported_and_clutchd_stops_sending(cfg, plan, db):
    hold_s = cfg.supervision.foreign_sender_hold_s
    windows = [(1.0, 1.3), (4.0, 4.01), (7.0, 7.5)]     # the last frame is sent at end - period
    ecu = Ecu(db)

    def extra(t):
        if any(start - 1e-9 <= t < end - 1e-9 for start, end in windows):
            return [can.Message(arbitration_id=CCU_1, is_extended_id=False,
                                data=ecu.payload("CCU_1", {"TargetPistonPress": 9.0, "CtrlMode": 1}))]
        return []

    until_s = windows[-1][1] + hold_s + 1.5
    run = run_service(cfg, plan, db, until_s, extra=extra)
    svc = run.service
    n_foreign = sum(round((end - start) / PERIOD_S) for start, end in windows)
    assert svc.parser.foreign_sender == n_foreign
    assert svc.counters.foreign_episodes == len(windows)
    clutchd_ccu1 = sorted(m.timestamp for _, m in run.restbus.received if m.arbitration_id == CCU_1)
    silence, resumed, survived = [], [], 0
    for start, end in windows:
        last_foreign = end - PERIOD_S
        # clutchd's CCU_1 from the first foreign frame on (it stops at its next tick), and its
        # first after the hold
        silence.append(sum(start - 1e-9 <= s < start + 0.1 for s in clutchd_ccu1))
        after = min(s for s in clutchd_ccu1 if s > start + 0.1)
        resumed.append(round((after - (last_foreign + hold_s)) / PERIOD_S))
        # nothing sent by clutchd between the first foreign frame's tick and hold_s after the last
        quiet = [s for s in clutchd_ccu1 if start + PERIOD_S < s <= last_foreign + hold_s - 1e-9]
        ep = episode(run, start, last_foreign + hold_s, cfg.control.gate, 2, until_s)
        survived += not quiet and ep.survived
        assert not quiet, (start, quiet[:3])
        assert ep.survived, ep.why_not
    assert max(silence) <= 1 and max(resumed) <= 1, (silence, resumed)
    status = svc.status_line()
    assert f"other_sender={n_foreign}" in status
    # reported on the bus once clutchd sends again
    assert all(any(end + hold_s - 0.01 <= t <= end + hold_s + 0.2 and int(ccu_field(db, m, "FaultFlags"))
                   & FAULT_FLAG_BUS for t, m in run.restbus.received if m.arbitration_id == CCU_2)
               for _, end in windows)
    table.record("other_sender", table.Row(
        "another node sends on clutchd's IDs (CCU_1)", len(windows), survived,
        f"- (CCU_1 sent after the first foreign one: {table.ticks(silence)})",
        f"{table.ticks(resumed)} after the {hold_s:g} s hold",
        f"other_sender={n_foreign}, episodes={svc.counters.foreign_episodes}, "
        f"not_sent={svc.link.tx_suppressed}; CCU_2.FaultFlags bit 0"))


def test_own_echoes_are_not_another_sender(cfg, plan):
    """With receive_own_messages the driver marks echoes (is_rx False): not a foreign sender.
    The link's filters pass clutchd's own IDs, so that another sender is seen at all."""
    filters = InputParser(plan).filters(own_ids=True)
    assert {f["can_id"] for f in filters} == {0x100, 0x110, 0x120, 0x130, 0x140, 0x150, 0x200, 0x210, 0x220}
    channel = "faults-echo"
    bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=True)
    clock = ManualClock()
    service = Service(cfg, plan, bus, clock, rx_mode="poll")
    try:
        for k in range(1, 20):
            clock.t = k * PERIOD_S
            service.tick(clock.t, k)
        assert service.receiver.own_echo >= 2 * 18
        assert service.parser.foreign_sender == 0 and service.link.tx_suppressed == 0
    finally:
        bus.shutdown()

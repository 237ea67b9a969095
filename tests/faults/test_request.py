"""Plausibility of the hybrid controller's torque request: clamped to the configured range and
rise rate, counted, flagged, never a fallback for a request that can be clamped."""

from __future__ import annotations

import math

import can

import fault_table as table
from fault_rig import CCU_2, PERIOD_S, ccu_field, run_service
from ecu_helpers import Ecu
from clutchd.core.types import CTRL_TORQUE
from clutchd.service import FAULT_FLAG_DATA

# (from t, requested torque Nm): steps the restbus makes
PROFILE = ((0.0, 40.0), (1.0, 400.0), (2.0, 40.0), (3.0, 900.0), (4.0, -800.0), (5.0, 40.0))
UNTIL_S = 6.0


def _request(t: float) -> float:
    return next(v for t0, v in reversed(PROFILE) if t >= t0 - 1e-9)


def test_implausible_requests_are_clamped_counted_and_flagged(cfg, plan, db):
    v = cfg.validity
    ecu = Ecu(db)
    hcu = db.get_message_by_name("HCU_1").frame_id

    def extra(t):
        values = {"ClutchTorqueReq": _request(t), "ClutchModeReq": 1}
        return [can.Message(timestamp=t, arbitration_id=hcu, is_extended_id=False,
                            data=ecu.payload("HCU_1", values))]

    seen = []

    def script(t, restbus, service):
        restbus.silent.add("HCU_1")                       # its HCU_1 comes from extra()
        seen.append((t, service.inputs.clutch_torque_req_nm, service.last_outputs.ctrl_mode))

    run = run_service(cfg, plan, db, UNTIL_S, extra=extra, script=script)
    parser = run.service.parser
    valid = [(t, r, m) for t, r, m in seen if t > 0.2 and math.isfinite(r)]
    assert valid and all(m == CTRL_TORQUE for _, _, m in valid)       # clamped, not fallback
    assert max(abs(r) for _, r, _ in valid) <= v.request_torque_abs_max_nm
    step_nm = v.request_torque_rise_nm_s * PERIOD_S
    rises = [abs(b[1]) - abs(a[1]) for a, b in zip(valid, valid[1:])]
    assert max(rises) <= step_nm + 1e-9
    # the 40 -> 400 Nm step becomes a ramp of (400 - 40) / step ticks, then holds 400
    ramp = [r for t, r, _ in valid if 1.0 <= t < 2.0]
    n_ramp = math.ceil((400.0 - 40.0) / step_nm)
    assert abs(ramp[n_ramp + 2] - 400.0) < 1e-6 and ramp[n_ramp - 3] < 400.0
    # falling is not limited: back at 40 Nm at once
    assert any(abs(r - 40.0) < 1e-6 for t, r, _ in valid if 2.0 <= t < 2.03)
    # counted: every sample beyond the range (900 and -800 Nm for 1 s each), every limited rise
    ticks_beyond = sum(1 for t, _, _ in valid if 3.0 <= t < 5.0)
    assert abs(parser.request_abs - ticks_beyond) <= 2, (parser.request_abs, ticks_beyond)
    n_rate = n_ramp - 1 + math.ceil((500.0 - 40.0) / step_nm) - 1
    assert abs(parser.request_rate - n_rate) <= 2, (parser.request_rate, n_rate)
    # on the bus: CCU_2.FaultFlags bit 1 after each step up
    for t_step in (1.0, 3.0):
        assert any(t_step <= t <= t_step + 0.3 and int(ccu_field(db, m, "FaultFlags")) & FAULT_FLAG_DATA
                   for t, m in run.restbus.received if m.arbitration_id == CCU_2)
    assert f"clamped={parser.request_abs + parser.request_rate}" in run.service.status_line()
    table.record("request", table.Row(
        "implausible torque request: +360 Nm step, 900 Nm, -800 Nm", 3, 3,
        "- (clamped, stays in torque control)", "0 (falls at once)",
        f"request_rate={parser.request_rate}, request_abs={parser.request_abs}; CCU_2.FaultFlags bit 1"))

"""The engine side checked against the motor side (core/crosscheck.py)."""

from __future__ import annotations

import math

from clutchd.core.crosscheck import CrossCheck, CrossCheckParams
from clutchd.core.observer import ClutchTorqueObserver, ObserverParams

DT_S = 0.01
PARAMS = CrossCheckParams()


def check() -> CrossCheck:
    return CrossCheck(PARAMS, ClutchTorqueObserver(ObserverParams(), 0.18, DT_S).coeffs, DT_S)


def ramp_hold(seconds: float, peak_nm: float = 60.0):
    for k in range(round(seconds / DT_S)):
        yield min(k * DT_S / 1.5, 1.0) * peak_nm


def test_sides_that_agree_within_the_ecus_offset_never_hold_learning():
    cc = check()
    for torque in ramp_hold(30.0):
        # the engine side 3 Nm high (an ECU offset inside allowed_nm), the motor side exact
        assert not cc.step(torque + 3.0, torque, True)
    assert cc.episodes == 0 and not cc.disagree


def test_an_engine_torque_1_5_times_too_high_is_suspect_at_once_and_a_fault_after_confirm_s():
    cc = check()
    ticks_to_suspect = ticks_to_fault = None
    for k, torque in enumerate(ramp_hold(6.0)):
        held = cc.step(1.5 * (torque + 14.0) - 14.0, torque, True)   # c = 1.5 on a 14 Nm friction
        if held and ticks_to_suspect is None:
            ticks_to_suspect = k
        if cc.disagree and ticks_to_fault is None:
            ticks_to_fault = k
    assert ticks_to_suspect is not None and ticks_to_suspect * DT_S <= 0.5
    assert ticks_to_fault is not None
    assert (ticks_to_fault - ticks_to_suspect) * DT_S >= PARAMS.confirm_s - DT_S
    assert cc.episodes == 1


def test_the_fault_holds_while_unobservable_and_clears_after_clear_s_of_agreement():
    cc = check()
    for torque in ramp_hold(5.0):
        cc.step(1.5 * torque + 10.0, torque, True)
    assert cc.disagree
    for _ in range(10000):                    # in gear: nothing to compare, the fault stays
        assert cc.step(math.nan, 30.0, False)
    assert cc.disagree
    ticks = 0
    while cc.step(30.0, 30.0, True):          # l re-learned: the sides agree again
        ticks += 1
    assert abs(ticks * DT_S - PARAMS.clear_s) <= 1.0      # the low pass settles first
    assert cc.episodes == 1


def test_disabled_never_holds():
    cc = CrossCheck(CrossCheckParams(enabled=False), ClutchTorqueObserver(ObserverParams(), 0.18, DT_S).coeffs, DT_S)
    assert not any(cc.step(3.0 * t, t, True) for t in ramp_hold(10.0))

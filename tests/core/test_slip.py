"""Slip-engagement detection (W14-W16): thresholds, hold-off, counter, direction."""

import math

import pytest

from clutchd.core.slip import SlipDetector, SlipParams

DT = 0.01
P = SlipParams()
# a tick well inside every condition
GOOD = dict(p_t_bar=2.0, slip_rad_s=50.0, t_ec_hat_nm=30.0, estimate_ok=True)


def step(det: SlipDetector, **overrides) -> bool:
    args = dict(GOOD, **overrides)
    return det.step(args["p_t_bar"], args["slip_rad_s"], args["t_ec_hat_nm"], args["estimate_ok"])


def test_defaults_are_consistent():
    assert P.c1_bar < P.c2_bar


@pytest.mark.parametrize("field, value", [("c1_bar", 9.5), ("c1_bar", 9.0)])
def test_rejects_c1_not_below_c2(field, value):
    with pytest.raises(ValueError):
        SlipParams(**{field: value})


@pytest.mark.parametrize("overrides", [
    dict(p_t_bar=P.c1_bar), dict(p_t_bar=P.c1_bar - 0.01),           # W14 lower, inclusive bound fails
    dict(p_t_bar=P.c2_bar), dict(p_t_bar=P.c2_bar + 0.01),           # W14 upper
    dict(slip_rad_s=P.c3_rad_s), dict(slip_rad_s=-P.c3_rad_s),      # W15
    dict(t_ec_hat_nm=P.c4_nm),                                       # W16
    dict(estimate_ok=False),
    dict(p_t_bar=math.nan), dict(slip_rad_s=math.nan), dict(t_ec_hat_nm=math.nan),
])
def test_no_engagement_starts_at_or_beyond_each_threshold(overrides):
    det = SlipDetector(P, DT)
    assert not step(det, **overrides)
    assert not det.engaged and det.count == 0


@pytest.mark.parametrize("overrides", [
    dict(p_t_bar=P.c1_bar + 0.01), dict(p_t_bar=P.c2_bar - 0.01),
    dict(slip_rad_s=P.c3_rad_s + 0.01), dict(slip_rad_s=-P.c3_rad_s - 0.01, t_ec_hat_nm=-(P.c4_nm + 0.01)),
    dict(t_ec_hat_nm=P.c4_nm + 0.01),
])
def test_engagement_starts_just_inside_each_threshold(overrides):
    det = SlipDetector(P, DT)
    assert step(det, **overrides)
    assert det.engaged and det.started and det.count == 1


def test_torque_sign_follows_the_slip_direction():
    det = SlipDetector(P, DT)
    # motor faster than engine: the clutch drags the engine up, T_ec_hat < 0
    assert step(det, slip_rad_s=-40.0, t_ec_hat_nm=-25.0)
    assert det.direction == -1 and det.torque_nm == 25.0
    # positive T_ec_hat against a negative slip is no transmitted torque
    det2 = SlipDetector(P, DT)
    assert not step(det2, slip_rad_s=-40.0, t_ec_hat_nm=25.0)


def test_hold_off_joins_a_short_gap_into_one_engagement():
    det = SlipDetector(P, DT)
    hold_ticks = round(P.hold_off_s / DT)
    for _ in range(20):
        step(det)
    for _ in range(hold_ticks):      # torque noise dips below c4 for the whole hold-off
        step(det, t_ec_hat_nm=P.c4_nm - 1.0)
        assert det.engaged and not det.ended
    for _ in range(20):
        step(det)
    assert det.count == 1


def test_a_gap_longer_than_the_hold_off_ends_the_engagement_and_counts_the_next():
    det = SlipDetector(P, DT)
    hold_ticks = round(P.hold_off_s / DT)
    for _ in range(20):
        step(det)
    ended_at = None
    for k in range(hold_ticks + 5):
        step(det, p_t_bar=0.0)
        if det.ended:
            ended_at = k
    assert ended_at == hold_ticks      # the tick after the hold-off ran out
    assert not det.engaged
    step(det)
    assert det.started and det.count == 2


def test_data_inside_an_engagement_does_not_need_w16_but_needs_w14_w15():
    det = SlipDetector(P, DT)
    step(det)
    # below c4 (noise) inside the engagement: still data, unbiased by the threshold
    assert step(det, t_ec_hat_nm=P.c4_nm - 3.0)
    # W14 and W15 still apply per tick
    assert not step(det, p_t_bar=P.c1_bar)
    assert not step(det, slip_rad_s=1.0)
    assert not step(det, estimate_ok=False)
    assert det.engaged


def test_a_direction_change_ends_one_engagement_and_starts_another():
    det = SlipDetector(P, DT)
    step(det)
    step(det, slip_rad_s=-50.0, t_ec_hat_nm=-30.0)
    assert det.ended and det.started and det.count == 2 and det.direction == -1


def test_counter_starts_from_the_restored_value():
    det = SlipDetector(P, DT, count=41)
    step(det)
    assert det.count == 42

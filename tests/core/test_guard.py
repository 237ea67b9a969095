"""The outcome guard (core/guard.py): learning held where the learned map predicts the estimate
worse than the nominal map, the map pulled back, learning resumed once it is no worse."""

from __future__ import annotations

import math

import pytest

from clutch_synth import PROFILE_A, PROFILE_B, Pipeline, run_engagements, true_shape_nm
from clutchd.core.guard import OutcomeGuard, OutcomeGuardParams
from clutchd.core.tptm import TptmParams

TRUTH = (1.1, 0.1)
N_WRONG, N_RIGHT = 10, 20      # engagements with the engine map 1.5x off, then with it right
WRONG_C = 1.5
TORQUE_NOISE_NM = 2.0


def _engagements(enabled: bool):
    """TRUTH's clutch; the estimate 1.5x the truth for N_WRONG engagements (a wrong engine map
    the adapters fit), then right (l re-learned): the map learned from the first is 1.5x off."""
    pipe = Pipeline.build(TptmParams(guard=OutcomeGuardParams(enabled=enabled)))
    guard = pipe.adaptation.guard
    held = []
    n = N_WRONG + N_RIGHT
    results = run_engagements(pipe, [TRUTH] * n, [PROFILE_A if k % 2 else PROFILE_B for k in range(n)], seed=3,
                              torque_noise_nm=TORQUE_NOISE_NM, torque_factors=[WRONG_C] * N_WRONG + [1.0] * N_RIGHT,
                              on_engagement=lambda k: held.append(guard.held))
    return results, held, guard


@pytest.fixture(scope="module")
def guarded():
    return _engagements(True)


def test_a_map_fitted_to_a_consistently_wrong_estimate_is_not_seen(guarded):
    """The blind spot (module doc): the map learned from the 1.5x estimate fits it."""
    results, held, _ = guarded
    assert not any(held[:N_WRONG])
    assert results[N_WRONG - 1].independent[0] > 1.4 * TRUTH[0]


def test_a_changed_estimate_holds_learning_and_pulls_the_map_back_to_nominal(guarded):
    results, held, guard = guarded
    pull = OutcomeGuardParams().pull_per_engagement
    first = held.index(True)
    assert N_WRONG <= first <= N_WRONG + 1 and guard.episodes == 1
    # an engagement that starts and ends held learns nothing: only the pull moves the map,
    # alpha - 1 and beta by (1 - pull) each
    for k in range(first + 1, len(held)):
        if not (held[k - 1] and held[k]):
            continue
        for method in ("independent", "rls"):
            (a0, b0), (a1, b1) = getattr(results[k - 1], method), getattr(results[k], method)
            assert a1 - 1.0 == pytest.approx((1.0 - pull) * (a0 - 1.0), abs=1e-12)
            assert b1 == pytest.approx((1.0 - pull) * b0, abs=1e-12)
    # released once no worse; then learning converges on the truth as from a first start
    assert held[-1] is False and sum(held) <= 6
    for method in ("independent", "rls"):
        alpha, beta = getattr(results[-1], method)
        assert abs(alpha / TRUTH[0] - 1.0) <= 0.02 and abs(beta - TRUTH[1]) <= 0.03, (method, alpha, beta)


PRESSURES_BAR = [1.5 + 0.25 * k for k in range(11)]     # the engagements' pressures, 1.5-4 bar


def map_error_nm(alpha: float, beta: float) -> float:
    """RMS over PRESSURES_BAR of alpha f(p - beta) against the true map (f the rig's own table,
    which is also the nominal map's shape)."""
    a, b = TRUTH
    return math.sqrt(sum((alpha * true_shape_nm(p - beta) - a * true_shape_nm(p - b)) ** 2
                         for p in PRESSURES_BAR) / len(PRESSURES_BAR))


def test_after_the_change_the_guard_is_worse_than_the_nominal_map_for_fewer_engagements(guarded):
    """Against the truth: engagements after the change whose learned map errs more than the
    nominal map (which the guard pulls towards), with the guard and with learning alone. Measured:
    2 / 2 (independent / RLS) with the guard, 4 / 5 alone; the learned map's error at the end
    is below the nominal map's either way."""
    on, _, _ = guarded
    off, held_off, guard_off = _engagements(False)
    assert not any(held_off) and guard_off.episodes == 0
    nominal = map_error_nm(1.0, 0.0)
    for method in ("independent", "rls"):
        worse_on = [k + 1 for k in range(N_WRONG, len(on)) if map_error_nm(*getattr(on[k], method)) > nominal]
        worse_off = [k + 1 for k in range(N_WRONG, len(off)) if map_error_nm(*getattr(off[k], method)) > nominal]
        print(f"\n{method}: worse than the nominal map ({nominal:.2f} Nm) after engagements {worse_on} with the "
              f"guard, {worse_off} alone")
        assert len(worse_on) < len(worse_off)
        assert max(worse_on) <= N_WRONG + 3
        assert map_error_nm(*getattr(on[-1], method)) < 0.5 * nominal


def _engagement(guard: OutcomeGuard, n: int, learned_err_nm: float, nominal_err_nm: float) -> bool:
    for _ in range(n):
        guard.sample(0.0, learned_err_nm, nominal_err_nm)
    return guard.end_engagement()


def test_margin_ring_and_sample_count():
    p = OutcomeGuardParams(engagements=2, margin_nm=1.0, min_samples=10)
    g = OutcomeGuard(p)
    assert not _engagement(g, 50, 2.9, 2.0)                 # worse by less than the margin
    assert _engagement(g, 50, 5.0, 2.0)                     # rms over the two: sqrt((2.9^2+5^2)/2) = 4.09
    assert g.rms_learned_nm == pytest.approx(math.sqrt((2.9 ** 2 + 5.0 ** 2) / 2))
    assert _engagement(g, 5, 0.0, 9.0)                      # too few samples: not compared, still held
    assert not _engagement(g, 50, 1.0, 2.0) or g.rms_learned_nm > g.rms_nominal_nm + 1.0
    assert not _engagement(g, 50, 1.0, 2.0)                 # the ring has forgotten the bad one
    assert g.episodes == 1
    never = OutcomeGuard(OutcomeGuardParams(enabled=False))
    assert not _engagement(never, 50, 50.0, 0.0) and never.episodes == 0

"""After a reset of the adaptation the tracking is that of a first start.

Closed loop on the virtual vehicle (hil.closed_loop, simulated clock, idle-slip-short: 5 slip
engagements in 45 s). clutchd starts with the learned values of another clutch pack (the old
part's: alpha 1.4, beta -0.3 bar); a tester resets the adaptation over UDS (extended session,
SecurityAccess, RoutineControl 0x0201: the whole server path, without ISO-TP) while the clutch
is open before the first engagement. Every engagement's tracking is then as in a run that
started from nominal values, and the old part's values would have tracked worse."""

from __future__ import annotations

from dataclasses import replace

import pytest

from clutchd import hil, metrics
from clutchd.core.learned import LearnedState
from clutchd.diag.uds import security_key
from clutchd.sim.scenario import load_scenario

RESET_AT_S = 0.5


def _tracking(result) -> list[float]:
    a = metrics.align(result)
    return [metrics.tracking_rms_nm(a, range(n, n + 1)) for n in range(1, metrics.engagements(a) + 1)]


def _reset_over_uds(service, replies: list) -> None:
    done = []

    def hook(t, inp, out):
        if done or t < RESET_AT_S or not service.diag.clutch_open():
            return
        done.append(t)
        shell = service.diag
        replies.append(shell.handle(bytes.fromhex("1003")))
        seed = shell.handle(bytes.fromhex("2701"))[2:]
        replies.append(shell.handle(bytes.fromhex("2702") + security_key(service.cfg.diag.secret, seed)))
        replies.append(shell.handle(bytes.fromhex("31010201")))

    service.tick_hooks.append(hook)


def test_after_a_reset_the_tracking_is_that_of_a_first_start(cfg):
    scenario = load_scenario("idle-slip-short")
    old_part = replace(LearnedState.nominal(cfg.control), alpha=1.4, rls_x=(1.4, -0.3), beta_bar=-0.3,
                       lambda_bar=LearnedState.nominal(cfg.control).lambda_bar - 0.3)
    assert old_part.problem(cfg.control) is None
    fresh = _tracking(hil.closed_loop(scenario, cfg))
    stale = _tracking(hil.closed_loop(scenario, cfg, learned=old_part))
    replies: list = []
    reset = hil.closed_loop(scenario, cfg, learned=old_part, on_service=lambda s: _reset_over_uds(s, replies))
    after = _tracking(reset)
    print(f"\ntracking RMS per engagement (Nm): nominal start {[round(x, 2) for x in fresh]}; "
          f"old part's values {[round(x, 2) for x in stale]}; old values, reset at {RESET_AT_S} s "
          f"{[round(x, 2) for x in after]}")
    assert [r.hex(" ") for r in replies] == ["50 03 00 32 01 f4", "67 02", "71 01 02 01 00"]
    assert reset.service.diag.restarts == 1
    assert len(fresh) == len(after) == len(stale) == 5
    assert after == pytest.approx(fresh, rel=0.05, abs=0.1)      # as after a first start
    assert stale[0] > fresh[0] + 1.0                             # the old part's values hurt

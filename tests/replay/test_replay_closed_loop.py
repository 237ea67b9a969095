"""Replay of a closed-loop recording (clutchd against the virtual vehicle) reproduces it tick for tick."""

from __future__ import annotations

import numpy as np
import pytest

from clutchd import config as config_mod
from clutchd import hil, replay
from clutchd.sim.scenario import load_scenario

RUN_S = 20.0          # two slip engagements of idle-slip-short
CCU_1 = 0x200


def test_replay_of_a_closed_loop_recording_reproduces_the_run_tick_for_tick():
    frames: list[tuple[float, int, bytes]] = []
    run = hil.closed_loop(load_scenario("idle-slip-short"), duration_s=RUN_S,
                          record=lambda t_s, key, data: frames.append((t_s, key, bytes(data))))
    live = run.ticks
    replayed = []

    def on_tick(t_s, inp, out):
        replayed.append((out.est_clutch_torque_nm, out.target_pressure_bar, out.ctrl_mode, out.slip_engaged, out.engagement_count, out.slope_gain,
                         out.parallel_shift_bar, out.torque_constant))

    # the run learned from its own command, CCU_1 carries it rounded to 0.01 bar: --own-command;
    # the ticks on the run's own instants (a frame stamped at a tick's instant is seen by the
    # next tick, live and in the replay)
    _, summary = replay.replay_frames(sorted(frames, key=lambda f: f[0]), config_mod.load(),
                                      on_tick=on_tick, tick_origin_s=live.t_s[0], log_command=False)
    expected = list(zip(live.est_clutch_torque_nm, live.target_pressure_bar, live.ctrl_mode, live.slip_engaged, live.engagement_count, live.slope_gain,
                        live.parallel_shift_bar, live.torque_constant))
    n = len(replayed)
    assert n >= RUN_S / 0.01 - 2 and n <= len(expected)
    # same core, same inputs: equal to the last bits but for the float rounding of the times
    # (tick instants t0 + k dt live, integer microseconds in the replay) the extrapolation of
    # the speeds to the tick multiplies: below 1e-9 relative
    assert len(replayed) == n
    for k, (got, want) in enumerate(zip(replayed, expected)):
        assert got == pytest.approx(want, rel=1e-9, abs=1e-9), (k, got, want)
    assert summary["engagements"] >= 2
    learned = run.learned.to_dict()
    assert summary["learned_final"].keys() == learned.keys()
    for key, value in learned.items():
        got = summary["learned_final"][key]
        if isinstance(value, str):
            assert got == value, key
        else:
            assert np.allclose(got, value, rtol=1e-9, atol=1e-12), key
    # with the log's CCU_1 as the applied pressure the adapters see the rounded command: close, not equal
    _, open_loop = replay.replay_frames(sorted(frames, key=lambda f: f[0]), config_mod.load(),
                                        tick_origin_s=live.t_s[0])
    assert open_loop["applied_pressure_frames"] == sum(1 for f in frames if f[1] == CCU_1)
    assert abs(open_loop["learned_final"]["alpha"] - run.learned.alpha) < 0.01

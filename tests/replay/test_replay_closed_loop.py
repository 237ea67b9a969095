"""Replay of a closed-loop recording (clutchd against the virtual vehicle) reproduces it tick for tick."""

from __future__ import annotations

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
    # on the simulated clock a frame stamped at a tick's instant reaches the daemon one tick later
    _, summary = replay.replay_frames(sorted(frames, key=lambda f: f[0]), config_mod.load(),
                                      on_tick=on_tick, tick_origin_s=live.t_s[0] - 1e-6, log_command=False)
    expected = list(zip(live.est_clutch_torque_nm, live.target_pressure_bar, live.ctrl_mode, live.slip_engaged, live.engagement_count, live.slope_gain,
                        live.parallel_shift_bar, live.torque_constant))
    n = len(replayed)
    assert n >= RUN_S / 0.01 - 2 and n <= len(expected)
    assert replayed == expected[:n]
    assert summary["engagements"] >= 2 and summary["learned_final"] == run.learned.to_dict()
    # with the log's CCU_1 as the applied pressure the adapters see the rounded command: close, not equal
    _, open_loop = replay.replay_frames(sorted(frames, key=lambda f: f[0]), config_mod.load(),
                                        tick_origin_s=live.t_s[0] - 1e-6)
    assert open_loop["applied_pressure_frames"] == sum(1 for f in frames if f[1] == CCU_1)
    assert abs(open_loop["learned_final"]["alpha"] - run.learned.alpha) < 0.01

"""clutchd with can-utils on a real vcan0: candump records it, canplayer plays to it.

(a) ``candump -l`` records a live clutchd + vehicle session and ``clutchd replay`` reads it.
(b) ``canplayer`` plays a vehicle log onto vcan0 while ``clutchd run`` listens, and what clutchd
    sends (recorded by candump) matches ``clutchd replay`` of the same log.
"""

import csv
import json
import math
import subprocess

import can
import numpy as np
import pytest
from clutchd.bus.parser import ValidityParams

import vcan_hil

pytestmark = pytest.mark.vcan

REPLAY_TIMEOUT_S = 120.0
PERIOD_S = 0.01
# Rows clutchd replay must produce: a tick per 10 ms of the log, bar the first and last tick.
ROWS_MIN_FRACTION = 0.99
# after the vehicle's first frames the daemon's inputs are all fresh within a few ticks
FRESH_AFTER_S = 0.1
# A value is known exactly at the ticks where its frame (EMS_1 for the estimate, CCU_1 for the
# applied pressure) is fresh in the log: the last one before the tick at most the timeout
# (validity.timeout_periods x its cycle) old. Ticks within a period of that edge are not judged.
EDGE_MARGIN_S = PERIOD_S
# How often a stall of the loaded VM (vehicle or clutchd) may leave a frame stale: 0-1.6 % of the
# vehicle's ticks seen; a share above this means the session did not test much.
FRESH_MIN_FRACTION = 0.9


def replay(log, out_dir):
    """``clutchd replay LOG --out DIR`` -> (its CSV as {column: [str, ...]}, the log time of t = 0)."""
    done = subprocess.run(vcan_hil.clutchd_argv("replay", log, "--out", out_dir), capture_output=True,
                          text=True, timeout=REPLAY_TIMEOUT_S)
    assert done.returncode == 0, done.stderr
    (path,) = out_dir.glob("*.csv")
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    summary = json.loads(path.with_suffix(".summary.json").read_text())
    return {name: [row[name] for row in rows] for name in rows[0]}, summary["log_start_s"]


def numbers(column):
    """A CSV column as floats, empty fields (unknown values) as NaN."""
    return np.array([float(v) if v else math.nan for v in column])


def freshness(stamps, t, timeout_s):
    """(surely fresh, surely stale) masks over ticks ``t``: the age of the last frame stamped
    before each tick (a frame at a tick's instant is the next tick's) against ``timeout_s``."""
    idx = np.searchsorted(stamps, t, side="left") - 1
    age = np.where(idx >= 0, t - stamps[np.maximum(idx, 0)], np.inf)
    return age <= timeout_s - EDGE_MARGIN_S, age > timeout_s + EDGE_MARGIN_S


def assert_known_where_fresh(name, values, stamps, t, vehicle, frame, unknown_where_stale):
    """``values`` known at every tick of the vehicle where ``frame``'s log stamps are fresh (and
    unknown where they are stale if ``unknown_where_stale``)."""
    message = vcan_hil.database().get_message_by_name(frame)
    timeout_s = ValidityParams().timeout_periods * message.cycle_time / 1000.0
    fresh, stale = freshness(stamps, t, timeout_s)
    fresh, stale = fresh & vehicle, stale & vehicle
    known = np.isfinite(values)
    print(f"{name}: {frame} fresh in {fresh.sum()} of {vehicle.sum()} vehicle ticks, stale in "
          f"{stale.sum()}; known in {known[fresh].mean():.2%} of the fresh, {known[stale].mean() if stale.any() else 0:.2%} of the stale")
    assert fresh.sum() >= FRESH_MIN_FRACTION * vehicle.sum()
    assert known[fresh].all(), f"{name} unknown at fresh ticks t = {t[fresh & ~known][:5]}"
    assert not (unknown_where_stale and known[stale].any()), f"{name} known at stale ticks t = {t[stale & known][:5]}"


def test_clutchd_replay_reads_a_candump_log_of_a_live_session(hil_baseline, tmp_path):
    log = hil_baseline.candump_log
    frames = vcan_hil.read_log(log)
    span_s = max(s[-1] for s, _ in frames.values()) - min(s[0] for s, _ in frames.values())
    table, t0_s = replay(log, tmp_path)

    est = numbers(table["est_clutch_torque"])
    applied = numbers(table["applied_pressure"])
    slipping = numbers(table["slip_engaged"]) == 1
    print(f"\ncandump log: {sum(len(d) for _, d in frames.values())} frames over {span_s:.1f} s; "
          f"replay: {len(est)} rows, estimate known in {np.isfinite(est).mean():.1%}, "
          f"{slipping.sum()} rows in slip")
    assert len(est) >= ROWS_MIN_FRACTION * span_s / PERIOD_S
    # every value written is a finite number: empty means unknown, never nan or inf
    for name, column in table.items():
        assert all(math.isfinite(float(v)) for v in column if v), name
    # while the vehicle ran the estimate is known, but where EMS_1 is stale (a stall of the
    # vehicle longer than the frame timeout), and slip engagements were seen
    t_log = numbers(table["t"]) + t0_s
    ems_s = frames[vcan_hil.INPUT_IDS[0]][0]
    vehicle = (t_log > ems_s[0] + FRESH_AFTER_S) & (t_log < ems_s[-1])
    assert_known_where_fresh("estimate", est, ems_s, t_log, vehicle, "EMS_1",
                             unknown_where_stale=True)
    assert slipping.any()
    # the live clutchd's CCU_1 is in the log: its target pressure is the applied one (where it is
    # stale, replay's own command is: the vehicle then acts on the last one it received)
    ccu1_s = frames[vcan_hil.database().get_message_by_name("CCU_1").frame_id][0]
    assert_known_where_fresh("applied pressure", applied, ccu1_s, t_log, vehicle, "CCU_1",
                             unknown_where_stale=False)


# canplayer session: the first 3 engagements of the vehicle's record (4 s lead + 3 x 8 s)
PLAY_S = 28.0
# Live clutchd vs clutchd replay of the played log. Both start from nominal and learn from
# clutchd's own command (the played log has no CCU_1), so they compute the same estimates, but
# on different timing: the replay ticks every 10 ms on the log's timeline and sees each frame at
# its logged time; live, each frame arrives when canplayer sends it (in the VM up to ~90 ms off
# the log's timeline, p99 printed) and clutchd's late or skipped ticks (4-14 % in the VM) step
# its observer (W8-W13) fewer times, which it catches up over tens of ms. So each live estimate
# must lie within the replay's estimates over +-TIMING_S of its instant, widened by
# VALUE_MARGIN_NM (CCU_2 carries 0.1 Nm; the observer's catching up after a skip): on the
# ramps that allows a time shift, in the holds (flat for 3 s) it pins the value.
TIMING_S = 0.15
VALUE_MARGIN_NM = 0.5
# Share of the live ticks in slip that must be inside: the ticks right after a stall of the VM
# longer than TIMING_S (up to ~0.3 s, a few per session) are not.
INSIDE_MIN = 0.97


def test_canplayer_playback_gives_the_estimates_of_clutchd_replay(hil_baseline, tmp_path):
    # the vehicle's frames only: the recorded clutchd's would collide with the live one's IDs
    vehicle = [m for m in can.CanutilsLogReader(str(hil_baseline.record))
               if m.arbitration_id not in vcan_hil.CLUTCHD_IDS]
    played = tmp_path / "played.log"
    with open(played, "w") as out:
        out.writelines(vcan_hil.candump_log_line(m.timestamp, vcan_hil.CHANNEL, m)
                       for m in vehicle if m.timestamp - vehicle[0].timestamp <= PLAY_S)

    procs = vcan_hil.Processes()
    try:
        dump = vcan_hil.start_candump(procs, tmp_path)
        clutchd = vcan_hil.start_clutchd(procs, tmp_path)
        player = procs.start(["canplayer", "-I", str(played), f"{vcan_hil.CHANNEL}={vcan_hil.CHANNEL}"])
        assert player.wait(timeout=PLAY_S + vcan_hil.SIM_TIMEOUT_S) == 0
        stderr = vcan_hil.stop_clutchd(procs, clutchd, tmp_path)
        session_log = vcan_hil.stop_candump(procs, dump, tmp_path)
    finally:
        procs.close()
    table, t0_s = replay(played, tmp_path / "replay")

    # the log's clock onto the live one, from the played EMS_1 frames, one to one
    ems = vcan_hil.INPUT_IDS[0]
    logged = vcan_hil.read_log(played, (ems,))[ems]
    live = vcan_hil.read_log(session_log, (ems, vcan_hil.CCU_2_ID))
    assert live[ems][1] == logged[1], "canplayer did not put the log's EMS_1 frames on vcan0"
    delays_s = live[ems][0] - logged[0]
    offset_s = float(np.median(delays_s))
    pacing_ms = float(np.percentile(np.abs(delays_s - offset_s), 99)) * 1e3

    # replay ticks on the live clock; the live ticks (CCU_2 as candump stamped them) in slip
    t_replay = numbers(table["t"]) + t0_s + offset_s
    est_replay = numbers(table["est_clutch_torque"])
    slip_replay = numbers(table["slip_engaged"]) == 1
    t_live, data = live[vcan_hil.CCU_2_ID]
    est_live = vcan_hil.decode(vcan_hil.database(), vcan_hil.CCU_2_ID, data, "EstClutchTorque")
    row = np.clip(np.searchsorted(t_replay, t_live, side="right") - 1, 0, len(t_replay) - 1)
    in_slip = slip_replay[row] & np.isfinite(est_replay[row])
    inside = []
    for t, est in zip(t_live[in_slip], est_live[in_slip]):
        near = est_replay[np.searchsorted(t_replay, t - TIMING_S):np.searchsorted(t_replay, t + TIMING_S, side="right")]
        near = near[np.isfinite(near)]
        inside.append(near.min() - VALUE_MARGIN_NM <= est <= near.max() + VALUE_MARGIN_NM)
    diff = est_live[in_slip] - est_replay[row[in_slip]]
    ticks, skipped, _, _ = vcan_hil.status(stderr)
    print(f"\ncanplayer {PLAY_S:.0f} s: pacing p99 {pacing_ms:.1f} ms; live clutchd {ticks} ticks, {skipped} skipped; "
          f"{len(inside)} live ticks in slip: {np.mean(inside):.2%} within +-{TIMING_S * 1e3:.0f} ms / "
          f"+-{VALUE_MARGIN_NM} Nm of the replay (bound {INSIDE_MIN:.0%}); "
          f"same-instant difference RMS {np.sqrt(np.mean(diff ** 2)):.2f} Nm, max {np.abs(diff).max():.2f} Nm")
    assert len(inside) > 0
    assert np.mean(inside) >= INSIDE_MIN

"""``clutchd replay``: timeline, open loop, formats, history, missing inputs, interruption."""

from __future__ import annotations

import gzip
import io
import json
import math
import multiprocessing
import os
import signal
import sys

import cantools
import pytest

from replay_helpers import convert, read_csv, run_cli
from logsynth import DBC, INPUT_FRAMES, synth_log
from clutchd import config as config_mod
from clutchd import logio, replay
from clutchd.core.learned import LearnedState


def summary_of(out_dir, name):
    return json.loads((out_dir / f"{name}.summary.json").read_text())


def test_two_replays_give_byte_identical_csvs(tmp_path, can0_log):
    for run in ("a", "b"):
        assert run_cli(can0_log, "--out", tmp_path / run) == 0
    first = (tmp_path / "a" / "can0.csv").read_bytes()
    assert first == (tmp_path / "b" / "can0.csv").read_bytes()
    assert first.count(b"\n") == 801          # header + one row per 10 ms tick over 8 s


def test_candump_asc_blf_and_gzip_give_the_same_csv(tmp_path, two_channel_log):
    logs = [two_channel_log, convert(two_channel_log, tmp_path / "x.asc"),
            convert(two_channel_log, tmp_path / "x.blf")]
    packed = tmp_path / "y.log.gz"
    packed.write_bytes(gzip.compress(two_channel_log.read_bytes()))
    logs.append(packed)
    assert run_cli(*logs, "--channel", "can0", "--independent", "--out", tmp_path / "out") == 0
    names = replay.out_names([str(p) for p in logs])
    csvs = [(tmp_path / "out" / f"{n}.csv").read_bytes() for n in names]
    assert len(set(names)) == 4 and all(c == csvs[0] for c in csvs[1:])
    assert csvs[0].count(b"\n") == 801


def test_the_channel_option_selects_one_bus_of_a_multi_channel_log(tmp_path, two_channel_log, can0_log):
    assert run_cli(two_channel_log, "--channel", "can0", "--out", tmp_path) == 0
    assert run_cli(can0_log, "--out", tmp_path) == 0
    assert (tmp_path / "two-channel.csv").read_bytes() == (tmp_path / "can0.csv").read_bytes()
    s = summary_of(tmp_path, "two-channel")
    assert s["log"]["other_channel"] == 5600 and s["counters"] == {}    # no E2E error from can1's noise


def ccu1_pressures(path):
    """TargetPistonPress of every CCU_1 frame of a candump log, decoded by cantools itself."""
    db = cantools.database.load_file(str(DBC))
    out = []
    for line in path.read_text().splitlines():
        stamp, _, frame = line.split()
        frame_id, _, data = frame.partition("#")
        if int(frame_id, 16) == 0x200:
            value = db.decode_message(0x200, bytes.fromhex(data))["TargetPistonPress"]
            out.append((float(stamp[1:-1]), value))
    return out


def test_open_loop_learns_from_the_logs_target_pressure(tmp_path):
    # every frame stamped exactly at a tick: inputs at a tick are seen by it, a CCU_1 command
    # stamped at a tick acted after it, so tick k sees the command of tick k-1
    log = tmp_path / "aligned.log"
    synth_log(log, 8.0, offsets_us={name: 0 for name in INPUT_FRAMES + ("CCU_1",)})
    assert run_cli(log, "--out", tmp_path) == 0
    rows = read_csv(tmp_path / "aligned.csv")
    commands = ccu1_pressures(log)
    assert len(rows) == len(commands) == 800
    assert float(rows[0]["applied_pressure"]) == float(rows[0]["target_pressure"])  # nothing before
    for k in range(1, len(rows)):
        assert float(rows[k]["applied_pressure"]) == pytest.approx(commands[k - 1][1], abs=1e-9)
    own = [float(r["target_pressure"]) for r in rows]
    applied = [float(r["applied_pressure"]) for r in rows]
    assert max(abs(a - b) for a, b in zip(own, applied)) > 0.1     # clutchd's own command beside it
    assert summary_of(tmp_path, "aligned")["applied_pressure_source"] == "log (CCU_1)"


def test_without_ccu1_clutchds_own_command_is_applied(tmp_path, no_ccu1_log):
    assert run_cli(no_ccu1_log, "--out", tmp_path) == 0
    rows = read_csv(tmp_path / "no-ccu1.csv")
    assert all(r["applied_pressure"] == r["target_pressure"] for r in rows)
    assert summary_of(tmp_path, "no-ccu1")["applied_pressure_source"] == "clutchd's own command"


def without_motor_config(tmp_path):
    path = tmp_path / "no-motor.yaml"
    path.write_text("mapping:\n  allow_unmapped: true\n  inputs:\n"
                    "    mot_speed: {signal: '', required: false}\n    mot_torque: {signal: ''}\n")
    return path


def test_missing_inputs_are_empty_never_nan_and_said_once(tmp_path, capsys):
    log = tmp_path / "no-eca.log"      # ECA_1 (piston position, pressure, oil temperature) absent
    synth_log(log, 4.0, frames=tuple(f for f in INPUT_FRAMES if f != "ECA_1"))
    assert run_cli(log, "--config", without_motor_config(tmp_path), "--out", tmp_path) == 0
    err = capsys.readouterr().err
    text = (tmp_path / "no-eca.csv").read_text()
    assert "nan" not in text.lower() and "inf" not in text.lower()
    rows = read_csv(tmp_path / "no-eca.csv")
    for column in ("mot_speed", "mot_torque", "piston_pos", "piston_press", "oil_temp", "slip_engaged"):
        assert all(r[column] == "" for r in rows), column
    assert all(r["est_clutch_torque"] != "" for r in rows[5:])     # the observer needs no motor
    assert err.count("inputs not mapped") == 1 and "mot_speed" in err and "slip_engaged" in err
    s = summary_of(tmp_path, "no-eca")
    assert s["missing_inputs"]["never_received"] == ["piston_pos", "piston_press", "oil_temp"]
    assert s["missing_inputs"]["outputs_left_empty"] == ["slip_engaged"]


def test_logs_are_one_vehicle_history_unless_independent(tmp_path, can0_log, no_ccu1_log):
    assert run_cli(can0_log, no_ccu1_log, "--out", tmp_path / "h", "--save-state", tmp_path / "s.json") == 0
    first, second = summary_of(tmp_path / "h", "can0"), summary_of(tmp_path / "h", "no-ccu1")
    nominal = LearnedState.nominal(config_mod.load().control).to_dict()
    assert first["learned_start"] == nominal and first["engagements"] > 0
    assert first["learned_final"] != nominal
    assert second["learned_start"] == first["learned_final"]
    assert json.loads((tmp_path / "s.json").read_text()) == second["learned_final"]
    # the second log of the history == that log alone, started from the first one's values
    (tmp_path / "a.json").write_text(json.dumps(first["learned_final"]))
    assert run_cli(no_ccu1_log, "--state", tmp_path / "a.json", "--out", tmp_path / "alone") == 0
    assert (tmp_path / "alone" / "no-ccu1.csv").read_bytes() == (tmp_path / "h" / "no-ccu1.csv").read_bytes()
    # --independent: each from the same start, in parallel processes
    assert run_cli(can0_log, no_ccu1_log, "--independent", "--out", tmp_path / "i") == 0
    assert summary_of(tmp_path / "i", "no-ccu1")["learned_start"] == nominal
    assert (tmp_path / "i" / "can0.csv").read_bytes() == (tmp_path / "h" / "can0.csv").read_bytes()


def test_a_rejected_state_file_means_nominal_values_and_one_line(tmp_path, can0_log, capsys):
    state = tmp_path / "bad.json"
    state.write_text('{"version": 1, "alpha": "x"}')
    assert run_cli(can0_log, "--state", state, "--out", tmp_path) == 0
    assert "starting from nominal" in capsys.readouterr().err
    assert state.exists()                        # replay only reads the file


def frames_of(path):
    frames, _ = logio.iter_frames(path, None, "can0")
    return frames


def test_a_corrupt_timestamp_is_dropped_and_a_real_gap_skips_its_ticks(can0_log):
    cfg = config_mod.load()
    clean = frames_of(can0_log)
    _, base = replay.replay_frames(clean, cfg)
    bad = list(clean)
    bad[0] = (bad[0][0] + 1e6, *bad[0][1:])            # the very first frame
    bad[3000] = (bad[3000][0] + 8e9, *bad[3000][1:])   # a digit flipped in the middle
    bad[-1] = (bad[-1][0] + 1e5, *bad[-1][1:])         # and the last one
    _, s = replay.replay_frames(bad, cfg)
    assert s["bad_timestamps"]["count"] == 3 and s["gaps"]["count"] == 0
    assert abs(s["ticks"] - base["ticks"]) <= 1
    # a 3 s hole in the log, longer than --max-gap: its ticks are skipped, not run on stale data
    t0 = clean[0][0]
    holed = [f for f in clean if not 2.0 <= f[0] - t0 < 5.0]
    _, s = replay.replay_frames(holed, cfg, max_gap_s=1.0)
    assert s["gaps"]["count"] == 1 and s["bad_timestamps"]["count"] == 0
    assert s["ticks"] == pytest.approx(base["ticks"] - 300, abs=2)
    gap_from, gap_to = s["gaps"]["list"][0]
    assert gap_from == pytest.approx(2.0, abs=0.011) and gap_to == pytest.approx(5.0, abs=0.011)


def test_replay_frames_is_the_same_code_path_as_the_command(tmp_path, can0_log):
    assert run_cli(can0_log, "--out", tmp_path) == 0
    seen = []
    replayer, s = replay.replay_frames(frames_of(can0_log), config_mod.load(), csv_path=tmp_path / "api.csv",
                                       on_tick=lambda t, inp, out: seen.append(t))
    assert (tmp_path / "api.csv").read_bytes() == (tmp_path / "can0.csv").read_bytes()
    assert len(seen) == s["ticks"] == 800 and seen[1] - seen[0] == pytest.approx(0.01)
    # a fixed tick origin (a recording's first tick) puts the ticks there
    origin = frames_of(can0_log)[0][0] - 0.004
    _, s = replay.replay_frames(frames_of(can0_log), config_mod.load(), tick_origin_s=origin)
    assert s["log_start_s"] == origin and s["ticks"] == 800


def test_ctrl_c_keeps_what_was_written(tmp_path, can0_log, monkeypatch):
    real = logio.read_log

    def interrupted(*args, **kwargs):
        for batch in real(*args, **kwargs):
            yield batch[: len(batch) // 2]
            raise KeyboardInterrupt

    monkeypatch.setattr(logio, "read_log", interrupted)
    assert run_cli(can0_log, "--out", tmp_path) == replay.EXIT_INTERRUPTED
    s = summary_of(tmp_path, "can0")
    rows = read_csv(tmp_path / "can0.csv")
    assert s["interrupted"] and 300 < len(rows) == s["ticks"] < 800


def test_progress_bar_only_on_a_terminal(tmp_path, can0_log, capsys):
    assert run_cli(can0_log, "--out", tmp_path) == 0
    assert "\r" not in capsys.readouterr().err          # pytest's stderr is not a TTY
    stream = io.StringIO()
    bar = replay.Progress("x.log", True, stream)
    bar.update(50, 100, 12.0)
    bar.close()
    assert stream.getvalue().startswith("\rx.log [###############...............]  50%")


def test_plot_without_matplotlib_is_a_one_line_hint(tmp_path, can0_log, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    assert run_cli(can0_log, "--plot", "--out", tmp_path) == 0
    err = capsys.readouterr().err
    assert err.count("matplotlib") == 1 and "pip install" in err
    assert (tmp_path / "can0.csv").exists() and not (tmp_path / "can0.png").exists()


def test_plot_writes_a_png(tmp_path, can0_log):
    pytest.importorskip("matplotlib")
    assert run_cli(can0_log, "--plot", "--out", tmp_path) == 0
    assert (tmp_path / "can0.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_help_states_the_open_loop_semantics(capsys):
    with pytest.raises(SystemExit):
        run_cli("--help")
    text = capsys.readouterr().out
    assert "Open loop" in text and "CCU_1" in text and "--independent" in text


def test_usage_errors_exit_2(tmp_path, can0_log, capsys):
    assert run_cli(can0_log, can0_log, "--independent", "--save-state", tmp_path / "s.json") == 2
    bad = tmp_path / "bad.yaml"
    bad.write_text("mapping:\n  inputs:\n    eng_speed: {signal: EMS_1.NoSuchSignal}\n")
    assert run_cli(can0_log, "--config", bad) == 2
    assert "mapping.inputs.eng_speed" in capsys.readouterr().err


def test_a_file_that_is_not_a_log_is_reported_and_the_others_replayed(tmp_path, can0_log, capsys):
    junk = tmp_path / "junk.log"
    junk.write_bytes(bytes(range(256)) * 10)
    assert run_cli(junk, can0_log, "--out", tmp_path) == replay.EXIT_RUNTIME
    out = capsys.readouterr().out
    assert "junk.log: not replayed: not a CAN log" in out and (tmp_path / "can0.csv").exists()
    assert math.isfinite(summary_of(tmp_path, "can0")["duration_s"])


@pytest.fixture(scope="module")
def long_log(synth_dir):
    """90 s of can0 and can1: two batches and more of the frontend process's ticks, with
    EMS_1 silent for 3 s (an invalid span) and a flipped payload digit every 997 lines."""
    path = synth_dir / "long.log"
    synth_log(path, 90.0, noise_channel=True)
    lines = path.read_bytes().splitlines(keepends=True)
    t0 = float(lines[0][1:lines[0].index(b")")])
    kept = []
    for n, line in enumerate(lines):
        if 20.0 <= float(line[1:line.index(b")")]) - t0 < 23.0 and b" can0 100#" in line:
            continue
        if n % 997 == 0:
            line = line[:-2] + (b"0" if line[-2:-1] != b"0" else b"1") + b"\n"
        kept.append(line)
    path.write_bytes(b"".join(kept))
    return path


def _replay_long(log, out_dir, name, helpers):
    cfg = config_mod.load()
    plan, _ = config_mod.compile(cfg)
    return replay.replay_log(log, cfg, plan, None, replay.Options(out_dir=out_dir, channel="can0", helpers=helpers),
                             name)


def test_the_frontend_process_gives_the_same_csv_summary_and_learned_values(tmp_path, long_log):
    inline, staged = (_replay_long(long_log, tmp_path, name, name) for name in ("never", "always"))
    assert (tmp_path / "never.csv").read_bytes() == (tmp_path / "always.csv").read_bytes()
    assert staged.summary["helper_processes"] and not inline.summary["helper_processes"]
    own = {"wall_s", "speed_x_real_time", "helper_processes", "csv"}
    a, b = ({k: v for k, v in r.summary.items() if k not in own} for r in (inline, staged))
    assert a == b and inline.learned == staged.learned
    # what was compared: ticks of several batches, an invalid span, bad CRCs counted
    assert a["ticks"] > 2 * replay.TICKS_PER_BATCH
    assert a["invalid_spans"]["measurements"]["count"] >= 1
    assert a["counters"]["EMS_1.crc_error"] > 0


def test_ctrl_c_with_the_frontend_process_stops_after_a_whole_batch(tmp_path, long_log, monkeypatch):
    _replay_long(long_log, tmp_path, "full", "never")
    real = replay.Replayer.control_batch

    def then_ctrl_c(self, ticks):
        real(self, ticks)
        os.kill(os.getpid(), signal.SIGINT)

    monkeypatch.setattr(replay.Replayer, "control_batch", then_ctrl_c)
    cut = _replay_long(long_log, tmp_path, "cut", "always")
    rows = (tmp_path / "cut.csv").read_bytes()
    n_rows = rows.count(b"\n") - 1
    assert cut.interrupted and cut.summary["interrupted"]
    assert replay.TICKS_PER_BATCH <= n_rows == cut.summary["ticks"] < 9000
    assert (tmp_path / "full.csv").read_bytes().startswith(rows)      # the same ticks, cut at a row
    assert multiprocessing.active_children() == []


def test_helpers_only_for_a_long_log_with_a_core_to_spare(tmp_path, monkeypatch):
    long_log = tmp_path / "long.log"
    with open(long_log, "wb") as f:
        f.truncate(replay.PARALLEL_MIN_BYTES)
    short_log = tmp_path / "short.log"
    short_log.write_bytes(b"(1.0) can0 100#00\n")
    for idle, long_ok in ((2.0, True), (1.0, False), (None, None)):
        monkeypatch.setattr(replay.stages, "idle_cores", lambda idle=idle: idle)
        assert replay.use_helpers(short_log) is False
        if long_ok is not None:
            assert replay.use_helpers(long_log) is long_ok
    # measured where /proc/stat exists: a number of CPUs, each idle at most all the time
    monkeypatch.undo()
    free = replay.idle_cores(0.05)
    assert free is None or 0.0 <= free <= (os.cpu_count() or 1)


def test_the_adapters_learn_from_the_applied_pressure(tmp_path, can0_log, no_ccu1_log):
    # the same inputs, with and without the log's CCU_1: only the p_t the adapters see differs
    assert run_cli(can0_log, "--out", tmp_path / "a") == 0
    assert run_cli(no_ccu1_log, "--out", tmp_path / "b") == 0
    with_ccu1, without = summary_of(tmp_path / "a", "can0"), summary_of(tmp_path / "b", "no-ccu1")
    assert with_ccu1["engagements"] > 0 and without["engagements"] > 0
    assert with_ccu1["learned_final"]["rls_x"] != without["learned_final"]["rls_x"]


def test_a_stale_logged_command_teaches_nothing(tmp_path, can0_log):
    """Once the log has carried CCU_1, a span without it is a command that did not reach the
    clutch (the actuator on its timeout): nothing is learned there nor for the hold-off after,
    as live when clutchd's sends fail; the same ticks with CCU_1 present are learned from."""
    cfg = config_mod.load()
    ccu1 = b" %03X#" % cantools.database.load_file(str(DBC)).get_message_by_name("CCU_1").frame_id
    lines = can0_log.read_bytes().splitlines(keepends=True)
    t0 = float(lines[0][1:18])
    cut_s = (5.0, 6.0)              # inside the synthetic log's slip phase (3-8 s)
    gapped = tmp_path / "gapped.log"
    gapped.write_bytes(b"".join(line for line in lines
                                if not (ccu1 in line and cut_s[0] <= float(line[1:18]) - t0 < cut_s[1])))
    assert run_cli(can0_log, "--out", tmp_path / "a") == 0
    assert run_cli(gapped, "--out", tmp_path / "b") == 0
    full, cut = read_csv(tmp_path / "a" / "can0.csv"), read_csv(tmp_path / "b" / "gapped.csv")
    # from the first tick CCU_1 is stale to the end of the hold-off after it is back
    stale_from = cut_s[0] + cfg.validity.timeout_periods * cfg.loop.period_s - 1e-6
    quiet_to = cut_s[1] + cfg.control.tptm.command_holdoff_s
    window = [k for k, row in enumerate(full) if stale_from <= float(row["t"]) <= quiet_to]
    assert window and any(full[k]["adapt_active"] == "1" for k in window)
    assert all(cut[k]["adapt_active"] == "0" for k in window)
    # learned from before the gap; after it not again in this engagement (none began from a
    # released clutch since: Controller)
    assert any(row["adapt_active"] == "1" for row in cut if float(row["t"]) < cut_s[0])
    assert all(row["adapt_active"] == "0" for row in cut if float(row["t"]) > stale_from)

"""Learned values and config files: kill -9 at random instants never leaves an unloadable file;
a bad file means nominal values, one log line, the file kept aside; files writable by others
are refused (or warned about, as configured)."""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import random
import signal
import time
from pathlib import Path

import pytest

import fault_table as table
from clutchd import config as config_mod
from clutchd import persist
from clutchd.core.learned import LearnedState
from clutchd.service import load_learned

KILLS = 200


def _states(params, n):
    """n distinct, valid learned states (alpha and l walk inside their bounds)."""
    nominal = LearnedState.nominal(params)
    t, net = params.tptm, params.netorque
    out = []
    for i in range(n):
        f = (i % 97) / 97.0
        out.append(dataclasses.replace(
            nominal, alpha=t.alpha_min + f * (t.alpha_max - t.alpha_min), rls_x=(1.0, 0.0),
            l_hat=net.l_min + f * (net.l_max - net.l_min), engagements=i).to_dict())
    return out


def _saver(path: Path, states) -> None:
    """Child: save in a tight loop until killed."""
    i = 0
    while True:
        persist.save_atomic(path, states[i % len(states)])
        i += 1


def test_kill_9_at_200_random_instants_always_leaves_a_loadable_file(tmp_path, cfg):
    path = tmp_path / "learned.json"
    states = _states(cfg.control, 50)
    persist.save_atomic(path, states[0])
    rng = random.Random(8)
    loaded, torn, temps_seen = 0, 0, 0
    for _ in range(KILLS):
        pid = os.fork()
        if pid == 0:                                  # the child never returns into pytest
            try:
                _saver(path, states)
            finally:
                os._exit(1)
        time.sleep(rng.uniform(0.0, 0.02))
        os.kill(pid, signal.SIGKILL)
        _, status = os.waitpid(pid, 0)
        assert os.WIFSIGNALED(status) and os.WTERMSIG(status) == signal.SIGKILL
        temps_seen += len(list(tmp_path.glob(".learned.json.*.tmp")))
        state, reason = load_learned(cfg, path)       # also clears a killed save's temp file
        if state is not None and reason is None and state.to_dict() in states:
            loaded += 1
        else:
            torn += 1
        assert not list(tmp_path.glob(".learned.json.*.tmp"))
        assert not list(tmp_path.glob("learned.json.bad-*")), reason
    assert loaded == KILLS, (loaded, torn)
    assert temps_seen > 0          # some kills did land inside a save (between temp and rename)
    table.record("kill9_save", table.Row(
        "kill -9 while saving the learned values (random instants)", KILLS, loaded,
        "-", "0 (next start loads it)",
        f"{temps_seen} temp files of killed saves removed at start-up; 0 unloadable"))


def _bad_files(cfg):
    good = LearnedState.nominal(cfg.control).to_dict()
    text = json.dumps(good)
    return {
        "truncated": text[: len(text) // 2],
        "empty": "",
        "not JSON": "\x00\xff garbage",
        "a JSON list": "[1, 2, 3]",
        "NaN literal": text.replace('"alpha": 1.0', '"alpha": NaN'),
        "deep nesting": "[" * 100_000 + "]" * 100_000,
        "huge integer": text.replace('"alpha": 1.0', '"alpha": 1' + "0" * 400),
        "wrong version": json.dumps(dict(good, version=99)),
        "other config": json.dumps(dict(good, config_key="0123456789abcdef")),
        "out of bounds": json.dumps(dict(good, alpha=1e6)),
        "missing key": json.dumps({k: v for k, v in good.items() if k != "l_hat"}),
        "wrong type": json.dumps(dict(good, rls_p="identity")),
        "oversized": json.dumps(dict(good, pad="x" * (persist.MAX_STATE_BYTES + 10))),
    }


def test_bad_state_files_fall_back_to_nominal_with_one_line_and_are_kept_aside(tmp_path, cfg):
    rows = 0
    for name, content in _bad_files(cfg).items():
        d = tmp_path / name.replace(" ", "_")
        d.mkdir()
        path = d / "learned.json"
        path.write_text(content)
        state, reason = load_learned(cfg, path)
        assert state is None, name
        assert reason and "\n" not in reason and str(path) in reason, (name, reason)
        kept = list(d.glob("learned.json.bad-*"))
        assert len(kept) == 1 and f"kept as {kept[0]}" in reason, (name, reason)
        assert kept[0].read_text() == content               # kept as it was, for inspection
        assert not path.exists()
        rows += 1
    table.record("bad_state_file", table.Row(
        "bad learned-values file: truncated, empty, not JSON, NaN, nesting, huge int, version, "
        "config key, out of bounds, missing key, wrong type, oversized", rows, rows, "-",
        "0 (nominal values at start)", "one log line each; file kept as NAME.bad-<UTC time>"))


def test_quarantine_never_overwrites_and_keeps_at_most_max_kept(tmp_path):
    path = tmp_path / "learned.json"
    kept = []
    for i in range(persist.MAX_KEPT + 3):
        path.write_text(f"bad {i}")
        kept.append(persist.quarantine(path))
    assert all(k is not None for k in kept)
    # all in the same second (names -1, -2, ...): none overwritten, only the oldest pruned
    left = sorted(tmp_path.glob("learned.json.bad-*"))
    assert len(left) == persist.MAX_KEPT
    assert sorted(p.read_text() for p in left) == sorted(f"bad {i}" for i in range(3, persist.MAX_KEPT + 3))


def test_run_logs_one_line_for_a_wrong_version_file(tmp_path, cfg):
    """The daemon itself (subprocess): one warning line, nominal start, the file kept aside."""
    import subprocess
    import sys

    state = tmp_path / "learned.json"
    state.write_text(json.dumps(dict(LearnedState.nominal(cfg.control).to_dict(), version=7)))
    out = subprocess.run([sys.executable, "-m", "clutchd", "run", "--state", str(state),
                          "--bus", "virtual:persist-version", "--duration", "0.3"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    lines = [line for line in out.stderr.splitlines() if "learned values" in line]
    assert len(lines) == 1 and "version 7" in lines[0] and "starting from nominal" in lines[0], lines
    assert len(list(tmp_path.glob("learned.json.bad-*"))) == 1


@pytest.mark.parametrize("what", ["state", "config", "dbc"])
def test_files_writable_by_others_are_refused_or_warned(tmp_path, cfg, what, caplog):
    state = tmp_path / "learned.json"
    persist.save_atomic(state, LearnedState.nominal(cfg.control).to_dict())
    dbc = tmp_path / "clutchd.dbc"
    dbc.write_bytes(Path(config_mod.resolve_dbc_paths(cfg)[0]).read_bytes())
    conf = tmp_path / "clutchd.yaml"
    conf.write_text("dbc:\n  files: [clutchd.dbc]\n")
    os.chmod({"state": state, "config": conf, "dbc": dbc}[what], 0o646)
    loaded = config_mod.load(conf)
    with pytest.raises(PermissionError, match="writable by others"):
        load_learned(loaded, state)
    section = "state" if what == "state" else "supervision"
    key = "writable_by_others" if what == "state" else "config_writable_by_others"
    conf.write_text(conf.read_text() + f"{section}:\n  {key}: warn\n")
    warned = config_mod.load(conf)
    caplog.set_level(logging.WARNING)
    restored, reason = load_learned(warned, state)
    assert restored is not None
    warning = reason if what == "state" else " ".join(r.getMessage() for r in caplog.records)
    assert "writable by others" in warning

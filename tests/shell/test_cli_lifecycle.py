"""The installed command, its lifecycle under SIGTERM, and the systemd unit."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from clutchd import config as config_mod
from clutchd.core.learned import LearnedState
from notify_rig import NotifySocket

REPO = Path(__file__).resolve().parents[2]
CLUTCHD = shutil.which("clutchd", path=str(Path(sys.executable).parent)) or shutil.which("clutchd")


def test_entry_point_help_and_version():
    assert CLUTCHD, "the clutchd console script is not installed beside this Python"
    out = subprocess.run([CLUTCHD, "--help"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0
    for sub in ("run", "check-config", "demo", "sim", "replay"):
        assert sub in out.stdout
    ver = subprocess.run([sys.executable, "-m", "clutchd", "--version"], capture_output=True, text=True,
                         timeout=60)
    assert ver.returncode == 0 and ver.stdout.startswith("clutchd ")


def test_check_config_on_the_shipped_file_via_the_entry_point():
    out = subprocess.run([CLUTCHD, "check-config", str(REPO / "config" / "clutchd.yaml")],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "period_s: 0.01" in out.stdout


def test_bad_usage_exits_2():
    out = subprocess.run([CLUTCHD, "run", "--bus", "nocolon"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert "INTERFACE:CHANNEL" in out.stderr


def test_sigterm_saves_a_valid_learned_values_file_and_exits_0(tmp_path):
    state = tmp_path / "learned.json"
    sock = NotifySocket(tmp_path / "notify")
    proc = subprocess.Popen([CLUTCHD, "run", "--state", str(state), "--bus", "virtual:sigterm-test"],
                            env=dict(os.environ, NOTIFY_SOCKET=sock.path),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        # running (its signal handlers in place), however slow the machine is to start it
        assert sock.wait_for("STATUS=ticks=", 30.0), "no status line"
        assert proc.poll() is None, proc.stderr.read()
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
        sock.close()
    assert proc.returncode == 0, err
    data = json.loads(state.read_text())
    _, reason = LearnedState.from_dict(data, config_mod.Config().control)
    assert reason is None, reason
    assert not list(tmp_path.glob(".learned.json.*.tmp")), "a temporary file was left behind"
    assert "ticks=" in err  # the final status line


def test_corrupt_state_file_is_kept_aside_and_run_starts_from_nominal(tmp_path):
    state = tmp_path / "learned.json"
    state.write_text('{"version": 1, "alpha": ')  # truncated
    out = subprocess.run([CLUTCHD, "run", "--state", str(state), "--bus", "virtual:corrupt-test",
                          "--duration", "0.5"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "starting from nominal" in out.stderr
    kept = list(tmp_path.glob("learned.json.bad-*"))
    assert len(kept) == 1 and kept[0].read_text() == '{"version": 1, "alpha": '
    # the run saved a fresh, valid file in its place
    assert LearnedState.from_dict(json.loads(state.read_text()), config_mod.Config().control)[1] is None


def test_world_writable_state_file_is_refused(tmp_path):
    state = tmp_path / "learned.json"
    state.write_text("{}")
    os.chmod(state, 0o666)
    out = subprocess.run([CLUTCHD, "run", "--state", str(state), "--bus", "virtual:perm-test",
                          "--duration", "0.2"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert "writable by others" in out.stderr


def _systemd_analyze() -> str | None:
    return shutil.which("systemd-analyze")


@pytest.mark.skipif(_systemd_analyze() is None, reason="systemd-analyze not installed (.ci/run installs systemd)")
def test_systemd_unit_verifies(tmp_path):
    unit = (REPO / "systemd" / "clutchd.service").read_text()
    # verify needs the ExecStart binary to exist: point it at this install's clutchd
    unit = unit.replace("/usr/local/bin/clutchd", CLUTCHD)
    path = tmp_path / "clutchd.service"
    path.write_text(unit)
    out = subprocess.run([_systemd_analyze(), "verify", str(path)], capture_output=True, text=True,
                         timeout=120)
    problems = [line for line in (out.stdout + out.stderr).splitlines()
                if "clutchd.service" in line]
    assert out.returncode == 0 and not problems, out.stdout + out.stderr


def test_systemd_unit_hardening_is_present():
    unit = (REPO / "systemd" / "clutchd.service").read_text()
    for line in ("Type=notify", "WatchdogSec=", "Restart=on-failure", "DynamicUser=yes",
                 "StateDirectory=clutchd", "ConfigurationDirectory=clutchd", "NoNewPrivileges=yes",
                 "ProtectSystem=strict", "ProtectHome=yes", "PrivateTmp=yes",
                 "RestrictAddressFamilies=AF_CAN AF_UNIX AF_NETLINK", "MemoryDenyWriteExecute=yes"):
        assert line in unit, line
    assert "\nCapabilityBoundingSet=\n" in unit
    net = (REPO / "systemd" / "80-can0.network").read_text()
    assert "BitRate=" in net and "RestartSec=" in net
    assert "Kind=vcan" in (REPO / "systemd" / "80-vcan0.netdev").read_text()

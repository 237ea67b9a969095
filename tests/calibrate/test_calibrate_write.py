"""How ``clutchd calibrate`` writes its outputs: an overlay that does not load never reaches
calibration.yaml, the check is against the base the user runs with (the embedded default without
--config), and both files are written whole or not at all. The identification is stubbed (fast)."""

from __future__ import annotations

import os
from pathlib import Path
from types import SimpleNamespace

import pytest
import yaml

from clutchd import cli
from clutchd import config as config_mod
from clutchd.calibrate import cli as cal_cli
from clutchd.calibrate import report
from clutchd.calibrate.identify import Calibration
from clutchd.configload import ConfigError


@pytest.fixture
def stubbed(monkeypatch, tmp_path):
    """calibrate on a stub log and a stub identification whose overlay is ``state['tree']``;
    ``state['loads']``: every path list ``config.load`` was called with."""
    state = {"tree": {"loop": {"period_s": 0.01}}, "loads": []}
    monkeypatch.setattr(cal_cli, "read_log", lambda path, cfg, plan, channel: SimpleNamespace(
        format="candump", duration_s=1.0))
    monkeypatch.setattr(cal_cli, "identify", lambda logs, cfg, channel=None: Calibration([]))
    monkeypatch.setattr(report, "overlay", lambda estimates: state["tree"])
    real_load = config_mod.load

    def spy(path=None):
        state["loads"].append(None if path is None else [str(p) for p in config_mod.paths_of(path)])
        return real_load(path)

    monkeypatch.setattr(config_mod, "load", spy)
    log = tmp_path / "x.log"
    log.write_text("")
    state["log"] = str(log)
    return state


def _leftovers(out: Path) -> list[str]:
    return sorted(p.name for p in out.iterdir() if p.name not in ("calibration.yaml", "calibration.md"))


def test_without_config_the_overlay_is_checked_on_the_embedded_default(stubbed, tmp_path):
    out = tmp_path / "cal"
    assert cli.main(["calibrate", stubbed["log"], "--out", str(out)]) == 0
    check = stubbed["loads"][-1]
    assert check[0] == str(config_mod.default_config_path()) and len(check) == 2
    assert yaml.safe_load((out / "calibration.yaml").read_text()) == {"loop": {"period_s": 0.01}}
    assert (out / "calibration.md").read_text().startswith("# Calibration")
    assert _leftovers(out) == []


def test_with_config_the_overlay_is_checked_on_the_given_files(stubbed, tmp_path):
    base = tmp_path / "vehicle.yaml"
    base.write_text("loop:\n  period_s: 0.02\n")
    out = tmp_path / "cal"
    assert cli.main(["calibrate", stubbed["log"], "--config", str(base), "--out", str(out)]) == 0
    assert stubbed["loads"][-1][0] == str(base) and len(stubbed["loads"][-1]) == 2


def test_an_overlay_that_does_not_load_is_not_left_under_its_name(stubbed, tmp_path, capsys):
    out = tmp_path / "cal"
    out.mkdir()
    previous = "# an earlier, good calibration\nloop:\n  period_s: 0.01\n"
    (out / "calibration.yaml").write_text(previous)
    stubbed["tree"] = {"loop": {"period_s": 99.0}}         # out of range: does not load
    assert cli.main(["calibrate", stubbed["log"], "--out", str(out)]) == 1
    assert (out / "calibration.yaml").read_text() == previous   # untouched
    assert _leftovers(out) == [] and not (out / "calibration.md").exists()
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(out / "calibration.yaml") in err[0] and "loop.period_s" in err[0]
    assert ".tmp" not in err[0]


def test_write_overlay_and_write_atomic(tmp_path):
    target = tmp_path / "calibration.yaml"
    with pytest.raises(ConfigError) as err:
        cal_cli.write_overlay(target, "loop:\n  nope: 1\n", [config_mod.default_config_path()])
    assert err.value.source == str(target) and not list(tmp_path.iterdir())
    cal_cli.write_overlay(target, "loop:\n  period_s: 0.02\n", [config_mod.default_config_path()])
    assert config_mod.load([config_mod.default_config_path(), target]).loop.period_s == 0.02
    umask = os.umask(0)
    os.umask(umask)
    assert target.stat().st_mode & 0o777 == 0o666 & ~umask     # as a plain write would create it
    md = tmp_path / "calibration.md"
    md.write_text("old")

    with pytest.raises(TypeError):
        cal_cli.write_atomic(md, 42)              # a failed write: the old file stays whole
    assert md.read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == [
        "calibration.md", "calibration.yaml"]
    cal_cli.write_atomic(md, "new")
    assert md.read_text() == "new"

"""Several --config files: merged in order, later keys win, validated after the merge, errors name file and line."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from clutchd import cli
from clutchd import config as config_mod

REPO = Path(__file__).resolve().parents[2]


def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def test_later_file_wins_and_sections_merge_key_by_key(tmp_path):
    a = write(tmp_path / "a.yaml", "loop:\n  period_s: 0.02\n  ccu3_every: 5\ncontrol:\n  tptm:\n    alpha_max: 3.0\n")
    b = write(tmp_path / "b.yaml", "loop:\n  period_s: 0.01\ncontrol:\n  tptm:\n    drag_nm_s_rad: 0.01\n")
    cfg = config_mod.load([a, b])
    assert cfg.loop.period_s == 0.01          # b wins
    assert cfg.loop.ccu3_every == 5           # a's other key kept
    assert cfg.control.tptm.alpha_max == 3.0
    assert cfg.control.tptm.drag_nm_s_rad == 0.01
    assert cfg.sources == (str(a), str(b)) and cfg.source == str(b)
    # one file behaves as before
    assert config_mod.load(a).loop.period_s == 0.02


def test_a_cross_field_rule_is_checked_after_the_merge(tmp_path):
    # alone, a breaks reopen_backoff_min_s <= reopen_backoff_max_s (default max 2.0); b mends it
    a = write(tmp_path / "a.yaml", "supervision:\n  reopen_backoff_min_s: 5.0\n")
    b = write(tmp_path / "b.yaml", "supervision:\n  reopen_backoff_max_s: 10.0\n")
    with pytest.raises(config_mod.ConfigError):
        config_mod.load(a)
    cfg = config_mod.load([a, b])
    assert (cfg.supervision.reopen_backoff_min_s, cfg.supervision.reopen_backoff_max_s) == (5.0, 10.0)


@pytest.mark.parametrize("bad, key, line", [
    ("control:\n  tptm:\n    alpha_max: 30.0\n", "control.tptm.alpha_max", 3),
    ("\n\nloop:\n  period: 0.01\n", "loop.period", 4),
    ("loop:\n  period_s: fast\n", "loop.period_s", 2),
])
def test_an_error_names_the_file_and_line_of_the_offending_key(tmp_path, capsys, bad, key, line):
    good = write(tmp_path / "vehicle.yaml", "loop:\n  period_s: 0.01\ncontrol:\n  tptm:\n    alpha_max: 3.0\n")
    overlay = write(tmp_path / "calibration.yaml", bad)
    with pytest.raises(config_mod.ConfigError) as err:
        config_mod.load([good, overlay])
    assert str(err.value).startswith(f"{overlay}:{line}:") and key in str(err.value)
    # the same through the commands, one line, exit 2
    for argv in (["check-config", str(good), str(overlay)],
                 ["check-config", "--config", str(good), "--config", str(overlay)]):
        assert cli.main(argv) == 2
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1 and f"{overlay}:{line}:" in lines[0], lines


def test_the_first_file_is_named_when_its_key_is_the_one_that_is_wrong(tmp_path):
    a = write(tmp_path / "a.yaml", "loop:\n  rx_mode: sometimes\n")
    b = write(tmp_path / "b.yaml", "loop:\n  period_s: 0.01\n")
    with pytest.raises(config_mod.ConfigError, match=rf"^{a}:2: loop.rx_mode"):
        config_mod.load([a, b])


def test_a_duplicate_key_within_one_file_is_still_refused(tmp_path):
    a = write(tmp_path / "a.yaml", "loop:\n  period_s: 0.01\n")
    b = write(tmp_path / "b.yaml", "loop:\n  period_s: 0.01\n  period_s: 0.02\n")
    with pytest.raises(config_mod.ConfigError, match=rf"^{b}:3: .*duplicate key"):
        config_mod.load([a, b])


def test_a_free_mapping_is_replaced_whole(tmp_path):
    a = write(tmp_path / "a.yaml", "can:\n  interface: socketcan\n  channel: can0\n  bitrate: 500000\n")
    b = write(tmp_path / "b.yaml", "can:\n  interface: virtual\n  channel: x\n")
    assert config_mod.load([a, b]).can == {"interface": "virtual", "channel": "x"}


def test_errors_found_after_loading_name_the_file_that_set_the_key(tmp_path):
    a = write(tmp_path / "a.yaml", "loop:\n  period_s: 0.01\n")
    b = write(tmp_path / "b.yaml", "\ncan:\n  interface: warp-drive\n  channel: x\n")
    with pytest.raises(config_mod.ConfigError, match=rf"^{b}:3: can.interface"):
        config_mod.load([a, b])
    c = write(tmp_path / "c.yaml", "dbc:\n  files: [no-such.dbc]\n")
    with pytest.raises(config_mod.ConfigError, match=rf"^{c}:2: dbc.files\[0\]"):
        config_mod.compile(config_mod.load([c, a]))


def test_relative_dbc_paths_resolve_against_the_file_that_names_them(tmp_path):
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "mine.dbc").write_text((REPO / "dbc" / "clutchd.dbc").read_text())
    vehicle = write(tmp_path / "sub" / "vehicle.yaml", "dbc:\n  files: [mine.dbc]\n")
    overlay = write(tmp_path / "calibration.yaml", "loop:\n  period_s: 0.01\n")
    cfg = config_mod.load([vehicle, overlay])
    assert config_mod.resolve_dbc_paths(cfg) == [str(tmp_path / "sub" / "mine.dbc")]


def test_check_config_prints_the_merged_config(tmp_path, capsys):
    a = write(tmp_path / "a.yaml", "loop:\n  period_s: 0.02\n")
    b = write(tmp_path / "b.yaml", "control:\n  tptm:\n    alpha_max: 3.0\n")
    assert cli.main(["check-config", str(a), "--config", str(b)]) == 0
    out = yaml.safe_load(capsys.readouterr().out)
    assert out["loop"]["period_s"] == 0.02 and out["control"]["tptm"]["alpha_max"] == 3.0
    assert "sources" not in out and "source" not in out


def test_run_and_replay_accept_several_configs():
    parser = cli.build_parser()
    for command in (["run"], ["replay", "x.log"], ["calibrate", "x.log"]):
        args = parser.parse_args(command + ["--config", "a.yaml", "--config", "b.yaml"])
        assert args.config == ["a.yaml", "b.yaml"], command

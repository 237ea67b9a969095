"""Configuration: the shipped file is valid, bad files are rejected with key and line, exit 2."""

from __future__ import annotations

import re
import textwrap
from pathlib import Path

import pytest
import yaml

from clutchd import cli
from clutchd import config as config_mod

REPO = Path(__file__).resolve().parents[2]
SHIPPED = REPO / "config" / "clutchd.yaml"


def test_shipped_config_is_the_embedded_default_and_equals_the_defaults():
    packaged = config_mod.default_config_path()
    assert packaged.read_bytes() == SHIPPED.read_bytes()
    cfg = config_mod.load(SHIPPED)
    assert config_mod.effective(cfg) == config_mod.effective(config_mod.Config())
    plan, problems = config_mod.compile(cfg)
    assert problems == []
    assert {f.name for f in plan.tx_frames} == {"CCU_1", "CCU_2", "CCU_3"}


def test_check_config_prints_effective_config(capsys):
    assert cli.main(["check-config", str(SHIPPED)]) == 0
    out = capsys.readouterr().out
    assert yaml.safe_load(out)["loop"]["period_s"] == 0.01


# (YAML text, key the message must name, line the message must name)
BAD = {
    "unknown key": ("loop:\n  period: 0.01\n", "loop.period", 2),
    "wrong type": ("loop:\n  period_s: fast\n", "loop.period_s", 2),
    "out of range": ("state:\n  save_interval_s: 1.0\nloop:\n  period_s: 5.0\n", "loop.period_s", 4),
    "bad choice": ("loop:\n  rx_mode: sometimes\n", "loop.rx_mode", 2),
    "bool for int": ("loop:\n  ccu3_every: true\n", "loop.ccu3_every", 2),
    "list for scalar": ("loop:\n  period_s: [1, 2]\n", "loop.period_s", 2),
    "unreadable yaml": ("loop:\n  period_s: [0.01\n", "", 3),
    "section not a mapping": ("loop: 3\n", "loop", 1),
    "missing DBC signal": ("mapping:\n  inputs:\n    eng_speed:\n      signal: EMS_1.EngSpeedX\n",
                           "mapping.inputs.eng_speed", 4),
    "bad unit": ("mapping:\n  inputs:\n    eng_speed:\n      unit: furlong/fortnight\n",
                 "mapping.inputs.eng_speed", 4),
    "unmapped required input": ("mapping:\n  inputs:\n    eng_speed:\n      signal: ''\n",
                                "mapping.inputs.eng_speed", 4),
    "unknown can interface": ("can:\n  interface: warp-drive\n  channel: x\n", "can.interface", 2),
    "missing DBC file": ("dbc:\n  files: [no-such.dbc]\n", "dbc.files[0]", 2),
    "non-finite number": ("loop:\n  period_s: .nan\n", "loop.period_s", 2),
}


@pytest.mark.parametrize("name", sorted(BAD))
def test_bad_config_exits_2_with_one_line_naming_key_and_line(name, tmp_path, capsys):
    text, key, line = BAD[name]
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    assert cli.main(["check-config", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert f"{path}:{line}:" in err, err
    assert key in err, err


def test_unknown_key_message_lists_the_known_keys(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("loop:\n  perid_s: 0.01\n")
    with pytest.raises(config_mod.ConfigError, match=r"known: .*period_s"):
        config_mod.load(path)


def test_a_frames_table_replaces_the_default_one(tmp_path):
    """A production DBC's frames table must not inherit clutchd's own frames."""
    path = tmp_path / "c.yaml"
    path.write_text(textwrap.dedent("""\
        mapping:
          frames:
            EMS_1:
              e2e: none
        """))
    cfg = config_mod.load(path)
    assert cfg.mapping.frames == {"EMS_1": config_mod.Config().mapping.frames["EMS_1"].__class__(e2e="none")}
    assert config_mod.Config().mapping.frames["HCU_1"].e2e == "j1850"


def test_config_is_frozen():
    cfg = config_mod.Config()
    with pytest.raises(AttributeError):
        cfg.loop.period_s = 1.0  # type: ignore[misc]


def test_relative_dbc_paths_resolve_against_the_config_file(tmp_path):
    (tmp_path / "sub").mkdir()
    dbc = (REPO / "dbc" / "clutchd.dbc").read_text()
    (tmp_path / "sub" / "mine.dbc").write_text(dbc)
    path = tmp_path / "sub" / "c.yaml"
    path.write_text("dbc:\n  files: [mine.dbc]\n")
    cfg = config_mod.load(path)
    assert config_mod.resolve_dbc_paths(cfg) == [str(tmp_path / "sub" / "mine.dbc")]
    assert re.search("mine.dbc$", config_mod.resolve_dbc_paths(cfg)[0])

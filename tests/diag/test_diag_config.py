"""The diag: section: defaults work on the shipped vehicle; bad values are rejected with file, line, key."""

from __future__ import annotations

import pytest

from clutchd import config as config_mod
from clutchd.configload import ConfigError


def test_shipped_defaults(cfg):
    d = cfg.diag
    assert (d.request_id, d.response_id, d.functional_id) == (0x7E5, 0x7ED, 0x7DF)
    assert d.secret == b"clutchd-virtual"
    assert d.enabled


@pytest.mark.parametrize("text, message", [
    ("diag:\n  request_id: 0x200\n", "2: diag.request_id: 0x200 is the DBC's frame CCU_1"),
    ("diag:\n  functional_id: 0x150\n", "2: diag.functional_id: 0x150 is the DBC's frame HCU_1"),
    ("diag:\n  request_id: 0x800\n", "2: diag.request_id: 2048 is above the maximum 2047"),
    ("diag:\n  response_id: 0x7E5\n", "diag: request_id, response_id and functional_id must differ"),
    ("diag:\n  security_secret: zz\n", "diag: security_secret: expected hex digits"),
    ("diag:\n  security_secret: '0011'\n", "security_secret: at least 8 bytes"),
    ("diag:\n  aging_cycles: 0\n", "2: diag.aging_cycles: 0 cycles is below the minimum 1 cycles"),
    ("diag:\n  debounce: 3\n", "2: diag.debounce: unknown key"),
    ("diag:\n  s3_server_s: fast\n", "2: diag.s3_server_s: expected a number"),
])
def test_bad_values_rejected_with_key_and_line(tmp_path, text, message):
    path = tmp_path / "c.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        config_mod.compile(config_mod.load(path))
    assert message in str(info.value) and str(path) in str(info.value)


def test_disabled_diag_frees_the_ids(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("diag:\n  enabled: false\n  request_id: 0x200\n")
    config_mod.compile(config_mod.load(path))


def test_fault_memory_file_writable_by_others_is_refused(cfg, tmp_path):
    import os
    from dataclasses import replace

    from clutchd.diag.shell import prepare

    path = tmp_path / "faults.json"
    path.write_text("{}")
    os.chmod(path, 0o666)
    c = replace(cfg, diag=replace(cfg.diag, fault_memory_path=str(path)))
    with pytest.raises(PermissionError, match="refusing fault memory file"):
        prepare(c, None)
    warn = replace(c, state=replace(c.state, writable_by_others="warn"))
    kwargs = prepare(warn, None)
    try:
        assert kwargs["fault_memory_path"] == path
        assert kwargs["fault_memory"].records == {}          # "{}" is not a fault memory: kept aside
        assert list(tmp_path.glob("faults.json.bad-*"))
    finally:
        kwargs["diag_bus"].shutdown()


def test_check_config_redacts_the_security_secret(tmp_path, capsys):
    import yaml

    from clutchd import cli

    secret = "00112233445566778899aabbccddeeff"
    path = tmp_path / "c.yaml"
    path.write_text(f"diag:\n  security_secret: '{secret}'\n")
    assert config_mod.load(path).diag.security_secret == secret      # loaded and used as given
    assert cli.main(["check-config", str(path)]) == 0
    out = capsys.readouterr().out
    assert secret not in out
    assert yaml.safe_load(out)["diag"]["security_secret"] == "<redacted>"

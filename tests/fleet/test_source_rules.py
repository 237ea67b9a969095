"""The fleet's inputs (manifest, folder, fsspec URLs) and its rules, without a cluster."""

from __future__ import annotations

import math

import pytest

pytest.importorskip("fsspec")

from clutchd.configload import ConfigError
from clutchd.fleet.rules import (BandRule, FleetRules, TorqueConstantRule, TouchPointRule, VehicleFacts, evaluate,
                                 load_rules, slope_per_1000)
from clutchd.fleet.source import SourceError, load_source, parse_manifest


# ------------------------------------------------------------------ manifest


def test_manifest_paths_resolved_against_its_folder(tmp_path):
    manifest = tmp_path / "fleet.yaml"
    manifest.write_text("vehicles:\n"
                        "  - id: A1\n    config: cfg/a1.yaml\n    logs: [a/day1.log, /abs/day2.log.gz]\n"
                        "  - id: 7\n    logs: ['s3://bucket/b/day1.blf']\n", encoding="utf-8")
    a, b = load_source(str(manifest))
    assert a.vehicle_id == "A1" and a.logs == (f"{tmp_path}/a/day1.log", "/abs/day2.log.gz")
    assert a.config == f"{tmp_path}/cfg/a1.yaml"
    assert b.vehicle_id == "7" and b.logs == ("s3://bucket/b/day1.blf",) and b.config is None


def test_json_manifest_on_an_fsspec_url():
    import fsspec

    with fsspec.open("memory://fleets/f.json", "w") as f:
        f.write('{"vehicles": [{"id": "X", "logs": ["x/1.log", "x/2.log"]}]}')
    (x,) = load_source("memory://fleets/f.json")
    assert x.logs == ("memory://fleets/x/1.log", "memory://fleets/x/2.log")


@pytest.mark.parametrize("text, message", [
    ("- a\n", "expected a mapping with a 'vehicles' list"),
    ("vehicles: []\n", "vehicles: expected a non-empty list"),
    ("vehicles: [{id: A, logs: [a.log]}]\nextra: 1\n", "unknown key(s) extra"),
    ("vehicles: [{id: A, logs: [a.log], cfg: x}]\n", "vehicles[0]: unknown key(s) cfg"),
    ("vehicles: [{logs: [a.log]}]\n", "vehicles[0].id: expected a non-empty vehicle id"),
    ("vehicles: [{id: A, logs: [a.log]}, {id: A, logs: [b.log]}]\n", "vehicles[1].id: 'A' is also vehicles[0]"),
    ("vehicles: [{id: A, logs: []}]\n", "vehicles[0].logs: expected a non-empty list"),
    ("vehicles: [{id: A, logs: [a.log, 42]}]\n", "vehicles[0].logs[1]: expected a path, got 42"),
    ("vehicles: [{id: A, logs: [a.log], config: 3}]\n", "vehicles[0].config: expected a path, got 3"),
    ("vehicles: [{id: A, logs: [a.log]\n", "fleet.yaml: line 2: not YAML/JSON"),
])
def test_bad_manifest_named_with_file_and_entry(text, message):
    with pytest.raises(SourceError) as info:
        parse_manifest(text, "fleet.yaml")
    assert str(info.value).startswith("fleet.yaml:") and message in str(info.value)


def test_folder_vehicles_and_logs_in_name_order(tmp_path):
    for vehicle, names in {"B": ["2.log", "1.log.gz", "notes.txt"], "A": ["x.asc"], "empty": ["readme"]}.items():
        (tmp_path / vehicle).mkdir()
        for name in names:
            (tmp_path / vehicle / name).write_bytes(b"")
    (tmp_path / "top.log").write_bytes(b"")
    vehicles = load_source(str(tmp_path))
    assert [(v.vehicle_id, [p.rsplit("/", 1)[1] for p in v.logs]) for v in vehicles] == [
        ("A", ["x.asc"]), ("B", ["1.log.gz", "2.log"])]


def test_folder_on_an_fsspec_url():
    import fsspec

    for name in ("V1/a.log", "V1/b.log", "V2/a.log"):
        with fsspec.open(f"memory://tree/{name}", "wb") as f:
            f.write(b"(1.0) can0 100#00\n")
    vehicles = load_source("memory://tree")
    assert [(v.vehicle_id, [p.rsplit("/", 2)[1:] for p in v.logs]) for v in vehicles] == [
        ("V1", [["V1", "a.log"], ["V1", "b.log"]]), ("V2", [["V2", "a.log"]])]
    for log in vehicles[0].logs:      # URLs the workers can open
        assert log.startswith("memory://")
        with fsspec.open(log, "rb") as f:
            assert f.read() == b"(1.0) can0 100#00\n"


def test_folder_without_vehicles_and_unknown_source(tmp_path):
    with pytest.raises(SourceError, match="no vehicle"):
        load_source(str(tmp_path))
    (tmp_path / "list.txt").write_text("x")
    with pytest.raises(SourceError, match="neither a folder nor a manifest"):
        load_source(str(tmp_path / "list.txt"))


# ------------------------------------------------------------------ rules


def test_rules_from_yaml_and_their_validation(tmp_path):
    path = tmp_path / "rules.yaml"
    path.write_text("touch_point: {max_fall_bar_per_1000: 3.5}\ntorque_constant: {low: 0.9, high: 1.1}\n")
    rules = load_rules(path)
    assert rules.touch_point.max_fall_bar_per_1000 == 3.5 and rules.touch_point.settle_engagements == 50
    assert (rules.torque_constant.low, rules.torque_constant.high, rules.torque_constant.min_periods) == (0.9, 1.1, 2)
    assert rules.slope_gain == FleetRules().slope_gain
    for text, where in (("touch_point: {max_fall: 1}\n", "touch_point.max_fall"),
                        ("touch_point: {max_fall_bar_per_1000: -1}\n", "below the minimum"),
                        ("slope_gain: {low: 1.2, high: 0.8}\n", "low (1.2) must be below high (0.8)")):
        path.write_text(text)
        with pytest.raises(ConfigError, match=r"rules\.yaml") as info:
            load_rules(path)
        assert where in str(info.value)


def facts(vid="V", engagements=(), beta=(), alpha=1.0, l=1.0, periods=10):
    return VehicleFacts(vid, tuple(engagements), tuple(beta), alpha, l, periods)


def test_slope_is_least_squares_per_1000():
    assert slope_per_1000((1, 2, 3, 4), (0.0, -0.01, -0.02, -0.03)) == pytest.approx(-10.0)
    assert math.isnan(slope_per_1000((5, 5), (0.0, 1.0)))


def test_each_rule_at_its_boundary():
    rules = FleetRules(TouchPointRule(5.0, 2, 4), BandRule(0.8, 1.25), TorqueConstantRule(0.92, 1.08, 2))
    # the settling engagements (1, 2) are left out: only the fall after them counts
    falling = facts("tp", range(1, 7), (0.5, 0.4, 0.0, -0.0051, -0.0102, -0.0153))
    just_inside = facts("ok", range(1, 7), (0.0, 0.0, 0.0, -0.0049, -0.0098, -0.0147))
    too_few = facts("few", range(1, 6), (0.0, 0.0, 0.0, -1.0, -2.0))
    flags = evaluate([falling, just_inside, too_few,
                      facts("a_lo", alpha=0.7999), facts("a_hi", alpha=1.2501), facts("a_ok", alpha=1.25),
                      facts("l_lo", l=0.9199), facts("l_hi", l=1.0801), facts("l_ok", l=0.92),
                      facts("l_unjudged", l=0.5, periods=1)], rules)
    assert [(f.vehicle_id, f.rule) for f in flags] == [
        ("tp", "touch_point"), ("a_lo", "slope_gain"), ("a_hi", "slope_gain"),
        ("l_lo", "torque_constant"), ("l_hi", "torque_constant")]
    assert flags[0].values["slope_bar_per_1000"] == pytest.approx(-5.1)
    assert flags[0].values["engagements"] == 4


# ------------------------------------------------------------------ the command refuses bad input before a cluster starts


def test_command_refuses_a_bad_source_config_or_rules(tmp_path, capsys):
    pytest.importorskip("distributed")
    from clutchd.cli import main

    (tmp_path / "V1").mkdir()
    (tmp_path / "V1" / "a.log").write_text("(1.0) can0 100#00\n")
    manifest = tmp_path / "fleet.yaml"
    manifest.write_text("vehicles:\n  - id: V1\n    config: missing.yaml\n    logs: [V1/a.log]\n")
    assert main(["fleet", str(manifest), "--out", str(tmp_path / "out")]) == 2
    assert f"{tmp_path}/missing.yaml: config not found" in capsys.readouterr().err
    bad_config = tmp_path / "bad.yaml"
    bad_config.write_text("loop:\n  period_s: -1\n")
    assert main(["fleet", str(tmp_path), "--out", str(tmp_path / "out"), "--config", str(bad_config)]) == 2
    assert "bad.yaml:2" in capsys.readouterr().err
    rules = tmp_path / "rules.yaml"
    rules.write_text("slope_gain: {low: 2.0, high: 1.0}\n")
    assert main(["fleet", str(tmp_path), "--out", str(tmp_path / "out"), "--rules", str(rules)]) == 2
    assert "rules.yaml" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()

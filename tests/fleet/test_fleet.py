"""``clutchd fleet`` on the synthetic fleet: the flagged vehicles, and the learned values of every
vehicle equal to a sequential ``clutchd replay`` of its logs, on a LocalCluster and on a real
cluster (scheduler and workers as processes), with a worker killed mid-run and with a corrupt log."""

from __future__ import annotations

import json
import random
from pathlib import Path

import pytest

from conftest import MAP_OFF, N_LOGS, SPECS, WORN

from clutchd import config as config_mod
from clutchd.cli import main
from clutchd.fleet.chain import VehicleJob
from clutchd.fleet.rules import load_rules
from clutchd.fleet.run import run_fleet, write_outputs
from clutchd.fleet.source import load_source

pytestmark = pytest.mark.slow
EXPECTED_FLAGS = {*((v, "touch_point") for v in WORN), *((v, "torque_constant") for v in MAP_OFF)}


def replay_history(logs: list[str], out: Path) -> list[dict]:
    """``clutchd replay LOG...`` (one history, in order): each log's final learned values."""
    state = out / "state.json"
    main(["replay", *logs, "--out", str(out), "--save-state", str(state)])
    names = [Path(p).name.split(".")[0] for p in logs]
    finals = [json.loads((out / f"{n}.summary.json").read_text())["learned_final"] for n in names]
    assert json.loads(state.read_text()) == finals[-1]
    return finals


@pytest.fixture(scope="module")
def reference(fleet_dir, tmp_path_factory) -> dict[str, list[dict]]:
    """Per vehicle, the learned values after each of its logs by sequential ``clutchd replay``."""
    out = tmp_path_factory.mktemp("reference")
    return {v.vehicle_id: replay_history(list(v.logs), out / v.vehicle_id) for v in load_source(str(fleet_dir))}


def learned_per_log(out: Path) -> dict[str, list[dict]]:
    """From the fleet's logs dataset: per vehicle, each log's final learned values, in chain order."""
    import pyarrow.dataset as ds

    table = ds.dataset(out / "logs", format="parquet", partitioning="hive").to_table().to_pylist()
    by_vehicle: dict[str, list[tuple[int, dict]]] = {}
    for row in table:
        summary = json.loads(row["summary_json"])
        by_vehicle.setdefault(row["vehicle"], []).append((row["log_index"], summary.get("learned_final")))
    return {v: [learned for _, learned in sorted(rows, key=lambda r: r[0])] for v, rows in by_vehicle.items()}


def reported(out: Path, section: str) -> list[list[str]]:
    """The rows of a table of fleet-report.md under ``## section``."""
    lines = (out / "fleet-report.md").read_text().splitlines()
    start = lines.index(f"## {section}")
    rows = []
    for line in lines[start + 1:]:
        if line.startswith("## "):
            break
        if line.startswith("| ") and not line.startswith("| vehicle |"):
            rows.append([cell.strip() for cell in line.strip("|").split("|")])
    return rows


def test_local_cluster_flags_exactly_the_three_and_matches_replay(fleet_dir, rules_file, reference, tmp_path,
                                                                   capsys):
    out = tmp_path / "out"
    assert main(["fleet", str(fleet_dir), "--out", str(out), "--workers", "2", "--rules", str(rules_file)]) == 0
    flagged = {(row[0], row[1]) for row in reported(out, "Flagged vehicles")}
    assert flagged == EXPECTED_FLAGS
    assert learned_per_log(out) == reference
    # one row per engagement, the engagement counter running on across each vehicle's logs
    import pyarrow.dataset as ds
    engagements = ds.dataset(out / "engagements", format="parquet", partitioning="hive").to_table().to_pylist()
    assert {r["vehicle"] for r in engagements} == {s.vehicle_id for s in SPECS}
    for vehicle, finals in reference.items():
        counts = [r["engagement"] for r in engagements if r["vehicle"] == vehicle]
        assert sorted(counts) == list(range(1, finals[-1]["engagements"] + 1))
    assert all(r["energy_j"] > 0 and r["duration_s"] > 0 for r in engagements)
    summary = capsys.readouterr().out.strip().splitlines()[-1]
    assert summary.startswith(f"clutchd fleet: {len(SPECS)} vehicles, {len(SPECS) * N_LOGS} logs, ")
    assert " 0 failures, " in summary
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        return
    assert (out / "fleet-learned.png").stat().st_size > 0 and (out / "fleet-trajectories.png").stat().st_size > 0


def test_real_cluster_matches_replay_and_reports_a_corrupt_log(fleet_dir, rules_file, reference, dask_cluster,
                                                               tmp_path):
    from distributed import Client

    with Client(dask_cluster.address, timeout="60s") as client:
        client.wait_for_workers(2, timeout=60)
    out = tmp_path / "out"
    assert main(["fleet", str(fleet_dir), "--out", str(out), "--scheduler", dask_cluster.address,
                 "--rules", str(rules_file)]) == 0
    assert learned_per_log(out) == reference
    assert {(row[0], row[1]) for row in reported(out, "Flagged vehicles")} == EXPECTED_FLAGS

    # a manifest whose V01 has a corrupt log between its two good ones
    v01 = sorted((fleet_dir / "V01").glob("*.log"))
    corrupt = tmp_path / "V01-day02-corrupt.log"
    corrupt.write_bytes(random.Random(0).randbytes(20000))
    manifest = tmp_path / "fleet.yaml"
    manifest.write_text("vehicles:\n"
                        f"  - id: V01\n    logs: [{v01[0]}, {corrupt.name}, {v01[2]}]\n"
                        f"  - id: V02\n    logs: [{', '.join(str(p) for p in sorted((fleet_dir / 'V02').glob('*.log')))}]\n"
                        "  - id: V05\n    logs: [V05/not-there.log]\n",
                        encoding="utf-8")
    out2 = tmp_path / "out2"
    assert main(["fleet", str(manifest), "--out", str(out2), "--scheduler", dask_cluster.address]) == 1
    failed = reported(out2, "Failed logs")
    assert [(row[0], row[1]) for row in failed] == [("V01", str(corrupt)),
                                                    ("V05", str(tmp_path / "V05" / "not-there.log"))]
    assert failed[0][2].startswith("unreadable: not a CAN log")
    assert failed[1][2].startswith("unreadable: cannot open")
    learned = learned_per_log(out2)
    assert learned["V02"] == reference["V02"]
    # V01 went on from the last good state: as clutchd replay of its good logs alone
    good_only = replay_history([str(v01[0]), str(v01[2])], tmp_path / "v01-good")
    assert learned["V01"][0] == good_only[0] and learned["V01"][2] == good_only[1]
    assert learned["V01"][1] == learned["V01"][0]     # the corrupt log taught nothing


def test_logs_from_an_fsspec_url_replay_as_local_ones(fleet_dir, reference):
    """The chain itself (no cluster: fsspec's memory filesystem lives in this process)."""
    import fsspec

    from clutchd.fleet.chain import replay_vehicle

    logs = []
    for path in sorted((fleet_dir / "V02").glob("*.log")):
        url = f"memory://fleet-url-test/V02/{path.name}"
        with fsspec.open(url, "wb") as f:
            f.write(path.read_bytes())
        logs.append(url)
    result = replay_vehicle(VehicleJob("V02", tuple(logs), config_mod.load(None)))
    assert [o.log for o in result.logs] == logs and not result.failures
    assert [o.learned_final for o in result.logs] == reference["V02"]


def test_worker_killed_mid_run_costs_a_retry_not_a_result(fleet_dir, rules_file, reference, dask_cluster,
                                                           tmp_path):
    from distributed import Client

    cfg = config_mod.load(None)
    jobs = [VehicleJob(v.vehicle_id, v.logs, cfg) for v in load_source(str(fleet_dir))]
    killed: list[tuple[str, list[str]]] = []

    with Client(dask_cluster.address, timeout="60s") as client:
        client.wait_for_workers(2, timeout=60)

        def kill_a_busy_worker(_result) -> None:
            if killed:
                return
            names = {addr: w["name"] for addr, w in client.scheduler_info()["workers"].items()}
            busy = {names[addr]: list(keys) for addr, keys in client.processing().items() if keys}
            name = sorted(busy)[0]
            dask_cluster.kill_worker(name)
            killed.append((name, busy[name]))

        results = run_fleet(client, jobs, on_result=kill_a_busy_worker)
    assert killed and killed[0][1], "a worker was killed while it held a vehicle's chain"
    assert [r.vehicle_id for r in results] == [j.vehicle_id for j in jobs]      # each once, none lost
    assert {r.vehicle_id: [o.learned_final for o in r.logs] for r in results} == reference
    flags, totals = write_outputs(tmp_path / "out", results, load_rules(rules_file), 1.0)
    assert {(f.vehicle_id, f.rule) for f in flags} == EXPECTED_FLAGS
    assert totals.failures == 0 and totals.logs == len(jobs) * N_LOGS

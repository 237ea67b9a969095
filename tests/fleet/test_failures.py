"""One vehicle that fails does not end the fleet: a config the worker cannot compile, a replay CSV
that cannot be read, a task that raises (KilledWorker after the retries) are that vehicle's failed
logs with the reason; the CLI turns a scheduler it cannot reach and an output folder it cannot
write into one line and exit 1; a config given as a URL may name only packaged DBC files.
Fast: the replay is stubbed where a real one is not the point, the cluster is in-process."""

from __future__ import annotations

import socket
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import pytest

from test_chain import tick, write_csv

from clutchd import config as config_mod
from clutchd import replay as replay_mod
from clutchd.cli import main
from clutchd.configload import ConfigError
from clutchd.fleet import cli as fleet_cli
from clutchd.fleet import run as run_mod
from clutchd.fleet.chain import LogOutcome, VehicleJob, VehicleResult, replay_vehicle
from clutchd.fleet.rules import FleetRules


@pytest.fixture(scope="module")
def cfg():
    return config_mod.load(None)


# ------------------------------------------------------------------ the chain


def test_a_config_that_does_not_compile_fails_the_vehicles_logs_not_the_fleet(cfg):
    broken = replace(cfg, dbc=replace(cfg.dbc, files=("/nonexistent/vehicle.dbc",)))
    result = replay_vehicle(VehicleJob("V9", ("a.log", "b.log"), broken))      # no exception
    assert [(o.log, o.ok) for o in result.logs] == [("a.log", False), ("b.log", False)]
    assert all(o.reason.startswith("config: ConfigError: ") and "DBC file not found" in o.reason
               for o in result.logs)
    assert result.learned_final["engagements"] == 0          # nominal: nothing was learned


def _learned(generation: int) -> SimpleNamespace:
    return SimpleNamespace(generation=generation, to_dict=lambda: {"generation": generation})


def test_a_csv_that_cannot_be_read_fails_its_log_and_the_chain_goes_on_from_the_last_good_state(
        cfg, monkeypatch):
    started_from = []

    def fake_replay_log(path, cfg, plan, learned, options, name):
        started_from.append(getattr(learned, "generation", None))
        csv = options.out_dir / f"{name}.csv"
        if Path(path).name == "b.log":
            csv.write_text("not,the,replay,columns\n1,2,3,4\n")
        else:
            write_csv(csv, [tick(0, False, 0), tick(1, True, 0), tick(2, False, 1)])
        summary = {"csv": str(csv), "log": {"path": path}, "duration_s": 1.0, "log_start_s": 0.0}
        return SimpleNamespace(summary=summary, learned=_learned(len(started_from)), replayed=True,
                               interrupted=False)

    monkeypatch.setattr(replay_mod, "replay_log", fake_replay_log)
    result = replay_vehicle(VehicleJob("V1", ("a.log", "b.log", "c.log"), cfg))
    a, b, c = result.logs
    assert a.ok and c.ok and not b.ok
    assert b.vehicle_id == "V1" and b.log == "b.log" and b.reason      # pyarrow's reason
    # c started from what a taught (b's replay did not count), and the vehicle ends with c's
    assert started_from == [None, 1, 1]
    assert a.learned_final == {"generation": 1} and result.learned_final == {"generation": 3}
    assert len(a.engagements) == 1 and b.engagements == []


# ------------------------------------------------------------------ run_fleet


@pytest.fixture
def inprocess_client():
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=1, threads_per_worker=2, processes=False, dashboard_address=":0") as cluster, \
            Client(cluster) as client:
        yield client


def _good(job: VehicleJob) -> VehicleResult:
    return VehicleResult(job.vehicle_id, [LogOutcome(job.vehicle_id, i, log, True, summary={"duration_s": 1.0})
                                          for i, log in enumerate(job.logs)], {"engagements": 0})


def test_a_task_that_raises_is_its_vehicles_failure_and_the_rest_completes(cfg, inprocess_client, monkeypatch,
                                                                           tmp_path):
    from distributed import KilledWorker

    def task(job: VehicleJob) -> VehicleResult:
        if job.vehicle_id == "BAD":
            raise KilledWorker("clutchd-fleet-BAD", SimpleNamespace(address="tcp://127.0.0.1:1"), 1)
        return _good(job)

    monkeypatch.setattr(run_mod, "replay_vehicle", task)
    jobs = [VehicleJob(v, (f"{v}/a.log", f"{v}/b.log"), cfg) for v in ("A", "BAD", "C")]
    results = run_mod.run_fleet(inprocess_client, jobs)
    assert [r.vehicle_id for r in results] == ["A", "BAD", "C"]
    assert not results[0].failures and not results[2].failures
    bad = results[1].failures
    assert [o.log for o in bad] == ["BAD/a.log", "BAD/b.log"]
    assert all(o.reason.startswith("task: KilledWorker: ") for o in bad)
    assert results[1].learned_final["engagements"] == 0
    # and the fleet is written, the failed vehicle in it
    flags, sums = run_mod.write_outputs(tmp_path / "out", results, FleetRules(), 1.0)
    assert sums.vehicles == 3 and sums.failures == 2
    report = (tmp_path / "out" / "fleet-report.md").read_text()
    assert "| BAD | BAD/a.log | task: KilledWorker: " in report


# ------------------------------------------------------------------ the command


@pytest.fixture
def source(tmp_path) -> Path:
    (tmp_path / "fleet" / "V1").mkdir(parents=True)
    (tmp_path / "fleet" / "V1" / "day1.log").write_text("")
    return tmp_path / "fleet"


def _one_line(capsys) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return err.strip().splitlines()[-1]


def test_a_scheduler_that_cannot_be_reached_is_one_line_and_exit_1(source, tmp_path, monkeypatch, capsys):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]          # closed once the with ends: nothing listens there
    monkeypatch.setattr(fleet_cli, "CONNECT_TIMEOUT", "1s")
    address = f"tcp://127.0.0.1:{port}"
    assert main(["fleet", str(source), "--out", str(tmp_path / "out"), "--scheduler", address]) == 1
    line = _one_line(capsys)
    assert line.startswith(f"clutchd fleet: the scheduler at {address}: ") and "connect" in line


class _NoCluster:
    def __init__(self, args) -> None:
        pass

    def __enter__(self):
        return None

    def __exit__(self, *exc) -> None:
        pass


def test_an_output_folder_that_cannot_be_written_is_one_line_and_exit_1(source, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(fleet_cli, "_Cluster", _NoCluster)
    monkeypatch.setattr(run_mod, "run_fleet", lambda client, jobs, progress=False: [_good(j) for j in jobs])
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    assert main(["fleet", str(source), "--out", str(blocker / "out")]) == 1
    line = _one_line(capsys)
    assert line.startswith(f"clutchd fleet: cannot write to {blocker / 'out'}: ")


def _url_config(name: str, text: str) -> str:
    import fsspec

    url = f"memory://fleet-config-test/{name}"
    with fsspec.open(url, "w") as f:
        f.write(text)
    return url


def test_a_url_config_naming_a_dbc_beside_it_is_refused_naming_the_url_and_key(source, tmp_path, capsys):
    url = _url_config("relative.yaml", "dbc:\n  files: [mine.dbc]\n")
    with pytest.raises(ConfigError) as err:
        fleet_cli.load_configs({url})
    assert err.value.source == url and err.value.key == "dbc.files[0]" and "pkg:" in err.value.message
    assert str(err.value).startswith(f"{url}:2: dbc.files[0]: 'mine.dbc'")
    assert main(["fleet", str(source), "--out", str(tmp_path / "out"), "--config", url]) == 2
    line = _one_line(capsys)
    assert url in line and "dbc.files[0]" in line and "/tmp" not in line.split(url)[0]


def test_a_url_config_is_named_by_its_url(tmp_path):
    good = _url_config("good.yaml", "loop:\n  period_s: 0.02\ndbc:\n  files: ['pkg:clutchd.dbc']\n")
    cfg = fleet_cli.load_configs({good})[good]
    assert cfg.loop.period_s == 0.02 and cfg.source == good and cfg.sources == (good,)
    config_mod.compile(cfg)            # as a worker does, after the temporary copy is gone
    bad = _url_config("bad.yaml", "\nloop:\n  period_s: fast\n")
    with pytest.raises(ConfigError, match=rf"^{bad}:3: loop.period_s"):
        fleet_cli.load_configs({bad})

"""The fleet on a Dask cluster: one task per vehicle, results gathered and written by the client.

``run_fleet(client, jobs)`` submits one ``chain.replay_vehicle`` task per vehicle
(vehicles in parallel, each one's logs in order inside its task) and gathers the
results as they complete. Tasks are pure and their keys derived from their
input, so the scheduler's retry of a task whose worker was lost (Dask reruns
what a dead worker held, up to ``distributed.scheduler.allowed-failures``) gives the
same result once: nothing is written by a task, and the client keeps one result
per vehicle. A task that still fails (an exception, ``KilledWorker`` after the
retries) is that vehicle's failure, each of its logs with the reason; the rest of
the fleet completes. ``write_outputs`` then writes the Parquet datasets and the report.
"""

from __future__ import annotations

import hashlib
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from clutchd.fleet import report
from clutchd.fleet.chain import VehicleJob, VehicleResult, describe, failed_vehicle, replay_vehicle
from clutchd.fleet.rules import Flag, FleetRules, evaluate


def task_key(job: VehicleJob) -> str:
    """A key that is the same for the same job (a retry is the same task, never a second one)."""
    digest = hashlib.sha256(repr(job).encode()).hexdigest()[:16]
    return f"clutchd-fleet-{job.vehicle_id}-{digest}"


def run_fleet(client: Any, jobs: list[VehicleJob], progress: bool = False,
              on_result: Callable[[VehicleResult], None] | None = None) -> list[VehicleResult]:
    """Every job's chain on ``client``'s cluster; the results in ``jobs`` order.

    ``progress``: Dask's progress bar (on a terminal). ``on_result`` after each result
    arrives, in this thread (tests use it to kill a worker mid-run)."""
    from distributed import as_completed
    from distributed import progress as dask_progress

    futures = [client.submit(replay_vehicle, job, key=task_key(job), pure=True, retries=1) for job in jobs]
    index = {f.key: i for i, f in enumerate(futures)}
    results: list[VehicleResult | None] = [None] * len(jobs)
    try:
        if progress:
            dask_progress(futures)
            sys.stderr.write("\n")
        for future in as_completed(futures):
            i = index[future.key]
            try:
                result = future.result()
            except Exception as exc:  # noqa: BLE001 - e.g. KilledWorker after the retries: this vehicle fails
                result = failed_vehicle(jobs[i], f"task: {describe(exc)}")
            results[i] = result
            if on_result is not None:
                on_result(result)
    finally:
        for f in futures:
            f.release()
    return [r for r in results if r is not None]


@dataclass
class Totals:
    vehicles: int
    logs: int
    log_hours: float
    failures: int
    engagements: int
    wall_s: float

    def as_dict(self) -> dict[str, Any]:
        return self.__dict__.copy()

    def line(self) -> str:
        speed = self.log_hours * 3600.0 / self.wall_s if self.wall_s > 0 else 0.0
        return (f"clutchd fleet: {self.vehicles} vehicles, {self.logs} logs, {self.log_hours:.3f} log-hours, "
                f"{self.failures} failures, {self.wall_s:.1f} s wall ({speed:.0f}x real time)")


def totals(results: list[VehicleResult], wall_s: float) -> Totals:
    logs = [o for r in results for o in r.logs]
    return Totals(len(results), len(logs), sum(o.summary.get("duration_s", 0.0) for o in logs if o.ok) / 3600.0,
                  sum(not o.ok for o in logs), sum(len(o.engagements) for o in logs), wall_s)


def write_outputs(out: Path, results: list[VehicleResult], rules: FleetRules, wall_s: float) -> tuple[
        list[Flag], Totals]:
    """The datasets, the report and its PNGs in ``out``; (the flags, the totals)."""
    out.mkdir(parents=True, exist_ok=True)
    report.write_dataset(report.engagement_rows(results), out / "engagements", report.ENGAGEMENT_FIELDS)
    report.write_dataset(report.log_rows(results), out / "logs")
    flags = evaluate([report.vehicle_facts(r) for r in results], rules)
    sums = totals(results, wall_s)
    report.write_report(out, results, flags, rules, sums.as_dict())
    return flags, sums


def wall_clock() -> float:
    return time.perf_counter()

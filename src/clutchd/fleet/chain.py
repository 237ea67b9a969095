"""One vehicle's chain: its logs replayed in order, the learned values carried from one to the next.

This is the task a Dask worker runs (``replay_vehicle``), and it is pure: a
``VehicleJob`` in, a ``VehicleResult`` out, nothing written but scratch files
in a temporary folder of its own that it removes. Run twice (a worker lost
mid-run, the task retried elsewhere), it returns the same result, so no result is
lost or doubled; the client alone writes the fleet's outputs.

The chain is the one of ``clutchd replay LOG1 LOG2 ...`` (``replay.cli.run``): each
log is ``replay.replay_log`` from the learned values the previous log ended with,
so a vehicle's learned values equal those of a sequential ``clutchd replay`` of its
logs. A log that fails (cannot be fetched or read, gives no tick, raises) is
reported with its reason and the chain goes on from the last good state, which
is also what ``clutchd replay`` does with an unreadable log (its start state
passes through unchanged).
A config the worker cannot compile fails each of the vehicle's logs with that
reason (the vehicle's result, never an exception that would end the fleet).

Per engagement, from the replay CSV (one row per tick): the slip run's start and
end, the values in use after it (alpha and beta: the map at that pack and oil temperature,
the CSV's slope_gain and parallel_shift; l: the torque constant, a blend of the
net-torque estimates), the slip energy through the
clutch by clutchd's estimate (sum of |T_ec_hat (w_e - w_m)| dt), the tracking
error (RMS of T_ec_hat - T_ec_req) and the two estimators' spread (RMS of paper -
fused) over the run; NaN where the log lacks what a figure needs.
"""

from __future__ import annotations

import math
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from clutchd.config import Config

LOG_SUFFIXES = (".log", ".asc", ".blf", ".log.gz", ".asc.gz", ".blf.gz")
# CSV columns an engagement's figures are computed from (replay.csvsink.CSV_COLUMNS)
ENGAGEMENT_COLUMNS = ("t", "slip_engaged", "engagement", "slope_gain", "parallel_shift", "torque_constant",
                      "periods", "est_clutch_torque", "est_clutch_torque_paper", "est_clutch_torque_fused",
                      "clutch_torque_req", "eng_speed", "mot_speed")


@dataclass(frozen=True)
class VehicleJob:
    """What one vehicle's chain needs; picklable (the Config, not the compiled plan)."""

    vehicle_id: str
    logs: tuple[str, ...]            # local paths or fsspec URLs, in the order they are replayed
    config: Config
    learned: dict[str, Any] | None = None     # start values (LearnedState.to_dict), None: nominal
    max_gap_s: float = 5.0
    log_command: bool = True


@dataclass
class LogOutcome:
    """One log of a chain: replayed (``ok``) or failed with ``reason``."""

    vehicle_id: str
    index: int                       # position in the vehicle's chain, from 0
    log: str
    ok: bool
    reason: str = ""
    summary: dict[str, Any] = field(default_factory=dict)     # replay summary (empty if it failed)
    learned_final: dict[str, Any] = field(default_factory=dict)
    engagements: list[dict[str, Any]] = field(default_factory=list)
    l_used_final: float = math.nan   # the l clutchd compensated with at the log's last tick (CSV)


@dataclass
class VehicleResult:
    vehicle_id: str
    logs: list[LogOutcome]
    learned_final: dict[str, Any]    # after the last good log (the start values if none was)

    @property
    def failures(self) -> list[LogOutcome]:
        return [o for o in self.logs if not o.ok]


def replay_vehicle(job: VehicleJob) -> VehicleResult:
    """The vehicle's logs in order through ``replay_log``, learned values carried (module doc)."""
    from clutchd import config as config_mod
    from clutchd.core.learned import LearnedState
    from clutchd.replay import Options, replay_log

    cfg = job.config
    learned = _start_state(job)
    learned_final = (learned if learned is not None else LearnedState.nominal(cfg.control)).to_dict()
    try:
        plan, _ = config_mod.compile(cfg)
    except Exception as exc:  # noqa: BLE001 - e.g. a DBC the worker cannot reach: every log fails, not the fleet
        return failed_vehicle(job, f"config: {describe(exc)}", learned_final)
    outcomes: list[LogOutcome] = []
    scratch = Path(tempfile.mkdtemp(prefix=f"clutchd-fleet-{_safe(job.vehicle_id)}-"))
    try:
        # no progress bar and no helper processes: a worker is one replay on one core
        options = Options(out_dir=scratch, max_gap_s=job.max_gap_s, log_command=job.log_command,
                          progress=False, helpers="never")
        for index, url in enumerate(job.logs):
            name = f"{index:05d}"
            summary: dict[str, Any] = {}
            try:
                local = fetch_log(url, scratch, name)
                result = replay_log(local, cfg, plan, learned, options, name)
                summary = result.summary
                reason = _failure(summary, result.replayed, result.interrupted)
                if not reason:
                    # a CSV that cannot be read is this log's failure too (the learned values not taken)
                    engagements, l_used = engagements_of(Path(summary["csv"]), summary.get("log_start_s") or 0.0)
            except Exception as exc:  # noqa: BLE001 - one bad log must not end the vehicle's chain
                reason = describe(exc)
            if reason:
                outcomes.append(LogOutcome(job.vehicle_id, index, url, False, reason,
                                           summary=_portable(summary, url) if summary else {}))
                _empty(scratch)
                continue
            learned = result.learned
            learned_final = learned.to_dict()
            outcomes.append(LogOutcome(job.vehicle_id, index, url, True, summary=_portable(summary, url),
                                       learned_final=learned_final, engagements=engagements,
                                       l_used_final=l_used))
            _empty(scratch)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    return VehicleResult(job.vehicle_id, outcomes, learned_final)


def failed_vehicle(job: VehicleJob, reason: str, learned_final: dict[str, Any] | None = None) -> VehicleResult:
    """A vehicle none of whose logs could be replayed (its config, its task): each log failed with
    ``reason``; the learned values those it started from (``learned_final``, else the job's or nominal)."""
    if learned_final is None:
        from clutchd.core.learned import LearnedState
        learned = _start_state(job)
        learned_final = (learned if learned is not None else LearnedState.nominal(job.config.control)).to_dict()
    return VehicleResult(job.vehicle_id, [LogOutcome(job.vehicle_id, i, url, False, reason)
                                          for i, url in enumerate(job.logs)], learned_final)


def describe(exc: BaseException) -> str:
    """``Type: message`` of an exception, one line (never raising: a remote error's str() may fail)."""
    try:
        text = str(exc)
    except Exception:  # noqa: BLE001
        text = "(no message)"
    return f"{type(exc).__name__}: {' '.join(text.split())}" if text else type(exc).__name__


def _start_state(job: VehicleJob) -> Any:
    """The LearnedState the chain starts from (None: nominal)."""
    from clutchd.core.learned import LearnedState
    return LearnedState.from_dict(job.learned, job.config.control)[0] if job.learned is not None else None


def _failure(summary: dict[str, Any], replayed: bool, interrupted: bool) -> str:
    """Why a replayed log does not count, or ''."""
    log = summary.get("log", {})
    if log.get("unreadable"):
        return f"unreadable: {log['unreadable']}"
    if interrupted:
        return "interrupted"
    if not replayed:
        return "no frame of the mapped IDs (nothing to replay)"
    return ""


def _portable(summary: dict[str, Any], url: str) -> dict[str, Any]:
    """The summary without the worker's scratch paths (the log named by its URL)."""
    out = {k: v for k, v in summary.items() if k not in ("csv", "plot")}
    out["log"] = {**summary.get("log", {}), "path": url}
    return out


def _empty(scratch: Path) -> None:
    """Remove one log's CSV, summary and fetched copy (a vehicle may have months of logs)."""
    for path in scratch.iterdir():
        path.unlink()


def _safe(text: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in text)[:40]


def fetch_log(url: str, scratch: Path, name: str) -> str:
    """A local path for ``url``: the file itself when local, else a copy in ``scratch`` (fsspec),
    keeping its suffixes (``.log.gz``) for the readers."""
    import fsspec

    fs, path = fsspec.core.url_to_fs(url)
    if "file" in _protocols(fs):
        return path
    lower = path.lower()
    suffix = next((s for s in sorted(LOG_SUFFIXES, key=len, reverse=True) if lower.endswith(s)), "")
    local = scratch / f"{name}.fetched{suffix}"
    with fs.open(path, "rb") as src, open(local, "wb") as dst:
        shutil.copyfileobj(src, dst, 1 << 20)
    return str(local)


def _protocols(fs: Any) -> tuple[str, ...]:
    protocol = fs.protocol
    return (protocol,) if isinstance(protocol, str) else tuple(protocol)


# ------------------------------------------------------------------ engagements from the CSV


def engagements_of(csv_path: Path, log_start_s: float) -> tuple[list[dict[str, Any]], float]:
    """(one dict per slip run in a replay CSV (module doc), times in the log's own clock;
    the torque constant clutchd used at the last tick)."""
    import numpy as np
    import pyarrow.csv as pacsv

    table = pacsv.read_csv(csv_path, convert_options=pacsv.ConvertOptions(
        include_columns=list(ENGAGEMENT_COLUMNS),
        column_types={c: "float64" for c in ENGAGEMENT_COLUMNS}))
    col = {c: table.column(c).to_numpy(zero_copy_only=False) for c in ENGAGEMENT_COLUMNS}
    n = len(col["t"])
    if n == 0:
        return [], math.nan
    slipping = np.nan_to_num(col["slip_engaged"], nan=0.0) > 0.5
    edges = np.diff(np.concatenate(([0], slipping.astype(np.int8), [0])))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)   # [start, end) per run
    dt = np.diff(col["t"]).mean() if n > 1 else 0.0
    rows = []
    for a, b in zip(starts, ends):
        after = min(b, n - 1)         # the first tick after the run: what it taught
        torque = col["est_clutch_torque"][a:b]
        slip = col["eng_speed"][a:b] - col["mot_speed"][a:b]
        rows.append({
            "t_start_s": log_start_s + col["t"][a],
            "t_end_s": log_start_s + col["t"][b - 1],
            "duration_s": float(col["t"][b - 1] - col["t"][a] + dt),
            "engagement": _int(col["engagement"][after]),
            "alpha": float(col["slope_gain"][after]),
            "beta_bar": float(col["parallel_shift"][after]),
            "l": float(col["torque_constant"][after]),
            "periods": _int(col["periods"][after]),
            "energy_j": _nansum(np.abs(torque * slip)) * dt,
            "tracking_rms_nm": _rms(torque - col["clutch_torque_req"][a:b]),
            "estimator_spread_rms_nm": _rms(col["est_clutch_torque_paper"][a:b] - col["est_clutch_torque_fused"][a:b]),
            "peak_torque_nm": _nanmax(np.abs(torque)),
        })
    return rows, float(col["torque_constant"][-1])


def _int(x: float) -> int:
    return int(x) if x == x else -1


def _nansum(x: Any) -> float:
    import numpy as np
    finite = x[np.isfinite(x)]
    return float(finite.sum()) if finite.size else math.nan


def _nanmax(x: Any) -> float:
    import numpy as np
    finite = x[np.isfinite(x)]
    return float(finite.max()) if finite.size else math.nan


def _rms(x: Any) -> float:
    import numpy as np
    finite = x[np.isfinite(x)]
    return float(np.sqrt(np.mean(finite * finite))) if finite.size else math.nan

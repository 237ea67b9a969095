"""The fleet's outputs, written once by the client: Parquet datasets, the report, its plots.

``DIR/engagements/`` and ``DIR/logs/`` are Parquet datasets (hive-partitioned by
``vehicle``), one row per engagement (``chain.engagements_of``) and per log (its
replay summary, the main figures as columns and the whole of it as JSON in
``summary_json``); ``DIR/fleet-report.md`` says which vehicles are flagged, by which
rule and on what evidence (``rules``), the learned values of every vehicle, the
failed logs, and shows ``DIR/fleet-*.png`` (with the ``plot`` extra: matplotlib).
Everything here is a function of the results: the same results, the same files.
"""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path
from typing import Any

from clutchd.fleet.chain import VehicleResult
from clutchd.fleet.rules import Flag, FleetRules, VehicleFacts

ENGAGEMENT_FIELDS = ("t_start_s", "t_end_s", "duration_s", "engagement", "alpha", "beta_bar", "l", "periods",
                     "energy_j", "tracking_rms_nm", "estimator_spread_rms_nm", "peak_torque_nm")


def engagement_rows(results: list[VehicleResult]) -> list[dict[str, Any]]:
    return [{"vehicle": r.vehicle_id, "log_index": o.index, "log": o.log, **{k: e[k] for k in ENGAGEMENT_FIELDS}}
            for r in results for o in r.logs for e in o.engagements]


def log_rows(results: list[VehicleResult]) -> list[dict[str, Any]]:
    rows = []
    for r in results:
        for o in r.logs:
            s = o.summary
            final = s.get("learned_final", {})
            start = s.get("learned_start", {})
            log = s.get("log", {})
            rows.append({
                "vehicle": r.vehicle_id, "log_index": o.index, "log": o.log, "ok": o.ok, "reason": o.reason,
                "log_start_s": _f(s.get("log_start_s")), "duration_s": _f(s.get("duration_s")),
                "ticks": int(s.get("ticks", 0)), "engagements": int(s.get("engagements", 0)),
                "periods": int(s.get("periods", 0)),
                "frames": int(log.get("frames", 0)), "bad_records": int(log.get("bad_records", 0)),
                "ended_early": log.get("ended_early", ""),
                "gaps": int(s.get("gaps", {}).get("count", 0)),
                "bad_timestamps": int(s.get("bad_timestamps", {}).get("count", 0)),
                "invalid_s": _f(s.get("invalid_spans", {}).get("measurements", {}).get("total_s")),
                **{f"{k}_start": _f(start.get(k)) for k in ("alpha", "beta_bar", "l_hat")},
                **{f"{k}_final": _f(final.get(k)) for k in ("alpha", "beta_bar", "l_hat")},
                "l_used_final": o.l_used_final,
                "wall_s": _f(s.get("wall_s")),
                "summary_json": json.dumps(s, sort_keys=True, default=str),
            })
    return rows


def _f(x: Any) -> float:
    return float(x) if isinstance(x, (int, float)) and not isinstance(x, bool) else math.nan


def write_dataset(rows: list[dict[str, Any]], folder: Path, schema_from: tuple[str, ...] | None = None) -> None:
    """``rows`` as a Parquet dataset partitioned by vehicle, replacing any earlier one whole."""
    import pyarrow as pa
    import pyarrow.dataset as ds

    tmp = folder.with_name(folder.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    if rows:
        table = pa.Table.from_pylist(rows)
        ds.write_dataset(table, tmp, format="parquet", partitioning=["vehicle"], partitioning_flavor="hive",
                         basename_template="part-{i}.parquet", existing_data_behavior="overwrite_or_ignore")
    else:   # an empty dataset still has its columns (write_dataset would write no file, no folder)
        import pyarrow.parquet as pq

        table = pa.table({**{k: pa.array([], pa.float64()) for k in (schema_from or ())},
                          "vehicle": pa.array([], pa.string())})
        tmp.mkdir(parents=True)
        pq.write_table(table, tmp / "part-0.parquet")
    shutil.rmtree(folder, ignore_errors=True)
    tmp.rename(folder)


def l_used_final(result: VehicleResult) -> float:
    """The torque constant clutchd used at the end of the vehicle's last good log."""
    good = [o for o in result.logs if o.ok]
    return good[-1].l_used_final if good else math.nan


def vehicle_facts(result: VehicleResult) -> VehicleFacts:
    """What the rules judge: beta after each engagement, the final alpha, l in use, periods."""
    engagements = [e for o in result.logs for e in o.engagements]
    final = result.learned_final
    return VehicleFacts(result.vehicle_id, tuple(e["engagement"] for e in engagements),
                        tuple(e["beta_bar"] for e in engagements), float(final.get("alpha", math.nan)),
                        l_used_final(result), int(final.get("n_periods", 0)))


# ------------------------------------------------------------------ the report


def write_report(out: Path, results: list[VehicleResult], flags: list[Flag], rules: FleetRules,
                 totals: dict[str, Any]) -> Path:
    """``out/fleet-report.md`` and its PNGs (where matplotlib is installed)."""
    pngs = _plots(out, results, {f.vehicle_id for f in flags})
    lines = ["# clutchd fleet report", "",
             f"{totals['vehicles']} vehicles, {totals['logs']} logs, {totals['log_hours']:.3f} log-hours, "
             f"{totals['failures']} failed logs, {totals['engagements']} engagements.", ""]
    lines += ["## Flagged vehicles", ""]
    if flags:
        lines += ["| vehicle | rule | evidence |", "|---|---|---|"]
        lines += [f"| {f.vehicle_id} | {f.rule} | {f.evidence} |" for f in flags]
    else:
        lines.append("None.")
    tp, a, l = rules.touch_point, rules.slope_gain, rules.torque_constant
    lines += ["", "Rules: touch point (learned beta) falling faster than "
              f"{tp.max_fall_bar_per_1000:g} bar per 1000 engagements (least squares over the engagements after "
              f"the first {tp.settle_engagements}, at least {tp.min_engagements}); slope gain alpha outside "
              f"[{a.low:g}, {a.high:g}]; torque constant l outside [{l.low:g}, {l.high:g}] (after at least "
              f"{l.min_periods} net-torque periods).", ""]
    for title, name in (("Learned values across the fleet", "fleet-learned.png"),
                        ("Trajectories over the engagements", "fleet-trajectories.png")):
        if name in pngs:
            lines += [f"## {title}", "", f"![{title}]({name})", ""]
    if not pngs:
        lines += ["(No plots: they need matplotlib, `pip install 'clutchd[plot]'`.)", ""]
    lines += ["## Vehicles", "", "Learned values after the vehicle's last good log: alpha, beta (at the reference "
              "oil temperature), l in use and l_hat of the net-torque periods; the trend of the parallel shift in "
              "use after each engagement.", "",
              "| vehicle | logs | failed | engagements | alpha | beta [bar] | l | l_hat | periods |"
              " beta trend [bar/1000] |", "|---|---|---|---|---|---|---|---|---|---|"]
    from clutchd.fleet.rules import touch_point_trend
    for r in results:
        f = r.learned_final
        slope, _ = touch_point_trend(vehicle_facts(r), rules.touch_point)
        lines.append(f"| {r.vehicle_id} | {len(r.logs)} | {len(r.failures)} | {f.get('engagements', 0)} | "
                     f"{f.get('alpha', math.nan):.4f} | {f.get('beta_bar', math.nan):+.4f} | "
                     f"{l_used_final(r):.4f} | {f.get('l_hat', math.nan):.4f} | {f.get('n_periods', 0)} | "
                     f"{'-' if not math.isfinite(slope) else f'{slope:+.3g}'} |")
    failures = [o for r in results for o in r.failures]
    lines += ["", "## Failed logs", ""]
    if failures:
        lines += ["| vehicle | log | reason |", "|---|---|---|"]
        lines += [f"| {o.vehicle_id} | {o.log} | {o.reason} |" for o in failures]
    else:
        lines.append("None.")
    path = out / "fleet-report.md"
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def _plots(out: Path, results: list[VehicleResult], flagged: set[str]) -> set[str]:
    """The report's PNGs; the names written (none without matplotlib)."""
    try:
        import matplotlib
    except ImportError:
        return set()
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    quantities = (("alpha", "alpha"), ("beta_bar", "beta [bar]"), ("l", "l"))
    fig, axes = plt.subplots(1, 3, figsize=(13, 4))
    for ax, (key, label) in zip(axes, quantities):
        values = [l_used_final(r) if key == "l" else r.learned_final.get(key, math.nan) for r in results]
        colors = ["tab:red" if r.vehicle_id in flagged else "tab:blue" for r in results]
        ax.scatter(range(len(values)), values, c=colors)
        ax.set_xticks(range(len(values)), [r.vehicle_id for r in results], rotation=90, fontsize="x-small")
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
    axes[1].set_title("final learned values (red: flagged)")
    fig.tight_layout()
    fig.savefig(out / "fleet-learned.png", dpi=90)
    plt.close(fig)
    fig, axes = plt.subplots(3, 1, sharex=True, figsize=(11, 9))
    for r in results:
        rows = [e for o in r.logs for e in o.engagements]
        if not rows:
            continue
        x = [e["engagement"] for e in rows]
        style = {"color": "tab:red", "linewidth": 1.6} if r.vehicle_id in flagged else {"color": "0.6",
                                                                                          "linewidth": 0.8}
        for ax, (key, label) in zip(axes, quantities):
            ax.plot(x, [e[key] for e in rows], marker=".", **style)
            ax.set_ylabel(label)
        if r.vehicle_id in flagged:
            axes[1].annotate(r.vehicle_id, (x[-1], rows[-1]["beta_bar"]), fontsize="small", color="tab:red")
    axes[-1].set_xlabel("engagements (cumulative, per vehicle)")
    axes[0].set_title("learned values after each engagement, per vehicle (red: flagged)")
    for ax in axes:
        ax.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "fleet-trajectories.png", dpi=90)
    plt.close(fig)
    return {"fleet-learned.png", "fleet-trajectories.png"}

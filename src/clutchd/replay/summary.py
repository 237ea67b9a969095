"""What one log's replay reports: its result, the inputs it lacked, a few lines on stdout, a plot."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from clutchd.bus.dbcmap import Plan
from clutchd.core.learned import LearnedState
from clutchd.replay.csvsink import OUTPUT_NEEDS


@dataclass
class LogResult:
    path: str
    summary: dict[str, Any]
    learned: LearnedState
    interrupted: bool = False
    replayed: bool = True          # the log was readable and gave at least one tick
    channel: str | None = None


def missing_inputs(plan: Plan, summary: dict[str, Any]) -> dict[str, list[str]]:
    """Inputs the CSV leaves empty all through: unmapped, or mapped to a frame never received."""
    received = summary["frames_received"]
    never = []
    for route in plan.inputs:
        frames = {plan.rx_frames[i].name for i, _ in route.sources}
        if any(received.get(name, 0) == 0 for name in frames):
            never.append(route.name)
    missing = set(plan.unmapped_inputs) | set(never)
    outputs = [o for o, ins in OUTPUT_NEEDS.items() if missing & set(ins)]
    return {"unmapped": list(plan.unmapped_inputs), "never_received": never, "outputs_left_empty": outputs}


# ------------------------------------------------------------------ plots


def plot_csv(csv_path: Path, png_path: Path, title: str) -> str:
    """A PNG of a replay CSV (speeds, torques, pressures, learned values); the file, or a hint."""
    try:
        import matplotlib
    except ImportError:
        return "not written: --plot needs matplotlib (pip install 'clutchd[plot]')"
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    wanted = ("t", "eng_speed", "mot_speed", "eng_torque_nom", "est_eng_torque", "est_clutch_torque",
              "clutch_torque_req", "target_pressure", "applied_pressure", "slope_gain", "parallel_shift",
              "torque_constant")
    with open(csv_path, encoding="ascii") as f:
        header = f.readline().rstrip("\n").split(",")
        index = [header.index(c) for c in wanted]
        columns: list[list[float]] = [[] for _ in wanted]
        for line in f:
            fields = line.rstrip("\n").split(",")
            for col, i in zip(columns, index):
                value = fields[i]
                col.append(float(value) if value else math.nan)
    data = {name: np.asarray(col) for name, col in zip(wanted, columns)}
    rpm = 60.0 / (2.0 * math.pi)
    fig, axes = plt.subplots(4, 1, sharex=True, figsize=(11, 10))
    t = data["t"]
    axes[0].plot(t, data["eng_speed"] * rpm, label="engine speed")
    axes[0].plot(t, data["mot_speed"] * rpm, label="motor speed")
    axes[0].set_ylabel("rpm")
    for name, label in (("eng_torque_nom", "engine torque (ECU)"), ("est_eng_torque", "engine torque (l-corrected)"),
                        ("est_clutch_torque", "clutch torque estimate"), ("clutch_torque_req", "request")):
        axes[1].plot(t, data[name], label=label)
    axes[1].set_ylabel("Nm")
    axes[2].plot(t, data["target_pressure"], label="clutchd target")
    axes[2].plot(t, data["applied_pressure"], label="applied (log)", linestyle="--")
    axes[2].set_ylabel("bar")
    axes[3].plot(t, data["slope_gain"], label="alpha")
    axes[3].plot(t, data["parallel_shift"], label="beta [bar]")
    axes[3].plot(t, data["torque_constant"], label="l")
    axes[3].set_xlabel("t [s]")
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper right", fontsize="small")
    axes[0].set_title(f"clutchd replay: {title}")
    fig.tight_layout()
    fig.savefig(png_path, dpi=100)
    plt.close(fig)
    return str(png_path)


# ------------------------------------------------------------------ on stdout


def print_summary(result: LogResult) -> None:
    """A few lines per log on stdout; the JSON has everything."""
    s = result.summary
    name = Path(result.path).name
    if "error" in s:
        print(f"{name}: not replayed: {s['error']}")
        return
    log = s["log"]
    if log["unreadable"]:
        print(f"{name}: not replayed: {log['unreadable']}")
        return
    speed = f", {s['speed_x_real_time']:.0f}x real time" if s.get("speed_x_real_time") else ""
    print(f"{name}: {log['format']}, {s['duration_s']:.1f} s of log, {s['ticks']} ticks in {s['wall_s']:.2f} s{speed}"
          + (" (INTERRUPTED)" if result.interrupted else ""))
    print(f"  frames: {log['records']} read, {log['frames']} used, {log['other_channel']} of other channels, "
          f"{log['unknown_id_frames']} of {len(log['unknown_ids'])} IDs not in the mapping, "
          f"{log['bad_records']} bad"
          + (f"; channels {', '.join(log['channels'])} mixed (select one with --channel)"
             if len(log["channels"]) > 1 and log["other_channel"] == 0 else ""))
    if not s["ticks"]:
        print("  nothing to replay: no frame of the mapped IDs"
              + (f" on channel {result.channel}" if result.channel else "")
              + (f" (channels in the log: {', '.join(log['channels'])})" if log["channels"] else ""))
        return
    if log["unknown_ids"]:
        top = list(log["unknown_ids"].items())[:3]
        where = "line" if "blf" not in log["format"] else "at"
        print("  IDs not in the mapping: "
              + ", ".join(f"{k} x{v['frames']} (first {where} {v['first'].rsplit(':', 1)[-1]})" for k, v in top)
              + (f", +{len(log['unknown_ids']) - 3} more in the JSON" if len(log["unknown_ids"]) > 3 else ""))
    for problem in log["problems"][:5]:
        print(f"  bad record: {problem}")
    if log["ended_early"]:
        print(f"  file ends early: {log['path']}: {log['ended_early']}")
    missing = s["missing_inputs"]
    if missing["never_received"]:
        print(f"  inputs mapped but not in this log (empty): {', '.join(missing['never_received'])}")
    if missing["outputs_left_empty"]:
        print(f"  estimates left empty for want of inputs: {', '.join(missing['outputs_left_empty'])}")
    print(f"  applied target pressure: {s['applied_pressure_source']}")
    final = s["learned_final"]
    kinds = ", ".join(f"{kind} {n['accepted']}/{n['accepted'] + sum(n['discarded'].values())}"
                      for kind, n in s["netorque"].items())
    print(f"  engagements {s['engagements']}, net-torque periods {s['periods']} (accepted/closed: {kinds}); "
          f"learned: alpha {final['alpha']:.4f}, "
          f"beta {final['beta_bar']:+.4f} bar, l {final['l_hat']:.4f}")
    spans = s["invalid_spans"]
    print(f"  inputs invalid {spans['measurements']['total_s']:.2f} s in {spans['measurements']['count']} spans, "
          f"request invalid {spans['request']['total_s']:.2f} s in {spans['request']['count']} spans")
    if s["counters"] or s["gate"]:
        items = list(s["counters"].items()) + [(f"gate.{k}", v) for k, v in s["gate"].items()]
        print("  counters: " + ", ".join(f"{k} {v}" for k, v in items[:12])
              + (f" (+{len(items) - 12} in the JSON)" if len(items) > 12 else ""))
    for what in ("gaps", "bad_timestamps"):
        if s[what]["count"]:
            print(f"  {what.replace('_', ' ')}: {s[what]['count']}")
    if s["late_frames"]:
        print(f"  frames older than the last tick: {s['late_frames']} (up to {s['max_late_s']:.3f} s)")
    if s.get("plot"):
        print(f"  plot: {s['plot']}")
    print(f"  -> {s['csv']}")

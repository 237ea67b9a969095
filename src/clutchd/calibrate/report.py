"""What calibration writes: the config overlay (only what was identified) and the report.

``overlay(estimates)``: the nested mapping of the config keys the identified values set
(dotted keys from ``Estimate.key`` or, for a value that sets several keys, the keys of its
``overlay`` mapping). ``markdown(...)``: every value with its uncertainty, the number of
samples or events, the key and the default it replaces, and the values not identified
with the reason. ``plots(...)``: one PNG per fit (the ``plot`` extra), or none.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from clutchd.calibrate.estimate import Estimate
from clutchd.configload import to_plain


def _set(tree: dict[str, Any], dotted: str, value: Any) -> None:
    *parents, leaf = dotted.split(".")
    node = tree
    for name in parents:
        node = node.setdefault(name, {})
    node[leaf] = value


def _get(tree: Any, dotted: str) -> Any:
    for name in dotted.split("."):
        if not isinstance(tree, dict) or name not in tree:
            return None
        tree = tree[name]
    return tree


MAX_REL_SIGMA = 0.5   # a value less sure than this (1 sigma / |value|) informs the report, not the config


def too_uncertain(e: Estimate) -> bool:
    return not (math.isfinite(e.sigma) and abs(e.sigma) <= MAX_REL_SIGMA * abs(e.value))  # type: ignore[arg-type]


def overlay_items(estimates: list[Estimate]) -> list[tuple[str, Any, Estimate]]:
    """(config key, value, estimate) of everything the overlay writes: identified values with a
    config key and an uncertainty within ``MAX_REL_SIGMA`` of the value."""
    out = []
    for e in estimates:
        if not e.identified or e.overlay is None or too_uncertain(e):
            continue
        if isinstance(e.overlay, dict):
            out += [(k, v, e) for k, v in e.overlay.items()]
        elif e.key:
            out.append((e.key, e.overlay, e))
    return out


def overlay(estimates: list[Estimate]) -> dict[str, Any]:
    tree: dict[str, Any] = {}
    for key, value, _ in overlay_items(estimates):
        _set(tree, key, list(value) if isinstance(value, tuple) else value)
    return tree


def _fmt(x: Any) -> str:
    if isinstance(x, float):
        return f"{x:.4g}"
    if isinstance(x, (list, tuple)):
        return "[" + ", ".join(_fmt(v) for v in x) + "]"
    return str(x)


def markdown(estimates: list[Estimate], base_cfg: Any, logs: list[dict], config_files: list[str],
             plots: list[str]) -> str:
    defaults = to_plain(base_cfg)
    written = {id(e) for _, _, e in overlay_items(estimates)}
    lines = ["# Calibration", "", "Logs:", ""]
    for log in logs:
        lines.append(f"- `{log['path']}`: {log.get('format', '?')}, {log.get('duration_s', 0.0):.1f} s"
                     + (f", error: {log['error']}" if "error" in log else ""))
    lines += ["", "Base config: " + (", ".join(f"`{c}`" for c in config_files) if config_files
                                     else "the embedded default"), ""]
    lines += ["## Identified", "",
              "| quantity | value | uncertainty (1 sigma) | from | config key | default | written |",
              "|---|---|---|---|---|---|---|"]
    for e in estimates:
        if not e.identified:
            continue
        kind = f" ({e.detail['kind']})" if "kind" in e.detail and "sigma" in e.name else ""
        keys = list(e.overlay) if isinstance(e.overlay, dict) else ([e.key] if e.key else [])
        default = "; ".join(_fmt(_get(defaults, k)) for k in keys) if keys else "-"
        value_written = ("; ".join(_fmt(v) for v in e.overlay.values()) if isinstance(e.overlay, dict)
                         else _fmt(e.overlay)) if id(e) in written else "no"
        note = e.detail.get("overlay_note")
        if e.overlay is not None and too_uncertain(e):
            note = (f"not written: its uncertainty is above {MAX_REL_SIGMA:.0%} of the value; "
                    "more or longer logs narrow it")
        lines.append(f"| {e.name}{kind} | {_fmt(e.value)} {e.unit} | {_fmt(e.sigma)} | {e.n} {e.n_what} | "
                     f"{', '.join(f'`{k}`' for k in keys) or '-'} | {default} | {value_written}"
                     f"{' (' + note + ')' if note else ''} |")
    missing = [e for e in estimates if not e.identified]
    lines += ["", "## Not identified", ""]
    if missing:
        lines += [f"- **{e.name}**" + (f" (`{e.key}` keeps its value)" if e.key else "") + f": {e.reason}"
                  for e in missing]
    else:
        lines.append("Everything above was identified.")
    if plots:
        lines += ["", "## Fits", ""] + [f"![{Path(p).stem}]({Path(p).name})" for p in plots]
    lines.append("")
    return "\n".join(lines)


def plots(out_dir: Path, actuator_fits: list[dict], touch_fits: list[dict], drag: dict) -> list[str]:
    """One PNG per fit (needs matplotlib; returns [] without it)."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return []
    written = []
    for i, f in enumerate(actuator_fits):
        if "fit" not in f:
            continue
        fit, x = f["fit"], f["x"]
        t, p = fit.t_meas_s, fit.p_meas_bar
        k = int(np.argmax(p > 0.3)) if np.any(p > 0.3) else 0
        sel = (t > t[k] - 1.0) & (t < t[k] + 8.0)
        fig, ax = plt.subplots(figsize=(8, 4))
        ax.plot(t[sel], p[sel], ".", ms=2, label="measured piston pressure")
        ax.plot(t[sel], fit.predict(*x)[sel], "-", label=f"model: dead {x[0] * 1e3:.1f} ms, lag {x[1] * 1e3:.1f} ms, "
                                                           f"play {x[2]:.3f} bar")
        cmd_t, cmd_p = fit.t_cmd_s, fit.p_t_bar
        sc = (cmd_t > t[k] - 1.0) & (cmd_t < t[k] + 8.0)
        ax.step(cmd_t[sc], cmd_p[sc], where="post", lw=0.8, label="CCU_1 target pressure")
        ax.set_xlabel("t (s)")
        ax.set_ylabel("bar")
        ax.legend(fontsize=8)
        ax.set_title(f"actuator: {Path(f['log']).name}")
        path = out_dir / f"actuator-{i + 1}.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        written.append(str(path))
    for i, f in enumerate(touch_fits):
        if "touch_bar" not in f:
            continue
        fig, ax = plt.subplots(figsize=(6, 4))
        ax.plot(f["p"], f["d"], ".", ms=2)
        ax.axvline(f["touch_bar"], color="k", lw=0.8, label=f"touch point {f['touch_bar']:.3f} bar")
        ax.set_xlabel("piston pressure (bar)")
        ax.set_ylabel("piston position (mm)")
        ax.legend(fontsize=8)
        ax.set_title(f"touch point: {Path(f['log']).name}")
        path = out_dir / f"touch-point-{i + 1}.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        written.append(str(path))
    if drag.get("slip_rad_s") is not None and len(drag["slip_rad_s"]):
        fig, ax = plt.subplots(figsize=(6, 4))
        s, tq = drag["slip_rad_s"], drag["t_ec_nm"]
        ax.plot(s, tq, ".", ms=1, alpha=0.3)
        b = float(np.sum(tq * s) / np.sum(s * s))
        xs = np.linspace(min(0.0, s.min()), s.max(), 10)
        ax.plot(xs, b * xs, "k-", label=f"b_drag {b:.4g} Nm s/rad")
        ax.set_xlabel("slip speed (rad/s)")
        ax.set_ylabel("T_ec, released (Nm)")
        ax.legend(fontsize=8)
        path = out_dir / "drag.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        written.append(str(path))
    return written


def finite_or_none(x: float) -> float | None:
    return x if isinstance(x, float) and math.isfinite(x) else None

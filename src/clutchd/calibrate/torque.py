"""A first torque constant l (T_e = l T_e_nom) from the logs' open-clutch engine windows.

The estimator is clutchd's own (core/netorque.py, its "windows" kind: with the clutch
released and the engine firing, J_e dw_e/dt + b_drag (w_e - w_m) = l T_e_nom + b per
window, the windows combined by their information), run by replay over the logs as one
vehicle history (``replay.replay_frames``, the live code path on the log's timeline),
with only that kind learning (``control.netorque.periods: [windows]``) and the drag the
calibration identified. Its result is (l_win, info_win, n_windows) of the final learned
state: l with the standard error 1/sqrt(info_win).

l is a learned value, not a config key: it goes in the report, not the overlay (a state
file from ``clutchd replay --save-state`` carries it to the daemon).
"""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

from clutchd import logio
from clutchd import replay
from clutchd.calibrate.estimate import Estimate
from clutchd.config import Config

MIN_WINDOWS = 3


def identify_torque_constant(paths: list[str | Path], cfg: Config, drag_nm_s_rad: float | None,
                             channel: str | None = None) -> Estimate:
    net = replace(cfg.control.netorque, periods=("windows",))
    tptm = cfg.control.tptm if drag_nm_s_rad is None else replace(cfg.control.tptm, drag_nm_s_rad=drag_nm_s_rad)
    run_cfg = replace(cfg, control=replace(cfg.control, netorque=net, tptm=tptm))
    learned = None
    discarded: dict[str, int] = {}
    for path in paths:
        frames, report = logio.iter_frames(path, None, channel)
        if report.unreadable or not frames:
            continue
        replayer, summary = replay.replay_frames(frames, run_cfg, learned=learned)
        learned = replayer.pipeline.learned_state()
        for reason, n in summary["netorque"].get("windows", {}).get("discarded", {}).items():
            discarded[reason] = discarded.get(reason, 0) + n
    name, unit = "torque constant l (open-clutch windows)", "-"
    if learned is None:
        return Estimate.missing(name, unit, "no log could be replayed")
    n = learned.n_windows
    if n < MIN_WINDOWS or not learned.info_win > 0.0:
        why = ", ".join(f"{k} {v}" for k, v in discarded.items()) or "none seen"
        return Estimate.missing(name, unit, f"{n} open-clutch engine windows accepted (need {MIN_WINDOWS}; "
                                            f"discarded: {why})", n=n, n_what="windows")
    return Estimate(name, unit, learned.l_win, 1.0 / math.sqrt(learned.info_win), n, "windows",
                    detail={"overlay_note": "a learned value, not a config key: `clutchd replay --save-state` "
                                            "over these logs carries it to the daemon",
                            "discarded": discarded})

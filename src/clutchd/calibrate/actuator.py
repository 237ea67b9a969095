"""The actuator from the log: CCU_1's target pressure p_t against ECA_1's measured piston pressure.

clutchd's own alignment model (``core.tptm.ActuatorModel``, what the adapters align with):

    p_cmd(t) = p_t(t - tau_d)                               dead time
    p_v      = valve_after(p_v, p_cmd, h/2)                 play of width h (tptm.valve_after)
    dp_a/dt  = (p_v - p_a) / tau                            first-order lag, exact ZOH

The model's output is the lag of p_v + h/2 (the command itself on the settled rising
branch, tptm's docstring); the piston pressure a sensor measures is that minus h/2, the
lag of p_v (read no lower than 0), the valve starting where the first measured pressure
says (at rest a released valve sits anywhere inside its play: h/2 after a release).
So the measured pressure is predicted as lag_tau(p_v)(t_j) at each ECA_1
frame time t_j, p_v following CCU_1 frame by frame (the play acts at each new command),
the lag integrated exactly on a 1 ms grid (``GRID_S``; the dead time is continuous, the
samples read by linear interpolation on the grid), and

    (tau_d, tau, h) = argmin sum_j (p_meas_j - lag_tau(p_v)(t_j - tau_d))^2

by Nelder-Mead from the configured values, the uncertainty from the Gauss-Newton
covariance s^2 (J^T J)^-1 at the minimum (J by finite differences). The play's width
belongs to the log's oil temperature (its median while the clutch is applied): logs at
several temperatures give a table of h against it.

Symbols and units: pressures in bar, times in s, temperatures in degC.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.optimize import minimize
from scipy.signal import lfilter

from clutchd.calibrate.estimate import Estimate
from clutchd.calibrate.reading import APPLIED, LogData
from clutchd.core.tptm import TptmParams, valve_after

GRID_S = 0.001
MIN_APPLIES = 3               # engagements (rises of p_t above ACTIVE_BAR) needed
ACTIVE_BAR = 0.3              # p_t above this: the clutch is being applied
DEAD_TIME_MAX_S = 0.3
LAG_MAX_S = 1.0
PLAY_MAX_BAR = 1.0


def _valve(p_t_bar: np.ndarray, half_bar: float, valve0_bar: float) -> np.ndarray:
    """p_v after each command, the play of tptm.valve_after, from ``valve0_bar`` (inside the play)."""
    out = np.empty(len(p_t_bar))
    valve = valve0_bar
    for k, p in enumerate(p_t_bar.tolist()):
        valve = valve_after(valve, p, half_bar)
        out[k] = valve
    return out


class ActuatorFit:
    """The least-squares problem of the module docstring for one log."""

    def __init__(self, t_cmd_s: np.ndarray, p_t_bar: np.ndarray, t_meas_s: np.ndarray, p_meas_bar: np.ndarray):
        self.t_cmd_s, self.p_t_bar = t_cmd_s, p_t_bar
        self.t_meas_s, self.p_meas_bar = t_meas_s, p_meas_bar
        self.grid_s = np.arange(t_cmd_s[0], t_meas_s[-1] + GRID_S, GRID_S)
        self._cmd_index = np.searchsorted(t_cmd_s, self.grid_s, side="right") - 1
        self._valve_cache: dict[float, np.ndarray] = {}
        # where the valve rests at the start: the first measured pressure (settled), inside the play
        self._p0_bar = float(np.median(p_meas_bar[:5])) if len(p_meas_bar) else 0.0

    def predict(self, dead_time_s: float, lag_s: float, play_bar: float) -> np.ndarray:
        """The measured pressure the model predicts at each ECA_1 frame."""
        half = 0.5 * max(play_bar, 0.0)
        key = round(half, 6)
        valve = self._valve_cache.get(key)
        if valve is None:
            p0 = min(max(self._p0_bar, self.p_t_bar[0] - key), self.p_t_bar[0] + key)
            valve = self._valve_cache[key] = _valve(self.p_t_bar, key, p0)
        # p_v on the grid (held at its first value before the first command)
        idx = self._cmd_index
        v_grid = valve[np.clip(idx, 0, None)]
        # dp/dt = (p_v - p)/tau, exact ZOH per grid step: p_k+1 = a p_k + (1 - a) p_v,k
        a = math.exp(-GRID_S / max(lag_s, 1e-4))
        p_grid = lfilter([1.0 - a], [1.0, -a], v_grid, zi=[a * v_grid[0]])[0]
        # a pressure sensor reads no less than 0 (the signal's range)
        return np.maximum(np.interp(self.t_meas_s - dead_time_s, self.grid_s + GRID_S, p_grid), 0.0)

    def residual(self, x: np.ndarray) -> np.ndarray:
        return self.p_meas_bar - self.predict(*x)

    def cost(self, x: np.ndarray) -> float:
        d, lag, h = x
        if not (0.0 <= d <= DEAD_TIME_MAX_S and 1e-3 <= lag <= LAG_MAX_S and 0.0 <= h <= PLAY_MAX_BAR):
            return 1e30
        r = self.residual(x)
        return float(r @ r)


def fit_log(log: LogData, start: tuple[float, float, float]) -> dict:
    """Dead time, lag and play of one log (module docstring), or the reason it has none."""
    if not log.has(APPLIED):
        return {"reason": "no CCU_1 target pressure in the log (clutchd's command is what the fit needs)"}
    if not log.has("piston_press_bar"):
        return {"reason": "no measured piston pressure (ECA_1.PistonPress) in the log"}
    cmd, meas = log.series[APPLIED], log.series["piston_press_bar"]
    applied = cmd.value > ACTIVE_BAR
    rises = int(np.sum(applied[1:] & ~applied[:-1]))
    if rises < MIN_APPLIES:
        return {"reason": f"{rises} applications of the clutch (p_t above {ACTIVE_BAR} bar; need {MIN_APPLIES})",
                "events": rises}
    lo, hi = cmd.t_s[0], cmd.t_s[-1]
    inside = (meas.t_s > lo + DEAD_TIME_MAX_S) & (meas.t_s <= hi)
    fit = ActuatorFit(cmd.t_s, cmd.value, meas.t_s[inside], meas.value[inside])
    x0 = np.array(start, dtype=float)
    simplex = np.array([x0, x0 + [0.01, 0.0, 0.0], x0 + [0.0, 0.3 * x0[1] + 0.01, 0.0], x0 + [0.0, 0.0, 0.05]])
    best = minimize(fit.cost, x0, method="Nelder-Mead",
                    options={"initial_simplex": simplex, "xatol": 1e-5, "fatol": 1e-9, "maxiter": 400})
    x = best.x
    r = fit.residual(x)
    n = len(r)
    s2 = float(r @ r) / max(n - 3, 1)
    steps = np.array([5e-4, 1e-3, 2e-3])
    jac = np.column_stack([(fit.residual(x + e) - fit.residual(x - e)) / (2.0 * e[i])
                           for i, e in enumerate(np.diag(steps))])
    try:
        cov = s2 * np.linalg.inv(jac.T @ jac)
        sd = np.sqrt(np.maximum(np.diag(cov), 0.0))
    except np.linalg.LinAlgError:
        sd = np.full(3, math.nan)
    oil = log.series.get("oil_temp_degc")
    oil_degc = math.nan
    if oil is not None and len(oil):
        at = oil.at(cmd.t_s[applied])
        at = at[np.isfinite(at)]
        oil_degc = float(np.median(at)) if len(at) else math.nan
    return {"dead_time_s": float(x[0]), "lag_s": float(x[1]), "play_bar": float(x[2]),
            "sd": [float(v) for v in sd], "samples": n, "events": rises, "rms_bar": math.sqrt(s2),
            "oil_degc": oil_degc, "converged": bool(best.success), "fit": fit, "x": x}


def identify_actuator(logs: list[LogData], tptm: TptmParams) -> tuple[list[Estimate], list[dict]]:
    """Dead time and lag pooled over the logs, the play per log's oil temperature; and per log."""
    start = (tptm.actuator_delay_s, max(tptm.actuator_lag_s, 0.01), float(np.mean(tptm.actuator_play_bar)))
    fits = []
    for log in logs:
        res = fit_log(log, start)
        res["log"] = log.path
        fits.append(res)
    ok = [f for f in fits if "dead_time_s" in f and f["converged"] and all(np.isfinite(f["sd"]))]
    reasons = "; ".join(f"{f['log']}: {f.get('reason', 'the fit did not converge')}"
                        for f in fits if f not in ok)
    if not ok:
        why = reasons or "no log"
        return ([Estimate.missing("actuator dead time", "s", why, "control.tptm.actuator_delay_s"),
                 Estimate.missing("actuator lag", "s", why, "control.tptm.actuator_lag_s"),
                 Estimate.missing("actuator play (mean of the logs)", "bar", why,
                                  "control.tptm.actuator_play_bar")], fits)
    out = []
    for i, (name, unit, key) in enumerate((("actuator dead time", "s", "control.tptm.actuator_delay_s"),
                                           ("actuator lag", "s", "control.tptm.actuator_lag_s"))):
        values = np.array([f["x"][i] for f in ok])
        w = np.array([1.0 / max(f["sd"][i], 1e-9) ** 2 for f in ok])
        value = float(np.sum(w * values) / w.sum())
        # the logs' spread beyond their own uncertainty counts too (a vehicle, not one log); the
        # dead time also carries the grid's resolution (the Gauss-Newton figure alone is ~0.1 ms)
        sd = math.sqrt(1.0 / w.sum() + (GRID_S ** 2 / 12.0 if i == 0 else 0.0))
        if len(ok) > 1:
            sd = max(sd, float(np.std(values, ddof=1)) / math.sqrt(len(ok)))
        e = Estimate(name, unit, value, sd, sum(f["events"] for f in ok), "applications", key,
                     round(value, 4), detail={"per_log": [(f["log"], f["x"][i], f["sd"][i]) for f in ok]})
        out.append(e)
    # the play: one width per log at its oil temperature
    points = sorted((f["oil_degc"], f["play_bar"], f["sd"][2], f["events"], f["log"]) for f in ok
                    if math.isfinite(f["oil_degc"]))
    if not points:
        out.append(Estimate.missing("actuator play (mean of the logs)", "bar",
                                    "no oil temperature (ECA_1.OilTemp) in the logs", "control.tptm.actuator_play_bar"))
        return out, fits
    play = Estimate("actuator play (mean of the logs)", "bar", float(np.mean([p[1] for p in points])),
                    float(math.sqrt(sum(p[2] ** 2 for p in points)) / len(points)), sum(p[3] for p in points),
                    "applications", "control.tptm.actuator_play_bar",
                    detail={"per_log": [(p[4], p[1], p[2]) for p in points],
                            "by_oil_degc": [(p[0], p[1], p[2]) for p in points]})
    temps = _distinct_temps(points)
    if len(temps) >= 2:
        play.overlay = {"control.tptm.actuator_play_temp_degc": [round(t, 1) for t, _ in temps],
                        "control.tptm.actuator_play_bar": [round(max(h, 0.0), 4) for _, h in temps]}
    else:
        # one temperature: the configured table scaled through the measured point (its shape kept)
        t0, h0 = temps[0]
        nominal = float(np.interp(t0, tptm.actuator_play_temp_degc, tptm.actuator_play_bar))
        factor = h0 / nominal if nominal > 0 else 1.0
        play.overlay = {"control.tptm.actuator_play_temp_degc": list(tptm.actuator_play_temp_degc),
                        "control.tptm.actuator_play_bar": [round(min(max(h * factor, 0.0), 1.99), 4)
                                                           for h in tptm.actuator_play_bar]}
    out.append(play)
    out += [Estimate(f"actuator play at {t:.0f} degC ({log})", "bar", h, sd, n, "applications",
                     detail={"log": log, "oil_degc": t}) for t, h, sd, n, log in points]
    return out, fits


def _distinct_temps(points: list[tuple]) -> list[tuple[float, float]]:
    """Play widths at oil temperatures at least 5 K apart (closer ones averaged)."""
    groups: list[list[tuple]] = []
    for p in points:
        if groups and p[0] - groups[-1][0][0] < 5.0:
            groups[-1].append(p)
        else:
            groups.append([p])
    return [(float(np.mean([p[0] for p in g])), float(np.mean([p[1] for p in g]))) for g in groups]

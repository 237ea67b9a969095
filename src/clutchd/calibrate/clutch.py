"""The pack: its drag from released slip, its touch point from piston position against pressure.

Drag (``control.tptm.drag_nm_s_rad``, b_drag). With the clutch released and settled (the
piston at rest, p_t 0 for ``OPEN_SETTLE_S``) and the engine running, the engine side
carries only the drag (method.md's driveline, clutch open):

    T_ec = T_e - J_e dw_e/dt = b_drag (w_e - w_m)

T_e = l T_e_nom with the config's torque constant (its ``netorque.l_init``), J_e the
config's (``driveline.J_e_kgm2``, a data-sheet value), dw_e/dt the slope of a
least-squares line over ``DERIV_S`` of w_e (no raw differences of a noisy speed).
b_drag = sum(T_ec s) / sum(s^2), s = w_e - w_m: a line through 0, as the model has no
offset. The engine ECU's slow map errors are not noise per tick: the uncertainty comes
from resampling blocks of ``BLOCK_S`` (a block bootstrap), so an error that drifts over a
minute widens it as it should.

Touch point (the pressure where the pack is reached). ECA_1 carries the piston position
d_a and the piston pressure p_a of one instant: below the touch point the piston moves
against its return spring (steep, linear), above it against the pack (flat). The
touch point is the pressure at the knot of a continuous fit of the pressure against the
position (the pressure sensor's noise, 0.02 bar, is the larger one: it belongs in the
dependent variable, or it rounds the corner and moves it), linear below, quadratic above:

    p = p_k + b_1 min(d_a - d_k, 0) + b_2 max(d_a - d_k, 0) + b_3 max(d_a - d_k, 0)^2

on the samples with the piston off its rest (d_a > ``REST_MM``), d_k by a grid search of
the least squares: first on those of the lowest 2.5 bar, then only up to the position about ``ABOVE_BAR``
above the knot's pressure (one sample set per search, so the sums compare); p_k the
touch point, its uncertainty by a bootstrap of the samples.
The touch point belongs to the log's oil temperature (median over those samples); the
map's zero (``control.tptm.pressure_bar``, its last pressure of zero torque lambda_n)
follows as the touch point at ``tptm.temp_ref_degc`` (by ``tptm.touch_point_per_k_bar``)
plus half the play (the target pressure at which the rising branch reaches it,
tptm.ActuatorModel: beta then starts near 0).

Symbols and units: torques in Nm, speeds in rad/s, pressures in bar, positions in mm.
"""

from __future__ import annotations

import math

import numpy as np

from clutchd.calibrate.estimate import Estimate
from clutchd.calibrate.reading import APPLIED, LogData
from clutchd.config import Config

OPEN_SETTLE_S = 1.0
DERIV_S = 0.2
BLOCK_S = 20.0
ENGINE_RUNNING_RAD_S = 400.0 * 2.0 * math.pi / 60.0
MIN_SLIP_RAD_S = 10.0
MIN_OPEN_S = 20.0
REST_MM = 0.3
ABOVE_BAR = 1.0
MIN_TOUCH_SAMPLES = 30
RETURN_SIDE = 0.9           # samples below this fraction of the knot's position are on the return spring
MIN_RETURN_SAMPLES = 30
BOOTSTRAP = 200


def _slope(t_s: np.ndarray, x: np.ndarray, half_s: float) -> np.ndarray:
    """dx/dt at each sample: the least-squares line over +-half_s (a centred window)."""
    out = np.full(len(x), np.nan)
    if len(x) < 3:
        return out
    period = float(np.median(np.diff(t_s)))
    m = max(int(round(half_s / period)), 1)
    k = np.arange(-m, m + 1, dtype=float)
    weights = k / (np.sum(k * k) * period)
    conv = np.convolve(x, weights[::-1], mode="same")
    out[m:-m] = conv[m:-m]
    return out


def open_clutch_samples(log: LogData, cfg: Config) -> dict | None:
    """T_ec and the slip at the engine's frames while released and settled; None without them."""
    need = ("eng_speed_rad_s", "mot_speed_rad_s", "eng_torque_nom_nm")
    if not all(log.has(a) for a in need):
        return {"reason": "the log lacks " + ", ".join(a for a in need if not log.has(a))}
    eng = log.series["eng_speed_rad_s"]
    t = eng.t_s
    w_e = eng.value
    w_m = log.series["mot_speed_rad_s"].at(t)
    t_nom = log.series["eng_torque_nom_nm"].at(t)
    open_now = np.ones(len(t), dtype=bool)
    if log.has(APPLIED):
        cmd = log.series[APPLIED]
        applied_t = cmd.t_s[cmd.value > 0.0]
        # released for OPEN_SETTLE_S: no p_t > 0 within that time before
        if len(applied_t):
            last = np.searchsorted(applied_t, t, side="right") - 1
            since = np.where(last >= 0, t - applied_t[np.clip(last, 0, None)], np.inf)
            open_now &= since > OPEN_SETTLE_S
    if log.has("piston_pos_mm"):
        pos = log.series["piston_pos_mm"].at(t)
        open_now &= np.nan_to_num(pos, nan=np.inf) < 0.05
    elif not log.has(APPLIED):
        return {"reason": "neither CCU_1's target pressure nor the piston position says when the clutch is open"}
    dw_e = _slope(t, w_e, DERIV_S / 2.0)
    slip = w_e - w_m
    ok = (open_now & (w_e > ENGINE_RUNNING_RAD_S) & (np.abs(slip) > MIN_SLIP_RAD_S)
          & np.isfinite(dw_e) & np.isfinite(t_nom) & np.isfinite(slip))
    period = float(np.median(np.diff(t)))
    if ok.sum() * period < MIN_OPEN_S:
        return {"reason": f"{ok.sum() * period:.1f} s with the clutch released and settled, the engine running "
                          f"and slipping (need {MIN_OPEN_S:.0f} s)"}
    line = cfg.control.driveline
    l_torque = cfg.control.netorque.l_init if hasattr(cfg.control.netorque, "l_init") else 1.0
    t_ec = l_torque * t_nom[ok] - line.J_e_kgm2 * dw_e[ok]
    return {"t_s": t[ok], "t_ec_nm": t_ec, "slip_rad_s": slip[ok], "period_s": period}


def identify_drag(logs: list[LogData], cfg: Config) -> tuple[Estimate, dict]:
    """b_drag over every log's released, settled samples (module docstring)."""
    parts, reasons = [], []
    for log in logs:
        res = open_clutch_samples(log, cfg)
        if "reason" in res:
            reasons.append(f"{log.path}: {res['reason']}")
            continue
        parts.append(res)
    key = "control.tptm.drag_nm_s_rad"
    if not parts:
        return Estimate.missing("pack drag", "Nm s/rad", "; ".join(reasons), key), {}
    t_ec = np.concatenate([p["t_ec_nm"] for p in parts])
    slip = np.concatenate([p["slip_rad_s"] for p in parts])
    # blocks of BLOCK_S per log (the block index carries the log too)
    blocks = np.concatenate([np.floor((p["t_s"] - p["t_s"][0]) / BLOCK_S) + 1e6 * i for i, p in enumerate(parts)])
    b = float(np.sum(t_ec * slip) / np.sum(slip * slip))
    ids = np.unique(blocks)
    num = np.array([np.sum(t_ec[blocks == i] * slip[blocks == i]) for i in ids])
    den = np.array([np.sum(slip[blocks == i] ** 2) for i in ids])
    rng = np.random.default_rng(0)
    boot = []
    for _ in range(BOOTSTRAP):
        pick = rng.integers(0, len(ids), len(ids))
        boot.append(np.sum(num[pick]) / np.sum(den[pick]))
    sd = float(np.std(boot)) if len(ids) > 1 else math.nan
    e = Estimate("pack drag", "Nm s/rad", b, sd, len(t_ec), "samples", key)
    if b < 0.0:
        e.reason = f"the fit gives a negative drag ({b:.4g} Nm s/rad): the engine torque's errors exceed it"
        e.value = None
        return e, {"t_ec_nm": t_ec, "slip_rad_s": slip}
    e.overlay = round(b, 5)
    e.detail = {"blocks": int(len(ids)), "slip_mean_rad_s": float(np.mean(slip)),
                "torque_mean_nm": float(np.mean(t_ec)),
                "note": reasons}
    return e, {"t_ec_nm": t_ec, "slip_rad_s": slip}


def _knot_fit(d: np.ndarray, p: np.ndarray, knots_mm: np.ndarray, cap_mm: float) -> tuple[float, float, float]:
    """(knot position, pressure there, SSE) of the continuous fit of p against d_a (module
    docstring) on the samples below ``cap_mm``: one set for every knot, so their SSEs compare."""
    best = (math.nan, math.nan, math.inf)
    sel = d < cap_mm
    if sel.sum() < 10:
        return best
    ds, ps = d[sel], p[sel]
    ones = np.ones(len(ds))
    for k in knots_mm:
        x = ds - k
        up = np.maximum(x, 0.0)
        reg = np.column_stack([ones, np.minimum(x, 0.0), up, up * up])
        coef, *_ = np.linalg.lstsq(reg, ps, rcond=None)
        r = ps - reg @ coef
        sse = float(r @ r)
        if sse < best[2]:
            best = (float(k), float(coef[0]), sse)
    return best


def identify_touch_point(log: LogData) -> dict:
    """The touch point of one log at its oil temperature, or the reason there is none."""
    if not (log.has("piston_pos_mm") and log.has("piston_press_bar")):
        return {"reason": "no piston position and pressure (ECA_1.PistonPos, PistonPress) in the log"}
    pos, press = log.series["piston_pos_mm"], log.series["piston_press_bar"]
    if len(pos) != len(press) or not np.array_equal(pos.t_s, press.t_s):
        press_v = press.at(pos.t_s)
    else:
        press_v = press.value
    d, p = pos.value, press_v
    sel = np.isfinite(d) & np.isfinite(p) & (d > REST_MM)
    d, p = d[sel], p[sel]
    if len(d) < MIN_TOUCH_SAMPLES:
        return {"reason": f"{len(d)} samples with the piston off its rest (need {MIN_TOUCH_SAMPLES})"}
    d_lo, d_hi = float(np.min(d)), float(np.max(d))   # (not a quantile: a log locked most of its time)
    coarse = np.linspace(d_lo + 0.05 * (d_hi - d_lo), d_hi - 0.02 * (d_hi - d_lo), 200)
    # the pressure is the dependent variable: its sensor noise is the larger one, the position's
    # (a few um) hardly moves a pressure on the steep side of the pack
    # (a first look over the lowest 2.5 bar: the knot, roughly; a lock pressure far up the
    # pack's curve would bend a quadratic away from it)
    low = p < float(np.min(p)) + 2.5
    k0, p0, _ = _knot_fit(d[low], p[low], coarse, math.inf)
    if not math.isfinite(k0):
        return {"reason": "no knot fits"}
    # then only up to about ABOVE_BAR above the knot (the pack's curve kept short)
    above = (p > p0 + 0.9 * ABOVE_BAR) & (p < p0 + 1.1 * ABOVE_BAR)
    cap = float(np.median(d[above])) if above.sum() >= 5 else math.inf
    step = (d_hi - d_lo) / 2000.0
    k, touch, _ = _knot_fit(d, p, np.arange(k0 - 100 * step, k0 + 100 * step, step), cap)
    rng = np.random.default_rng(0)
    boot = []
    for _ in range(60):
        pick = rng.integers(0, len(p), len(p))
        _, pb, _ = _knot_fit(d[pick], p[pick], np.arange(k - 40 * step, k + 40 * step, 2 * step), cap)
        if math.isfinite(pb):
            boot.append(pb)
    # the return spring's side must hold enough samples clearly below the knot to see the
    # slope change (a fast fill passes it in a few: the knot is then only the pack's curve)
    n_steep = int(np.sum(d < RETURN_SIDE * k))
    if n_steep < MIN_RETURN_SAMPLES:
        return {"reason": f"{n_steep} samples on the return spring's side (below {RETURN_SIDE:.0%} of the knot's "
                          f"{k:.2f} mm; need {MIN_RETURN_SAMPLES}): the piston passes it too fast to see the slope "
                          f"change", "samples": int(len(p))}
    oil = log.series.get("oil_temp_degc")
    oil_degc = math.nan
    if oil is not None and len(oil):
        at = oil.at(pos.t_s[sel])
        at = at[np.isfinite(at)]
        oil_degc = float(np.median(at)) if len(at) else math.nan
    return {"touch_bar": touch, "touch_mm": k, "sd": float(np.std(boot)) if len(boot) > 5 else math.nan,
            "samples": int(len(p)), "steep_samples": n_steep, "oil_degc": oil_degc, "p": p, "d": d}


def touch_estimates(logs: list[LogData], cfg: Config, play: Estimate | None) -> tuple[list[Estimate], list[dict]]:
    """The touch point per log, referred to ``tptm.temp_ref_degc``, and the map's zero from it."""
    tptm = cfg.control.tptm
    fits = []
    for log in logs:
        res = identify_touch_point(log)
        res["log"] = log.path
        fits.append(res)
    ok = [f for f in fits if "touch_bar" in f and math.isfinite(f["sd"]) and math.isfinite(f["oil_degc"])]
    if not ok:
        why = "; ".join(f"{f['log']}: {f.get('reason', 'no oil temperature')}" for f in fits) or "no log"
        return [Estimate.missing("touch point", "bar", why, "control.tptm.pressure_bar")], fits
    # referred to temp_ref_degc by the configured slope
    refs = [(f["touch_bar"] - tptm.touch_point_per_k_bar * (f["oil_degc"] - tptm.temp_ref_degc), f) for f in ok]
    w = np.array([1.0 / max(f["sd"], 1e-4) ** 2 for _, f in refs])
    value = float(np.sum(w * [r for r, _ in refs]) / w.sum())
    sd = math.sqrt(1.0 / w.sum())
    touch = Estimate("touch point at temp_ref_degc", "bar", value, sd, sum(f["samples"] for f in ok), "samples",
                     "control.tptm.pressure_bar",
                     detail={"per_log": [(f["log"], f["touch_bar"], f["sd"], f["oil_degc"]) for f in ok],
                             "temp_ref_degc": tptm.temp_ref_degc, "per_k_bar": tptm.touch_point_per_k_bar})
    # the map's zero: lambda_n = touch point + h/2 at temp_ref (the rising branch's target pressure)
    table_p, table_t = list(tptm.pressure_bar), list(tptm.torque_nm)
    zero_idx = max(i for i, tq in enumerate(table_t) if tq == 0.0)
    lambda_n = table_p[zero_idx]
    half_play = 0.0
    if play is not None and play.identified and isinstance(play.overlay, dict):
        half_play = 0.5 * float(np.interp(tptm.temp_ref_degc, play.overlay["control.tptm.actuator_play_temp_degc"],
                                          play.overlay["control.tptm.actuator_play_bar"]))
    shift = value + half_play - lambda_n
    new_p = [round(x + shift, 4) if i > 0 else 0.0 for i, x in enumerate(table_p)]
    if all(b > a for a, b in zip(new_p, new_p[1:])):
        touch.overlay = new_p
        touch.detail["map_zero_bar"] = value + half_play
        touch.detail["map_zero_default_bar"] = lambda_n
    else:
        touch.detail["overlay_note"] = "not written: the shifted map would not be increasing"
    per_log = [Estimate(f"touch point at {f['oil_degc']:.0f} degC ({f['log']})", "bar", f["touch_bar"], f["sd"],
                        f["samples"], "samples", detail={"log": f["log"], "oil_degc": f["oil_degc"]}) for f in ok]
    return [touch] + per_log, fits

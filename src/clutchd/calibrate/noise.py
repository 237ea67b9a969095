"""Sensor noise of a speed or torque signal: sigma, kind (white or angle-like), crank ripple.

The signal is high-passed window by window: in each window of ``WINDOW`` consecutive
frames (no frame lost inside it) the least-squares fit of a cubic in time, and for the
engine speed also the firing ripple ``a cos(n_f theta) + b sin(n_f theta)`` (theta the
crank angle integrated from the measured speed itself), is taken off; r = (I - P) x is
what is left. For noise n of autocovariance sigma^2 (I + rho T) (T: ones beside the
diagonal; rho = 0 white, rho = -1/2 an angle sensor's difference, sensors.py) plus the
quantization's white step^2/12, the sums over the windows

    S0 = sum r_k^2      = sigma^2 (A0 + rho B0) + q A0,     A0 = tr(I - P),  B0 = tr((I - P) T)
    S1 = sum r_k r_k+1  = sigma^2 (A1 + rho B1) + q A1,     A1 = tr(D (I - P)),  B1 = tr(D (I - P) T (I - P))

(D the one-step shift, q = step^2/12) are linear in u = sigma^2 and v = sigma^2 rho: two
equations, solved exactly, so the fit's own high pass biases neither sigma nor rho (the
naive lag-1 autocorrelation of r would read about -0.1 for white noise). The kind is the
nearer of white (rho 0) and angle (rho -1/2). The uncertainty comes from resampling the
windows (bootstrap). Windows where the signal itself moves more than noise (a shift, a
clutch lock-up, the lash crossed) are trimmed: a window whose S0 per degree of freedom is
beyond ``TRIM`` x the median is left out. Pure noise windows beyond it are left out too:
for a window's S0 ~ chi^2 with nu = tr(I - P) degrees of freedom, cut at x_c = TRIM x its
median, the kept ones' mean is nu F_nu+2(x_c) / F_nu(x_c), and the sums are divided by
that ratio (about 1 % at nu = 28).
A window with a sample at exactly 0 on a signal that cannot go below 0 (a speed sensor at
standstill, clipped or dropped out) is left out too.

The ripple amplitude sqrt(a^2 + b^2) per window is regressed on the window's mean engine
torque (``max(T_e_nom, 0)``): a_0 + a_T T, the model of sensors.py's CrankRipple.

Symbols and units: speeds in rpm here (the config's unit for these sigmas), torques in Nm.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.stats import chi2

from clutchd.calibrate.estimate import Estimate
from clutchd.calibrate.reading import LogData, Series

WINDOW = 32            # frames per window (0.32 s at 10 ms)
POLY_DEGREE = 3
TRIM = 1.8             # windows with S0 beyond this x the median are left out (the drive's shifts, lash)
MIN_WINDOWS = 20
FIRINGS_PER_REV = 2.0  # a 4-cylinder fires twice per revolution (CrankRipple's n_f)
ALIAS_MIN_RAD = 0.35   # ripple aliased within this of 0 (mod 2 pi) per frame: not separable from the signal
BOOTSTRAP = 200
RAD_S_TO_RPM = 60.0 / (2.0 * math.pi)

# (TickInputs attribute, name, unit, scale to the unit, cannot be negative)
SIGNALS = (
    ("eng_speed_rad_s", "eng_speed", "rpm", RAD_S_TO_RPM, True),
    ("mot_speed_rad_s", "mot_speed", "rpm", RAD_S_TO_RPM, False),
    ("trans_in_speed_rad_s", "trans_in_speed", "rpm", RAD_S_TO_RPM, True),
    ("wheel_speed_rad_s", "wheel_speed", "rpm", RAD_S_TO_RPM, True),
    ("mot_torque_nm", "mot_torque", "Nm", 1.0, False),
    ("eng_torque_nom_nm", "eng_torque_nom", "Nm", 1.0, False),
)


def _windows(t_s: np.ndarray, n: int) -> list[int]:
    """Start indices of non-overlapping runs of ``n`` frames without a lost frame inside."""
    if len(t_s) < n:
        return []
    dt = np.diff(t_s)
    period = float(np.median(dt))
    broken = np.flatnonzero((dt > 1.5 * period) | (dt < 0.5 * period))
    starts, i = [], 0
    for b in list(broken) + [len(t_s) - 1]:
        while i + n <= b + 1:
            starts.append(i)
            i += n
        i = b + 1
    return starts


def _moments(resid_op: np.ndarray) -> tuple[float, float, float, float]:
    """(A0, B0, A1, B1) of the module docstring for the residual operator I - P."""
    n = resid_op.shape[0]
    t = np.eye(n, k=1) + np.eye(n, k=-1)
    m = resid_op @ t @ resid_op
    a0 = float(np.trace(resid_op))
    b0 = float(np.trace(m))
    a1 = float(np.trace(resid_op, offset=1))
    b1 = float(np.trace(m, offset=1))
    return a0, b0, a1, b1


def _solve(s0: float, s1: float, m: np.ndarray, q: float) -> tuple[float, float]:
    """(sigma^2, rho) from the sums and the summed moments m = (A0, B0, A1, B1)."""
    a0, b0, a1, b1 = m
    mat = np.array([[a0, b0], [a1, b1]])
    rhs = np.array([s0 - q * a0, s1 - q * a1])
    u, v = np.linalg.solve(mat, rhs)
    return float(u), float(v / u) if u > 0 else math.nan


def signal_noise(series: Series, scale: float, nonnegative: bool, ripple_of: Series | None = None,
                 torque: Series | None = None) -> dict:
    """The noise of one signal (module docstring). ``ripple_of``: fit the firing ripple on the
    crank angle of this speed (rad/s) too; ``torque``: the engine torque for its amplitude."""
    t_s, x = series.t_s, series.value * scale
    starts = _windows(t_s, WINDOW)
    tau = np.linspace(-1.0, 1.0, WINDOW)
    poly = np.vander(tau, POLY_DEGREE + 1)
    period_s = float(np.median(np.diff(t_s))) if len(t_s) > 1 else math.nan
    p_poly = poly @ np.linalg.pinv(poly)
    moments_poly = _moments(np.eye(WINDOW) - p_poly)
    rows = []   # per window: s0, s1, A0, B0, A1, B1, ripple amplitude, mean torque
    for i in starts:
        xw = x[i:i + WINDOW]
        if nonnegative and np.any(xw == 0.0):
            continue
        amp = math.nan
        t_mean = math.nan
        if ripple_of is not None:
            w = series.value[i:i + WINDOW]          # rad/s
            # crank angle from the measured speed, trapezoid on the frame grid
            theta = np.concatenate(([0.0], np.cumsum(0.5 * (w[1:] + w[:-1]) * period_s)))
            step_rad = (FIRINGS_PER_REV * float(np.mean(w)) * period_s) % (2.0 * math.pi)
            if min(step_rad, 2.0 * math.pi - step_rad) < ALIAS_MIN_RAD:
                continue
            reg = np.column_stack([poly, np.cos(FIRINGS_PER_REV * theta), np.sin(FIRINGS_PER_REV * theta)])
            coef, *_ = np.linalg.lstsq(reg, xw, rcond=None)
            amp = math.hypot(coef[-2], coef[-1])
            resid_op = np.eye(WINDOW) - reg @ np.linalg.pinv(reg)
            m = _moments(resid_op)
            r = xw - reg @ coef
            if torque is not None:
                t_mean = float(np.nanmean(torque.at(t_s[i:i + WINDOW])))
        else:
            r = xw - p_poly @ xw
            m = moments_poly
        rows.append((float(r @ r), float(r[:-1] @ r[1:]), *m, amp, t_mean))
    if len(rows) < MIN_WINDOWS:
        return {"windows": len(rows), "reason": f"{len(rows)} usable windows of {WINDOW} frames "
                                                f"(need {MIN_WINDOWS}: the signal is missing, at 0 or moving)"}
    a = np.array(rows)
    per = a[:, 0] / a[:, 2]
    keep = per <= TRIM * np.median(per)
    a = a[keep].copy()
    q = (series.step * scale) ** 2 / 12.0
    # the trim's own bias on pure noise windows (module docstring)
    nu = float(np.median(a[:, 2]))
    x_c = TRIM * chi2.median(nu)
    kept_mean = float(chi2.cdf(x_c, nu + 2) / chi2.cdf(x_c, nu))
    a[:, 0:2] /= kept_mean
    sums = a[:, :6].sum(axis=0)
    sigma2, rho = _solve(sums[0], sums[1], sums[2:6], q)
    rng = np.random.default_rng(0)
    boot_s, boot_r = [], []
    for _ in range(BOOTSTRAP):
        pick = a[rng.integers(0, len(a), len(a)), :6].sum(axis=0)
        s2, r_ = _solve(pick[0], pick[1], pick[2:6], q)
        if s2 > 0:
            boot_s.append(math.sqrt(s2))
            boot_r.append(r_)
    if not sigma2 > 0.0:
        return {"windows": int(len(a)), "reason": f"no noise above the bus resolution ({series.step * scale:g}: "
                                                  f"its step^2/12 holds all the variance)"}
    out = {"windows": int(len(a)), "trimmed": int((~keep).sum()), "samples": int(len(a) * WINDOW),
           "sigma": math.sqrt(sigma2) if sigma2 > 0 else math.nan, "sigma_sd": float(np.std(boot_s)),
           "rho": rho, "rho_sd": float(np.std(boot_r)), "kind": "angle" if rho < -0.25 else "white",
           "quantization_step": series.step * scale}
    if ripple_of is not None:
        amp, tq = a[:, 6], a[:, 7]
        ok = np.isfinite(amp) & np.isfinite(tq)
        # E[amp^2] = A^2 + 2 sigma^2 / N (the fit's own noise): taken off before the regression
        amp2 = np.maximum(amp[ok] ** 2 - 2.0 * max(sigma2, 0.0) / WINDOW, 0.0)
        amp_c = np.sqrt(amp2)
        load = np.maximum(tq[ok], 0.0)
        if ok.sum() >= MIN_WINDOWS:
            reg = np.column_stack([np.ones(ok.sum()), load])
            if np.ptp(load) < 5.0:   # one load only: the amplitude at it
                reg = reg[:, :1]
            coef, res, *_ = np.linalg.lstsq(reg, amp_c, rcond=None)
            dof = max(len(amp_c) - reg.shape[1], 1)
            s2 = float(np.sum((amp_c - reg @ coef) ** 2)) / dof
            cov = s2 * np.linalg.inv(reg.T @ reg)
            out["ripple_rpm"] = float(coef[0])
            out["ripple_rpm_sd"] = math.sqrt(cov[0, 0])
            out["ripple_per_nm"] = float(coef[1]) if reg.shape[1] > 1 else math.nan
            out["ripple_per_nm_sd"] = math.sqrt(cov[1, 1]) if reg.shape[1] > 1 else math.nan
            out["ripple_windows"] = int(ok.sum())
    return out


def identify_noise(logs: list[LogData]) -> dict[str, dict]:
    """Per signal, the noise over all logs' windows pooled (each log's windows analysed in it)."""
    results: dict[str, dict] = {}
    for attr, name, unit, scale, nonneg in SIGNALS:
        per_log = []
        for log in logs:
            if not log.has(attr, WINDOW * MIN_WINDOWS):
                continue
            ripple = log.series[attr] if attr == "eng_speed_rad_s" else None
            res = signal_noise(log.series[attr], scale, nonneg, ripple, log.series.get("eng_torque_nom_nm"))
            res["log"] = log.path
            per_log.append(res)
        results[name] = {"unit": unit, "per_log": per_log, **_pool(per_log)}
    return results


def _pool(per_log: list[dict]) -> dict:
    """The logs' sigmas and rhos combined by their uncertainties; the reason if none."""
    ok = [r for r in per_log if math.isfinite(r.get("sigma", math.nan)) and r.get("sigma_sd", 0) > 0]
    if not ok:
        reasons = "; ".join(f"{r['log']}: {r['reason']}" for r in per_log if "reason" in r)
        return {"reason": reasons or "no log carries the signal"}
    w = np.array([1.0 / r["sigma_sd"] ** 2 for r in ok])
    sigma = float(np.sum(w * [r["sigma"] for r in ok]) / w.sum())
    wr = np.array([1.0 / max(r["rho_sd"], 1e-6) ** 2 for r in ok])
    rho = float(np.sum(wr * [r["rho"] for r in ok]) / wr.sum())
    out = {"sigma": sigma, "sigma_sd": math.sqrt(1.0 / w.sum()), "rho": rho, "rho_sd": math.sqrt(1.0 / wr.sum()),
           "kind": "angle" if rho < -0.25 else "white", "samples": sum(r["samples"] for r in ok)}
    rip = [r for r in ok if "ripple_rpm" in r]
    if rip:
        best = max(rip, key=lambda r: r["ripple_windows"])
        for k in ("ripple_rpm", "ripple_rpm_sd", "ripple_per_nm", "ripple_per_nm_sd", "ripple_windows"):
            out[k] = best[k]
    return out


def noise_estimates(noise: dict[str, dict]) -> list[Estimate]:
    """The noise results as Estimates, with the config keys they set (where a key means that)."""
    out = []
    keys = {"eng_speed": "control.observer.fused.eng_speed_sigma_rpm",
            "mot_torque": "control.observer.fused.mot_torque_sigma_nm"}
    for name, res in noise.items():
        label = f"{name} noise sigma"
        if "sigma" not in res:
            out.append(Estimate.missing(label, res["unit"], res.get("reason", "?"), keys.get(name, "")))
            continue
        e = Estimate(label, res["unit"], res["sigma"], res["sigma_sd"], res["samples"], "samples",
                     keys.get(name, ""), detail={"kind": res["kind"], "rho": res["rho"], "rho_sd": res["rho_sd"]})
        if name == "eng_speed":
            # the fused estimator's w_e sigma holds the ripple too: its RMS at idle, a/sqrt(2)
            ripple = res.get("ripple_rpm", 0.0)
            e.overlay = round(math.sqrt(res["sigma"] ** 2 + 0.5 * ripple ** 2), 3)
            e.detail["overlay_note"] = "sqrt(sigma^2 + ripple^2/2): the key holds the ripple too"
        elif name == "mot_torque":
            e.overlay = round(res["sigma"], 3)
        elif name == "mot_speed":
            e.detail["overlay_note"] = ("not written: control.observer.fused.mot_speed_sigma_rpm also holds what "
                                        "the motor side's model misses, which the sensor's noise does not measure")
        out.append(e)
        out.append(Estimate(f"{name} noise lag-1 autocorrelation", "-", res["rho"], res["rho_sd"], res["samples"],
                            detail={"kind": res["kind"]}))
        if "ripple_rpm" in res:
            out.append(Estimate("eng_speed crank ripple at idle", "rpm", res["ripple_rpm"], res["ripple_rpm_sd"],
                                res["ripple_windows"], "windows"))
            if math.isfinite(res.get("ripple_per_nm", math.nan)):
                out.append(Estimate("eng_speed crank ripple per Nm", "rpm/Nm", res["ripple_per_nm"],
                                    res["ripple_per_nm_sd"], res["ripple_windows"], "windows"))
    return out

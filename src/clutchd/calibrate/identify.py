"""All the identifications over a vehicle's logs: the Estimates and the fits behind them.

The functional core of ``clutchd calibrate``: logs already read (``reading.read_log``) in,
Estimates and the fits' data out; no files. Each quantity's module says how:

    noise.py      sensor noise per speed and torque signal, its kind, the crank ripple
    actuator.py   dead time, lag and play from CCU_1's target against ECA_1's pressure
    clutch.py     the pack's drag from released slip, the touch point from d_a against p_a
    torque.py     a first torque constant from open-clutch engine windows (replayed: it reads
                  the log files again, the one part that does)
"""

from __future__ import annotations

import logging
import warnings
from dataclasses import dataclass, field
from typing import Any

from clutchd.calibrate.actuator import identify_actuator
from clutchd.calibrate.clutch import identify_drag, touch_estimates
from clutchd.calibrate.estimate import Estimate
from clutchd.calibrate.noise import identify_noise, noise_estimates
from clutchd.calibrate.reading import LogData
from clutchd.calibrate.torque import identify_torque_constant
from clutchd.config import Config

log = logging.getLogger("clutchd")


@dataclass
class Calibration:
    estimates: list[Estimate]
    noise: dict[str, dict] = field(default_factory=dict)
    actuator_fits: list[dict] = field(default_factory=list)
    touch_fits: list[dict] = field(default_factory=list)
    drag_data: dict[str, Any] = field(default_factory=dict)

    def get(self, name: str) -> Estimate | None:
        return next((e for e in self.estimates if e.name == name), None)


def identify(logs: list[LogData], cfg: Config, torque_constant: bool = True,
             channel: str | None = None) -> Calibration:
    """Every quantity over ``logs`` (one vehicle), identified or with the reason it is not.
    ``torque_constant``: also replay the logs for it (``torque.py``; the slowest part)."""
    guard = _Guard()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)   # all-NaN windows are skipped, not errors
        noise = guard("sensor noise", identify_noise, logs) or {}
        estimates = (noise_estimates(noise) if noise
                     else [Estimate.missing("sensor noise", "-", guard.failed("sensor noise"))])
        actuator, actuator_fits = guard("actuator", identify_actuator, logs, cfg.control.tptm) or (
            [Estimate.missing("actuator dead time", "s", guard.failed("actuator"))], [])
        estimates += actuator
        drag, drag_data = guard("pack drag", identify_drag, logs, cfg) or (
            Estimate.missing("pack drag", "Nm s/rad", guard.failed("pack drag")), {})
        estimates.append(drag)
        play = next((e for e in actuator if e.name == "actuator play (mean of the logs)"), None)
        touch, touch_fits = guard("touch point", touch_estimates, logs, cfg, play) or (
            [Estimate.missing("touch point", "bar", guard.failed("touch point"))], [])
        estimates += touch
        if torque_constant:
            b_drag = drag.value if drag.identified else None
            estimates.append(guard("torque constant", identify_torque_constant, [log.path for log in logs], cfg,
                                   b_drag, channel)
                             or Estimate.missing("torque constant l (open-clutch windows)", "-",
                                                 guard.failed("torque constant")))
    return Calibration(estimates, noise, actuator_fits, touch_fits, drag_data)


class _Guard:
    """``guard(what, fn, *args)`` = ``fn(*args)``; an unexpected error in one identification
    leaves that one out (the error in the report: a bug, reported as one) instead of stopping
    the others."""

    def __init__(self) -> None:
        self.errors: dict[str, str] = {}

    def __call__(self, what: str, fn: Any, *args: Any) -> Any:
        try:
            return fn(*args)
        except Exception as exc:  # noqa: BLE001 - the report names it; the other values still come
            self.errors[what] = f"{type(exc).__name__}: {exc}"
            log.warning("calibrate: %s failed: %s", what, self.errors[what])
            log.debug("calibrate: %s", what, exc_info=True)   # the traceback with --log-level DEBUG
            return None

    def failed(self, what: str) -> str:
        return (f"the identification failed ({self.errors.get(what, '?')}): a bug of clutchd calibrate, "
                "please report it")

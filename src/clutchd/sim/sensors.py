"""How the virtual ECUs measure and send: sensor noise and frame timing.

Quantization is the DBC's: every value is encoded at its signal's resolution
(EngSpeed 0.25 rpm, PistonPress 0.01 bar, OilTemp 1 degC, ...) and clamped to
its range, exactly as a real ECU's frame would carry it. On top of that each
measured signal gets zero-mean Gaussian noise of the sigma below (the speeds
an angle sensor's, see below), and each
frame a transmit delay (queueing/arbitration jitter), an ECU clock error and
occasional loss. All random draws come from RNGs seeded from the scenario
seed and the ECU's name, so a run is reproducible to the bit.

The four speed sensors measure an angle (crank and wheel teeth, the
transmission's Hall sensor, the motor's resolver) and report its change over
the task period: their noise is the angle error at the two ends of that
period, not an error of its own in each sample (``AngleSpeedNoise``). So a
speed's noise has the sigma below, but its integral over any span carries only
the two end errors, as the sensor's angle does; white noise of that sigma
would random-walk in an integral such as the shaft twist of the net-torque
estimate (N10), which no angle sensor does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from clutchd.params import param


@dataclass(frozen=True)
class SensorParams:
    """Noise sigmas of the measured signals (typical production sensors).

    Engine speed from the 60-2 crank wheel, averaged by the EMS over a tooth
    segment (residual firing ripple ~2 rpm); resolver for the motor (0.5 rpm);
    Hall sensor on the transmission input (1 rpm); wheel speed sensors read 0
    below ~2.5 km/h (15 wheel rpm); piston pressure sensor 0.02 bar; position
    0.005 mm; the MCU's torque estimate 0.3 Nm.
    """

    eng_speed_rpm: float = param(2.0, 0.0, 1000.0, "rpm")
    mot_speed_rpm: float = param(0.5, 0.0, 1000.0, "rpm")
    trans_in_speed_rpm: float = param(1.0, 0.0, 1000.0, "rpm")
    wheel_speed_rpm: float = param(0.1, 0.0, 100.0, "rpm")
    wheel_speed_dropout_rpm: float = param(15.0, 0.0, 500.0, "rpm", "wheel speed reads 0 below this")
    mot_torque_nm: float = param(0.3, 0.0, 100.0, "Nm")
    air_flow_rel: float = param(0.01, 0.0, 1.0, "")
    piston_pos_mm: float = param(0.005, 0.0, 10.0, "mm")
    piston_press_bar: float = param(0.02, 0.0, 10.0, "bar")
    oil_temp_degc: float = param(0.3, 0.0, 20.0, "degC")


class AngleSpeedNoise:
    """Speed noise of an angle sensor: ``u_k - u_(k-1)`` with ``u_k`` ~ N(0, sigma/sqrt(2)),
    the angle error at the end of each measured period in speed x period units (module doc):
    each sample's noise has sd ``sigma``, consecutive ones are correlated -1/2."""

    __slots__ = ("_rng", "_sigma_u", "_u_prev")

    def __init__(self, rng, sigma: float) -> None:
        self._rng = rng
        self._sigma_u = sigma / math.sqrt(2.0)
        self._u_prev = rng.gauss(0.0, self._sigma_u)

    def draw(self) -> float:
        u = self._rng.gauss(0.0, self._sigma_u)
        noise = u - self._u_prev
        self._u_prev = u
        return noise


@dataclass(frozen=True)
class EcuTiming:
    """When an ECU's 10 ms task runs: phase offset and clock error."""

    offset_s: float = param(0.0, 0.0, 1.0, "s")
    clock_ppm: float = param(0.0, -1000.0, 1000.0, "ppm")


def _default_timing() -> dict[str, EcuTiming]:
    # distinct phases and clock errors per ECU (crystal tolerance +-100 ppm), so
    # the relative timing of the frames slides slowly over a long run
    return {
        "EMS_1": EcuTiming(0.0000, 40.0),
        "MCU_1": EcuTiming(0.0013, -25.0),
        "TCU_1": EcuTiming(0.0027, 10.0),
        "ESC_1": EcuTiming(0.0041, -60.0),
        "ECA_1": EcuTiming(0.0055, 30.0),
        "HCU_1": EcuTiming(0.0069, -15.0),
    }


@dataclass(frozen=True)
class RestbusParams:
    period_s: float = param(0.01, 0.001, 1.0, "s", "every frame of the virtual vehicle (bus.md)")
    e2e: bool = True
    jitter_s: float = param(0.0004, 0.0, 0.005, "s", "transmit delay after the task, uniform in [0, jitter]")
    loss_probability: float = param(0.001, 0.0, 0.5, "", "a frame is lost (its counter still advances)")
    timing: dict[str, EcuTiming] = field(default_factory=_default_timing)

"""How the virtual ECUs measure and send: sensor noise and frame timing.

Quantization is the DBC's: every value is encoded at its signal's resolution
(EngSpeed 0.25 rpm, PistonPress 0.01 bar, OilTemp 1 degC, ...) and clamped to
its range, exactly as a real ECU's frame would carry it. On top of that each
measured signal gets zero-mean Gaussian noise of the sigma below (the speeds
an angle sensor's by default, see below), and each
frame a transmit delay (queueing/arbitration jitter), an ECU clock error and
occasional loss. All random draws come from RNGs seeded from the scenario
seed and the ECU's name, so a run is reproducible to the bit; each optional
feature below draws from an RNG of its own, so switching it on leaves every
other draw as it was.

The four speed sensors measure an angle (crank and wheel teeth, the
transmission's Hall sensor, the motor's resolver) and report its change over
the task period: their noise is the angle error at the two ends of that
period, not an error of its own in each sample (``AngleSpeedNoise``). So a
speed's noise has the sigma below, but its integral over any span carries only
the two end errors, as the sensor's angle does; white noise of that sigma
would random-walk in an integral such as the shaft twist of the net-torque
estimate (N10), which no angle sensor does. A scenario may choose that harder
kind per signal (``<signal>_noise: white``, ``WhiteSpeedNoise``: independent
per sample, e.g. a speed filtered or computed from edge periods with
independent jitter): lag-1 autocorrelation 0 instead of the angle's -1/2.

Measured values that differ from the truth by more than noise (all off by default):

    EngSpeed   + residual firing ripple (``CrankRipple``), in the measured signal only (the
               EMS's own idle control sees the true speed):
                   (a_0 + a_T max(T_e, 0)) sin(n_f theta_e)
               a_0 = crank_ripple_rpm at idle and no load, a_T = crank_ripple_rpm_per_nm,
               T_e the engine's true net torque, n_f = cylinders/2 firings per revolution
               (2 for the 4-cylinder: twice the crank frequency), theta_e the crank angle
               (the true engine speed integrated); sampled by the EMS's 10 ms task, so
               above 1500 rpm (4 cylinders) it aliases, as in a real frame. Zero while the
               engine does not fire.
    MotTorque  gain (``plant.motor.torque_report_gain``) and an offset that drifts slowly
               (with the inverter's temperature, ``DriftingOffset``):
                   T_m_rep = g T_m + o + o_d sin(2 pi t / P + phase) + noise
               o = mot_torque_offset_nm, o_d = mot_torque_offset_drift_nm,
               P = mot_torque_offset_period_s, phase drawn from the scenario seed
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass, field
from typing import Literal

from clutchd.params import param

SpeedNoiseKind = Literal["angle", "white"]


@dataclass(frozen=True)
class SensorParams:
    """Noise sigmas of the measured signals (typical production sensors), noise kinds,
    crank ripple and the MCU's torque offset (module docstring).

    Engine speed from the 60-2 crank wheel, averaged by the EMS over a tooth
    segment (residual firing ripple ~2 rpm, lumped into the noise unless the
    ripple is modelled itself, ``crank_ripple_*``: ~3 rpm at idle on a
    4-cylinder with a dual-mass flywheel); resolver for the motor (0.5 rpm);
    Hall sensor on the transmission input (1 rpm); wheel speed sensors read 0
    below ~2.5 km/h (15 wheel rpm); piston pressure sensor 0.02 bar; position
    0.005 mm; the MCU's torque estimate 0.3 Nm, its offset a fraction of a Nm
    drifting with the inverter's temperature over minutes.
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
    eng_speed_noise: SpeedNoiseKind = param("angle", doc="angle (AngleSpeedNoise) or white (WhiteSpeedNoise)")
    mot_speed_noise: SpeedNoiseKind = param("angle", doc="angle or white")
    trans_in_speed_noise: SpeedNoiseKind = param("angle", doc="angle or white")
    wheel_speed_noise: SpeedNoiseKind = param("angle", doc="angle or white")
    crank_ripple_rpm: float = param(0.0, 0.0, 100.0, "rpm", "EngSpeed firing ripple amplitude at idle, no load")
    crank_ripple_rpm_per_nm: float = param(0.0, 0.0, 1.0, "rpm/Nm", "growth of that amplitude with net torque")
    mot_torque_offset_nm: float = param(0.0, -50.0, 50.0, "Nm", "MCU_1.MotTorque offset")
    mot_torque_offset_drift_nm: float = param(0.0, 0.0, 50.0, "Nm", "amplitude of the offset's slow drift")
    mot_torque_offset_period_s: float = param(300.0, 1.0, 1e6, "s", "period of that drift")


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


class WhiteSpeedNoise:
    """Speed noise independent in each sample, ~ N(0, sigma): lag-1 autocorrelation 0."""

    __slots__ = ("_rng", "_sigma")

    def __init__(self, rng, sigma: float) -> None:
        self._rng = rng
        self._sigma = sigma

    def draw(self) -> float:
        return self._rng.gauss(0.0, self._sigma)


def speed_noise(kind: SpeedNoiseKind, sigma: float, ecu_rng, white_seed: str) -> AngleSpeedNoise | WhiteSpeedNoise:
    """The configured noise of one speed signal: the angle kind draws from the ECU's RNG (as
    always), the white kind from an RNG of its own seeded with ``white_seed``."""
    if kind == "white":
        return WhiteSpeedNoise(random.Random(white_seed), sigma)
    return AngleSpeedNoise(ecu_rng, sigma)


class CrankRipple:
    """Residual firing ripple of the measured engine speed (module docstring), in rpm.

    The crank angle integrates the true engine speed between the EMS's samples (trapezoid
    over the plant time since the last one), kept out of the plant's 1 ms loop for speed:
    no other signal depends on the angle, and the integral's error against the plant's own
    steps is a fraction of a milliradian per period."""

    __slots__ = ("_a0_rpm", "_a_rpm_per_nm", "_firings_per_rev", "_theta_rad", "_w_rad_s", "_t_s")

    def __init__(self, rpm: float, rpm_per_nm: float, firings_per_rev: float, w_e_rad_s: float) -> None:
        self._a0_rpm = rpm
        self._a_rpm_per_nm = rpm_per_nm
        self._firings_per_rev = firings_per_rev
        self._theta_rad = 0.0
        self._w_rad_s = w_e_rad_s
        self._t_s = 0.0

    def sample(self, t_s: float, w_e_rad_s: float, net_torque_nm: float, firing: bool) -> float:
        """The ripple at ``t_s`` (0 while the engine does not fire); advances the crank angle."""
        # theta_e += (w_prev + w_e)/2 (t - t_prev)
        self._theta_rad += 0.5 * (self._w_rad_s + w_e_rad_s) * (t_s - self._t_s)
        self._w_rad_s, self._t_s = w_e_rad_s, t_s
        if not firing:
            return 0.0
        # (a_0 + a_T max(T_e, 0)) sin(n_f theta_e)
        amplitude = self._a0_rpm + self._a_rpm_per_nm * max(net_torque_nm, 0.0)
        return amplitude * math.sin(self._firings_per_rev * self._theta_rad)


class DriftingOffset:
    """o + o_d sin(2 pi t / P + phase): a sensor offset drifting slowly, the phase drawn once."""

    __slots__ = ("_offset", "_drift", "_period_s", "_phase_rad")

    def __init__(self, offset: float, drift: float, period_s: float, rng) -> None:
        self._offset = offset
        self._drift = drift
        self._period_s = period_s
        self._phase_rad = rng.uniform(0.0, 2.0 * math.pi)

    def at(self, t_s: float) -> float:
        return self._offset + self._drift * math.sin(2.0 * math.pi * t_s / self._period_s + self._phase_rad)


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

"""A stand-in for clutchd: open-loop nominal feedforward, to exercise the vehicle alone.

Not clutchd's controller (the sim shares no code with it): the plain inverse
of the *nominal* maps, no estimation, no adaptation - what a daemon that never
learns would command. Used by the sim's tests, the plant benchmark and for
looking at the vehicle without the daemon:

    open  (mode 0): p_t = 0
    slip  (mode 1): p_t = f_n^-1(max(T_req, 0))     (f_n^-1(0) = lambda_n: pre-filled to the touch point)
    lock  (mode 2): p_t = p_lock
    c_t = h_n^-1(p_t)
"""

from __future__ import annotations

from dataclasses import dataclass, field

from clutchd.params import param
from clutchd.sim.actuator import ActuatorParams
from clutchd.sim.ecus import VirtualVehicle
from clutchd.sim.hcu import MODE_LOCK, MODE_SLIP
from clutchd.sim.tables import Table
from clutchd.sim.truth import NominalTptmParams


@dataclass(frozen=True)
class StandinParams:
    nominal: NominalTptmParams = field(default_factory=NominalTptmParams)
    lock_pressure_bar: float = param(9.0, 0.0, 50.0, "bar")
    period_s: float = param(0.01, 0.001, 1.0, "s")


class NominalFeedforward:
    """Maps the HCU's request to a CCU_1 command through the nominal maps only."""

    def __init__(self, params: StandinParams = StandinParams()) -> None:
        self.p = params
        n = params.nominal
        i0 = n.pressure_bar.index(n.intercept_bar)
        self._inverse_tptm = Table(n.torque_nm[i0:], n.pressure_bar[i0:], "inverse nominal TPTM")
        cpm = ActuatorParams()
        j0 = max(i for i, p in enumerate(cpm.cpm_pressure_bar) if p <= 0.0)
        self._inverse_cpm = Table(cpm.cpm_pressure_bar[j0:], cpm.cpm_current_ma[j0:], "inverse nominal CPM")

    def pressure_bar(self, torque_req_nm: float, mode: int) -> float:
        if mode == MODE_SLIP:
            return self._inverse_tptm(max(torque_req_nm, 0.0))
        if mode == MODE_LOCK:
            return self.p.lock_pressure_bar
        return 0.0

    def command(self, vv: VirtualVehicle, t_s: float) -> float:
        """Send one command for the HCU's current request; returns the pressure."""
        p_t = self.pressure_bar(vv.cmd.clutch_torque_req_nm, vv.cmd.clutch_mode_req)
        vv.command_clutch(t_s, p_t, self._inverse_cpm(p_t))
        return p_t


def run_open_loop(vv: VirtualVehicle, t_end_s: float, standin: NominalFeedforward | None = None,
                  frames: list[tuple[int, bytes, float]] | None = None) -> None:
    """Advance ``vv`` to ``t_end_s`` in control periods, the stand-in commanding the clutch;
    the vehicle's frames are appended to ``frames`` if given (else dropped)."""
    standin = standin or NominalFeedforward()
    period = standin.p.period_s
    k = round(vv.t_s / period)
    while k * period < t_end_s - 1e-12:
        k += 1
        t = min(k * period, t_end_s)
        vv.step_to(t)
        standin.command(vv, t)
        due = vv.frames_due()
        if frames is not None:
            frames.extend(due)

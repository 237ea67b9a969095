"""A guard on the outcome of the TPTM adaptation (not in the papers; issue 20).

The adapters fit the learned map ``alpha f_n(p - beta)`` (W17) to the clutch torque estimate.
Where that estimate changes under them (the torque constant l re-learned after a wrong engine
map, a repaired sensor, a replaced clutch pack), the map learned from the old estimate can
predict the new one worse than the nominal map would: then its feedforward is worse than no
learning. The guard keeps the nominal map's prediction beside the learned one, both aligned
with the actuator as the adapters' regressors are, and compares them against the estimate on
the samples the adapters learn from:

    e_L = T_ec_hat - alpha_hat phi_mu F[f_n(A[p_t] - beta_hat)]       the learned map's error
    e_N = T_ec_hat - phi_mu F[f_n(A[p_t] - beta_T)]                   the nominal map's

(beta_T the touch point's oil-temperature drift the nominal map also follows, phi_mu the pack's
friction factor, F the estimate's filter; tptm.py). Over the last ``engagements`` engagements
with samples, if ``rms(e_L) > rms(e_N) + margin_nm``, learning is held (``held``) and at the end
of every held engagement the map is pulled the share ``pull_per_engagement`` of the way back to
nominal (alpha to 1, beta to beta_T). The held engagements' samples keep being compared (the
map they see is the pulled one); once the last ``engagements`` no longer show the learned map
worse, learning resumes. The ring is not persisted: after a restart the guard starts empty.

What it cannot see: an estimate wrong by a constant factor from the start. The map learned
from it fits it (e_L small), whatever the truth; only a second view of the clutch can tell
(the cross-check, crosscheck.py, where the motor side sees it). The guard is for evidence that
changes, and for adapters that fail to fit their own evidence.

Sums per engagement in scalar slots; the ring of the last ``engagements`` is allocated once.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from clutchd.params import param


@dataclass(frozen=True)
class OutcomeGuardParams:
    """``control.tptm.guard``."""

    enabled: bool = True
    engagements: int = param(3, 1, 1000, "engagements", "recent engagements compared")
    margin_nm: float = param(1.0, 0.0, 1000.0, "Nm",
                             "learning is held where the learned map's RMS error exceeds the nominal "
                             "map's by more than this")
    pull_per_engagement: float = param(0.5, 0.0, 1.0, "-",
                                       "share of the way back to the nominal map per held engagement")
    min_samples: int = param(20, 1, 1000000, "ticks", "an engagement with fewer samples is not compared")


class OutcomeGuard:
    """``sample(torque_nm, learned_nm, nominal_nm)`` per learning sample, ``end_engagement() ->
    held``; ``held`` says whether the adapters may learn, ``episodes`` counts the holds."""

    __slots__ = ("_enabled", "_margin_nm", "_min_samples", "pull", "_sq_l", "_sq_n", "_n", "_i", "_n_samples", "_e_l", "_e_n", "held", "episodes", "rms_learned_nm", "rms_nominal_nm")

    def __init__(self, params: OutcomeGuardParams) -> None:
        self._enabled = params.enabled
        self._margin_nm = params.margin_nm
        self._min_samples = params.min_samples
        self.pull = params.pull_per_engagement
        n = params.engagements
        # per engagement: the sums of e_L^2, e_N^2 and the sample count (ring of the last n)
        self._sq_l = [0.0] * n
        self._sq_n = [0.0] * n
        self._n = [0] * n
        self._i = 0
        self._n_samples = 0
        self._e_l = self._e_n = 0.0
        self.held = False
        self.episodes = 0
        self.rms_learned_nm = self.rms_nominal_nm = math.nan

    def sample(self, torque_nm: float, learned_nm: float, nominal_nm: float) -> None:
        """One sample the adapters see (or would see, were learning not held)."""
        e_l = torque_nm - learned_nm
        e_n = torque_nm - nominal_nm
        self._e_l += e_l * e_l
        self._e_n += e_n * e_n
        self._n_samples += 1

    def end_engagement(self) -> bool:
        """Close the engagement's sums into the ring; hold or release; returns ``held``."""
        n = self._n_samples
        if n >= self._min_samples:
            i = self._i
            self._sq_l[i], self._sq_n[i], self._n[i] = self._e_l, self._e_n, n
            self._i = (i + 1) % len(self._n)
            total = sum(self._n)
            self.rms_learned_nm = math.sqrt(sum(self._sq_l) / total)
            self.rms_nominal_nm = math.sqrt(sum(self._sq_n) / total)
            if self._enabled:
                worse = self.rms_learned_nm > self.rms_nominal_nm + self._margin_nm
                if worse and not self.held:
                    self.episodes += 1
                self.held = worse
        self._n_samples = 0
        self._e_l = self._e_n = 0.0
        return self.held

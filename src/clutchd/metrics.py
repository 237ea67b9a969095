"""Figures of merit of a closed-loop run, against the virtual vehicle's ground truth.

The papers' figures, computed the same way for the demo's table and the HIL tests:

    estimate_rms_nm     clutch torque estimate vs the true clutch torque, over the ticks
                        where a slip engagement was requested and the clutch was slipping
                        (W paper: 6.5278 Nm over ~400 s of slip engagements at idle)
    tracking_rms_nm     true clutch torque vs the request, over the holds of the given
                        engagements (W paper Table I: 10.2108 Nm over 3 engagements at
                        the start, 3.745 Nm over 3 once alpha and beta converged)
    learned_error       alpha_hat/alpha - 1 and beta_hat - beta once clutchd has closed an
                        engagement (``closed_tick``)
    torque constant     l_hat vs 1/c (N paper: within 0.1 of 1/0.7 and 1/1.5)

Ticks and truth rows are both on the 10 ms grid from t = 0, so row k of one is
row k of the other.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MODE_SLIP = 1
HOLD_FLAT_NM = 0.05  # request change per tick below which a slip engagement is in its hold


@dataclass(frozen=True)
class Aligned:
    """Tick log and truth as equal-length arrays."""

    t_s: np.ndarray
    est_nm: np.ndarray            # the estimate clutchd used (ObserverParams.method)
    est_paper_nm: np.ndarray      # the paper observer's, beside it (W8-W13)
    est_fused_nm: np.ndarray      # the fused filter's (core/fused.py)
    true_nm: np.ndarray
    req_nm: np.ndarray
    mode_req: np.ndarray
    locked: np.ndarray
    engagement: np.ndarray        # truth: engagements started so far (1-based while in one)
    slip_engaged: np.ndarray      # clutchd: its own slip-engagement detector (W14-W16) engaged (1/0)
    alpha_hat: np.ndarray
    beta_hat: np.ndarray
    l_hat: np.ndarray
    alpha_true: np.ndarray
    beta_true: np.ndarray
    l_true: np.ndarray


def align(result) -> Aligned:
    ticks, truth = result.ticks, result.vehicle.truth
    n = min(len(ticks.t_s), len(truth))
    col = lambda name: np.asarray(truth[name][:n], dtype=float)  # noqa: E731
    tick = lambda values: np.asarray(values[:n], dtype=float)  # noqa: E731
    return Aligned(
        t_s=tick(ticks.t_s), est_nm=tick(ticks.est_clutch_torque_nm),
        est_paper_nm=tick(ticks.est_clutch_torque_paper_nm), est_fused_nm=tick(ticks.est_clutch_torque_fused_nm),
        true_nm=col("clutch_torque_nm"),
        req_nm=col("clutch_torque_req_nm"), mode_req=col("clutch_mode_req"), locked=col("locked"),
        engagement=col("engagement_index"), slip_engaged=tick(ticks.slip_engaged),
        alpha_hat=tick(ticks.slope_gain), beta_hat=tick(ticks.parallel_shift_bar), l_hat=tick(ticks.torque_constant),
        alpha_true=col("alpha"), beta_true=col("beta_bar"), l_true=col("torque_constant"))


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(x * x))) if x.size else float("nan")


def slipping(a: Aligned) -> np.ndarray:
    """Ticks of a requested slip engagement with the clutch slipping and carrying torque."""
    return (a.mode_req == MODE_SLIP) & (a.locked < 0.5) & (a.req_nm > 0.0)


def estimate_rms_nm(a: Aligned, t_from_s: float = 0.0, t_to_s: float = np.inf,
                    estimate: str = "est_nm", locked: bool = False) -> float:
    """RMS error of ``estimate`` (the one used, ``est_paper_nm`` or ``est_fused_nm``) during slip,
    or with ``locked`` while the clutch is locked."""
    phase = a.locked > 0.5 if locked else slipping(a)
    m = phase & (a.t_s >= t_from_s) & (a.t_s < t_to_s)
    return _rms(getattr(a, estimate)[m] - a.true_nm[m])


def holds(a: Aligned) -> np.ndarray:
    """Ticks where a slip engagement's request is flat and positive (the holds)."""
    flat = np.zeros_like(a.req_nm, dtype=bool)
    flat[1:] = np.abs(np.diff(a.req_nm)) < HOLD_FLAT_NM
    return flat & (a.mode_req == MODE_SLIP) & (a.req_nm > 1.0)


def tracking_rms_nm(a: Aligned, engagements: range) -> float:
    m = holds(a) & np.isin(a.engagement, list(engagements))
    return _rms(a.true_nm[m] - a.req_nm[m])


def end_of_engagement(a: Aligned, n: int) -> int:
    """Index of the last tick of engagement ``n`` (1-based): the end of the slip request
    during which the truth's engagement count reached ``n``.

    The truth counts an engagement once the clutch carries torque, so the first ticks
    of the next request still carry the old count: take the end of the request run,
    not the last tick with that count.
    """
    slip = (a.mode_req == MODE_SLIP).astype(np.int8)
    edges = np.flatnonzero(np.diff(np.concatenate(([0], slip, [0]))))
    for start, stop in zip(edges[::2], edges[1::2]):
        if a.engagement[stop - 1] == n and a.engagement[start] < n:
            return int(stop - 1)
    raise ValueError(f"the run has no engagement {n} (it has {engagements(a)})")


def closed_tick(a: Aligned, n: int) -> int:
    """Index of the tick on which clutchd closed engagement ``n``: the first tick from the end
    of its slip request on which clutchd's detector no longer reports an engagement (the
    independent method's W27-W28 update lands on that tick), at the latest the last tick
    before the next request.

    The detector ends an engagement ``SlipParams.hold_off_s`` after its data stop, so at
    the end of the request (``end_of_engagement``) the independent method's beta_hat is
    still the one of engagement n - 1.
    """
    k_end = end_of_engagement(a, n)
    after = a.mode_req[k_end + 1:] == MODE_SLIP
    stop = k_end + 1 + (int(np.argmax(after)) if after.any() else after.size)
    closed = np.flatnonzero(a.slip_engaged[k_end:stop] < 0.5)
    return k_end + int(closed[0]) if closed.size else stop - 1


def learned_error(a: Aligned, k: int) -> tuple[float, float]:
    """(alpha_hat/alpha - 1, beta_hat - beta in bar) at tick ``k``."""
    return float(a.alpha_hat[k] / a.alpha_true[k] - 1.0), float(a.beta_hat[k] - a.beta_true[k])


def engagements(a: Aligned) -> int:
    return int(a.engagement.max()) if a.engagement.size else 0

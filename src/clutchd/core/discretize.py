"""Exact zero-order-hold discretization of small linear systems (numpy only).

Used once at start-up by the observer (W8-W9, 2 states) and the actuator
alignment model of the adapters (1 state); the per-tick code then runs on the
resulting coefficients as plain floats. A continuous system

    dx/dt = A x + B u,      u held constant over each step of length dt

is, at the sample instants, exactly

    x_{k+1} = Ad x_k + Bd u_k,    [[Ad, Bd], [0, I]] = expm([[A, B], [0, 0]] dt)

(the augmented-matrix form of ``scipy.signal.cont2discrete(method='zoh')``).
Because Ad = expm(A dt) keeps the eigenvalues' moduli e^{Re(s) dt} < 1 of a
stable A, the recursion is stable for any dt; no forward-Euler step limit.

``expm`` is scaling and squaring on a truncated Taylor series: the matrix is
scaled by 2^-s until its 1-norm is below 1/2, where 18 Taylor terms are below
double-precision round-off (0.5^19/19! ~ 1e-23), then squared s times. For the
tiny, well-conditioned matrices here that is as accurate as scipy's Pade(13)
(checked against ``scipy.linalg.expm`` in the tests) and needs no scipy.

``ticks_covering`` turns a duration into the whole ticks that cover it.
"""

from __future__ import annotations

import math

import numpy as np

_TICK_ROUNDING = 1e-9       # a duration of whole ticks may divide to a hair above the integer


def ticks_covering(duration_s: float, dt_s: float) -> int:
    """The fewest whole ticks of ``dt_s`` that last at least ``duration_s``."""
    return math.ceil(duration_s / dt_s - _TICK_ROUNDING)


_TAYLOR_TERMS = 18          # terms of exp(X) for ||X||_1 <= 0.5: error < 1e-23
_SCALED_NORM_MAX = 0.5      # scale X by 2^-s until ||X||_1 <= this


def expm(a: np.ndarray) -> np.ndarray:
    """Matrix exponential of a small square matrix (scaling and squaring + Taylor)."""
    a = np.asarray(a, dtype=float)
    if a.ndim != 2 or a.shape[0] != a.shape[1]:
        raise ValueError(f"expm needs a square matrix, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError("expm needs a finite matrix")
    norm = float(np.max(np.sum(np.abs(a), axis=0))) if a.size else 0.0
    squarings = 0
    while norm > _SCALED_NORM_MAX:
        norm *= 0.5
        squarings += 1
    x = a / (2.0 ** squarings)
    result = np.eye(a.shape[0])
    term = np.eye(a.shape[0])
    for k in range(1, _TAYLOR_TERMS + 1):
        term = term @ x / k
        result = result + term
    for _ in range(squarings):
        result = result @ result
    return result


def zoh(a: np.ndarray, b: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact ZOH discretization: returns (Ad, Bd) of dx/dt = A x + B u at step dt_s."""
    a = np.atleast_2d(np.asarray(a, dtype=float))
    b = np.asarray(b, dtype=float)
    if b.ndim == 1:
        b = b.reshape(-1, 1)
    n, m = a.shape[0], b.shape[1]
    if a.shape != (n, n) or b.shape[0] != n:
        raise ValueError(f"zoh: A {a.shape} and B {b.shape} do not fit")
    if not (dt_s > 0.0 and np.isfinite(dt_s)):
        raise ValueError(f"zoh: dt_s must be positive and finite, got {dt_s}")
    # [[Ad, Bd], [0, I]] = expm([[A, B], [0, 0]] * dt)
    augmented = np.zeros((n + m, n + m))
    augmented[:n, :n] = a
    augmented[:n, n:] = b
    phi = expm(augmented * dt_s)
    return phi[:n, :n].copy(), phi[:n, n:].copy()

"""Exact ZOH (discretize.py) against scipy, which is a test dependency only."""

import numpy as np
import pytest
from scipy.linalg import expm as scipy_expm
from scipy.signal import cont2discrete

from clutchd.core.discretize import expm, zoh

J_E = 0.18


def observer_matrices(w0: float) -> tuple[np.ndarray, np.ndarray]:
    """W8-W9 with d = 2 w0, l = J_e w0^2; inputs [T_e, w_e]."""
    l_obs = J_E * w0 * w0
    a = np.array([[0.0, -1.0 / J_E], [l_obs, -2.0 * w0]])
    b = np.array([[1.0 / J_E, 0.0], [0.0, -l_obs]])
    return a, b


@pytest.mark.parametrize("seed", range(20))
def test_expm_matches_scipy_on_random_small_matrices(seed):
    rng = np.random.default_rng(seed)
    n = 1 + seed % 4
    a = rng.normal(scale=3.0, size=(n, n))
    np.testing.assert_allclose(expm(a), scipy_expm(a), rtol=1e-11, atol=1e-13)


def test_expm_of_zero_is_identity_and_of_diagonal_is_exp():
    np.testing.assert_array_equal(expm(np.zeros((3, 3))), np.eye(3))
    np.testing.assert_allclose(expm(np.diag([-50.0, 0.5, 3.0])), np.diag(np.exp([-50.0, 0.5, 3.0])), rtol=1e-13)


@pytest.mark.parametrize("w0", [2 * np.pi * 0.5, 2 * np.pi * 2.5, 2 * np.pi * 20.0])
@pytest.mark.parametrize("dt", [0.001, 0.01, 0.1, 1.0])
def test_zoh_of_observer_matches_cont2discrete(w0, dt):
    a, b = observer_matrices(w0)
    ad, bd = zoh(a, b, dt)
    ad_ref, bd_ref, *_ = cont2discrete((a, b, np.eye(2), np.zeros((2, 2))), dt, method="zoh")
    np.testing.assert_allclose(ad, ad_ref, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(bd, bd_ref, rtol=1e-10, atol=1e-12 * np.abs(bd_ref).max())


def test_zoh_of_first_order_lag_is_the_closed_form():
    tau, dt = 0.06, 0.01
    ad, bd = zoh(np.array([[-1.0 / tau]]), np.array([[1.0 / tau]]), dt)
    assert ad[0, 0] == pytest.approx(np.exp(-dt / tau), rel=1e-14)
    assert bd[0, 0] == pytest.approx(1.0 - np.exp(-dt / tau), rel=1e-13)


@pytest.mark.parametrize("dt", [0.0, -0.01, float("nan"), float("inf")])
def test_zoh_rejects_bad_step(dt):
    a, b = observer_matrices(10.0)
    with pytest.raises(ValueError):
        zoh(a, b, dt)


def test_expm_rejects_non_square_and_non_finite():
    with pytest.raises(ValueError):
        expm(np.zeros((2, 3)))
    with pytest.raises(ValueError):
        expm(np.array([[np.nan]]))

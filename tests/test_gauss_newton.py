"""The offset search's robust fit (pipeline.associate.at_offset.robust_gauss_newton) finds the
minimum scipy's least_squares finds for the same soft-L1 problem: free, with outliers, and with a
bound that holds the minimum on it."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import least_squares

from pipeline.associate.at_offset import robust_gauss_newton, soft_l1_cost


def _problem(seed: int, outliers: float):
    """Residuals (in noise levels) of a smooth 3-parameter curve fit, a share of them gross."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 2.0, 400)
    truth = np.array([0.3, -1.2, 0.8])
    y = truth[0] * np.sin(3 * t + truth[1]) + truth[2] * t + rng.normal(0, 0.01, len(t))
    bad = rng.random(len(t)) < outliers
    y[bad] += rng.normal(0, 0.5, bad.sum())

    def residual(x):
        return (x[0] * np.sin(3 * t + x[1]) + x[2] * t - y) / 0.01
    return residual, truth


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), outliers=st.sampled_from([0.0, 0.1, 0.3]))
def test_the_soft_l1_minimum_of_scipys_least_squares(seed, outliers):
    residual, truth = _problem(seed, outliers)
    x0 = truth + np.array([0.02, -0.05, 0.03])
    lo, hi = np.full(3, -np.inf), np.full(3, np.inf)
    got = robust_gauss_newton(residual, x0, lo, hi, np.full(3, 1e-6))
    ref = least_squares(residual, x0, loss="soft_l1", f_scale=3.0, x_scale=1e-3, ftol=1e-12,
                        xtol=1e-12, gtol=1e-12).x
    np.testing.assert_allclose(got, ref, atol=1e-5)      # the fit's own spread: ~1e-3
    assert soft_l1_cost(residual(got)) <= soft_l1_cost(residual(ref)) * (1 + 1e-8)
    assert np.abs(got - truth).max() < 0.05          # the robust fit is near the truth


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_a_bound_holds_the_minimum_and_the_others_still_fit(seed):
    residual, truth = _problem(seed, 0.1)
    lo = np.array([-np.inf, -np.inf, truth[2] + 0.05])      # the third held above its truth
    hi = np.full(3, np.inf)
    x0 = np.array([truth[0], truth[1], truth[2] + 0.1])
    got = robust_gauss_newton(residual, x0, lo, hi, np.full(3, 1e-6))
    ref = least_squares(residual, x0, bounds=(lo, hi), loss="soft_l1", f_scale=3.0,
                        x_scale=1e-3, ftol=1e-12, xtol=1e-12, gtol=1e-12).x
    assert got[2] == lo[2]
    np.testing.assert_allclose(got, ref, atol=1e-5)      # the fit's own spread: ~1e-3
    assert soft_l1_cost(residual(got)) <= soft_l1_cost(residual(ref)) * (1 + 1e-8)


def test_the_cost_is_scipys_soft_l1():
    r = np.array([0.0, 1.0, -4.0, 30.0])
    f = 3.0
    rho = 2.0 * (np.sqrt(1.0 + (r / f) ** 2) - 1.0)        # scipy's soft_l1 rho of z = (r/f)^2
    assert np.isclose(soft_l1_cost(r, f), 0.5 * f ** 2 * rho.sum())

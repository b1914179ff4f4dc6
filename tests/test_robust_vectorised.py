"""The solve stage's vectorised paths against the plain computations they replace: the hypothesis
costs (chain_residuals' figures) and the chain Jacobian (finite differences of the residual)."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.core import se3
from pipeline.solve import robust
from pipeline.solve.motions import _chain_error, chain_residual_jacobian


@pytest.mark.parametrize("scale_free", [False, True])
def test_hypothesis_costs_are_the_chain_residuals(scale_free):
    rng = np.random.default_rng(1)
    P = se3.se3_exp(rng.normal(size=(25, 6)) * [1, 1, 1, 0.3, 0.3, 0.3])
    C = se3.se3_exp(rng.normal(size=(25, 6)) * [1, 1, 1, 0.3, 0.3, 0.3])
    X = se3.se3_exp(rng.normal(size=(40, 6)) * 0.5)
    W = se3.se3_exp(rng.normal(size=(40, 6)) * 0.5)
    W[:3] = (P[0] @ X[:3] @ C[0])                      # exact for sample 0: tiny residuals
    s = rng.uniform(0.5, 2.0, 40) if scale_free else None
    L = 0.4
    rot, tr = robust.chain_residuals(P, C, X, W, s)
    want = L * np.radians(rot) + tr / 1000.0
    got = robust._chain_costs(P, C, X, W, L, s)
    assert got.shape == (40, 25)
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12)


def test_chain_jacobian_is_the_derivative_of_the_residual():
    rng = np.random.default_rng(4)
    P = se3.se3_exp(rng.normal(size=(2, 7, 6)))
    C = se3.se3_exp(rng.normal(size=(2, 7, 6)))
    X = se3.se3_exp(rng.normal(size=(2, 6)) * 0.5)
    W = se3.se3_exp(rng.normal(size=(2, 6)) * 0.5)
    L = np.array([0.4, 0.7])
    r, J = chain_residual_jacobian(P, C, X, W, L)
    np.testing.assert_allclose(r, _chain_error(P, C, X, W, L)[2], rtol=1e-12, atol=1e-15)
    h = 1e-6
    for k in range(12):
        d = np.zeros((2, 12))
        d[:, k] = h
        Xp, Wp = X @ se3.se3_exp(d[:, :6]), W @ se3.se3_exp(d[:, 6:])
        Xm, Wm = X @ se3.se3_exp(-d[:, :6]), W @ se3.se3_exp(-d[:, 6:])
        num = (_chain_error(P, C, Xp, Wp, L)[2] - _chain_error(P, C, Xm, Wm, L)[2]) / (2 * h)
        np.testing.assert_allclose(J[..., k], num, atol=1e-7)

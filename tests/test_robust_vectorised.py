"""The solve stage's vectorised paths against the plain computations they replace: the consensus
draws (the same triples as successive rng.choice calls), the hypothesis costs (chain_residuals'
figures), the batched nearest rotations (se3.project_to_so3), the chain Jacobian (finite
differences of the residual) and the single BLAS thread of the stage."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.core import se3
from pipeline.solve import robust
from pipeline.solve.axxb import _blas_thread_controls, one_blas_thread
from pipeline.solve.motions import _chain_error, _chain_residual_jacobian


def _loop_draws(n, count, rng):
    return np.stack([rng.choice(n, 3, replace=False) for _ in range(count)])


@pytest.mark.parametrize("n", [4, 5, 7, 16, 30, 601, 12000])
def test_draws_are_the_triples_of_successive_choice_calls(n):
    for seed in range(20):
        got = robust._draws(n, robust.HYPOTHESES, np.random.default_rng(seed))
        assert np.array_equal(got, _loop_draws(n, robust.HYPOTHESES, np.random.default_rng(seed)))


class _RejectingFirst:
    """A generator whose first 32-bit output is 0: the multiply-shift of the first bounded integer
    rejects it (0 is below the threshold for n = 16), so the draws must rewind and loop."""

    def __init__(self, seed):
        self.rng = np.random.default_rng(seed)
        self.bit_generator = self.rng.bit_generator
        self.calls = 0

    def integers(self, *args, **kwargs):
        out = self.rng.integers(*args, **kwargs)
        out.flat[0] = 0
        return out

    def choice(self, *args, **kwargs):
        self.calls += 1
        return self.rng.choice(*args, **kwargs)


def test_draws_rewind_and_loop_where_a_bounded_integer_would_reject():
    n = 16
    assert (2**32 - 1 - (n - 3)) % (n - 2) > 0          # 0 rejects for this bound
    fake = _RejectingFirst(3)
    got = robust._draws(n, 50, fake)
    assert fake.calls == 50
    assert np.array_equal(got, _loop_draws(n, 50, np.random.default_rng(3)))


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


def test_nearest_rotations_are_project_to_so3():
    rng = np.random.default_rng(2)
    R = se3.so3_exp(rng.normal(size=(300, 3)))
    cases = [R + 1e-3 * rng.normal(size=(300, 3, 3)),             # the usual: near-rotations
             se3.so3_exp(rng.normal(size=(300, 3, 3))).mean(axis=1),   # means of 3 rotations
             rng.normal(size=(300, 3, 3)),                            # half with det < 0
             np.einsum("ki,kj->kij", rng.normal(size=(20, 3)), rng.normal(size=(20, 3))),  # rank 1
             np.zeros((3, 3, 3))]
    for M in cases:
        np.testing.assert_allclose(robust._nearest_rotations(M), se3.project_to_so3(M),
                                   atol=1e-12)


def test_chain_jacobian_is_the_derivative_of_the_residual():
    rng = np.random.default_rng(4)
    P = se3.se3_exp(rng.normal(size=(2, 7, 6)))
    C = se3.se3_exp(rng.normal(size=(2, 7, 6)))
    X = se3.se3_exp(rng.normal(size=(2, 6)) * 0.5)
    W = se3.se3_exp(rng.normal(size=(2, 6)) * 0.5)
    L = np.array([0.4, 0.7])
    r, J = _chain_residual_jacobian(P, C, X, W, L)
    np.testing.assert_allclose(r, _chain_error(P, C, X, W, L)[2], rtol=1e-12, atol=1e-15)
    h = 1e-6
    for k in range(12):
        d = np.zeros((2, 12))
        d[:, k] = h
        Xp, Wp = X @ se3.se3_exp(d[:, :6]), W @ se3.se3_exp(d[:, 6:])
        Xm, Wm = X @ se3.se3_exp(-d[:, :6]), W @ se3.se3_exp(-d[:, 6:])
        num = (_chain_error(P, C, Xp, Wp, L)[2] - _chain_error(P, C, Xm, Wm, L)[2]) / (2 * h)
        np.testing.assert_allclose(J[..., k], num, atol=1e-7)


def test_one_blas_thread_inside_and_the_setting_restored_after(monkeypatch):
    controls = _blas_thread_controls()
    if not controls:
        pytest.skip("no bundled OpenBLAS here: threading is left alone")
    before = [get() for get, _ in controls]
    monkeypatch.setenv("OPENBLAS_NUM_THREADS", "3")       # the user's setting stands
    with one_blas_thread():
        assert [get() for get, _ in controls] == before
    monkeypatch.delenv("OPENBLAS_NUM_THREADS")
    with one_blas_thread():
        assert [get() for get, _ in controls] == [1] * len(controls)
        with one_blas_thread():
            assert [get() for get, _ in controls] == [1] * len(controls)
    assert [get() for get, _ in controls] == before

"""Ground-truth tests of pipeline.solve: the new mean (Eq. 13 properties), the Batch mean, the
covariance, and every AX = XB method, noise-free and with seeded noise, plus the degenerate cases
and the candidate guard.  All data are synthetic with a known X (metres, radians)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.core import se3
from pipeline.core.errors import SolveError
from pipeline.solve.axxb import METHODS, OPENCV_METHODS, AXXBResult, solve_axxb
from pipeline.solve.means import batch_mean, new_mean, se3_covariance
from pipeline.solve.opencv import chain_poses_from_motions

X_TRUE = se3.se3_exp(np.array([0.3, -0.5, 1.2, 0.05, -0.02, 0.1]))
B0 = se3.se3_exp(np.array([0.2, 0.1, 0.3, 0.05, 0.0, 0.02]))
# Anisotropic cloud (rad, m) as in the paper's experiment: B_i = B0 exp(xi_i).
CLOUD_STD = np.array([0.4, 0.25, 0.12, 0.06, 0.04, 0.03])

# Bounds, measured then given margin (noise-free, float64):
EXACT_DEG = 1e-8         # every method: measured <= 4e-13 deg
EXACT_MM = 1e-8          # every exact method: measured <= 2e-12 mm (OpenCV's included)


def cloud(n=200, seed=0, std=CLOUD_STD):
    rng = np.random.default_rng(seed)
    B = B0 @ se3.se3_exp(rng.normal(size=(n, 6)) * std)
    return X_TRUE @ B @ se3.inv(X_TRUE), B


def rot_err(Xe, X=X_TRUE):
    return float(se3.rotation_error_deg(X, Xe))


def trans_err(Xe, X=X_TRUE):
    return float(se3.translation_error_mm(X, Xe))


def random_pose(rng, rot=1.0, trans=0.5):
    return se3.se3_exp(np.concatenate([rng.normal(size=3) * rot, rng.normal(size=3) * trans]))


# ------------------------------------------------------------------------------- noise-free

@pytest.mark.parametrize("method", [m for m in METHODS if m != "new-mean"])
def test_noise_free_every_method_recovers_X(method):
    A, B = cloud()
    res = solve_axxb(A, B, method)
    assert isinstance(res, AXXBResult) and res.method == method
    assert rot_err(res.X) < EXACT_DEG
    assert trans_err(res.X) < EXACT_MM


@pytest.mark.parametrize("variant,bias_mm", [("second-order", 3.0), ("first-order", 12.0),
                                             ("exact-log", 0.5)])
def test_noise_free_new_mean_rotation_exact_translation_biased(variant, bias_mm):
    A, B = cloud()
    res = solve_axxb(A, B, "new-mean", mean_variant=variant)
    assert rot_err(res.X) < EXACT_DEG
    # The translation part of the new mean is not conjugation-equivariant: a deterministic bias
    # (measured 1.09 / 4.8 / 0.12 mm on this cloud), ordered first > second > exact-log.
    assert trans_err(res.X) < bias_mm


def test_new_mean_bias_ordering():
    A, B = cloud()
    errs = {v: trans_err(solve_axxb(A, B, mean_variant=v).X)
            for v in ("first-order", "second-order", "exact-log")}
    assert errs["first-order"] > 2 * errs["second-order"] > 2 * errs["exact-log"]


@pytest.mark.parametrize("tx", ["least-squares", "three-equations"])
def test_batch_both_translation_modes_exact(tx):
    A, B = cloud()
    res = solve_axxb(A, B, "batch", tx=tx)
    assert rot_err(res.X) < EXACT_DEG and trans_err(res.X) < EXACT_MM
    assert res.diagnostics["tx"] == tx


def test_chain_for_opencv_reproduces_motions():
    A, B = cloud(30)
    P, C = chain_poses_from_motions(A, B)
    np.testing.assert_allclose(se3.inv(P[:-1]) @ P[1:], A, atol=1e-12)
    np.testing.assert_allclose(C[:-1] @ se3.inv(C[1:]), B, atol=1e-12)


# ---------------------------------------------------------------- correspondence and units

@pytest.mark.parametrize("method", ["new-mean", "batch"])
def test_shuffling_B_changes_nothing_for_batch_family(method):
    A, B = cloud(300, seed=4)
    rng = np.random.default_rng(1)
    Bs = B[rng.permutation(len(B))]
    ref = solve_axxb(A, B, method, paired=False).X
    np.testing.assert_allclose(solve_axxb(A, Bs, method, paired=False).X, ref, atol=1e-10)
    # By default (equal lengths) the pairs are tested first: shuffled ones are seen as meaningless
    # (their rotation angles disagree), so the guard scores the covariance relation instead.
    res = solve_axxb(A, Bs, method)
    np.testing.assert_allclose(res.X, ref, atol=1e-10)
    assert not res.diagnostics["paired"] and res.diagnostics["pair_angle_ratio"] > 0.5
    d = solve_axxb(A, B, method).diagnostics
    assert d["paired"] and d["pair_angle_ratio"] < 1e-6 and "residual_rot_deg_rms" in d
    # Forced pairs on shuffled data: the guard sees no far better candidate and keeps the rule.
    np.testing.assert_allclose(solve_axxb(A, Bs, method, paired=True).X, ref, atol=1e-10)
    # Different lengths: every camera motion twice, shuffled, is the same distribution.
    B2 = np.concatenate([B, B])[rng.permutation(2 * len(B))]
    res = solve_axxb(A, B2, method)
    assert res.diagnostics["n_A"] == 300 and res.diagnostics["n_B"] == 600
    assert not res.diagnostics["paired"]
    assert rot_err(res.X, ref) < 1e-9 and trans_err(res.X, ref) < 1e-9


@pytest.mark.parametrize("method", METHODS)
def test_metres_vs_millimetres_noise_free(method):
    A, B = cloud(60, seed=2)
    S = np.diag([1000.0, 1000.0, 1000.0, 1.0])
    X_m = solve_axxb(A, B, method).X
    X_mm = solve_axxb(S @ A @ np.linalg.inv(S), S @ B @ np.linalg.inv(S), method).X
    np.testing.assert_allclose(X_mm[:3, :3], X_m[:3, :3], atol=1e-9)
    np.testing.assert_allclose(X_mm[:3, 3], 1000.0 * X_m[:3, 3], rtol=1e-8, atol=1e-8)


@pytest.mark.parametrize("method", ["new-mean", "batch", "kronecker-2step"])
def test_metres_vs_millimetres_with_noise(method):
    """These methods are exactly scale-equivariant, noise or not."""
    A, B = cloud(200, seed=3)
    rng = np.random.default_rng(5)
    B = B @ se3.se3_exp(rng.normal(size=(len(B), 6)) * 1e-3)
    S = np.diag([1000.0, 1000.0, 1000.0, 1.0])
    X_m = solve_axxb(A, B, method).X
    X_mm = solve_axxb(S @ A @ np.linalg.inv(S), S @ B @ np.linalg.inv(S), method).X
    np.testing.assert_allclose(X_mm[:3, :3], X_m[:3, :3], atol=1e-9)
    np.testing.assert_allclose(X_mm[:3, 3], 1000.0 * X_m[:3, 3], rtol=1e-7, atol=1e-7)


# ------------------------------------------------------------------------------ with noise

# Measured on 5 seeds, n = 500, motion noise 1e-3 rad / 0.5 mm on B (max deg, max mm):
# new-mean 0.037 / 1.20, batch 0.037 / 0.21, kronecker 0.015 / 0.21, kronecker-2step 0.015 / 0.18,
# OpenCV's (fed the chained poses, whose noise accumulates) up to 0.36 / 4.9.
NOISE_BOUNDS = {"new-mean": (0.1, 2.0), "batch": (0.1, 0.5), "kronecker": (0.05, 0.5),
                "kronecker-2step": (0.05, 0.5)}
NOISE_BOUNDS.update({m: (1.0, 10.0) for m in OPENCV_METHODS})


@pytest.mark.slow
def test_with_noise_errors_within_bounds():
    A, B = cloud(500, seed=0)
    rng = np.random.default_rng(100)
    Bn = B @ se3.se3_exp(rng.normal(size=(len(B), 6)) * np.array([1e-3] * 3 + [5e-4] * 3))
    for method, (deg, mm) in NOISE_BOUNDS.items():
        res = solve_axxb(A, Bn, method)
        assert rot_err(res.X) < deg, method
        assert trans_err(res.X) < mm, method
        assert res.diagnostics["residual_rot_deg_rms"] > 0.01  # the noise shows in the residuals


# ------------------------------------------------------------------- the new mean (Eq. 13)

rotvecs = st.lists(st.tuples(*[st.floats(-1.2, 1.2)] * 6), min_size=2, max_size=12)


def _poses(rows):
    xi = np.array(rows, dtype=float)
    xi[:, 3:] *= 0.5
    return se3.se3_exp(xi)


def _unique_rotation_mean(T, margin=1e-3):
    """The SVD rotation mean is unique (and stable to rounding) only when R_hat's singular values
    leave room: s2 > 0, and s2 > s3 where the last singular vector gets flipped."""
    U, s, Vt = np.linalg.svd(T[:, :3, :3].mean(axis=0))
    flipped = np.linalg.det(U @ Vt) < 0
    return s[1] > margin and (not flipped or s[1] - s[2] > margin)


@settings(max_examples=60, deadline=None, derandomize=True)
@given(rotvecs)
def test_eq13_matrix_eigenvalues_in_2_4(rows):
    T = _poses(rows)
    R_hat = T[:, :3, :3].mean(axis=0)
    R_M = new_mean(T)[:3, :3]
    lam = np.linalg.eigvals(3 * np.eye(3) - R_hat @ R_M.T)
    assert np.all(np.abs(lam.imag) < 1e-9)
    assert np.all(lam.real >= 2 - 1e-9) and np.all(lam.real <= 4 + 1e-9)


@settings(max_examples=40, deadline=None, derandomize=True)
@given(rotvecs, st.integers(0, 2**31 - 1))
def test_eq13_order_invariance_and_identical_samples(rows, seed):
    T = _poses(rows)
    if not _unique_rotation_mean(T):
        return
    perm = np.random.default_rng(seed).permutation(len(T))
    for variant in ("second-order", "first-order", "exact-log"):
        np.testing.assert_allclose(new_mean(T[perm], variant=variant), new_mean(T, variant=variant),
                                   atol=1e-10)
        np.testing.assert_allclose(new_mean(np.repeat(T[:1], 5, axis=0), variant=variant), T[0],
                                   atol=1e-12)


@settings(max_examples=40, deadline=None, derandomize=True)
@given(rotvecs, st.tuples(*[st.floats(-2, 2)] * 3))
def test_eq13_equal_rotations_give_the_mean_translation(rows, rv):
    T = _poses(rows)
    T[:, :3, :3] = se3.so3_exp(np.array(rv))
    np.testing.assert_allclose(new_mean(T)[:3, 3], T[:, :3, 3].mean(axis=0), atol=1e-12)
    np.testing.assert_allclose(new_mean(T)[:3, :3], T[0, :3, :3], atol=1e-12)


@settings(max_examples=40, deadline=None, derandomize=True)
@given(rotvecs, st.tuples(*[st.floats(-3, 3)] * 6))
def test_eq13_rotation_conjugation_equivariant(rows, xv):
    T = _poses(rows)
    X = se3.se3_exp(np.array(xv))
    if not _unique_rotation_mean(T):
        return  # the rotation mean itself is not unique
    M = new_mean(T)
    MX = new_mean(X @ T @ se3.inv(X))
    np.testing.assert_allclose(MX[:3, :3], X[:3, :3] @ M[:3, :3] @ X[:3, :3].T, atol=1e-9)


def test_new_mean_weights():
    rng = np.random.default_rng(7)
    T = np.stack([random_pose(rng) for _ in range(6)])
    w = rng.uniform(0.1, 1.0, size=6)
    # integer weights == repeating samples
    k = np.array([1, 2, 3, 1, 2, 1])
    for variant in ("second-order", "first-order", "exact-log"):
        np.testing.assert_allclose(new_mean(T, weights=k, variant=variant),
                                   new_mean(np.repeat(T, k, axis=0), variant=variant), atol=1e-12)
    assert np.allclose(new_mean(T, weights=w), new_mean(T, weights=3 * w))


def test_new_mean_matches_spec_formula():
    rng = np.random.default_rng(8)
    T = np.stack([random_pose(rng, 0.6) for _ in range(20)])
    R, t = T[:, :3, :3], T[:, :3, 3]
    R_hat, t_bar = R.mean(0), t.mean(0)
    U, _, Vt = np.linalg.svd(R_hat)
    R_M = U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt
    S = np.mean([R[i] @ R_M.T @ t[i] for i in range(len(T))], axis=0)
    t_M = np.linalg.solve(3 * np.eye(3) - R_hat @ R_M.T, 3 * t_bar - S)
    M = new_mean(T)
    np.testing.assert_allclose(M[:3, :3], R_M, atol=1e-12)
    np.testing.assert_allclose(M[:3, 3], t_M, atol=1e-12)
    # exact-log: translation condition of the Batch mean holds with R_M fixed
    Me = new_mean(T, variant="exact-log")
    xi = se3.se3_log(se3.inv(Me) @ T)
    assert np.abs(xi[:, 3:].mean(0)).max() < 1e-12


# --------------------------------------------------------------------- Batch and covariance

def test_batch_mean_is_the_fixed_point():
    A, _ = cloud(300, seed=9)
    M = batch_mean(A)
    xi = se3.se3_log(se3.inv(M) @ A)
    assert np.abs(xi.mean(axis=0)).max() < 1e-10
    # millimetres converge the same way
    S = np.diag([1000.0, 1000.0, 1000.0, 1.0])
    Mmm = batch_mean(S @ A @ np.linalg.inv(S))
    np.testing.assert_allclose(Mmm, S @ M @ np.linalg.inv(S), rtol=1e-9, atol=1e-9)


def test_batch_mean_conjugation_equivariant():
    A, B = cloud(100, seed=10)
    np.testing.assert_allclose(batch_mean(A), X_TRUE @ batch_mean(B) @ se3.inv(X_TRUE), atol=1e-10)


def test_se3_covariance_definition_and_adjoint_relation():
    A, B = cloud(150, seed=11)
    M_A, M_B = batch_mean(A), batch_mean(B)
    xi = se3.se3_log(se3.inv(M_B) @ B)
    np.testing.assert_allclose(se3_covariance(B, M_B), xi.T @ xi / len(B), atol=1e-12)
    w = np.linspace(1, 2, len(B))
    np.testing.assert_allclose(se3_covariance(B, M_B, weights=w),
                               (xi * (w / w.sum())[:, None]).T @ xi, atol=1e-12)
    Ad = se3.adjoint(X_TRUE)
    np.testing.assert_allclose(se3_covariance(A, M_A), Ad @ se3_covariance(B, M_B) @ Ad.T,
                               atol=1e-10)


def test_covariance_log_accurate_near_pi_and_zero():
    rng = np.random.default_rng(12)
    axes = rng.normal(size=(40, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    ang = np.concatenate([np.full(10, np.pi - 1e-6), np.full(10, 1e-9), rng.uniform(0, np.pi, 20)])
    xi = np.concatenate([axes * ang[:, None], rng.normal(size=(40, 3))], axis=1)
    T = se3.se3_exp(xi)
    cov = se3_covariance(T, np.eye(4))
    ref = se3.se3_log(T)
    np.testing.assert_allclose(cov, ref.T @ ref / len(T), atol=1e-7)


# ----------------------------------------------------------------------------- degenerate

@pytest.mark.parametrize("method", METHODS)
def test_fewer_than_three_motions(method):
    A, B = cloud(2)
    with pytest.raises(SolveError, match="fewer than 3 motions") as exc:
        solve_axxb(A, B, method)
    assert exc.value.figures["n"] == 2


@pytest.mark.parametrize("method", METHODS)
def test_all_rotations_about_one_axis(method):
    rng = np.random.default_rng(13)
    n = 40
    xi = np.zeros((n, 6))
    xi[:, 2] = rng.uniform(-1.0, 1.0, n)          # all about z
    xi[:, 3:] = rng.normal(size=(n, 3)) * 0.1
    B = se3.se3_exp(xi)
    A = X_TRUE @ B @ se3.inv(X_TRUE)
    with pytest.raises(SolveError, match="all rotations about one axis") as exc:
        solve_axxb(A, B, method)
    assert exc.value.figures["axis_spread_deg"] < 0.5


@pytest.mark.parametrize("method", ["new-mean", "batch"])
def test_nearly_equal_eigenvalues_of_S11(method):
    # Rotations of +-0.4 rad about each coordinate axis: an exactly isotropic rotation cloud.
    xi = np.zeros((6, 6))
    for k in range(3):
        xi[2 * k, k], xi[2 * k + 1, k] = 0.4, -0.4
    xi[:, 3:] = np.random.default_rng(14).normal(size=(6, 3)) * 0.05
    B = se3.se3_exp(xi)
    A = X_TRUE @ B @ se3.inv(X_TRUE)
    with pytest.raises(SolveError, match="nearly equal eigenvalues") as exc:
        solve_axxb(A, B, method)
    assert exc.value.figures["relative_gap"] < 1e-2
    # One plain sentence first: why the mean cannot answer, and what motion would let it.
    msg = str(exc.value)
    assert msg.startswith("the robot turned about equally much about every axis")
    assert "without pairs" in msg and "would let it" in msg and "relative_gap=" in msg
    # the pairwise methods are not troubled by it
    assert rot_err(solve_axxb(A, B, "kronecker").X) < EXACT_DEG


# -------------------------------------------------------------------------- candidate guard

def _symmetric_cloud(seed):
    """B and inv(B) for every sample: the rotation mean is exactly the identity, so the mean-axis
    rule has no axis to go by and picks a candidate arbitrarily."""
    rng = np.random.default_rng(seed)
    B = se3.se3_exp(rng.normal(size=(60, 6)) * CLOUD_STD)
    B = np.concatenate([B, se3.inv(B)])
    X = random_pose(rng)
    return X @ B @ se3.inv(X), B, X


@pytest.mark.parametrize("method", ["new-mean", "batch"])
@pytest.mark.parametrize("paired", [True, False])
def test_guard_fixes_a_flipped_candidate(paired, method):
    hits = 0
    for seed in range(6):
        A, B, X = _symmetric_cloud(seed)
        res = solve_axxb(A, B, method, paired=paired)
        d = res.diagnostics
        assert rot_err(res.X, X) < 1e-6, seed
        assert d["cost_gap_ratio"] > 5      # measured >= 13 (new-mean, unpaired), 1e12 otherwise
        if d["rule_index"] != d["chosen_index"]:
            assert d["guard_overridden"] and d["rule_cost_ratio"] > 5
            hits += 1
    assert hits >= 1  # the construction did make the rule pick a flipped candidate


def test_guard_does_not_override_a_sound_rule():
    A, B = cloud(300)
    d = solve_axxb(A, B).diagnostics
    assert d["rule_index"] == d["chosen_index"] and not d["guard_overridden"]
    assert d["cost_gap_ratio"] > 100
    assert len(d["candidate_costs"]) == 4


def test_diagnostics_are_plain_numbers():
    A, B = cloud(50)
    for method in METHODS:
        d = solve_axxb(A, B, method).diagnostics
        json.dumps(d)  # plain floats, ints, bools, strings and lists only
    d = solve_axxb(A, B).diagnostics
    assert len(d["eigenvalues_A"]) == 3 and len(d["eig_rel_gaps_B"]) == 2
    assert d["residual_trans_mm_rms"] >= 0 and d["residual_n"] == 50


def test_result_is_frozen_and_checked():
    A, B = cloud(20)
    res = solve_axxb(A, B, "kronecker")
    with pytest.raises(Exception):
        res.X = np.eye(4)
    with pytest.raises(ValueError):
        AXXBResult(X=np.zeros((4, 4)), method="x")


# ------------------------------------------------- fast-path helpers against their references

def test_nearest_rotation_one_svd_matches_spec_formula():
    rng = np.random.default_rng(21)
    flipped = 0
    for _ in range(100):
        M = rng.normal(size=(3, 3))
        U, _, Vt = np.linalg.svd(M)
        d = np.linalg.det(U @ Vt)
        flipped += d < 0
        ref = U @ np.diag([1.0, 1.0, d]) @ Vt
        R = se3.project_to_so3(M)
        np.testing.assert_allclose(R, ref, atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    assert 10 < flipped < 90  # both branches were exercised


def test_tx_normal_equations_equal_the_9_equation_least_squares():
    """_tx_solve's closed-form normal equations against numpy's lstsq on the explicit 9 x 3 system
    (R^T S_A11 R) skew(y) = S_B12 - R^T S_A12 R, for four candidates at once."""
    from pipeline.solve.axxb import _tx_solve
    _SKEW_BASIS = se3.skew(np.eye(3))          # K_k = skew(e_k)
    rng = np.random.default_rng(22)
    L = rng.normal(size=(6, 6))
    S_A, S_B = L @ L.T, rng.normal(size=(6, 6))
    Rs = se3.so3_exp(rng.normal(size=(4, 3)))
    ts, res = _tx_solve(Rs, S_A, S_B, "least-squares")
    for R, t, r in zip(Rs, ts, res):
        C = R.T @ S_A[:3, :3] @ R
        D = S_B[:3, 3:] - R.T @ S_A[:3, 3:] @ R
        E = (C @ _SKEW_BASIS).reshape(3, 9).T
        y = np.linalg.lstsq(E, D.reshape(9), rcond=None)[0]
        np.testing.assert_allclose(t, R @ y, rtol=1e-10, atol=1e-12)
        rel = np.linalg.norm(C @ se3.skew(y) - D) / (np.linalg.norm(D)
                                                      + np.linalg.norm(C) * np.linalg.norm(y))
        assert r == pytest.approx(rel, rel=1e-9)


def test_vectorised_candidate_costs_equal_their_definitions():
    from pipeline.solve.axxb import _covariance_costs, _kron_moment, _paired_rotation_costs
    A, B = cloud(80, seed=23)
    rng = np.random.default_rng(23)
    Bn = B @ se3.se3_exp(rng.normal(size=(len(B), 6)) * 1e-2)
    Rs = se3.so3_exp(rng.normal(size=(4, 3)))
    ts = rng.normal(size=(4, 3))
    # paired: mean_i ||R_Ai R - R R_Bi||_F^2
    got = _paired_rotation_costs(Rs, _kron_moment(A, Bn), len(A))
    ref = [np.mean(np.sum((A[:, :3, :3] @ R - R @ Bn[:, :3, :3]) ** 2, axis=(1, 2))) for R in Rs]
    np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-12)
    # covariance relation, term by term
    M_A, M_B = batch_mean(A), batch_mean(Bn)
    S_A, S_B = se3_covariance(A, M_A), se3_covariance(Bn, M_B)
    got = _covariance_costs(Rs, ts, S_A, S_B, M_A[:3, :3], M_B[:3, :3])
    for R, t, c in zip(Rs, ts, got):
        X = se3.make_T(R, t)
        D = S_A - se3.adjoint(X) @ S_B @ se3.adjoint(X).T
        n11, n22 = np.linalg.norm(S_A[:3, :3]), np.linalg.norm(S_A[3:, 3:])
        ref = (np.linalg.norm(M_A[:3, :3] @ R - R @ M_B[:3, :3]) ** 2 / 8
               + np.linalg.norm(D[:3, 3:]) ** 2 / (n11 * n22)
               + np.linalg.norm(D[3:, 3:]) ** 2 / n22 ** 2)
        assert c == pytest.approx(ref, rel=1e-9)


def test_fused_covariance_pass_equals_se3_covariance():
    from pipeline.solve.means import covariance_and_mean_twist
    A, _ = cloud(300, seed=24)
    M = new_mean(A)
    S, mt = covariance_and_mean_twist(A, M)
    np.testing.assert_allclose(S, se3_covariance(A, M), atol=1e-13)
    assert np.array_equal(S, S.T)
    np.testing.assert_allclose(mt, se3.se3_log(se3.inv(M) @ A).mean(axis=0), atol=1e-13)


@pytest.mark.parametrize("method", ["new-mean", "batch", "kronecker"])
@pytest.mark.parametrize("where", ["A", "B"])
@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_input_is_an_input_error_naming_the_stack(method, where, bad):
    """The new mean tests finiteness from its own weighted sum instead of a separate pass: every
    entry counts, the bottom row too."""
    from pipeline.core.errors import InputError
    A, B = cloud(40, seed=26)
    S = A if where == "A" else B
    S[7, 3, 1] = bad                       # bottom row: not read by the logs, still caught
    with pytest.raises(InputError, match=f"^{where}: expected finite"):
        solve_axxb(A, B, method)


def test_new_mean_non_finite_input_even_with_zero_weight():
    from pipeline.core.errors import InputError
    rng = np.random.default_rng(27)
    T = np.stack([random_pose(rng) for _ in range(6)])
    T[2, 0, 3] = np.inf
    for variant in ("second-order", "first-order", "exact-log"):
        with pytest.raises(InputError, match="finite"):
            new_mean(T, weights=[1, 1, 0, 1, 1, 1], variant=variant)


def test_residual_figures_over_the_strided_pair_sample():
    """Beyond PAIR_SAMPLE motions the residual figures come from an evenly strided sample, and
    residual_n says how many; they equal pair_residuals over exactly those motions."""
    from pipeline.solve.axxb import PAIR_SAMPLE, pair_residuals
    n = PAIR_SAMPLE + 500
    A, B = cloud(n, seed=28)
    rng = np.random.default_rng(28)
    B = B @ se3.se3_exp(rng.normal(size=(n, 6)) * 1e-3)
    res = solve_axxb(A, B)
    d = res.diagnostics
    step = -(-n // PAIR_SAMPLE)
    assert d["paired"] and d["residual_n"] == len(range(0, n, step)) <= PAIR_SAMPLE
    rot, tr = pair_residuals(A[::step], B[::step], res.X)
    assert d["residual_rot_deg_rms"] == pytest.approx(np.sqrt(np.mean(rot ** 2)), rel=1e-12)
    assert d["residual_trans_mm_max"] == pytest.approx(tr.max(), rel=1e-12)
    # ... and are close to the figures over all motions (a diagnostic, not an estimate)
    rot_all, _ = pair_residuals(A, B, res.X)
    assert d["residual_rot_deg_rms"] == pytest.approx(np.sqrt(np.mean(rot_all ** 2)), rel=0.05)


# ------------------------------------------- the converged new mean, and no correspondence at all

MOVEIT_REF = np.array([[0.3051901405578723, 0.7658671708087252, -0.5659562304487029, 0.659],
                       [0.9522595495757515, -0.240573329787737, 0.18795271542765124, -0.249],
                       [0.007792839537232421, -0.5962985407262706, -0.8027249354415666, 0.83],
                       [0.0, 0.0, 0.0, 1.0]])   # examples/real/moveit-calibration.reference.yaml


def _moveit():
    from fixtures.datasets import need_dataset

    path = need_dataset("moveit-calibration", "pose_samples.json")
    d = np.array(json.loads(path.read_text()), dtype=float)
    return path, d[:, 0], d[:, 1]


def test_converged_new_mean_on_real_moveit_pairs():
    """The closed form alone is ~95 mm off on the 50 real pairs (wide clouds: motions up to 180
    deg); as the start of the Batch iteration it lands within 2 mm / 0.5 deg of the published
    answer (measured 0.31 deg, 1.4 mm; Kronecker 0.32 deg, 1.05 mm)."""
    from pipeline.core.motion import motion_pairs, motions_from_poses

    _, P, C = _moveit()
    A, B = motions_from_poses(P, C, "eye-to-hand", motion_pairs(len(P), "all"))
    closed = solve_axxb(A, B, "new-mean")
    assert trans_err(closed.X, MOVEIT_REF) > 20.0
    res = solve_axxb(A, B, "new-mean", converge=True)
    d = res.diagnostics
    assert d["mean_converged"] and 0 < d["mean_steps_A"] < 100 and 0 < d["mean_steps_B"] < 100
    assert rot_err(res.X, MOVEIT_REF) < 0.5 and trans_err(res.X, MOVEIT_REF) < 2.0


def _write_camera_file(path, T):
    path.write_text(json.dumps([np.asarray(M).tolist() for M in T]))


def _cli_X(out):
    import yaml

    return np.array(yaml.safe_load(out.read_text())["transform"]["matrix"], dtype=float)


def test_new_mean_and_pair_by_none_through_solve_on_moveit(tmp_path, capsys):
    """`handeye solve --method new-mean` on the MoveIt pairs, paired and with `--pair-by none` on
    the camera poses shuffled (seeded, written to tmp): both within 2 mm / 0.5 deg of the
    published answer, the setup found from the unpaired clouds, and two shuffles give the same X."""
    from cli.main import main

    path, P, C = _moveit()
    assert main(["solve", "--robot-poses", str(path), "--method", "new-mean", "--bootstrap", "0",
                 "-o", str(tmp_path / "paired.yaml")]) == 0
    X_paired = _cli_X(tmp_path / "paired.yaml")
    assert rot_err(X_paired, MOVEIT_REF) < 0.5 and trans_err(X_paired, MOVEIT_REF) < 2.0
    answers = []
    for seed in (0, 1):
        cam = tmp_path / f"camera_shuffled_{seed}.json"
        _write_camera_file(cam, C[np.random.default_rng(seed).permutation(len(C))])
        out = tmp_path / f"none_{seed}.yaml"
        assert main(["solve", "--robot-poses", str(path), "--camera-poses", str(cam), "--pair-by",
                     "none", "--method", "new-mean", "-o", str(out)]) == 0
        answers.append(_cli_X(out))
    text = capsys.readouterr().out
    assert "eye-to-hand" in text and "third moments" in text and "pairing       none" in text
    for X in answers:
        assert rot_err(X, MOVEIT_REF) < 0.5 and trans_err(X, MOVEIT_REF) < 2.0
        assert rot_err(X, X_paired) < 0.1 and trans_err(X, X_paired) < 1.0
    assert rot_err(answers[0], answers[1]) < 1e-6 and trans_err(answers[0], answers[1]) < 1e-6


def test_pair_by_none_refusals_on_moveit(tmp_path, capsys):
    """Without pairs: a stated setup the third moments contradict exits 3 with both figures; a
    pairwise method exits 2; camera poses in mm beside robot poses in m exit 2 naming units."""
    from cli.main import main

    path, P, C = _moveit()
    cam = tmp_path / "camera.json"
    _write_camera_file(cam, C[::-1])
    base = ["solve", "--robot-poses", str(path), "--camera-poses", str(cam), "--pair-by", "none"]
    assert main(base + ["--setup", "eye-in-hand", "-o", str(tmp_path / "a.yaml")]) == 3
    err = capsys.readouterr().err
    assert "contradicted" in err and "third_moment_mismatch_eye-in-hand" in err
    assert "third_moment_mismatch_eye-to-hand" in err
    assert main(base + ["--method", "kronecker", "-o", str(tmp_path / "b.yaml")]) == 2
    assert "needs pairs" in capsys.readouterr().err
    mm = C.copy()
    mm[:, :3, 3] *= 1000.0
    _write_camera_file(cam, mm)
    assert main(base + ["--units", "m", "--camera-units", "m", "-o", str(tmp_path / "c.yaml")]) == 2
    assert "units" in capsys.readouterr().err


@pytest.mark.parametrize("setup", ["eye-in-hand", "eye-to-hand"])
def test_solve_unpaired_recovers_X_and_setup_in_any_order(setup):
    """Seeded scenes: the station-to-mean motions are conjugate sets, so noise-free the unpaired
    solve is exact and any order of the camera file gives the same X; the setup is decided by the
    rotations' third moments (measured ratios >= 100 with 0.1 deg / 0.5 mm camera noise)."""
    from fixtures.scenes import make_scene
    from pipeline.solve.motions import decide_setup_unpaired, solve_unpaired

    s = make_scene(n=40, seed=2, setup=setup, roll_deg=90, tilt_deg=30)
    sol = solve_unpaired(s.T_base_tcp, s.T_cam_board, setup)
    assert rot_err(sol.X, s.X) < 1e-6 and trans_err(sol.X, s.X) < 1e-6
    perm = np.random.default_rng(3).permutation(40)
    again = solve_unpaired(s.T_base_tcp, s.T_cam_board[perm], setup)
    assert rot_err(again.X, sol.X) < 1e-8 and trans_err(again.X, sol.X) < 1e-8
    np.testing.assert_allclose(again.T_world_board, s.W, atol=1e-6)
    noisy = make_scene(n=40, seed=2, setup=setup, roll_deg=90, tilt_deg=30,
                       camera_noise_deg=0.1, camera_noise_mm=0.5)
    found, ev = decide_setup_unpaired(noisy.T_base_tcp, noisy.T_cam_board[perm])
    assert found == setup and ev["ratio"] > 20


def test_pair_by_none_reads_an_inverted_camera_file_by_cheirality(tmp_path, capsys):
    """A seeded eye-to-hand scene whose camera file holds T_board_cam, shuffled (the board behind
    the camera in every pose read as T_cam_board): pair-by none inverts it by the order-free
    cheirality test, finds the setup and the true X.  (On MoveIt's frontal views both readings put
    the board in front: there the test is undecided and the file is read as stated.)"""
    from cli.main import main
    from fixtures.scenes import make_scene

    s = make_scene(n=30, seed=2, setup="eye-to-hand", roll_deg=90, tilt_deg=30)
    robot, cam = tmp_path / "robot.json", tmp_path / "board_cam.json"
    _write_camera_file(robot, s.T_base_tcp)
    _write_camera_file(cam, se3.inv(s.T_cam_board)[np.random.default_rng(5).permutation(30)])
    out = tmp_path / "r.yaml"
    assert main(["solve", "--robot-poses", str(robot), "--camera-poses", str(cam), "--pair-by",
                 "none", "--units", "m", "--camera-units", "m", "-o", str(out)]) == 0
    text = capsys.readouterr().out
    assert "read as T_board_cam" in text and "eye-to-hand" in text
    X = _cli_X(out)
    assert rot_err(X, s.X) < 1e-4 and trans_err(X, s.X) < 1e-3


@settings(max_examples=20, deadline=None, derandomize=True)
@given(st.permutations(list(range(24))), st.permutations(list(range(24))))
def test_unpaired_answer_is_invariant_to_the_order_of_both_files(perm_robot, perm_camera):
    """pair-by none's motion sets (each station's motion from its own file's mean) do not depend
    on the order of either file: any two orders give the same X and T_world_board."""
    from fixtures.scenes import make_scene
    from pipeline.solve.motions import solve_unpaired

    s = make_scene(n=24, seed=6, setup="eye-to-hand", roll_deg=90, tilt_deg=30,
                   camera_noise_deg=0.05, camera_noise_mm=0.3)
    ref = solve_unpaired(s.T_base_tcp, s.T_cam_board, "eye-to-hand", others=False)
    sol = solve_unpaired(s.T_base_tcp[list(perm_robot)], s.T_cam_board[list(perm_camera)],
                         "eye-to-hand", others=False)
    assert rot_err(sol.X, ref.X) < 1e-8 and trans_err(sol.X, ref.X) < 1e-8
    np.testing.assert_allclose(sol.T_world_board, ref.T_world_board, atol=1e-9)


@pytest.mark.parametrize("n,match", [(2, "fewer than 3 motions"), (40, "about one axis"),
                                     (0, "no rotation")])
def test_pairwise_solve_raises_on_degenerate_motions(n, match):
    rng = np.random.default_rng(14)
    xi = np.zeros((max(n, 5), 6))
    if n:
        xi[:, 2] = rng.uniform(-1.0, 1.0, len(xi))          # all about z
    xi[:, 3:] = rng.normal(size=(len(xi), 3)) * 0.1
    B = se3.se3_exp(xi)[:max(n, 5)] if n else se3.se3_exp(xi)
    B = B[:n] if n == 2 else B
    A = X_TRUE @ B @ se3.inv(X_TRUE)
    with pytest.raises(SolveError, match=match):
        solve_axxb(A, B, "kronecker-2step")

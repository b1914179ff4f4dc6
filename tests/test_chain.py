"""The assessment's batched and analytic shortcuts give what the plain computations give: the chain
least squares' normal equations, the projection's Jacobian, the reprojection refinement's minimum,
the bootstrap's batched board-pose draws and the one-call chain reprojection (seeded synthetic
data, ground truth known)."""

from __future__ import annotations

import numpy as np
import pytest

from fixtures.scenes import make_scene
from scipy.optimize import least_squares

from pipeline.assess.chain import (FirstOrderPoses, _projection_with_jacobian, chain_reprojection,
                                   refine_reprojection)
from pipeline.assess.uncertainty import bootstrap, chain_solver_many
from pipeline.core import se3
from pipeline.core.setup import Setup
from pipeline.images.camera import CameraModel
from pipeline.solve.motions import (_chain_normal_equations, chain_residual_jacobian,
                                    refine_chain_many)

PINHOLE = CameraModel(np.array([[900.0, 0, 640], [0, 905.0, 360], [0, 0, 1]]),
                      np.array([-0.1, 0.08, 0.0005, -0.0004, -0.02]), 1280, 720)
FISHEYE = CameraModel(np.array([[600.0, 0, 640], [0, 600.0, 360], [0, 0, 1]]),
                      np.array([0.01, -0.02, 0.003, -0.001]), 1280, 720, "fisheye")
BOARD = np.array([[x, y, 0.0] for x in np.linspace(0, 0.21, 8) for y in np.linspace(0, 0.15, 6)])


def test_normal_equations_are_those_of_the_chain_jacobian():
    """_chain_normal_equations (C's adjoints once, D Ad(inv E) in closed form) equals J^T J and
    J^T r of chain_residual_jacobian, away from the minimum too."""
    rng = np.random.default_rng(3)
    B, m = 4, 7
    P = se3.T_from_rotvec(rng.normal(0, 0.3, (B, m, 3)), rng.normal(0, 0.5, (B, m, 3)))
    C = se3.T_from_rotvec(rng.normal(0, 0.1, (B, m, 3)) + [0, 0, 0.5], rng.normal(0, 0.5, (B, m, 3)))
    X = se3.T_from_rotvec(rng.normal(0, 0.05, (B, 3)), rng.normal(0, 0.5, (B, 3)))
    W = se3.T_from_rotvec(rng.normal(0, 0.5, (B, 3)), rng.normal(0, 0.5, (B, 3)))
    L = rng.uniform(0.3, 0.8, B)
    r, J = chain_residual_jacobian(P, C, X, W, L)
    H, g = _chain_normal_equations(P, C, X, W, L, se3.adjoint(se3.inv(C)))
    np.testing.assert_allclose(H, np.einsum("bmki,bmkj->bij", J, J), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(g, np.einsum("bmki,bmk->bi", J, r), rtol=1e-10, atol=1e-12)


def test_batched_chain_least_squares_recovers_the_truth():
    """Noise-free chains from a start a few degrees and centimetres off: every problem lands on
    the true X and W."""
    s = make_scene(12, 4, "eye-in-hand", depth_m=(0.4, 0.6))
    P = Setup("eye-in-hand").robot_side(s.T_base_tcp)
    W_true = P[0] @ s.X @ s.T_cam_board[0]
    idx = np.array([np.arange(12), np.r_[0:6, 7:12, 6], np.arange(11, -1, -1)])
    start = se3.T_from_rotvec([0.01, -0.02, 0.015], [0.03, -0.02, 0.04])
    X, W, ok = refine_chain_many(P[idx], s.T_cam_board[idx], s.X @ start, W_true @ start, iterations=50)
    assert ok.all()
    assert np.all(se3.rotation_error_deg(s.X, X) < 1e-8)
    assert np.all(se3.translation_error_mm(s.X, X) < 1e-7)
    assert np.all(se3.translation_error_mm(W_true, W) < 1e-7)


@pytest.mark.parametrize("camera", [PINHOLE, FISHEYE], ids=["pinhole", "fisheye"])
def test_projection_jacobian_matches_finite_differences(camera):
    rng = np.random.default_rng(1)
    pc = rng.normal(0, 0.08, (30, 3)) + [0, 0, 0.5]
    uv, D = _projection_with_jacobian(camera)(pc)
    np.testing.assert_allclose(uv, camera.project(pc), atol=1e-12)
    h = 1e-6
    for k in range(3):
        step = np.zeros(3)
        step[k] = h
        num = (camera.project(pc + step) - camera.project(pc - step)) / (2 * h)
        np.testing.assert_allclose(D[:, :, k], num, rtol=1e-5, atol=1e-3)


def _image_chain(seed, n=8, noise_px=0.3, gross=True):
    """Eye-in-hand chain with known X and board pose: robot poses, corners (noisy, one gross)."""
    rng = np.random.default_rng(seed)
    X = se3.T_from_rotvec([0.05, 0.0, 0.1], [0.1, -0.1, 0.2])
    W = se3.T_from_rotvec([0.5, 0.0, 0.0], [np.pi, 0, 0])
    T_bt, corners = [], []
    for _ in range(n):
        T_board_cam = se3.T_from_rotvec(list(rng.uniform(0.0, 0.15, 2)) + [-0.5], rng.normal(0, 0.25, 3))
        T_bt.append(W @ T_board_cam @ se3.inv(X))
        T_cb = se3.inv(T_board_cam)
        corners.append(PINHOLE.project(BOARD @ T_cb[:3, :3].T + T_cb[:3, 3])
                       + rng.normal(0, noise_px, (len(BOARD), 2)))
    if gross:
        corners[2][5] += [25.0, -15.0]                     # one corner far off: the soft-L1 part
    return np.asarray(T_bt), corners, X, W


def test_analytic_refinement_reaches_the_finite_difference_minimum():
    """The refinement with the projection's own Jacobian ends where least squares with forward
    differences on the same objective ends, in fewer evaluations."""
    T_bt, corners, X_true, W_true = _image_chain(5)
    X0 = X_true @ se3.T_from_rotvec([0.002, 0, -0.001], [0, 0.003, 0.001])
    r = refine_reprojection(PINHOLE, [BOARD] * 8, corners, T_bt, X0, W_true, "eye-in-hand")

    T_r_inv = se3.inv(T_bt)
    uv_all = np.concatenate(corners)

    calls = []

    def residual(p):                                        # the same objective, image by image
        calls.append(1)
        X = X0 @ se3.se3_exp(p[:6])
        W = W_true @ se3.se3_exp(p[6:])
        return np.concatenate([PINHOLE.project(BOARD @ T[:3, :3].T + T[:3, 3])
                               for T in se3.inv(X) @ T_r_inv @ W]).ravel() - uv_all.ravel()

    def cost(res):                                          # soft-L1 at 1 px, what both minimise
        return float(np.sum(2.0 * (np.sqrt(1.0 + res ** 2) - 1.0)))

    fun0 = residual(np.zeros(12))
    fd = least_squares(residual, np.zeros(12), loss="soft_l1", max_nfev=100, ftol=1e-10, xtol=1e-10,
                       gtol=1e-10)
    fd = {"x": fd.x, "fun": residual(fd.x), "fun0": fun0, "nfev": len(calls), "converged": fd.success}
    X_fd = X0 @ se3.se3_exp(fd["x"][:6])
    assert r["message"] == "converged" and fd["converged"]
    p = np.r_[se3.se3_log(se3.inv(X0) @ r["X"]), se3.se3_log(se3.inv(W_true) @ r["T_world_board"])]
    assert cost(residual(p)) == pytest.approx(cost(fd["fun"]), rel=1e-12)
    # The minimum is flat along some directions: the two stop within 1e-6 deg / 1e-5 mm there.
    assert se3.rotation_error_deg(X_fd, r["X"]) < 1e-6
    assert se3.translation_error_mm(X_fd, r["X"]) < 1e-5
    assert r["rms_after_px"] == pytest.approx(float(np.sqrt(np.mean(fd["fun"] ** 2) * 2)), rel=1e-7)
    assert r["rms_before_px"] == pytest.approx(float(np.sqrt(np.mean(fd["fun0"] ** 2) * 2)), rel=1e-12)
    assert r["evaluations"] < fd["nfev"]
    # And the answer is the truth to the noise: 0.3 px on 8 views, one gross corner down-weighted.
    assert se3.rotation_error_deg(X_true, r["X"]) < 0.05 and se3.translation_error_mm(X_true, r["X"]) < 1.0


def test_chain_reprojection_in_one_call_marks_views_behind_the_camera():
    T_bt, corners, X, W = _image_chain(6, noise_px=0.0, gross=False)
    flipped = T_bt.copy()
    flipped[3] = W @ se3.T_from_rotvec([0, 0, 0.5], [0, 0, 0]) @ se3.inv(X)   # board behind view 3
    px = chain_reprojection(PINHOLE, [BOARD] * 8, corners, flipped, X, W, "eye-in-hand")
    assert np.isnan(px[3]) and np.all(px[np.arange(8) != 3] < 1e-6)
    no_corners = chain_reprojection(PINHOLE, [BOARD] * 7 + [np.zeros((0, 3))], corners, T_bt, X, W,
                                    "eye-in-hand")
    assert np.isnan(no_corners[7]) and np.all(no_corners[:7] < 1e-6)
    noisy = _image_chain(6, noise_px=0.5, gross=False)[1]
    per_view = [np.sqrt(np.mean(np.sum((PINHOLE.project(BOARD @ T[:3, :3].T + T[:3, 3]) - c) ** 2, axis=1)))
                for T, c in zip(se3.inv(X) @ se3.inv(T_bt) @ W, noisy)]
    np.testing.assert_allclose(chain_reprojection(PINHOLE, [BOARD] * 8, noisy, T_bt, X, W, "eye-in-hand"),
                               per_view, rtol=1e-12)


class _Tilt:
    """A batched camera hook (sample / poses) drawing a common tilt of every board pose."""

    def __init__(self, T_cam_board, sigma_rad):
        self.T_cam_board, self.sigma = T_cam_board, sigma_rad

    def sample(self, rng):
        return rng.normal(0, self.sigma, 3)

    def poses(self, idx, w):
        return se3.T_from_rotvec(np.zeros(3), w)[:, None] @ self.T_cam_board[idx]

    def __call__(self, rng, idx):
        return self.poses(np.asarray(idx)[None], self.sample(rng)[None])[0]


def test_batched_board_pose_draws_give_the_one_at_a_time_bootstrap():
    """A hook with sample/poses is drawn from the same rng in the same order as a plain one: the
    bootstrap's figures are the same, and the shared tilt widens them."""
    s = make_scene(14, 2, "eye-in-hand", depth_m=(0.4, 0.6), camera_noise_deg=0.03, camera_noise_mm=0.2)
    Tb, Tc = s.T_base_tcp, s.T_cam_board
    P = Setup("eye-in-hand").robot_side(Tb)
    X, W, _ = refine_chain_many(P[None], Tc[None], s.X, P[0] @ s.X @ Tc[0], iterations=50)
    many = chain_solver_many("eye-in-hand", X[0], W[0])
    hook = _Tilt(Tc, np.radians(0.05))
    batched = bootstrap(Tb, Tc, X[0], None, count=60, seed=4, camera_poses=hook, solve_many=many)
    plain = bootstrap(Tb, Tc, X[0], None, count=60, seed=4, solve_many=many,
                      camera_poses=lambda rng, idx: hook(rng, idx))
    alone = bootstrap(Tb, Tc, X[0], None, count=60, seed=4, solve_many=many)
    np.testing.assert_allclose(batched.rotation_samples_deg, plain.rotation_samples_deg, rtol=1e-9)
    np.testing.assert_allclose(batched.translation_samples_mm, plain.translation_samples_mm, rtol=1e-9)
    assert batched.rotation_deg > 1.5 * alone.rotation_deg


def test_first_order_poses_batch_equals_one_subset_at_a_time():
    rng = np.random.default_rng(8)
    n = 6
    S = rng.normal(0, 1e-3, (n, 6, 4))
    rv0, tv0 = rng.normal(0, 0.3, (n, 3)), rng.normal(0, 0.3, (n, 3)) + [0, 0, 0.5]
    hook = FirstOrderPoses(np.array([1.0, 1.0, 1.2, 1.0]), S, rv0, tv0)
    idx = np.array([[0, 2, 4], [1, 3, 5], [5, 0, 1]])
    a, b = np.random.default_rng(0), np.random.default_rng(0)
    one = np.asarray([hook(a, i) for i in idx])
    together = hook.poses(idx, np.asarray([hook.sample(b) for _ in idx]))
    np.testing.assert_allclose(together, one, atol=1e-15)
    dk = np.random.default_rng(0).normal(0, 1, 4) * [1.0, 1.0, 1.2, 1.0]
    np.testing.assert_allclose(one[0], se3.T_from_rotvec(tv0[idx[0]] + (S[idx[0]] @ dk)[:, 3:],
                                                         rv0[idx[0]] + (S[idx[0]] @ dk)[:, :3]),
                               atol=1e-15)

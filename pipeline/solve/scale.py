"""Camera poses known up to one scale factor (`camera_scale: free`): estimate it with X.

A camera trajectory from monocular SLAM or visual odometry has its translations in an unknown
unit: `t_cam_metric = s * t_cam`.  Rotations are unaffected, so the rotation of X comes from the
rotations alone; the translations then obey, per sample i of the chain `P[i] X C[i] = W`,

    R_P[i] t_X - t_W + s * R_P[i] R_X t_C[i] = -t_P[i]

linear in (t_X, t_W, s) once R_X is known.  `fit_scale` alternates that linear least squares with
the chain polish of (X, W) on the rescaled poses (`refine_chain`), so the answer is the joint
least squares over (X, W, s).  The start: R_X by aligning the motions' rotation vectors
(`closed_form_many`, scale-aware translation), which needs no metric translation.

Frames and units (docs/conventions.md): P the robot side (T_base_tcp eye-in-hand, T_tcp_base
eye-to-hand), C = T_cam_board in the file's unit, (n, 4, 4); X, W metres; `s` metres per file
unit.
"""

from __future__ import annotations

import numpy as np

from pipeline.core import se3
from pipeline.core.errors import SolveError

ROUNDS = 8


def scaled(C, s: float) -> np.ndarray:
    """C with its translations multiplied by s."""
    C = np.array(C, dtype=float, copy=True)
    C[..., :3, 3] *= s
    return C


def _linear_step(P, C, R_X):
    """(t_X, t_W, s, std of s) of the linear least squares with R_X fixed."""
    n = len(P)
    RP = P[:, :3, :3]
    M = np.zeros((n, 3, 7))
    M[:, :, :3] = RP
    M[:, :, 3:6] = -np.eye(3)
    M[:, :, 6] = np.einsum("nij,jk,nk->ni", RP, R_X, C[:, :3, 3])
    rhs = -P[:, :3, 3]
    M2, r2 = M.reshape(-1, 7), rhs.reshape(-1)
    x, *_ = np.linalg.lstsq(M2, r2, rcond=None)
    res = r2 - M2 @ x
    dof = max(len(r2) - 7, 1)
    cov = np.linalg.pinv(M2.T @ M2) * float(res @ res) / dof
    return x[:3], x[3:6], float(x[6]), float(np.sqrt(max(cov[6, 6], 0.0)))


def fit_scale(P, C, X0):
    """Joint least squares of (X, W, s) on the chains P[i] X (s C[i]) = W (module docstring).
    Returns (X, W, s, figures); SolveError where the scale is not positive (the camera barely
    translates, or the data do not fit).  `X0` gives the rotation of X (the consensus's answer)."""
    from pipeline.solve.motions import refine_chain

    P = np.asarray(P, float)
    C = np.asarray(C, float)
    R_X = np.asarray(X0, float)[:3, :3]
    t_X, t_W, s, s_std = _linear_step(P, C, R_X)
    if not s > 0:
        raise SolveError("the camera scale came out non-positive: the camera translations do not "
                         "determine it", {"scale": s, "n_samples": int(len(P))})
    X = se3.make_T(R_X, t_X)
    W = se3.make_T(se3.project_to_so3(np.mean(P[:, :3, :3] @ R_X @ C[:, :3, :3], axis=0)), t_W)
    for _ in range(ROUNDS):
        X, W, _ = refine_chain(P, scaled(C, s), X, W)
        t_X, t_W, s_new, s_std = _linear_step(P, C, X[:3, :3])
        if not s_new > 0:
            raise SolveError("the camera scale came out non-positive", {"scale": s_new})
        done = abs(s_new / s - 1.0) < 1e-10
        s = s_new
        if done:
            break
    X, W, _ = refine_chain(P, scaled(C, s), X, W)
    return X, W, s, {"scale": s, "scale_std": s_std, "n_samples": int(len(P))}


def estimate_camera_scale(T_base_tcp, T_cam_board, setup: str, *, seed: int = 0) -> dict:
    """The camera scale of paired poses, robust to gross outliers: the consensus over samples
    with the scale free (solve.robust), then `fit_scale` on its inliers.  -> {scale, scale_std,
    n_samples, n_inliers, meaning}."""
    from pipeline.core.setup import Setup
    from pipeline.solve.robust import consensus

    P = Setup(setup).robot_side(np.asarray(T_base_tcp, float))
    C = np.asarray(T_cam_board, float)
    cons = consensus(P, C, seed=seed, scale_free=True)
    X, W, s, fig = fit_scale(P[cons.inliers], C[cons.inliers], cons.X)
    return {"mode": "free", "scale": s, "scale_std": fig["scale_std"],
            "n_samples": int(len(P)), "n_inliers": int(cons.inliers.sum()),
            "meaning": "metres per unit of the camera file's translations (camera translations "
                       "x scale = metres); estimated jointly with X by least squares"}

"""Motions from pose samples: which sample pairs become motions, and the one motion builder.

Frames (docs/conventions.md): for a pair of samples (i, j) the robot motion is
`A_ij = inv(P[j]) @ P[i]` and the camera motion `B_ij = T_cam_board[j] @ inv(T_cam_board[i])`, with
`P` the robot side of the setup (`T_base_tcp` eye-in-hand, `T_tcp_base` eye-to-hand), so that
`A_ij @ X == X @ B_ij`.  Every stage that forms motions (solvers, convention check, pair check,
time alignment) calls `relative_motions` or `motions_from_poses` here.
"""

from __future__ import annotations

import numpy as np

from pipeline.core import se3
from pipeline.core.errors import InputError
from pipeline.core.setup import Setup

PAIR_SCHEMES = ("all", "consecutive", "min-rotation", "lag")


def motion_pairs(n: int, scheme: str = "all", T_base_tcp=None, t_s=None, lag_s: float = 1.0,
                 min_rot_deg: float = 5.0, max_pairs: int | None = None, rng=None) -> np.ndarray:
    """Which sample pairs become motions: (k, 2) int array of rows (i, j), the motion from sample j
    to sample i (`A_ij = inv(P[j]) @ P[i]`), i > j.

    Schemes (the documented choice):
    - "all" (default): every pair i > j, n(n-1)/2 motions.  For a set of distinct still poses this uses
      all the information and is what OpenCV's methods do internally.
    - "consecutive": (k+1, k).  Cheap, but consecutive samples of a stream turn little.
    - "min-rotation": every pair i > j whose robot rotation is at least `min_rot_deg` (needs
      T_base_tcp); small rotations carry little axis information and amplify noise in t_X.
    - "lag": for each sample i, the sample j whose time `t_s[j]` is closest to `t_s[i] - lag_s`
      (needs increasing `t_s`), kept when within half the median sample spacing of it.  On continuous
      streams pairs 0.5-2 s apart measured about 3x more accurate than consecutive keyframes
      (time-alignment.md).
    `max_pairs`: keep at most this many, a uniform random subset drawn with `rng` (default seed 0),
    in their original order.
    """
    if scheme not in PAIR_SCHEMES:
        raise InputError(f"pair scheme: expected one of {', '.join(PAIR_SCHEMES)}, got '{scheme}'")
    n = int(n)
    if scheme == "all":
        i, j = np.tril_indices(n, -1)
        pairs = np.stack([i, j], axis=1)
    elif scheme == "consecutive":
        k = np.arange(n - 1)
        pairs = np.stack([k + 1, k], axis=1)
    elif scheme == "min-rotation":
        if T_base_tcp is None:
            raise InputError("pair scheme 'min-rotation': expected T_base_tcp (the robot poses)")
        R = np.asarray(T_base_tcp, dtype=float)[:, :3, :3].reshape(n, 9)
        # trace(R_j^T R_i) for every pair from one Gram matrix; the angle of A_ij is the same for
        # T_base_tcp and its inverse, so this serves both setups.
        cos = np.clip((R @ R.T - 1.0) / 2.0, -1.0, 1.0)
        i, j = np.tril_indices(n, -1)
        keep = np.degrees(np.arccos(cos[i, j])) >= min_rot_deg
        pairs = np.stack([i[keep], j[keep]], axis=1)
    else:
        if t_s is None:
            raise InputError("pair scheme 'lag': expected sample times t_s")
        t = np.asarray(t_s, dtype=float).reshape(-1)
        if len(t) != n or not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
            raise InputError(f"t_s: expected {n} finite, strictly increasing times")
        if not lag_s > 0:
            raise InputError(f"lag_s: expected a positive lag, got {lag_s}")
        target = t - lag_s
        k = np.clip(np.searchsorted(t, target), 1, max(n - 1, 1))
        j = np.where(np.abs(t[k - 1] - target) <= np.abs(t[np.minimum(k, n - 1)] - target),
                     k - 1, np.minimum(k, n - 1))
        tol = 0.5 * float(np.median(np.diff(t))) if n > 1 else 0.0
        i = np.arange(n)
        keep = (j < i) & (np.abs(t[j] - target) <= tol)
        pairs = np.stack([i[keep], j[keep]], axis=1)
    pairs = pairs.astype(np.int64).reshape(-1, 2)
    if max_pairs is not None and len(pairs) > max_pairs:
        rng = np.random.default_rng(0) if rng is None else rng
        pick = np.sort(rng.choice(len(pairs), size=int(max_pairs), replace=False))
        pairs = pairs[pick]
    return pairs


def motions_from_poses(T_base_tcp, T_cam_board, setup, pairs):
    """(A, B) for rows (i, j) of `pairs`: `A = inv(P[j]) @ P[i]`,
    `B = T_cam_board[j] @ inv(T_cam_board[i])`, P = T_base_tcp (eye-in-hand) or inv(T_base_tcp)
    (eye-to-hand); `A[k] X = X B[k]`."""
    return relative_motions(Setup.parse(setup).robot_side(T_base_tcp), T_cam_board, pairs)


def relative_motions(P, C, pairs):
    """The motion builder: `A = inv(P[j]) @ P[i]`, `B = C[j] @ inv(C[i])` for rows (i, j), with P
    already the robot side of the setup (see pipeline.core.setup) and C = T_cam_board."""
    return robot_motions(P, pairs), camera_motions(C, pairs)


def robot_motions(P, pairs):
    """`A = inv(P[j]) @ P[i]` for rows (i, j) of `pairs` (P the robot side of the setup)."""
    P = np.asarray(P, dtype=float)
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    return se3.inv(P[pairs[:, 1]]) @ P[pairs[:, 0]]


def camera_motions(C, pairs):
    """`B = C[j] @ inv(C[i])` for rows (i, j) of `pairs` (C = T_cam_board)."""
    C = np.asarray(C, dtype=float)
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    return C[pairs[:, 1]] @ se3.inv(C[pairs[:, 0]])


def screw_invariants(T_motion: np.ndarray):
    """Rotation angle (rad), unit axis and translation along the axis (m) of motions (k, 4, 4)."""
    w = se3.so3_log(T_motion[:, :3, :3])
    ang = np.linalg.norm(w, axis=-1)
    axis = w / np.maximum(ang, 1e-12)[:, None]
    pitch = np.einsum("ki,ki->k", axis, T_motion[:, :3, 3])
    return ang, axis, pitch


def lag_pairs(t_s: np.ndarray, lags_s=(0.5, 1.0), tol_s: float | None = None,
              mask: np.ndarray | None = None) -> np.ndarray:
    """Index pairs (i, j) of samples about `lag` apart, for each lag: (k, 2) int.

    `j` is the sample nearest `t_i + lag`; pairs are kept when it lies within `tol_s` (default 0.6
    of the median interval) of that time.  `mask` restricts both ends to allowed samples.  On
    continuous streams pairs 0.5-2 s apart give about 3x lower hand-eye error than consecutive
    keyframes (docs/solvers.md).
    """
    t_s = np.asarray(t_s, dtype=float)
    idx = np.arange(len(t_s)) if mask is None else np.flatnonzero(mask)
    if len(idx) < 2:
        return np.zeros((0, 2), dtype=int)
    t = t_s[idx]
    if tol_s is None:
        tol_s = 0.6 * float(np.median(np.diff(t)))
    out = []
    for lag in lags_s:
        target = t + lag
        j = np.clip(np.searchsorted(t, target), 1, len(t) - 1)
        j = np.where(np.abs(t[j - 1] - target) < np.abs(t[j] - target), j - 1, j)
        ok = (np.abs(t[j] - target) <= tol_s) & (j > np.arange(len(t)))
        out.append(np.stack([idx[np.flatnonzero(ok)], idx[j[ok]]], axis=1))
    return np.concatenate(out, axis=0) if out else np.zeros((0, 2), dtype=int)

"""Means and covariances of SE(3) samples: the new mean, the Batch mean, the converged mean.

Poses are float64 (n, 4, 4) stacks in any length unit (the means keep it); twists are `[omega; v]`
(rotation first), rotation in rad.  The mathematics is in docs/solvers.md:
- `new_mean`: closed-form mean on SE(3) (the SVD rotation mean plus a second-order translation, Eq. 13).
- `batch_mean`: the converged fixed point of `sum_i log(inv(M) X_i) = 0` (Ackerman-Chirikjian).
- `converged_mean`: the Batch iteration started at the new mean.
- `se3_covariance`: `sum_i w_i xi_i xi_i^T`, `xi_i = vee(log(inv(M) X_i))`.

Everything is vectorised over the samples: per-sample work is a handful of BLAS products and
closed-form logs, never a Python loop.
"""

from __future__ import annotations

import numpy as np

from pipeline.core import se3
from pipeline.core.errors import InputError, SolveError

MEAN_VARIANTS = ("second-order", "first-order", "exact-log")
# Samples per block of the one-pass sums.  A block bounds the temporaries (some twenty rows of it,
# instead of each streaming the whole set through memory); below about ten thousand samples the
# per-call cost of the block's thirty-odd numpy operations outweighs what smaller rows save in
# cache, so a 10,000-motion solve takes its logs in one block and longer stacks in few.
BLOCK = 16384


def as_stack(T, name: str, finite: bool = True) -> np.ndarray:
    """An (n, 4, 4) float stack, checked for shape and finiteness only (check_transform would
    project every rotation by SVD, the cost of a whole solve).  `finite=False` leaves the
    finiteness test to the caller (new_mean_of_stack with `name`: its weighted sum reads every
    entry anyway)."""
    try:
        T = np.ascontiguousarray(T, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name}: expected numbers, got {exc}") from None
    if T.ndim == 2:
        T = T[None]
    if T.ndim != 3 or T.shape[-2:] != (4, 4):
        raise InputError(f"{name}: expected an (n, 4, 4) stack of poses, got shape {T.shape}")
    if len(T) == 0:
        raise SolveError(f"{name}: no samples", {"n": 0})
    # One contiguous sum is finite exactly when every entry is (short of overflow, which the full
    # check below then settles), without an isfinite mask the size of the stack.
    if finite and not np.isfinite(T.sum()):
        _require_finite(T, name)
    return T


def _require_finite(T: np.ndarray, name: str):
    """The full finiteness test, once a cheap sum of the entries came out non-finite."""
    if not np.all(np.isfinite(T)):
        raise InputError(f"{name}: expected finite numbers, got NaN or infinity")


def _weights(weights, n: int):
    """None (uniform, the fast path) or a normalised (n,) array."""
    if weights is None:
        return None
    w = np.asarray(weights, dtype=float).reshape(-1)
    if w.shape != (n,) or not np.all(np.isfinite(w)) or np.any(w < 0) or w.sum() <= 0:
        raise InputError(f"weights: expected {n} finite non-negative numbers with a positive sum")
    return w / w.sum()


def _wsum(F: np.ndarray, w) -> np.ndarray:
    """Weighted mean over the first axis of a 2-D array, as one BLAS product."""
    return np.full(len(F), 1.0 / len(F)) @ F if w is None else w @ F


def _wsum_cols(Z: np.ndarray, w) -> np.ndarray:
    """Weighted sum over the last axis of a component-major (k, n) array."""
    return Z.sum(axis=1) / Z.shape[1] if w is None else Z @ w


def _pick_matrix() -> np.ndarray:
    """(16, 7): from vec16(Y) to [trace(R) / 2, vee(R - R^T) / 2 = sin(theta) n, t] of Y, so that
    cos(theta) is the first pick less 1/2 (halving is exact in floating point)."""
    P = np.zeros((16, 7))
    P[[0, 5, 10], 0] = 0.5
    for k, ((a1, b1), (a2, b2)) in enumerate([((2, 1), (1, 2)), ((0, 2), (2, 0)),
                                               ((1, 0), (0, 1))]):
        P[4 * a1 + b1, 1 + k], P[4 * a2 + b2, 1 + k] = 0.5, -0.5
    P[[3, 7, 11], [4, 5, 6]] = 1.0
    return P


_PICK = _pick_matrix()
_PICK4 = _PICK.reshape(4, 28)          # rows a of [4a + b, k], for relative_picks


def relative_picks(M: np.ndarray | None) -> np.ndarray:
    """(16, 7): the picks of `_pick_matrix` of inv(M) @ Y from vec16(Y), for `log_relative`.

    vec16(inv(M) T_i) = vec16(T_i) @ L with L[4c + b, 4a + b] = Minv[a, c], so the picks
    L @ _PICK are [4c + b, k] = sum_a Minv[a, c] _PICK[4a + b, k]: one (4 x 4)(4 x 28) product."""
    if M is None:
        return _PICK
    return (se3.inv(np.asarray(M, dtype=float)).T @ _PICK4).reshape(16, 7)


# By hand: ~7x faster than se3.se3_log of the products, seconds over a converged mean at 100,000.
def log_relative(T: np.ndarray, M: np.ndarray | None = None, out: np.ndarray | None = None,
                 picks: np.ndarray | None = None) -> np.ndarray:
    """Twists vee(log(inv(M) @ T_i)) of a stack, component-major: (n,4,4) -> (6, n) [omega; v].
    With `out` ((k >= 6, n)), rows 0-5 of it receive the twists and `out` is returned (no copy);
    `picks`: relative_picks(M), where the caller takes the logs of many blocks about one M.

    The closed form of pipeline.core.se3.se3_log, evaluated without forming the n products: the seven
    numbers it needs per sample (trace and antisymmetric part of the rotation, the translation) are
    linear in the entries of T_i, so one (n x 16)(16 x 7) product gives them all.  The angle comes
    from atan2(sin, cos) of those numbers, accurate at every angle, and they also give J_l^-1's
    coefficient without further trigonometry; samples within 1e-3 rad of pi take se3.so3_log's
    symmetric-part branch for the axis.  J_l^-1 is applied as vectors,
    `v = (1 - c theta^2) t + c (w.t) w - w x t / 2`, `c = 1/theta^2 - (1 + cos) / (2 theta sin)`,
    with `1 - c theta^2 = (1 + cos) theta / (2 sin)` taken first.
    """
    n = len(T)
    LP = relative_picks(M) if picks is None else picks
    # (7 x 16)(16 x n) lands component-major directly, with no transposed copy of an (n x 7) result.
    Z = LP.T @ T.reshape(n, 16).T
    cos, h, t = Z[0] - 0.5, Z[1:4], Z[4:7]          # h = sin(theta) n
    sin = np.sqrt(np.einsum("in,in->n", h, h))
    theta = np.arctan2(sin, cos)
    theta2 = theta * theta
    small = theta < 1e-4
    near_pi = theta > np.pi - 1e-3
    any_small, any_pi = bool(small.any()), bool(near_pi.any())
    if any_small or any_pi:
        # Safe divisors; the rows they stand in for are overwritten below (series near 0; near pi
        # the axis comes from the symmetric branch and c from the tangent form).
        s_safe = np.where(small | (sin <= 0.0), 1.0, sin)
        t_safe = np.where(small, 1.0, theta)
        t2_safe = t_safe * t_safe
    else:
        s_safe, t_safe, t2_safe = sin, theta, theta2
    k = t_safe / s_safe                             # theta / sin: omega = k h
    # a = 1 - c theta^2 = (1 + cos) theta / (2 sin), without the cancellation of c's two terms
    a = (1.0 + cos) * (0.5 * k)
    c = (1.0 - a) / t2_safe
    if any_small:
        ts2 = theta2[small]
        k[small] = 1.0 + ts2 * (1.0 / 6.0) + ts2 * ts2 * (7.0 / 360.0)
        c[small] = 1.0 / 12.0 + ts2 * (1.0 / 720.0) + ts2 * ts2 * (1.0 / 30240.0)
        a[small] = 1.0 - c[small] * ts2
    if out is None:
        out = np.empty((6, n))
    omega = np.multiply(h, k, out=out[:3])
    if any_pi:
        Y = (np.eye(4) if M is None else se3.inv(np.asarray(M, dtype=float))) @ T[near_pi]
        omega[:, near_pi] = se3.so3_log(Y[:, :3, :3]).T
        # Near pi, 1 + cos and sin are both tiny and their rounding dominates the ratio; the angle
        # itself is accurate, so use (1 + cos) / sin = 1 / tan(theta / 2).
        tp = theta[near_pi]
        c[near_pi] = 1.0 / (tp * tp) - 1.0 / (2.0 * tp * np.tan(0.5 * tp))
        a[near_pi] = 1.0 - c[near_pi] * (tp * tp)
    # v = J_l^-1 t = t - w x t / 2 + c (w (w.t) - theta^2 t) = a t + c (w.t) w - (w / 2) x t
    v = np.multiply(t, a, out=out[3:6])
    v += omega * (c * np.einsum("in,in->n", omega, t))
    wx, wy, wz = 0.5 * omega
    tx_, ty, tz = t
    v[0] -= wy * tz - wz * ty
    v[1] -= wz * tx_ - wx * tz
    v[2] -= wx * ty - wy * tx_
    return out


# ------------------------------------------------------------------------------------- means

def new_mean(T, weights=None, variant: str = "second-order") -> np.ndarray:
    """The new mean of poses T (n,4,4) -> (4,4) (docs/solvers.md, section 1). Closed form, O(n),
    no log (except `exact-log`).

    Rotation: the nearest rotation R_M to R_hat = sum w_i R_i.  Translation by `variant`:
    - "second-order" (the paper's Eq. 13):
      `t_M = (3I - R_hat R_M^T)^-1 (3 t_bar - sum w_i R_i R_M^T t_i)`;
    - "first-order": `t_M = t_bar`;
    - "exact-log": the exact translation condition of the Batch mean with R_M fixed,
      `t_M = R_M (sum w_i Jinv_i)^-1 sum w_i Jinv_i R_M^T t_i`, `Jinv_i = J_l^-1(log(R_M^T R_i))`.
    """
    if variant not in MEAN_VARIANTS:
        raise InputError(f"mean variant: expected one of {', '.join(MEAN_VARIANTS)}, got '{variant}'")
    # Uniform weights: the mean's own sum tests finiteness (see new_mean_of_stack); given weights
    # may be 0, and a BLAS may skip zero factors, so those inputs get the separate test.
    T = as_stack(T, "T", finite=weights is not None)
    return new_mean_of_stack(T, _weights(weights, len(T)), variant,
                             name="T" if weights is None else None)


def new_mean_of_stack(T: np.ndarray, w, variant: str, name: str | None = None) -> np.ndarray:
    """new_mean on a shape-checked stack (w: None or normalised weights).  With `name` (uniform
    weights only), also the finiteness test of as_stack, from M_hat: every entry of every sample
    enters that sum with the non-zero factor 1/n, so it is finite exactly when the samples are,
    short of overflow, which the full test then settles."""
    n = len(T)
    F = T.reshape(n, 16)
    G = None
    # Non-finite samples make these sums NaN or inf (the test below); numpy's floating-point
    # warnings about it would only precede the InputError.
    with np.errstate(invalid="ignore", over="ignore"):
        if variant == "second-order":
            # All the sums Eq. 13 needs in one BLAS pass: W = [w_i, w_i t_i] (n x 4), F^T W holds
            # M_hat = sum w_i X_i (column 0) and G[a, b, c] = sum_i w_i R_i[a, b] t_i[c]
            # (columns 1-3); block by block, so W's rows are built from samples still in cache.
            FW = np.zeros((16, 4))
            Wt = np.empty((4, min(n, BLOCK)))   # built transposed: row writes are contiguous
            for lo in range(0, n, BLOCK):
                Fb = F[lo:lo + BLOCK]
                Wb = Wt[:, :len(Fb)]
                if w is None:
                    Wb[0] = 1.0 / n
                    np.multiply(Fb[:, 3:12:4].T, 1.0 / n, out=Wb[1:])
                else:
                    Wb[0] = w[lo:lo + BLOCK]
                    np.multiply(Fb[:, 3:12:4].T, w[lo:lo + BLOCK], out=Wb[1:])
                FW += Fb.T @ Wb.T
            Mhat, G = FW[:, 0].reshape(4, 4), FW[:, 1:].reshape(4, 4, 3)[:3, :3, :]
        else:
            Mhat = _wsum(F, w).reshape(4, 4)
        finite = np.isfinite(Mhat.sum())
    if name is not None and not finite:
        _require_finite(T, name)
    R_hat, t_bar = Mhat[:3, :3], Mhat[:3, 3]
    R_M = se3.project_to_so3(R_hat)
    if variant == "first-order":
        t_M = t_bar
    elif variant == "second-order":
        # sum_i w_i R_i R_M^T t_i = sum_bc R_M[c, b] G[a, b, c]: no per-sample products.
        S = np.einsum("abc,cb->a", G, R_M)
        # 3I - R_hat R_M^T has eigenvalues in [2, 4] (docs/solvers.md): always well conditioned.
        t_M = np.linalg.solve(3.0 * np.eye(3) - R_hat @ R_M.T, 3.0 * t_bar - S)
    else:
        xi = log_relative(T, se3.make_T(R_M, np.zeros(3)))    # [log(R_M^T R_i); Jinv_i R_M^T t_i]
        omega = xi[:3]
        theta2 = np.einsum("in,in->n", omega, omega)
        ww = np.full(n, 1.0 / n) if w is None else w
        # sum w_i Jinv_i = I - skew(sum w omega) / 2 + sum w c (omega omega^T - theta^2 I)
        cw = ww * se3.left_jacobian_inv_coeff(theta2)
        Jsum = (np.eye(3) * (1.0 - cw @ theta2) - 0.5 * se3.skew(omega @ ww)
                + (omega * cw) @ omega.T)
        t_M = R_M @ np.linalg.solve(Jsum, xi[3:] @ ww)
    return se3.make_T(R_M, t_M)


def batch_mean(T, weights=None, max_iter: int = 100) -> np.ndarray:
    """The Batch mean (docs/solvers.md, section 2): M with sum_i w_i log(inv(M) X_i) = 0,
    (n,4,4) -> (4,4).

    Starts from exp(mean log X_i) and iterates M <- M exp(mean log(inv(M) X_i)) until the step is
    below 1e-12 (rotation, rad; translation relative to the data's scale so millimetre input
    converges alike) or stalls at the floating-point floor below 1e-9.  Raises SolveError when it does
    not converge.
    """
    T = as_stack(T, "T")
    return batch_mean_of_stack(T, _weights(weights, len(T)), max_iter)


def batch_mean_of_stack(T: np.ndarray, w, max_iter: int = 100) -> np.ndarray:
    return iterate_mean(T, se3.se3_exp(_wsum_cols(log_relative(T), w)), w, max_iter)[0]


def iterate_mean(T: np.ndarray, M: np.ndarray, w, max_iter: int = 100, what: str = "Batch mean"):
    """The Batch iteration M <- M exp(mean_i log(inv(M) X_i)) from the start M until the step is
    below 1e-12 (rotation rad; translation relative to the data's scale) or stalls at the
    floating-point floor below 1e-9 -> (M, steps).  SolveError when it does not converge.

    The iteration is equivariant (conjugating the data by X conjugates every iterate), so two
    conjugate clouds started at conjugate points converge to conjugate means.  That is why the
    new mean is a good start: its rotation is exactly equivariant, its translation nearly so, and
    on wide real clouds (motions up to 180 deg) the Batch condition has several fixed points --
    started from exp(mean log X_i), A's and B's iterations need not reach corresponding ones."""
    scale = max(1.0, float(np.abs(T[:, :3, 3]).max()))
    prev = np.inf
    size = np.inf
    for k in range(max_iter):
        step = _wsum_cols(log_relative(T, M), w)
        size = max(np.linalg.norm(step[:3]), np.linalg.norm(step[3:]) / scale)
        M = M @ se3.se3_exp(step)
        if size < 1e-12 or (size < 1e-9 and size >= prev):
            return M, k + 1
        prev = size
    raise SolveError(f"{what} did not converge", {"iterations": max_iter, "last_step": size})


def converged_mean(T, weights=None, variant: str = "second-order", max_iter: int = 100
                   ) -> np.ndarray:
    """The new mean as the start of the Batch iteration, run to its fixed point (iterate_mean):
    (n,4,4) -> (4,4).  The Batch mean's condition `sum_i w_i log(inv(M) X_i) = 0`, so it is
    equivariant (mean(Y X_i Z) = Y mean(X_i) Z, mean(inv(X_i)) = inv(mean(X_i))), reached from
    the closed form's start; SolveError when it does not converge."""
    if variant not in MEAN_VARIANTS:
        raise InputError(f"mean variant: expected one of {', '.join(MEAN_VARIANTS)}, got '{variant}'")
    T = as_stack(T, "T")
    w = _weights(weights, len(T))
    return iterate_mean(T, new_mean_of_stack(T, w, variant), w, max_iter,
                        what="the mean started at the new mean")[0]


def se3_covariance(T, M, weights=None) -> np.ndarray:
    """Sigma = sum_i w_i xi_i xi_i^T with xi_i = vee(log(inv(M) X_i)), 6x6 in twist order [omega; v]
    (weights default 1/n).  Blocks: S11 rotation (rad^2), S12 (rad * length), S22 (length^2)."""
    T = as_stack(T, "T")
    M = np.asarray(M, dtype=float)
    w = _weights(weights, len(T))
    xi = log_relative(T, M)
    return xi @ xi.T / len(T) if w is None else (xi * w) @ xi.T


def covariance_and_mean_twist(T, M):
    """se3_covariance(T, M) and the mean twist mean_i vee(log(inv(M) T_i)) from the same logs,
    block by block (no twist array of the whole set: each block's logs and their Gram product
    are taken while the block is in cache)."""
    n = len(T)
    # A row of ones under the twists: one Gram product gives the covariance and the mean twist.
    xi = np.empty((7, min(n, BLOCK)))
    xi[6] = 1.0
    P = np.zeros((6, 7))
    picks = relative_picks(M)
    for lo in range(0, n, BLOCK):
        Tb = T[lo:lo + BLOCK]
        xb = xi[:, :len(Tb)]
        log_relative(Tb, M, out=xb, picks=picks)
        P += xb[:6] @ xb.T
    P /= n
    S = P[:, :6]
    return 0.5 * (S + S.T), P[:, 6]      # exactly symmetric


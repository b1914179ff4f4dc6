"""SE(3) and SO(3) core: exp/log, Jacobians, adjoint, inverse, projection, edge conversions.

Frames: `T_a_b` maps a point in frame b into frame a (`p_a = T_a_b @ p_b`).  Units: metres and
radians.  Twists are ordered rotation first, `xi = [omega; v]`, and `vee(log(T)) = [omega;
J_l(omega)^-1 t]`.  Every function works on a single pose `(4, 4)` or a stack `(..., 4, 4)`; vectors
likewise `(3,)` or `(..., 3)`.

Conversions at the edges are named `<to>_from_<from>`; quaternions always carry their order
(`quat_xyzw`, `quat_wxyz`), Euler angles are input-only and always carry their order.
"""

from __future__ import annotations

import math
import re

import numpy as np

from pipeline.core.errors import InputError

# Below this angle (rad) the closed forms switch to their Taylor series.
_SMALL = 1e-4
# Above pi minus this angle the rotation log switches to the symmetric-part formula.
_NEAR_PI = 1e-3
# Rows per block of Rodrigues' stacked closed form: a block's dozen temporaries stay in cache
# instead of each streaming through memory (half the time or less on a 1M-row robot log).
_BLOCK = 4096


# ----------------------------------------------------------------------------------------- SO(3)

def skew(w: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 3, 3) with skew(w) @ v == cross(w, v)."""
    w = np.asarray(w, dtype=float)
    K = np.zeros(w.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2] = -w[..., 2], w[..., 1]
    K[..., 1, 0], K[..., 1, 2] = w[..., 2], -w[..., 0]
    K[..., 2, 0], K[..., 2, 1] = -w[..., 1], w[..., 0]
    return K


def vee_so3(K: np.ndarray) -> np.ndarray:
    """(..., 3, 3) antisymmetric -> (..., 3)."""
    K = np.asarray(K, dtype=float)
    return np.stack([K[..., 2, 1], K[..., 0, 2], K[..., 1, 0]], axis=-1)


def _angle_and_axis_terms(omega: np.ndarray):
    theta2 = np.einsum("...i,...i->...", omega, omega)
    theta = np.sqrt(theta2)
    small = theta < _SMALL
    safe = np.where(small, 1.0, theta)
    return theta, theta2, small, safe


def so3_exp(omega: np.ndarray) -> np.ndarray:
    """Rotation vector (..., 3) -> rotation matrix (..., 3, 3) (Rodrigues)."""
    omega = np.asarray(omega, dtype=float)
    R = np.empty(omega.shape[:-1] + (3, 3))
    _exp_into(omega.reshape(-1, 3), R.reshape(-1, 3, 3))
    return R


def _exp_into(omega: np.ndarray, R: np.ndarray) -> None:
    """so3_exp of rotation vectors (n, 3) written into R (n, 3, 3), which may be a view (the
    rotation block of (n, 4, 4) poses), block by block."""
    for lo in range(0, len(omega), _BLOCK):
        w, Rb = omega[lo:lo + _BLOCK], R[lo:lo + _BLOCK]
        theta2 = np.einsum("...i,...i->...", w, w)
        theta = np.sqrt(theta2)
        small = theta < _SMALL
        if small.any():
            safe = np.where(small, 1.0, theta)
            a = np.where(small, 1.0 - theta2 / 6.0 + theta2**2 / 120.0, np.sin(safe) / safe)
            b = np.where(small, 0.5 - theta2 / 24.0 + theta2**2 / 720.0,
                         (1.0 - np.cos(safe)) / safe**2)
        else:
            a, b = np.sin(theta) / theta, (1.0 - np.cos(theta)) / theta**2
        # I + a K + b K^2 entry by entry (K^2 = w w^T - theta^2 I): stacked 3x3 matmuls cost
        # over a second more on a long robot log's rotation vectors.
        x, y, z = w[:, 0], w[:, 1], w[:, 2]
        bx, by, bz = b * x, b * y, b * z
        ax, ay, az = a * x, a * y, a * z
        Rb[:, 0, 0] = 1.0 - (by * y + bz * z)
        Rb[:, 1, 1] = 1.0 - (bx * x + bz * z)
        Rb[:, 2, 2] = 1.0 - (bx * x + by * y)
        Rb[:, 0, 1], Rb[:, 1, 0] = bx * y - az, bx * y + az
        Rb[:, 0, 2], Rb[:, 2, 0] = bx * z + ay, bx * z - ay
        Rb[:, 1, 2], Rb[:, 2, 1] = by * z - ax, by * z + ax


def _cos_anti_angle(R: np.ndarray):
    """(cos theta, anti = vee(R - R^T) = 2 sin(theta) n, theta in [0, pi]) of rotations (..., 3, 3).

    atan2 of sine and cosine, not arccos: near pi arccos loses half the digits (its slope is
    infinite there), while |anti| / 2 carries sin(theta) to full absolute precision."""
    cos = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    anti = vee_so3(R - np.swapaxes(R, -1, -2))
    return cos, anti, np.arctan2(0.5 * np.linalg.norm(anti, axis=-1), cos)


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation matrix (..., 3, 3) -> rotation vector (..., 3), angle in [0, pi].

    Near zero the series `theta / (2 sin theta) ~ 1/2 + theta^2/12`; near pi the axis is read from the
    symmetric part `(R + R^T)/2 - cos(theta) I = (1 - cos(theta)) n n^T`, the sign from the
    antisymmetric part.
    """
    R = np.asarray(R, dtype=float)
    cos, anti, theta = _cos_anti_angle(R)
    small = theta < _SMALL
    near_pi = theta > np.pi - _NEAR_PI
    sin = np.sin(theta)
    scale = np.where(small, 0.5 + theta**2 / 12.0 + 7.0 * theta**4 / 720.0,
                     theta / (2.0 * np.where(small | near_pi, 1.0, sin)))
    out = anti * scale[..., None]
    if np.any(near_pi):
        Rp = R[near_pi]
        cp = cos[near_pi]
        sym = 0.5 * (Rp + np.swapaxes(Rp, -1, -2)) - cp[:, None, None] * np.eye(3)
        sym = sym / (1.0 - cp)[:, None, None]  # n n^T
        diag = np.diagonal(sym, axis1=-2, axis2=-1)
        k = np.argmax(diag, axis=-1)
        col = sym[np.arange(len(k)), :, k]
        n = col / np.sqrt(np.maximum(diag[np.arange(len(k)), k], 1e-300))[:, None]
        n /= np.linalg.norm(n, axis=-1, keepdims=True)
        sign = np.sign(np.einsum("ij,ij->i", n, anti[near_pi]))
        sign = np.where(sign == 0, 1.0, sign)
        out[near_pi] = n * (sign * theta[near_pi])[:, None]
    return out


def left_jacobian(omega: np.ndarray) -> np.ndarray:
    """J_l(omega) = I + (1 - cos t)/t^2 K + (t - sin t)/t^3 K^2, (..., 3) -> (..., 3, 3)."""
    omega = np.asarray(omega, dtype=float)
    theta, theta2, small, safe = _angle_and_axis_terms(omega)
    b = np.where(small, 0.5 - theta2 / 24.0 + theta2**2 / 720.0, (1.0 - np.cos(safe)) / safe**2)
    c = np.where(small, 1.0 / 6.0 - theta2 / 120.0 + theta2**2 / 5040.0,
                 (safe - np.sin(safe)) / safe**3)
    K = skew(omega)
    return np.eye(3) + b[..., None, None] * K + c[..., None, None] * (K @ K)


def left_jacobian_inv(omega: np.ndarray) -> np.ndarray:
    """J_l(omega)^-1 = I - K/2 + (1/t^2 - (1 + cos t)/(2 t sin t)) K^2; singular at t = 2 pi."""
    omega = np.asarray(omega, dtype=float)
    c = left_jacobian_inv_coeff(np.einsum("...i,...i->...", omega, omega))
    K = skew(omega)
    return np.eye(3) - 0.5 * K + c[..., None, None] * (K @ K)


def left_jacobian_inv_coeff(theta2: np.ndarray) -> np.ndarray:
    """c(theta) = 1/t^2 - (1 + cos t)/(2 t sin t) of left_jacobian_inv from theta^2, with its
    series below _SMALL."""
    theta = np.sqrt(theta2)
    small = theta < _SMALL
    safe = np.where(small, 1.0, theta)
    return np.where(small, 1.0 / 12.0 + theta2 / 720.0 + theta2**2 / 30240.0,
                    1.0 / safe**2 - (1.0 + np.cos(safe)) / (2.0 * safe * np.sin(safe)))


def rotation_defects(M: np.ndarray):
    """(|M^T M - I|_F, det M) of each (..., 3, 3) matrix: how far it is from a rotation."""
    M = np.asarray(M, dtype=float)
    ortho = np.linalg.norm(np.swapaxes(M, -1, -2) @ M - np.eye(3), axis=(-2, -1))
    # A singular matrix (a zero row in a pose file) has det 0, not a warning: LAPACK's LU of it
    # divides by its zero pivot on the way.
    with np.errstate(divide="ignore", invalid="ignore"):
        return ortho, np.linalg.det(M)


# A matrix this close to a rotation (what so3_exp and quaternions give) is its own nearest rotation.
_ROTATION_TO_ROUNDING = 1e-14


def project_to_so3(M: np.ndarray) -> np.ndarray:
    """Nearest rotation (Frobenius) to each (..., 3, 3) matrix: U diag(1, 1, det(U V^T)) V^T.

    Matrices that are rotations to rounding (|M^T M - I|_F <= 1e-14, det > 0: what so3_exp and
    quaternions give) are their own nearest rotation and are returned as they are; the SVD, seconds
    on a long robot log, runs only on the others."""
    M = np.asarray(M, dtype=float)
    out = M.reshape(-1, 3, 3).copy()
    project_to_so3_in_place(out)
    return out.reshape(M.shape)


def project_to_so3_in_place(R: np.ndarray, defects=None) -> None:
    """project_to_so3 of a writable (n, 3, 3) stack (a view too: the rotation block of poses),
    in place.  `defects`: its `rotation_defects`, where the caller has them already."""
    if len(R) <= 16:                # a few matrices: the SVD costs less than the test
        fix = np.ones(len(R), bool)
    else:
        ortho, det = rotation_defects(R) if defects is None else defects
        fix = ~((ortho <= _ROTATION_TO_ROUNDING) & (det > 0))
    if fix.any():
        U, _, Vt = np.linalg.svd(R[fix])
        d = np.sign(np.linalg.det(U @ Vt))
        d = np.where(d == 0, 1.0, d)
        D = np.ones(U.shape[:-1])
        D[..., -1] = d
        R[fix] = (U * D[..., None, :]) @ Vt


# ----------------------------------------------------------------------------------------- SE(3)

def make_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Rotation (..., 3, 3) and translation (..., 3) -> (..., 4, 4)."""
    R = np.asarray(R, dtype=float)
    t = np.asarray(t, dtype=float)
    shape = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = np.zeros(shape + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def inv(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms (..., 4, 4): [R^T, -R^T t]."""
    T = np.asarray(T, dtype=float)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    return make_T(Rt, -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3]))


def compose(*Ts: np.ndarray) -> np.ndarray:
    """Left-to-right chain: compose(T_a_b, T_b_c) == T_a_c; stacks broadcast."""
    out = np.asarray(Ts[0], dtype=float)
    for T in Ts[1:]:
        out = out @ np.asarray(T, dtype=float)
    return out


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """Twist (..., 6) ordered [omega; v] -> (..., 4, 4)."""
    xi = np.asarray(xi, dtype=float)
    omega, v = xi[..., :3], xi[..., 3:]
    return make_T(so3_exp(omega), np.einsum("...ij,...j->...i", left_jacobian(omega), v))


def se3_log(T: np.ndarray) -> np.ndarray:
    """(..., 4, 4) -> twist (..., 6) [omega; J_l(omega)^-1 t]."""
    T = np.asarray(T, dtype=float)
    omega = so3_log(T[..., :3, :3])
    v = np.einsum("...ij,...j->...i", left_jacobian_inv(omega), T[..., :3, 3])
    return np.concatenate([omega, v], axis=-1)


def hat_se3(xi: np.ndarray) -> np.ndarray:
    """Twist (..., 6) -> its 4x4 Lie-algebra matrix."""
    xi = np.asarray(xi, dtype=float)
    H = np.zeros(xi.shape[:-1] + (4, 4))
    H[..., :3, :3] = skew(xi[..., :3])
    H[..., :3, 3] = xi[..., 3:]
    return H


def adjoint(T: np.ndarray) -> np.ndarray:
    """Ad(T) = [R 0; skew(t) R  R] (..., 6, 6) for [omega; v], so T hat(xi) T^-1 = hat(Ad(T) xi)."""
    T = np.asarray(T, dtype=float)
    R, t = T[..., :3, :3], T[..., :3, 3]
    A = np.zeros(T.shape[:-2] + (6, 6))
    A[..., :3, :3] = R
    A[..., 3:, 3:] = R
    A[..., 3:, :3] = skew(t) @ R
    return A


# ---------------------------------------------------------------------------------- error metrics

def rotation_angle_rad(R: np.ndarray) -> np.ndarray:
    """Geodesic angle of rotation matrices (..., 3, 3), robust near 0 and pi: the angle `so3_log`
    computes (`_cos_anti_angle`), without building the axis."""
    return _cos_anti_angle(np.asarray(R, dtype=float))[2]


def relative_angle_rad(R_j: np.ndarray, R_i: np.ndarray) -> np.ndarray:
    """The angle of `R_j^T R_i` for stacks (..., 3, 3), from its trace and antisymmetric part
    summed over the rows (`sum_k R_i[k] x R_j[k]`), without the matrix products (the gross-
    outlier scores take it on every sample's partners; the offset grids take the same angle of
    quaternions, `relative_angle_quat_rad`).  atan2 as in rotation_angle_rad (exact near 0
    and pi)."""
    cos = np.clip((np.einsum("...ab,...ab->...", R_j, R_i) - 1.0) / 2.0, -1.0, 1.0)
    # The cross products by components: np.cross moves axes and copies its stacks, three times
    # the cost on the tens of thousands of pairs the gross-outlier scores take.
    (x1, y1, z1), (x2, y2, z2) = np.moveaxis(R_i, -1, 0), np.moveaxis(R_j, -1, 0)
    ax = (y1 * z2 - z1 * y2).sum(axis=-1)
    ay = (z1 * x2 - x1 * z2).sum(axis=-1)
    az = (x1 * y2 - y1 * x2).sum(axis=-1)
    return np.arctan2(0.5 * np.sqrt(ax * ax + ay * ay + az * az), cos)


def relative_angle_quat_rad(q_j: np.ndarray, q_i: np.ndarray) -> np.ndarray:
    """`relative_angle_rad` of rotations given as quaternions [qx, qy, qz, qw] (..., 4), either
    sign: 2 atan2(|v|, |w|) of conj(q_j) q_i."""
    (xj, yj, zj, wj), (xi, yi, zi, wi) = np.moveaxis(q_j, -1, 0), np.moveaxis(q_i, -1, 0)
    w = wj * wi + xj * xi + yj * yi + zj * zi
    vx = wj * xi - xj * wi - yj * zi + zj * yi
    vy = wj * yi + xj * zi - yj * wi - zj * xi
    vz = wj * zi - xj * yi + yj * xi - zj * wi
    return 2.0 * np.arctan2(np.sqrt(vx * vx + vy * vy + vz * vz), np.abs(w))


def deviation_deg_mm(X: np.ndarray, X_b: np.ndarray) -> np.ndarray:
    """(..., 6) how far pose X_b is from X, in X's frame: the rotation log(R_X^T R_b) in degrees,
    then t_b - t_X in millimetres (the stated uncertainty's coordinates)."""
    R = np.asarray(X)[..., :3, :3]
    Rb = np.asarray(X_b)[..., :3, :3]
    rot = np.degrees(so3_log(np.swapaxes(R, -1, -2) @ Rb))
    trans = 1000.0 * (np.asarray(X_b)[..., :3, 3] - np.asarray(X)[..., :3, 3])
    return np.concatenate([rot, trans], axis=-1)


def rotation_angle_from_frobenius(D: np.ndarray) -> np.ndarray:
    """Angle between rotations P, Q from D = ||P - Q||_F = 2 sqrt(2) sin(theta / 2): the
    difference itself, so small angles keep their digits."""
    return 2.0 * np.arcsin(np.clip(D / (2.0 * np.sqrt(2.0)), 0.0, 1.0))


def rotation_error_deg(T_true: np.ndarray, T_est: np.ndarray) -> np.ndarray:
    """Angle of R_true^T R_est in degrees (conventions.md)."""
    Rt = np.asarray(T_true, dtype=float)[..., :3, :3]
    Re = np.asarray(T_est, dtype=float)[..., :3, :3]
    return np.degrees(rotation_angle_rad(np.swapaxes(Rt, -1, -2) @ Re))


def translation_error_mm(T_true: np.ndarray, T_est: np.ndarray) -> np.ndarray:
    """|| t_true - t_est || in millimetres (inputs in metres)."""
    d = np.asarray(T_true, dtype=float)[..., :3, 3] - np.asarray(T_est, dtype=float)[..., :3, 3]
    return 1000.0 * np.linalg.norm(d, axis=-1)


# ------------------------------------------------------------------------------------ validation

def check_transform(T, name: str = "transform", tol: float = 1e-6, repair_tol: float = 1e-3):
    """Validate (..., 4, 4) rigid transforms; returns float64 copies with rotations re-orthonormalised.

    Drift up to `repair_tol` (Frobenius distance of R^T R from I) is repaired silently by projection;
    beyond it the input is rejected with the offending index and figure.
    """
    try:
        T = np.array(T, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name}: expected numbers, got {exc}") from None
    if T.shape[-2:] != (4, 4):
        raise InputError(f"{name}: expected 4x4 matrices, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise InputError(f"{name}: expected finite numbers, got NaN or infinity")
    flat = T.reshape(-1, 4, 4)
    bottom = np.abs(flat[:, 3, :] - [0, 0, 0, 1]).max(axis=-1)
    if np.any(bottom > tol):
        i = int(np.argmax(bottom))
        raise InputError(f"{name}[{i}]: expected last row [0, 0, 0, 1], got {flat[i, 3].tolist()}")
    R = flat[:, :3, :3]
    ortho = np.linalg.norm(np.swapaxes(R, -1, -2) @ R - np.eye(3), axis=(-2, -1))
    det = np.linalg.det(R)
    bad = (ortho > repair_tol) | (det <= 0)
    if np.any(bad):
        i = int(np.argmax(bad))
        raise InputError(f"{name}[{i}]: expected a rotation matrix, got |R^T R - I| = {ortho[i]:.3g}, "
                         f"det R = {det[i]:.4g}")
    flat = flat.copy()
    flat[:, :3, :3] = project_to_so3(R)
    flat[:, 3, :] = [0, 0, 0, 1]
    return flat.reshape(T.shape)


# ------------------------------------------------------------------------------ edge conversions

def T_from_rotvec(t, rotvec) -> np.ndarray:
    """Translation (..., 3) m and rotation vector (..., 3) rad -> (..., 4, 4).  make_T(so3_exp(
    rotvec), t) to the bit, the rotations written in place (no stack of them to copy)."""
    t = np.asarray(t, dtype=float)
    rotvec = np.asarray(rotvec, dtype=float)
    shape = np.broadcast_shapes(t.shape[:-1], rotvec.shape[:-1])
    T = np.empty(shape + (4, 4))
    flat = T.reshape(-1, 4, 4)
    _exp_into(np.broadcast_to(rotvec, shape + (3,)).reshape(-1, 3), flat[:, :3, :3])
    T[..., :3, 3] = t
    T[..., 3, :3] = 0.0
    T[..., 3, 3] = 1.0
    return T


def rotvec_from_T(T) -> np.ndarray:
    """(..., 4, 4) -> rotation vector (..., 3), rad."""
    return so3_log(np.asarray(T, dtype=float)[..., :3, :3])


def so3_from_quat_xyzw(quat_xyzw) -> np.ndarray:
    """Quaternion(s) [qx, qy, qz, qw] (..., 4), normalised here -> rotation matrices (..., 3, 3)."""
    q = np.asarray(quat_xyzw, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0], R[..., 0, 1], R[..., 0, 2] = 1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)
    R[..., 1, 0], R[..., 1, 1], R[..., 1, 2] = 2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)
    R[..., 2, 0], R[..., 2, 1], R[..., 2, 2] = 2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)
    return R


def quat_xyzw_from_so3(R) -> np.ndarray:
    """Rotation matrices (..., 3, 3) -> unit quaternions [qx, qy, qz, qw] (..., 4) with qw >= 0.

    Shepperd's method: the quaternion is built from whichever of w, x, y, z has the largest
    magnitude, so no division by a small number happens anywhere on SO(3)."""
    R = np.asarray(R, dtype=float)
    m = R.reshape(-1, 3, 3)
    tr = np.trace(m, axis1=1, axis2=2)
    d = np.stack([m[:, 0, 0], m[:, 1, 1], m[:, 2, 2], tr], axis=1)
    k = np.argmax(d, axis=1)
    q = np.empty((len(m), 4))
    for i, (a, b, c) in enumerate(((0, 1, 2), (1, 2, 0), (2, 0, 1))):
        sel = k == i
        r = m[sel]
        s4 = 2.0 * np.sqrt(np.maximum(1.0 + r[:, a, a] - r[:, b, b] - r[:, c, c], 0.0))
        q[sel, a] = 0.25 * s4
        q[sel, b] = (r[:, b, a] + r[:, a, b]) / s4
        q[sel, c] = (r[:, c, a] + r[:, a, c]) / s4
        q[sel, 3] = (r[:, c, b] - r[:, b, c]) / s4
    sel = k == 3
    r = m[sel]
    s4 = 2.0 * np.sqrt(np.maximum(1.0 + tr[sel], 0.0))
    q[sel, 3] = 0.25 * s4
    q[sel, 0] = (r[:, 2, 1] - r[:, 1, 2]) / s4
    q[sel, 1] = (r[:, 0, 2] - r[:, 2, 0]) / s4
    q[sel, 2] = (r[:, 1, 0] - r[:, 0, 1]) / s4
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q *= np.where(q[:, 3:] < 0, -1.0, 1.0)
    return q.reshape(R.shape[:-2] + (4,))


def _axis_rotation(axis: str, a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    R = np.zeros(a.shape + (3, 3))
    i = "xyz".index(axis)
    j, k = (i + 1) % 3, (i + 2) % 3
    R[..., i, i] = 1.0
    R[..., j, j], R[..., j, k], R[..., k, j], R[..., k, k] = c, -s, s, c
    return R


def so3_from_euler(order: str, angles_rad) -> np.ndarray:
    """Euler angles (..., 3) in radians -> rotation matrices (..., 3, 3), SciPy's convention.

    Lower case (`"xyz"`) is extrinsic (fixed axes): R = R3(c) R2(b) R1(a); upper case (`"XYZ"`)
    intrinsic (moving axes): R = R1(a) R2(b) R3(c)."""
    a = np.asarray(angles_rad, dtype=float)
    Rs = [_axis_rotation(ax.lower(), a[..., i]) for i, ax in enumerate(order)]
    if order.islower():
        return Rs[2] @ Rs[1] @ Rs[0]
    return Rs[0] @ Rs[1] @ Rs[2]


def rpy_from_so3(R) -> np.ndarray:
    """Rotation matrix (3, 3) -> roll, pitch, yaw (rad): extrinsic x, y, z, as in a URDF
    `<origin rpy>` (R = Rz(yaw) Ry(pitch) Rx(roll)).  Yaw and pitch come from the first column;
    roll from what is left once they are taken out, so the three rebuild R to rounding even at
    pitch +-90 deg (where only roll - yaw or roll + yaw is defined, and yaw is then 0)."""
    R = np.asarray(R, dtype=float)
    yaw = float(np.arctan2(R[1, 0], R[0, 0]))
    pitch = float(np.arctan2(-R[2, 0], np.hypot(R[0, 0], R[1, 0])))
    rest = (_axis_rotation("z", np.array(yaw)) @ _axis_rotation("y", np.array(pitch))).T @ R
    return np.array([np.arctan2(rest[2, 1], rest[2, 2]), pitch, yaw])


def T_from_quat_xyzw(t, quat_xyzw) -> np.ndarray:
    """Translation and unit quaternion [qx, qy, qz, qw] -> (..., 4, 4). Rejects non-unit input."""
    q = np.asarray(quat_xyzw, dtype=float)
    norm = np.linalg.norm(q, axis=-1)
    if np.any(np.abs(norm - 1.0) > 1e-3):
        raise InputError(f"expected unit quaternions, got norm {float(np.max(np.abs(norm - 1))) + 1:.6g}")
    return make_T(so3_from_quat_xyzw(q), t)


def T_from_quat_wxyz(t, quat_wxyz) -> np.ndarray:
    """Translation and unit quaternion [qw, qx, qy, qz] -> (..., 4, 4)."""
    q = np.asarray(quat_wxyz, dtype=float)
    return T_from_quat_xyzw(t, np.concatenate([q[..., 1:], q[..., :1]], axis=-1))


def quat_xyzw_from_T(T) -> np.ndarray:
    """(..., 4, 4) -> unit quaternion [qx, qy, qz, qw] with qw >= 0."""
    return quat_xyzw_from_so3(np.asarray(T, dtype=float)[..., :3, :3])


def quat_wxyz_from_T(T) -> np.ndarray:
    """(..., 4, 4) -> unit quaternion [qw, qx, qy, qz] with qw >= 0."""
    q = quat_xyzw_from_T(T)
    return np.concatenate([q[..., 3:], q[..., :3]], axis=-1)


_EULER_ORDER = re.compile(r"^[xyzXYZ]{3}$")


def T_from_euler_deg(t, angles_deg, order: str) -> np.ndarray:
    """Input only: translation and Euler angles in degrees with an explicit SciPy order.

    Lower case (`"xyz"`) is extrinsic (fixed axes), upper case (`"ZYX"`) intrinsic, as in SciPy;
    UR/ROS roll-pitch-yaw is extrinsic `"xyz"` (= intrinsic `"ZYX"` applied yaw, pitch, roll).
    """
    if not _EULER_ORDER.match(order or "") or (order.islower() == order.isupper()):
        raise InputError(f"expected an Euler order of three axes all lower (extrinsic) or all upper "
                         f"(intrinsic) case such as 'xyz' or 'ZYX', got '{order}'")
    a = np.asarray(angles_deg, dtype=float)
    return make_T(so3_from_euler(order, np.radians(a)), t)


def T_from_ur_pose(p) -> np.ndarray:
    """UR pose [x, y, z, rx, ry, rz] (m, rotation vector rad) (..., 6) -> (..., 4, 4)."""
    p = np.asarray(p, dtype=float)
    if p.shape[-1] != 6:
        raise InputError(f"expected a UR pose of 6 numbers [x, y, z, rx, ry, rz], got shape {p.shape}")
    return T_from_rotvec(p[..., :3], p[..., 3:])


def ur_pose_from_T(T) -> np.ndarray:
    """(..., 4, 4) -> UR pose [x, y, z, rx, ry, rz] (m, rad)."""
    T = np.asarray(T, dtype=float)
    return np.concatenate([T[..., :3, 3], rotvec_from_T(T)], axis=-1)


def ur_pose_string_from_T(T, digits: int = 6) -> str:
    """A single (4, 4) -> URScript literal "p[x, y, z, rx, ry, rz]"."""
    return "p[" + ", ".join(f"{v:.{digits}f}" for v in ur_pose_from_T(T)) + "]"


# "p[x, y, z, rx, ry, rz]", or the six numbers without the brackets (both brackets or none).
_UR_LITERAL = re.compile(r"^\s*(?:p?\s*\[([^\[\]]*)\]|([^\[\]]*))\s*$")


def T_from_ur_pose_string(text: str, field: str | None = None) -> np.ndarray:
    """URScript literal "p[x, y, z, rx, ry, rz]" (metres, rotation vector; or the six numbers
    alone) -> T (4, 4).  InputError, naming `field` where given, for anything else."""
    m = _UR_LITERAL.match(text)
    try:
        values = [float(v) for v in (m.group(1) if m.group(1) is not None else m.group(2)).split(",")] \
            if m else []
    except ValueError:
        values = []
    if len(values) != 6 or not all(math.isfinite(v) for v in values):
        raise InputError(f"expected a UR pose 'p[x, y, z, rx, ry, rz]' (or x,y,z,rx,ry,rz), got "
                         f"'{text}'", field=field)
    return T_from_ur_pose(values)

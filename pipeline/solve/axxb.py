"""Hand-eye solvers for A X = X B: the new mean, the Batch method, Kronecker and OpenCV's methods.

Frames and units: `A[k]` are robot motions and `B[k]` camera motions with `A X = X B`
(docs/conventions.md: eye-in-hand `A_ij = inv(T_base_tcp[j]) @ T_base_tcp[i]`,
`B_ij = T_cam_board[j] @ inv(T_cam_board[i])`, `X = T_tcp_cam`).  Poses are float64 4x4; the
solvers are unit-agnostic (metres in, metres out; millimetres in, millimetres out) except where a
figure is labelled `_mm`, which assumes metres.  Twists are `[omega; v]` (rotation first).

The mathematics is in docs/solvers.md:
- `new_mean`: closed-form mean on SE(3) (the SVD rotation mean plus a second-order translation, Eq. 13).
- `batch_mean`: the converged fixed point of `sum_i log(inv(M) X_i) = 0` (Ackerman-Chirikjian).
- `se3_covariance`: `sum_i w_i xi_i xi_i^T`, `xi_i = vee(log(inv(M) X_i))`.
- `solve_axxb`: the Batch family (`new-mean`, `batch`) works on the two sets as distributions and
  never uses the order of B (A and B may differ in length); the pairwise methods (`kronecker`,
  `kronecker-2step` and OpenCV's five) need A[k] and B[k] to correspond.

Everything is vectorised over the samples: per-sample work is a handful of BLAS products and
closed-form logs, never a Python loop.
"""

from __future__ import annotations

import contextlib
import functools
import math
from dataclasses import dataclass, field

import numpy as np

from pipeline.core import se3
from pipeline.core.stats import median
from pipeline.core.errors import InputError, SolveError

METHODS = ("new-mean", "batch", "kronecker", "kronecker-2step",
           "tsai", "park", "horaud", "andreff", "daniilidis")
BATCH_FAMILY = ("new-mean", "batch")
OPENCV_METHODS = ("tsai", "park", "horaud", "andreff", "daniilidis")
MEAN_VARIANTS = ("second-order", "first-order", "exact-log")
TX_MODES = ("least-squares", "three-equations")

# Degeneracy thresholds (defaults of solve_axxb's keywords).
MIN_MOTIONS = 3
MIN_EIG_GAP = 1e-2          # relative gap between consecutive eigenvalues of S11 (_eig_figures)
MIN_AXIS_SPREAD_DEG = 0.5   # spread of the motions' rotation axes about their main direction
MIN_ROTATION_RAD = 1e-6     # motions turning less than this carry no axis
GUARD_RATIO = 5.0           # the candidate guard overrides the axis rule when it is this much better
PAIR_SAMPLE = 1024          # the pair test, the paired guard costs and the residual figures use
                            # at most this many (evenly strided) pairs, the same ones for all three:
                            # candidates' costs differ by orders of magnitude, and RMS residuals
                            # over 1024 pairs are within a few % of those over all
GUARD_SAMPLE = PAIR_SAMPLE
CENTRED_MEAN_DEG = 1e-4     # both means turn less than this: clouds centred on their mean
_RATIO_CAP = 1e12           # cost ratios are capped so diagnostics stay finite plain floats
OPENCV_MAX_MOTIONS = 500    # cv2.calibrateHandEye forms all pairs of the chained poses: O(n^2),
                            # measured 2.4 s for 300 motions (Andreff) on this machine


@dataclass(frozen=True)
class AXXBResult:
    """One solve of A X = X B: `X` (4x4, the inputs' units), the method, and plain-number diagnostics."""

    X: np.ndarray
    method: str
    diagnostics: dict = field(default_factory=dict)

    def __post_init__(self):
        X = np.asarray(self.X, dtype=float)
        if X.shape != (4, 4) or not np.all(np.isfinite(X)):
            raise ValueError(f"AXXBResult.X: expected a finite 4x4 matrix, got shape {X.shape}")
        err = np.abs(X[:3, :3].T @ X[:3, :3] - np.eye(3)).max()
        if err > 1e-6 or _det3(X[:3, :3]) <= 0:
            raise ValueError(f"AXXBResult.X: expected a rotation block, got |R^T R - I| = {err:.3g}")
        object.__setattr__(self, "X", X)


# ------------------------------------------------------------------------------------ helpers

def _find_blas_thread_controls(libdirs) -> list:
    """The (get, put) thread functions of each OpenBLAS bundled in `libdirs` (a pip wheel's
    `<package>.libs` folders: numpy's scipy-openblas, OpenCV's own OpenBLAS); [] for any other
    build (threading is then left alone).

    Why: the per-sample work here is tall-skinny products ((n x 16)(16 x 7)); multithreaded OpenBLAS
    splits them across threads that spin-wait, and on this shared 2-core machine that measured 1.7 ms
    single-threaded vs 17-88 ms threaded under load.  OpenCV's hand-eye methods solve their stacked
    systems through its own OpenBLAS, whose woken threads spin the same way (and keep spinning
    while the next numpy code runs): the solve stage measured 26-30 ms CPU with both libraries on
    one thread against 47-90 ms with both threaded, under load.  The solvers therefore run BLAS on
    one thread and restore the previous setting afterwards.
    """
    import ctypes
    import os

    out = []
    for libdir in libdirs:
        try:
            names = sorted(f for f in os.listdir(libdir) if "openblas" in f)
        except OSError:
            continue
        for path in (os.path.join(libdir, f) for f in names):
            try:
                lib = ctypes.CDLL(path)
            except OSError:  # pragma: no cover - not loadable here: leave it alone
                continue
            for name in ("scipy_openblas_{}_num_threads64_", "scipy_openblas_{}_num_threads_64_",
                         "scipy_openblas_{}_num_threads", "openblas_{}_num_threads"):
                get = getattr(lib, name.format("get"), None)
                put = getattr(lib, name.format("set"), None)
                if get is not None and put is not None:
                    put.argtypes = [ctypes.c_int]
                    out.append((get, put))
                    break
    return out


_BLAS = {"numpy": None, "cv2": None}     # found on first use; OpenCV's once cv2 is imported


def _blas_thread_controls() -> list:
    """(get, put) of numpy's OpenBLAS and, once cv2 has been imported, OpenCV's (no import here)."""
    import os
    import sys

    if _BLAS["numpy"] is None:
        _BLAS["numpy"] = _find_blas_thread_controls(
            [os.path.join(os.path.dirname(np.__file__), os.pardir, "numpy.libs")])
    if _BLAS["cv2"] is None and getattr(sys.modules.get("cv2"), "__file__", None):
        site = os.path.dirname(os.path.dirname(sys.modules["cv2"].__file__))
        _BLAS["cv2"] = _find_blas_thread_controls(
            [os.path.join(site, f) for f in os.listdir(site)
             if f.startswith("opencv") and f.endswith(".libs")])
    return _BLAS["numpy"] + (_BLAS["cv2"] or [])


@contextlib.contextmanager
def one_blas_thread():
    """BLAS on one thread inside (numpy's and OpenCV's OpenBLAS), the previous setting after
    (_find_blas_thread_controls says why); the solve stage runs inside one.  Where
    OPENBLAS_NUM_THREADS is set (by the user, or by the command line's default) that setting
    stands and nothing is changed."""
    import os

    if os.environ.get("OPENBLAS_NUM_THREADS"):
        yield
        return
    try:
        controls = _blas_thread_controls()
    except Exception:  # pragma: no cover - any other BLAS build: leave threading alone
        controls = []
    changed = []
    for get, put in controls:
        before = get()
        if before != 1:
            put(1)
            changed.append((put, before))
    try:
        yield
    finally:
        for put, before in changed:
            put(before)


def _single_blas_thread(fn):
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with one_blas_thread():
            return fn(*args, **kwargs)
    return wrapper


def _as_stack(T, name: str, finite: bool = True) -> np.ndarray:
    """Light validation only (shape and finiteness): a full check_transform projects every rotation
    by SVD, which would cost more than the whole solve at 100,000 samples.  `finite=False` leaves
    the finiteness test to the caller (_new_mean with `name`: its weighted sum reads every entry
    anyway, so the test costs nothing there)."""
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
    # check below then settles): a cheaper test than an isfinite mask at 100,000 poses.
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
    """Weighted mean over the first axis of a 2-D array, as a BLAS product (a column-wise
    F.sum(axis=0) over a tall array measured several times slower)."""
    return np.full(len(F), 1.0 / len(F)) @ F if w is None else w @ F


def _wsum_cols(Z: np.ndarray, w) -> np.ndarray:
    """Weighted sum over the last axis of a component-major (k, n) array."""
    return Z.sum(axis=1) / Z.shape[1] if w is None else Z @ w


def _pose(R, t) -> np.ndarray:
    """One 4x4 from R, t (se3.make_T broadcasts stacks; for a single pose its overhead measured
    ~0.1 ms, which shows in a 3 ms solve)."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def _inv1(T) -> np.ndarray:
    """Inverse of one rigid 4x4."""
    R = T[:3, :3].T
    return _pose(R, -R @ T[:3, 3])


def _nearest_rotation(M: np.ndarray):
    """U diag(1, 1, det(U V^T)) V^T from one SVD; the sign from the closed-form determinant."""
    U, s, Vt = np.linalg.svd(M)
    if _det3(U) * _det3(Vt) < 0:
        U[:, 2] = -U[:, 2]
    return U @ Vt


# Closed-form 3x3 helpers.  Why: numpy.linalg's det/solve/inv cost microseconds of Python-level
# dispatch on a 3x3 (type checks, LAPACK call setup), which adds up in a ~1.5 ms solve; plain
# float arithmetic on the nine entries does it in a fraction of that.

def _det3(M) -> float:
    """Determinant of one 3x3 (cofactor expansion)."""
    (a, b, c), (d, e, f), (g, h, i) = M.tolist()
    return a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)


def _solve3(M, y) -> np.ndarray:
    """x with M x = y for one well-conditioned 3x3 M (adjugate / determinant); raises
    LinAlgError for an exactly singular M, as numpy.linalg.solve does."""
    (a, b, c), (d, e, f), (g, h, i) = M.tolist()
    y0, y1, y2 = y.tolist()
    A0, A1, A2 = e * i - f * h, f * g - d * i, d * h - e * g      # cofactors of the first row
    det = a * A0 + b * A1 + c * A2
    if det == 0.0:
        raise np.linalg.LinAlgError("Singular matrix")
    r = 1.0 / det
    return np.array([(A0 * y0 + (c * h - b * i) * y1 + (b * f - c * e) * y2) * r,
                     (A1 * y0 + (a * i - c * g) * y1 + (c * d - a * f) * y2) * r,
                     (A2 * y0 + (b * g - a * h) * y1 + (a * e - b * d) * y2) * r])


def _jinv_coeff(theta2: np.ndarray) -> np.ndarray:
    """c(theta) of J_l^-1 = I - K/2 + c K^2 (pipeline.core.se3.left_jacobian_inv), with its series near 0."""
    theta = np.sqrt(theta2)
    small = theta < 1e-4
    safe = np.where(small, 1.0, theta)
    return np.where(small, 1.0 / 12.0 + theta2 / 720.0 + theta2**2 / 30240.0,
                    1.0 / safe**2 - (1.0 + np.cos(safe)) / (2.0 * safe * np.sin(safe)))


def _pick_matrix() -> np.ndarray:
    """(16, 7): from vec16(Y) to [trace(R), vee(R - R^T) = 2 sin(theta) n, t] of Y."""
    P = np.zeros((16, 7))
    P[[0, 5, 10], 0] = 1.0
    for k, ((a1, b1), (a2, b2)) in enumerate([((2, 1), (1, 2)), ((0, 2), (2, 0)),
                                               ((1, 0), (0, 1))]):
        P[4 * a1 + b1, 1 + k], P[4 * a2 + b2, 1 + k] = 1.0, -1.0
    P[[3, 7, 11], [4, 5, 6]] = 1.0
    return P


_PICK = _pick_matrix()
_PICK4 = _PICK.reshape(4, 28)          # rows a of [4a + b, k], for _log_relative's picks
_BLOCK_MASKS = np.zeros((16, 2))
_BLOCK_MASKS[[0, 1, 2, 4, 5, 6, 8, 9, 10], 0] = 1.0
_BLOCK_MASKS[[3, 7, 11], 1] = 1.0


def _log_relative(T: np.ndarray, M: np.ndarray | None = None, out: np.ndarray | None = None
                  ) -> np.ndarray:
    """Twists vee(log(inv(M) @ T_i)) of a stack, component-major: (n,4,4) -> (6, n) [omega; v].
    With `out` ((k >= 6, n)), rows 0-5 of it receive the twists and `out` is returned (no copy).

    The closed form of pipeline.core.se3.se3_log, evaluated without forming the n products: the seven
    numbers it needs per sample (trace and antisymmetric part of the rotation, the translation) are
    linear in the entries of T_i, so one (n x 16)(16 x 7) product gives them all.  The angle comes
    from atan2(sin, cos) of those numbers, accurate at every angle, and they also give J_l^-1's
    coefficient without further trigonometry; samples within 1e-3 rad of pi take se3.so3_log's
    symmetric-part branch for the axis.  J_l^-1 is applied as vectors,
    `v = t - w x t / 2 + c (w (w.t) - |w|^2 t)`, `c = 1/theta^2 - (1 + cos) / (2 theta sin)`.
    """
    n = len(T)
    # vec16(inv(M) T_i) = vec16(T_i) @ L with L[4c + b, 4a + b] = Minv[a, c], so the picks
    # L @ _PICK are [4c + b, k] = sum_a Minv[a, c] _PICK[4a + b, k]: one (4 x 4)(4 x 28) product.
    LP = _PICK if M is None else \
        (_inv1(np.asarray(M, dtype=float)).T @ _PICK4).reshape(16, 7)
    # (7 x 16)(16 x n) lands component-major directly; transposing an (n x 7) result measured 4x
    # slower than the product itself.
    Z = LP.T @ T.reshape(n, 16).T
    cos, anti, t = 0.5 * (Z[0] - 1.0), Z[1:4], Z[4:7]
    sin = 0.5 * np.sqrt(np.einsum("in,in->n", anti, anti))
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
    else:
        s_safe, t_safe = sin, theta
    inv_s = 1.0 / s_safe
    scale = (0.5 * t_safe) * inv_s
    c = 1.0 / (t_safe * t_safe) - (0.5 * (1.0 + cos)) * inv_s / t_safe
    if any_small:
        ts2 = theta2[small]
        scale[small] = 0.5 + ts2 * (1.0 / 12.0) + ts2 * ts2 * (7.0 / 720.0)
        c[small] = 1.0 / 12.0 + ts2 * (1.0 / 720.0) + ts2 * ts2 * (1.0 / 30240.0)
    if out is None:
        out = np.empty((6, n))
    omega = np.multiply(anti, scale, out=out[:3])
    if any_pi:
        Y = (np.eye(4) if M is None else _inv1(np.asarray(M, dtype=float))) @ T[near_pi]
        omega[:, near_pi] = se3.so3_log(Y[:, :3, :3]).T
        # Near pi, 1 + cos and sin are both tiny and their rounding dominates the ratio; the angle
        # itself is accurate, so use (1 + cos) / sin = 1 / tan(theta / 2).
        tp = theta[near_pi]
        c[near_pi] = 1.0 / (tp * tp) - 1.0 / (2.0 * tp * np.tan(0.5 * tp))
    wx, wy, wz = omega
    tx_, ty, tz = t
    v = np.multiply(omega, np.einsum("in,in->n", omega, t), out=out[3:6])
    v -= theta2 * t
    v *= c
    v += t
    v[0] -= 0.5 * (wy * tz - wz * ty)
    v[1] -= 0.5 * (wz * tx_ - wx * tz)
    v[2] -= 0.5 * (wx * ty - wy * tx_)
    return out


def _angle_from_frobenius(D: np.ndarray) -> np.ndarray:
    """Angle between rotations P, Q from ||P - Q||_F = 2 sqrt(2) sin(theta / 2): exact near 0."""
    return 2.0 * np.arcsin(np.clip(D / (2.0 * np.sqrt(2.0)), 0.0, 1.0))


# ------------------------------------------------------------------------------------- means

@_single_blas_thread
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
    # Uniform weights: the mean's own sum tests finiteness (see _new_mean); given weights may be 0,
    # and a BLAS may skip zero factors, so those inputs get the separate test.
    T = _as_stack(T, "T", finite=weights is not None)
    return _new_mean(T, _weights(weights, len(T)), variant, name="T" if weights is None else None)


def _new_mean(T: np.ndarray, w, variant: str, name: str | None = None) -> np.ndarray:
    """new_mean on a shape-checked stack (w: None or normalised weights).  With `name` (uniform
    weights only), also the finiteness test of _as_stack, from M_hat: every entry of every sample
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
            # (columns 1-3).
            Wt = np.empty((4, n))            # built transposed: row writes are contiguous
            if w is None:
                Wt[0] = 1.0 / n
                np.multiply(F[:, 3:12:4].T, 1.0 / n, out=Wt[1:])
            else:
                Wt[0] = w
                np.multiply(F[:, 3:12:4].T, w, out=Wt[1:])
            FW = F.T @ Wt.T
            Mhat, G = FW[:, 0].reshape(4, 4), FW[:, 1:].reshape(4, 4, 3)[:3, :3, :]
        else:
            Mhat = _wsum(F, w).reshape(4, 4)
        finite = np.isfinite(Mhat.sum())
    if name is not None and not finite:
        _require_finite(T, name)
    R_hat, t_bar = Mhat[:3, :3], Mhat[:3, 3]
    R_M = _nearest_rotation(R_hat)
    if variant == "first-order":
        t_M = t_bar
    elif variant == "second-order":
        # sum_i w_i R_i R_M^T t_i = sum_bc R_M[c, b] G[a, b, c]: no per-sample products.
        S = np.einsum("abc,cb->a", G, R_M)
        # 3I - R_hat R_M^T has eigenvalues in [2, 4] (docs/solvers.md): the closed form is safe.
        t_M = _solve3(3.0 * np.eye(3) - R_hat @ R_M.T, 3.0 * t_bar - S)
    else:
        xi = _log_relative(T, _pose(R_M, np.zeros(3)))    # [log(R_M^T R_i); Jinv_i R_M^T t_i]
        omega = xi[:3]
        theta2 = np.einsum("in,in->n", omega, omega)
        ww = np.full(n, 1.0 / n) if w is None else w
        # sum w_i Jinv_i = I - skew(sum w omega) / 2 + sum w c (omega omega^T - theta^2 I)
        cw = ww * _jinv_coeff(theta2)
        Jsum = (np.eye(3) * (1.0 - cw @ theta2) - 0.5 * se3.skew(omega @ ww)
                + (omega * cw) @ omega.T)
        t_M = R_M @ np.linalg.solve(Jsum, xi[3:] @ ww)
    return _pose(R_M, t_M)


@_single_blas_thread
def batch_mean(T, weights=None, max_iter: int = 100) -> np.ndarray:
    """The Batch mean (docs/solvers.md, section 2): M with sum_i w_i log(inv(M) X_i) = 0,
    (n,4,4) -> (4,4).

    Starts from exp(mean log X_i) and iterates M <- M exp(mean log(inv(M) X_i)) until the step is
    below 1e-12 (rotation, rad; translation relative to the data's scale so millimetre input
    converges alike) or stalls at the floating-point floor below 1e-9.  Raises SolveError when it does
    not converge.
    """
    T = _as_stack(T, "T")
    return _batch_mean(T, _weights(weights, len(T)), max_iter)


def _batch_mean(T: np.ndarray, w, max_iter: int = 100) -> np.ndarray:
    return _iterate_mean(T, se3.se3_exp(_wsum_cols(_log_relative(T), w)), w, max_iter)[0]


def _iterate_mean(T: np.ndarray, M: np.ndarray, w, max_iter: int = 100, what: str = "Batch mean"):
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
        step = _wsum_cols(_log_relative(T, M), w)
        size = max(_norm(step[:3]), _norm(step[3:]) / scale)     # _norm: np.linalg.norm's value
        M = M @ se3.se3_exp(step)
        if size < 1e-12 or (size < 1e-9 and size >= prev):
            return M, k + 1
        prev = size
    raise SolveError(f"{what} did not converge", {"iterations": max_iter, "last_step": size})


@_single_blas_thread
def converged_mean(T, weights=None, variant: str = "second-order", max_iter: int = 100
                   ) -> np.ndarray:
    """The new mean as the start of the Batch iteration, run to its fixed point (_iterate_mean):
    (n,4,4) -> (4,4).  The Batch mean's condition `sum_i w_i log(inv(M) X_i) = 0`, so it is
    equivariant (mean(Y X_i Z) = Y mean(X_i) Z, mean(inv(X_i)) = inv(mean(X_i))), reached from
    the closed form's start; SolveError when it does not converge."""
    if variant not in MEAN_VARIANTS:
        raise InputError(f"mean variant: expected one of {', '.join(MEAN_VARIANTS)}, got '{variant}'")
    T = _as_stack(T, "T")
    w = _weights(weights, len(T))
    return _iterate_mean(T, _new_mean(T, w, variant), w, max_iter,
                         what="the mean started at the new mean")[0]


@_single_blas_thread
def se3_covariance(T, M, weights=None) -> np.ndarray:
    """Sigma = sum_i w_i xi_i xi_i^T with xi_i = vee(log(inv(M) X_i)), 6x6 in twist order [omega; v]
    (weights default 1/n).  Blocks: S11 rotation (rad^2), S12 (rad * length), S22 (length^2)."""
    T = _as_stack(T, "T")
    M = np.asarray(M, dtype=float)
    w = _weights(weights, len(T))
    xi = _log_relative(T, M)
    return xi @ xi.T / len(T) if w is None else (xi * w) @ xi.T


def _covariance_and_mean_twist(T, M):
    """se3_covariance(T, M) and the mean twist mean_i vee(log(inv(M) T_i)) from the same logs."""
    n = len(T)
    # A row of ones under the twists: one Gram product gives the covariance and the mean twist.
    xi = np.empty((7, n))
    xi[6] = 1.0
    _log_relative(T, M, out=xi)
    # xi[:6] @ xi.T, not xi @ xi.T: numpy sends a square X @ X.T to BLAS syrk, which measured
    # 5x slower than this (6 x n)(n x 7) gemm on a 7-row X (138 vs 26 us at n = 10,000).
    P = xi[:6] @ xi.T
    P /= n
    S = P[:, :6]
    return 0.5 * (S + S.T), P[:, 6]      # exactly symmetric, as the syrk product was


# --------------------------------------------------------------------------- degeneracy checks

def rotation_axis_scatter(A, omega=None) -> dict:
    """Figures of how the motions' rotation axes spread (for the "all about one axis" check).

    `axis_scatter_eigenvalues`: ascending eigenvalues of mean(n n^T) over the unit axes of the motions
    that turn more than MIN_ROTATION_RAD (they sum to 1; a single axis gives [0, 0, 1]);
    `axis_spread_deg` = atan(sqrt(l2 / l3)), about the RMS angle of the axes from their main direction
    in the best second direction; `rotation_deg_min/median/max`; `n_rotating`; `n`.
    `omega`: the rotation vectors of A where already computed.
    """
    A = _as_stack(A, "A")
    if omega is None:
        omega = se3.so3_log(A[:, :3, :3])
    theta = np.linalg.norm(omega, axis=1)
    turning = theta > MIN_ROTATION_RAD
    out = {"n": int(len(A)), "n_rotating": int(turning.sum()),
           "rotation_deg_min": float(np.degrees(theta.min())),
           "rotation_deg_median": float(np.degrees(median(theta))),
           "rotation_deg_max": float(np.degrees(theta.max()))}
    if turning.sum() == 0:
        out.update(axis_scatter_eigenvalues=[0.0, 0.0, 0.0], axis_spread_deg=0.0)
        return out
    axes = omega[turning] / theta[turning, None]
    lam = np.clip(np.linalg.eigvalsh(axes.T @ axes / len(axes)), 0.0, None)
    out["axis_scatter_eigenvalues"] = [float(x) for x in lam]
    out["axis_spread_deg"] = float(np.degrees(np.arctan(np.sqrt(lam[1] / lam[2]))))
    return out


def _check_motions(A, B):
    for name, S in (("A", A), ("B", B)):
        if len(S) < MIN_MOTIONS:
            raise SolveError(f"fewer than {MIN_MOTIONS} motions in {name}: AX=XB needs at least "
                             f"{MIN_MOTIONS} (and rotations about two different axes)",
                             {"n": int(len(S)), "min": MIN_MOTIONS})


def _check_axes(A, min_axis_spread_deg: float, extra: dict | None = None, sc: dict | None = None):
    """rotation_axis_scatter(A) (or `sc`, that of A computed already), raising SolveError where
    fewer than 2 motions turn or the axes spread less than `min_axis_spread_deg`."""
    sc = rotation_axis_scatter(A) if sc is None else sc
    figures = {"n_rotating": sc["n_rotating"], "rotation_deg_max": sc["rotation_deg_max"],
               "axis_spread_deg": sc["axis_spread_deg"],
               "axis_scatter_eigenvalues": sc["axis_scatter_eigenvalues"], **(extra or {})}
    if sc["n_rotating"] < 2:
        raise SolveError("the motions contain (almost) no rotation: fewer than 2 motions turn "
                         f"more than {MIN_ROTATION_RAD:g} rad, X is undetermined", figures)
    if sc["axis_spread_deg"] < min_axis_spread_deg:
        raise SolveError(f"all rotations about one axis: the rotation axes spread "
                         f"{sc['axis_spread_deg']:.3g} deg < {min_axis_spread_deg:g} deg, so the "
                         f"rotation of X about that axis (and its translation along it) is "
                         f"undetermined", figures)
    return sc


# ------------------------------------------------------------------------------ Batch family

def _eig_figures(S11: np.ndarray):
    """Ascending eigenvalues, eigenvectors and the relative gaps (l2 - l1) / l2, (l3 - l2) / l3.

    Each gap is taken relative to the larger of its two eigenvalues: how well a pair of principal
    axes is separated depends on how far apart the two variances are compared with their own size
    (a cloud with variances 0.21, 0.22, 3.0 rad^2 separates its two small axes by 4 %, not 0.3 %).
    Variances below 1e-12 of the largest count as zero (a one-dimensional cloud has gap 0)."""
    lam, Q = np.linalg.eigh(S11)
    floor = max(float(lam[2]), 1e-300) * 1e-12
    gaps = [float((lam[1] - lam[0]) / max(lam[1], floor)),
            float((lam[2] - lam[1]) / max(lam[2], floor))]
    return lam, Q, gaps


_SKEW_BASIS = se3.skew(np.eye(3))          # K_k = skew(e_k), so skew(y) = sum_k y_k K_k
# The four sign patterns D_k of the candidates R_k = Q_A D_k Q_B^T (times sign(det Q_A det Q_B)).
_FLIPS = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], dtype=float)


def _skew_stack(y: np.ndarray) -> np.ndarray:
    """skew of each row of y: (k, 3) -> (k, 3, 3)."""
    K = np.zeros((len(y), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -y[:, 2], y[:, 1], -y[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = y[:, 2], -y[:, 1], y[:, 0]
    return K


def _tx_solve(Rs, S_A, S_B, tx: str):
    """Translations of candidates Rs (k, 3, 3) from (R^T S_A11 R) skew(y) = S_B12 - R^T S_A12 R,
    t_X = R y, all k in one batched pass (per-candidate calls cost more in numpy dispatch than in
    arithmetic).

    Returns t_X (k, 3) and the relative residuals (k,) of the 9 equations (0 for a consistent
    candidate)."""
    Rt = Rs.transpose(0, 2, 1)
    C = Rt @ S_A[:3, :3] @ Rs
    D = S_B[:3, 3:] - Rt @ S_A[:3, 3:] @ Rs
    if tx == "least-squares":
        # Normal equations of the 9 x 3 system E y = vec(D), E's column j = vec(C skew(e_j)), in
        # closed form: <C skew(a), C skew(b)> = a^T (tr(G) I - G) b with G = C^T C, and
        # <C skew(e_j), D> = vee(H - H^T)_j with H = C^T D (tests check them against E itself).
        Ct = C.transpose(0, 2, 1)
        G = Ct @ C
        H = Ct @ D
        N = -G
        N[:, [0, 1, 2], [0, 1, 2]] += np.trace(G, axis1=1, axis2=2)[:, None]
        rhs = np.stack([H[:, 2, 1] - H[:, 1, 2], H[:, 0, 2] - H[:, 2, 0], H[:, 1, 0] - H[:, 0, 1]],
                       axis=1)
        y = np.linalg.solve(N, rhs[:, :, None])[..., 0]
    else:
        lam = np.linalg.eigvalsh(C)
        bad = ~(lam[:, 0] > 1e-12 * np.maximum(lam[:, 2], 1e-300))
        if bad.any():
            raise SolveError("the three-equation translation needs an invertible rotation covariance "
                             "S11, and this rotation cloud is planar; use tx='least-squares'",
                             {"eigenvalues": [float(x) for x in lam[int(np.argmax(bad))]]})
        Mt = np.linalg.solve(C, D)
        y = np.stack([Mt[:, 2, 1], -Mt[:, 2, 0], Mt[:, 1, 0]], axis=1)
    res = C @ _skew_stack(y) - D
    norm = (np.sqrt((D * D).sum(axis=(1, 2)))
            + np.sqrt((C * C).sum(axis=(1, 2)) * (y * y).sum(axis=1)) + 1e-300)
    return (Rs @ y[:, :, None])[..., 0], np.sqrt((res * res).sum(axis=(1, 2))) / norm


def _covariance_costs(Rs, ts, S_A, S_B, R_MA, R_MB) -> np.ndarray:
    """Dimensionless inconsistency of each candidate X = (Rs[k], ts[k]) with M_A X = X M_B
    (rotation) and Sigma_A = Ad(X) Sigma_B Ad(X)^T (blocks 12 and 22, each scaled by its natural
    size so the cost does not depend on the length unit): (k,)."""
    Ad = np.zeros((len(Rs), 6, 6))
    Ad[:, :3, :3] = Ad[:, 3:, 3:] = Rs
    Ad[:, 3:, :3] = _skew_stack(ts) @ Rs
    D = S_A - Ad @ S_B @ Ad.transpose(0, 2, 1)
    n11 = math.sqrt(float((S_A[:3, :3] ** 2).sum())) + 1e-300
    n22 = math.sqrt(float((S_A[3:, 3:] ** 2).sum())) + 1e-300
    E = R_MA @ Rs - Rs @ R_MB
    e_mean = (E * E).sum(axis=(1, 2)) / 8.0
    D12, D22 = D[:, :3, 3:], D[:, 3:, 3:]
    e12 = (D12 * D12).sum(axis=(1, 2)) / (n11 * n22)
    e22 = (D22 * D22).sum(axis=(1, 2)) / n22 ** 2
    return e_mean + e12 + e22


def _paired_rotation_costs(Rs, H4, n) -> np.ndarray:
    """mean_i ||R_Ai R - R R_Bi||_F^2 of each candidate R (k, 3, 3) from the moment
    H4[j,l,m,k] = sum_i R_Ai[j,l] R_Bi[m,k]: = 6 - 2/n sum R[l,k] R[j,m] H4[j,l,m,k], O(1) each."""
    RR = np.einsum("cjm,clk->cjlmk", Rs, Rs).reshape(len(Rs), 81)
    return np.maximum(6.0 - 2.0 / n * (RR @ H4.reshape(81)), 0.0)


def _kron_moment(A, B):
    """H4[j,l,m,k] = sum_i R_Ai[j,l] R_Bi[m,k] from one (16 x n)(n x 16) BLAS product."""
    return _kron_moment_flat(A.reshape(len(A), 16), B.reshape(len(B), 16))


def _kron_moment_flat(FA, FB):
    """_kron_moment on (k, 16) row views (strided samples need no copy)."""
    return (FA.T @ FB).reshape(4, 4, 4, 4)[:3, :3, :3, :3]


def _pair_sample(A, B):
    """Every step-th pair as (k, 16) rows, k <= PAIR_SAMPLE: the paired guard scores its
    candidates on them and the residual figures are taken over the same pairs."""
    return _stack_samples(A)[1], _stack_samples(B)[1]


def _stack_samples(T):
    """What the pair test, the paired guard and the residual figures read of one stack, taken in
    one go while the stack is in cache (solve_axxb calls this right after its pass over the stack;
    read later, the strided rows came from memory and measured 0.05-0.1 ms more per solve at 10,000
    motions): every `ceil(len / PAIR_SAMPLE)`-th motion as (k, 16) contiguous rows, and their
    rotation traces (_pair_angle_ratio)."""
    n = len(T)
    F = T.reshape(n, 16)
    step = -(-n // PAIR_SAMPLE)
    rows = F if step == 1 else F[::step].copy()
    return rows @ _TRACE, rows


def _axis(R):
    """Unit rotation axis (zero vector for the identity) and angle (deg) of one rotation."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R.tolist()
    ax, ay, az = r21 - r12, r02 - r20, r10 - r01
    s2 = math.sqrt(ax * ax + ay * ay + az * az)
    th = math.atan2(0.5 * s2, 0.5 * (r00 + r11 + r22 - 1.0))
    if th > math.pi - 1e-3:            # the antisymmetric part vanishes near pi
        w = se3.so3_log(R)
        return w / np.linalg.norm(w), math.degrees(th)
    anti = np.array([ax, ay, az])
    return (anti / s2 if s2 > 0 else anti), math.degrees(th)


def _norm(v) -> float:
    return math.sqrt(float(v @ v))


def _stack_statistics(T, method, mean_variant, name=None):
    """(M, Sigma, mean twist) of one stack: its mean (new mean or Batch mean), then at once its
    covariance about M, while the stack is still in cache (measured ~0.1 ms per 10,000 motions
    against the mean of the other stack in between).  `name`: the new mean's finiteness test."""
    M = (_new_mean(T, None, mean_variant, name=name) if method == "new-mean"
         else _batch_mean(T, None))
    S, mt = _covariance_and_mean_twist(T, M)
    return M, S, mt


def _stack_pass(T, name, new_mean_stats: bool, mean_variant, converge: bool = False,
                info: dict | None = None):
    """solve_axxb's reads of one stack, in the order that finds it in cache: the new mean (first:
    it also tests finiteness; or _as_stack's sum did), the samples of _stack_samples, then the
    covariance pass (its temporaries would evict the stack).  -> (stats or None, samples).

    `converge`: the new mean is the start of the Batch iteration (_iterate_mean), run to its
    fixed point; `info` receives `mean_steps_<name>` and how far the closed form was from it."""
    if not new_mean_stats:
        return None, _stack_samples(T)
    M = _new_mean(T, None, mean_variant, name=name)
    samples = _stack_samples(T)
    if converge:
        M0 = M
        M, steps = _iterate_mean(T, M0, None, what=f"the mean of {name} started at the new mean")
        if info is not None:
            info[f"mean_steps_{name}"] = int(steps)
            info[f"mean_closed_form_moved_rot_deg_{name}"] = float(np.degrees(
                _angle_from_frobenius(np.linalg.norm(M[:3, :3] - M0[:3, :3]))))
            info[f"mean_closed_form_moved_trans_{name}"] = _norm(M[:3, 3] - M0[:3, 3])
    return (M, *_covariance_and_mean_twist(T, M)), samples


def _solve_batch_family(A, B, method, tx, mean_variant, paired, min_eig_gap, min_axis_spread_deg,
                        guard_ratio, stats=None, sample=None, axis_scatter=None):
    """`stats`: (_stack_statistics of A, of B) when already computed (solve_axxb computes the new
    mean's first: they also test the inputs' finiteness).  `sample`: the pairs of _pair_sample
    (paired only).  `axis_scatter`: rotation_axis_scatter(A) where already computed."""
    if stats is None:
        stats = (_stack_statistics(A, method, mean_variant),
                 _stack_statistics(B, method, mean_variant))
    (M_A, S_A, _), (M_B, S_B, _) = stats
    diag, Q_A, Q_B = _batch_figures(A, B, method, tx, mean_variant, paired, stats)
    _require_eig_gap(A, diag, min_eig_gap, min_axis_spread_deg, axis_scatter)
    X, choice = _guarded_candidate(A, B, M_A, M_B, S_A, S_B, Q_A, Q_B, tx, paired, guard_ratio,
                                   sample)
    diag.update(choice)
    return X, diag


def _batch_figures(A, B, method, tx, mean_variant, paired, stats):
    """(diagnostics, Q_A, Q_B): the eigenvectors of S_A11, S_B11 (ascending eigenvalues) and the
    figures every Batch-family solve reports before choosing a candidate."""
    (_, S_A, mt_A), (_, S_B, mt_B) = stats
    lam_A, Q_A, gaps_A = _eig_figures(S_A[:3, :3])
    lam_B, Q_B, gaps_B = _eig_figures(S_B[:3, :3])
    diag = {"n_A": int(len(A)), "n_B": int(len(B)), "tx": tx, "paired": bool(paired),
            "eigenvalues_A": lam_A.tolist(), "eigenvalues_B": lam_B.tolist(),
            "eig_rel_gaps_A": gaps_A, "eig_rel_gaps_B": gaps_B,
            # How far each mean is from the Batch condition mean_i log(inv(M) X_i) = 0 (rotation
            # rad, translation in the input's length unit): 0 for the Batch mean; for the new mean
            # it grows with the rotation spread and is what biases t_X.
            "mean_condition_rot_A": _norm(mt_A[:3]),
            "mean_condition_trans_A": _norm(mt_A[3:]),
            "mean_condition_rot_B": _norm(mt_B[:3]),
            "mean_condition_trans_B": _norm(mt_B[3:])}
    if method == "new-mean":
        diag["mean_variant"] = mean_variant
    diag["eig_min_rel_gap"] = float(min(gaps_A + gaps_B))
    return diag, Q_A, Q_B


def _require_eig_gap(A, diag, min_eig_gap, min_axis_spread_deg, axis_scatter=None):
    """SolveError unless the eigenvalues of both S11 are distinct enough to fix principal axes."""
    min_gap = diag["eig_min_rel_gap"]
    if not min_gap >= min_eig_gap:
        figures = {"relative_gap": float(min_gap), "min_gap": min_eig_gap,
                   "eigenvalues_A": diag["eigenvalues_A"], "eigenvalues_B": diag["eigenvalues_B"]}
        # A one-dimensional rotation cloud is usually all rotations about one axis: name it so.
        _check_axes(A, min_axis_spread_deg, figures, axis_scatter)
        raise SolveError(isotropy_sentence(diag["eig_rel_gaps_A"] + diag["eig_rel_gaps_B"],
                                           min_eig_gap), figures)


def isotropy_sentence(gaps, min_eig_gap: float = MIN_EIG_GAP) -> str:
    """The plain sentence for a rotation cloud whose covariance eigenvalues (nearly) coincide:
    why a correspondence-free mean cannot answer, and what motion would let it.  `gaps`: the
    relative eigenvalue gaps (_eig_figures) of A's and then B's S11."""
    both = min(gaps[0], gaps[2]) < min_eig_gap and min(gaps[1], gaps[3]) < min_eig_gap
    how = "about every axis" if both else "about two of its axes"
    return (f"the robot turned about equally much {how} (nearly equal eigenvalues of the "
            f"rotation covariance), so a correspondence-free mean cannot match the robot's axes "
            f"to the camera's without pairs; motions that turn clearly more about one axis than "
            f"about the others (say twice the tilt range) would let it")


def third_moment_mismatch(A, B, R) -> float:
    """How far the third moments of the rotation logs of A and of B, turned by R, disagree:
    ||m3_A - (R x R x R) m3_B|| / (||m3_A|| + ||m3_B||), in [0, 1].  m3 = mean w (x) w (x) w,
    w = log(R_i) (the clouds centred on their mean, as solve_unpaired forms them).

    Second moments cannot tell a cloud from its inverse (log(inv(Y)) = -log(Y)); odd moments flip
    sign.  So with unpaired clouds this figure decides what the covariance relation cannot: about
    0 when A = X B inv(X) as sets, about 1 when A matches the inverted B (the other setup, or the
    camera file read the other way round)."""
    def m3(T):
        w = _log_relative(_as_stack(T, "T"))[:3]
        return np.einsum("in,jn,kn->ijk", w, w, w) / w.shape[1]

    a, b = m3(A), m3(B)
    b = np.einsum("ia,jb,kc,abc->ijk", R, R, R, b)
    return float(np.linalg.norm(a - b) / (np.linalg.norm(a) + np.linalg.norm(b) + 1e-300))


def _guarded_candidate(A, B, M_A, M_B, S_A, S_B, Q_A, Q_B, tx, paired, guard_ratio, sample):
    """The four candidates R_k = Q_A D_k Q_B^T with their translations; the mean-axis rule's pick
    unless the guard's consistency cost says another is `guard_ratio` times better.
    -> (X, figures of the choice)."""
    R_MA, R_MB = M_A[:3, :3], M_B[:3, :3]
    n_A, ang_A = _axis(R_MA)
    n_B, ang_B = _axis(R_MB)
    sdet = 1.0 if _det3(Q_A) * _det3(Q_B) >= 0 else -1.0
    # All four candidates at once: R_k = Q_A D_k Q_B^T, their translations, residuals and costs.
    Rs = (Q_A * (_FLIPS * sdet)[:, None, :]) @ Q_B.T
    ts, lsq_res = _tx_solve(Rs, S_A, S_B, tx)
    axis_dist = np.sqrt(((n_A - Rs @ n_B) ** 2).sum(axis=1)).tolist()
    rule = int(np.argmin(axis_dist))
    cov_costs = _covariance_costs(Rs, ts, S_A, S_B, R_MA, R_MB)
    costs, kind = _guard_costs(A, B, Rs, cov_costs, paired, sample)
    # Both means (nearly) the identity -- e.g. clouds of motions to their own mean station, as
    # solve_unpaired forms them: the mean axes carry no direction, the consistency cost decides.
    centred = max(ang_A, ang_B) < CENTRED_MEAN_DEG
    order = np.argsort(costs)
    best = int(order[0])
    floor = max(costs[best], 1e-300)
    rule_ratio = min(costs[rule] / floor, _RATIO_CAP)
    chosen = best if (best != rule and (centred or rule_ratio > guard_ratio)) else rule
    return _pose(Rs[chosen], ts[chosen]), {
        "mean_rotation_deg_A": ang_A, "mean_rotation_deg_B": ang_B,
        "rule_axis_distances": axis_dist, "rule_index": rule,
        "rule": "lowest cost (centred clouds: no mean axis)" if centred else "mean axis",
        "candidate_costs": costs, "candidate_cost_kind": kind,
        "chosen_index": int(chosen), "guard_overridden": bool(chosen != rule),
        "cost_gap_ratio": float(min(costs[int(order[1])] / floor, _RATIO_CAP)),
        "rule_cost_ratio": float(rule_ratio),
        "tx_relative_residual": float(lsq_res[chosen]),
        "covariance_cost": float(cov_costs[chosen]),
    }


def _guard_costs(A, B, Rs, cov_costs, paired, sample):
    """(cost of each candidate as a list, what the cost is): AX = XB rotation residuals of the
    pairs when `paired`, else the covariance relation."""
    if not paired:
        return cov_costs.tolist(), ("covariance: M_A X = X M_B rotation + "
                                    "Sigma_A = Ad(X) Sigma_B Ad(X)^T")
    # The four candidates differ by 180-degree turns, so their pair costs differ by orders of
    # magnitude: an evenly strided sample of at most GUARD_SAMPLE pairs decides as well as all.
    # One moment H4 of the sample scores every candidate.
    FA, FB = _pair_sample(A, B) if sample is None else sample
    costs = _paired_rotation_costs(Rs, _kron_moment_flat(FA, FB), len(FA)).tolist()
    return costs, "pairs: mean ||R_A R - R R_B||_F^2"


# ---------------------------------------------------------------------------- pairwise methods

def _kronecker_one_step(A, B, chunk: int = 8192):
    """Andreff et al. 2001: least squares over [vec(R_X); t_X] (column-major vec), R_X projected.

    The 12 equations per motion are accumulated into the 12x12 normal equations chunk by chunk, so
    memory stays bounded at any n (the stacked 12n x 12 system would be 100 MB per 100,000 motions).
    """
    I3, I9 = np.eye(3), np.eye(9)
    N = np.zeros((12, 12))
    r = np.zeros(12)
    for s in range(0, len(A), chunk):
        a, b = A[s:s + chunk], B[s:s + chunk]
        n = len(a)
        RA, RB, tA, tB = a[:, :3, :3], b[:, :3, :3], a[:, :3, 3], b[:, :3, 3]
        L = np.zeros((n, 12, 12))
        # Column-major vec: vec(R_A R R_B^T) = (R_B kron R_A) vec(R).
        L[:, :9, :9] = I9 - np.einsum("nik,njl->nijkl", RB, RA).reshape(n, 9, 9)
        # (t_B^T kron I3) vec(R) = R t_B
        L[:, 9:, :9] = np.einsum("nk,ij->nikj", tB, I3).reshape(n, 3, 9)
        L[:, 9:, 9:] = I3 - RA
        Lf = L.reshape(-1, 12)
        N += Lf.T @ Lf                # one BLAS product (the einsum over n measured 6x slower)
        r += np.einsum("nki,nk->i", L[:, 9:, :], tA)
    sol = np.linalg.solve(N, r)
    R = _nearest_rotation(sol[:9].reshape(3, 3, order="F"))
    return se3.make_T(R, sol[9:])


def _translation_given_rotation(A, B, R):
    """(I - R_A) t_X = t_A - R_X t_B by least squares over all motions."""
    n = len(A)
    L = (np.eye(3)[None] - A[:, :3, :3]).reshape(3 * n, 3)
    rhs = (A[:, :3, 3] - B[:, :3, 3] @ R.T).reshape(3 * n)
    return np.linalg.lstsq(L, rhs, rcond=None)[0]


def _kronecker_two_step(A, B):
    """Rotation: null vector of sum (I9 - R_A kron R_B)^T (I9 - R_A kron R_B) (row-major vec); as the
    Kronecker products are orthogonal this is the top eigenvector of S + S^T, S = sum R_A kron R_B."""
    n = len(A)
    H4 = _kron_moment(A, B)          # H4[j,l,m,k] = sum RA[j,l] RB[m,k]
    S = H4.transpose(0, 2, 1, 3).reshape(9, 9)              # (R_A kron R_B)[(j,m),(l,k)]
    lam, V = np.linalg.eigh(S + S.T)
    Rv = V[:, -1].reshape(3, 3)
    if _det3(Rv) < 0:
        Rv = -Rv
    R = _nearest_rotation(Rv)
    return _pose(R, _translation_given_rotation(A, B, R)), {"kron_eigengap": float(
        (lam[-1] - lam[-2]) / (2.0 * n))}


def chain_poses_from_motions(A, B):
    """Absolute poses whose consecutive motions are A, B (the OpenCV adapter's input).

    T_base_tcp[0] = I, T_base_tcp[k+1] = T_base_tcp[k] @ A_k and T_cam_board[0] = I,
    T_cam_board[k+1] = inv(B_k) @ T_cam_board[k], so that inv(T_base_tcp[k]) @ T_base_tcp[k+1] = A_k
    and T_cam_board[k] @ inv(T_cam_board[k+1]) = B_k (docs/conventions.md with i = k+1, j = k).
    """
    n = len(A)
    P = np.empty((n + 1, 4, 4))
    C = np.empty((n + 1, 4, 4))
    P[0] = C[0] = np.eye(4)
    Binv = se3.inv(B)
    # A running product has no vectorised form in numpy; n is capped (OPENCV_MAX_MOTIONS).
    for k in range(n):
        P[k + 1] = P[k] @ A[k]
        C[k + 1] = Binv[k] @ C[k]
    return P, C


def opencv_hand_eye(T_base_tcp, T_cam_board, method: str) -> np.ndarray:
    """cv2.calibrateHandEye on absolute poses -> X = T_tcp_cam (eye-in-hand meaning; pass
    inv(T_base_tcp) for eye-to-hand).  OpenCV forms every pair i < j itself."""
    import cv2

    flags = {"tsai": cv2.CALIB_HAND_EYE_TSAI, "park": cv2.CALIB_HAND_EYE_PARK,
             "horaud": cv2.CALIB_HAND_EYE_HORAUD, "andreff": cv2.CALIB_HAND_EYE_ANDREFF,
             "daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS}
    # OpenCV's names, only here: gripper2base = T_base_tcp, target2cam = T_cam_board,
    # cam2gripper = T_tcp_cam.
    gripper2base = np.asarray(T_base_tcp, dtype=float)
    target2cam = np.asarray(T_cam_board, dtype=float)
    try:
        R_cam2gripper, t_cam2gripper = cv2.calibrateHandEye(
            list(gripper2base[:, :3, :3]), list(gripper2base[:, :3, 3:4]),
            list(target2cam[:, :3, :3]), list(target2cam[:, :3, 3:4]), method=flags[method])
    except cv2.error as exc:
        raise SolveError(f"OpenCV {method} failed: {str(exc).strip().splitlines()[-1]}",
                         {"n_poses": len(gripper2base)}) from None
    R = np.asarray(R_cam2gripper, dtype=float)
    t = np.asarray(t_cam2gripper, dtype=float).reshape(3)
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        raise SolveError(f"OpenCV {method} returned no finite answer", {"n_poses": len(gripper2base)})
    return se3.make_T(_nearest_rotation(R), t)


def pair_residuals(A, B, X):
    """Per-motion AX = XB residuals: rotation angle (deg) between R_A R and R R_B, and the norm of
    the translation of A X - X B (x1000: mm for metre input).

    Computed as inv(X) A X - B, whose blocks have the same norms (R^T (R_A R - R R_B) and
    R^T (A X - X B)_t), with one (n x 16)(16 x 16) product; the difference itself, not
    6 - 2 tr(...), so tiny residuals keep their digits."""
    A = np.ascontiguousarray(A, dtype=float)
    B = np.ascontiguousarray(B, dtype=float)
    return _pair_residuals_flat(A.reshape(len(A), 16), B.reshape(len(B), 16), X)


def _pair_residuals_flat(FA, FB, X):
    """pair_residuals on (k, 16) row views (strided subsamples need no copy)."""
    # vec16(inv(X) A X) = vec16(A) @ L with L[4c + d, 4a + b] = inv(X)[a, c] X[d, b]
    L = np.einsum("ac,db->cdab", _inv1(X), X).reshape(16, 16)
    D = FA @ L
    D -= FB
    D *= D
    sq = D @ _BLOCK_MASKS                      # squared norms of the rotation and translation blocks
    rot = np.degrees(_angle_from_frobenius(np.sqrt(sq[:, 0])))
    return rot, 1000.0 * np.sqrt(sq[:, 1])


RESIDUAL_SAMPLE = PAIR_SAMPLE   # solve_axxb's residual figures use at most this many motions


def _residual_summary(sample, X) -> dict:
    """RMS and max AX = XB residuals over every motion, or over the evenly strided sample of at most
    RESIDUAL_SAMPLE of them from _pair_sample (`residual_n` says how many): these are diagnostics,
    and at 10,000 motions and more the full pass cost as much as the new mean itself.  Per-motion
    residuals of all motions: pair_residuals (solve_poses reports them)."""
    rot, tr = _pair_residuals_flat(*sample, X)
    k = len(rot)
    return {"residual_n": int(k),
            "residual_rot_deg_rms": math.sqrt(float(rot @ rot) / k),
            "residual_rot_deg_max": float(rot.max()),
            "residual_trans_mm_rms": math.sqrt(float(tr @ tr) / k),
            "residual_trans_mm_max": float(tr.max())}


_TRACE = np.zeros(16)
_TRACE[[0, 5, 10]] = 1.0


def _pair_angle_ratio(A, B) -> float:
    """median |c(A_k) - c(B_k)| / median |c(A_k) - c(B_(k + n/2))| with c = trace of the rotation
    (a monotone function of the angle, invariant under conjugation by X): about 0 for corresponding
    motions (noise only), about 1 for unrelated (shuffled, misaligned) ones."""
    # Every k-th motion (at most PAIR_SAMPLE) is plenty for a median (and keeps this O(1)).
    return _pair_angle_ratio_traces(_stack_samples(A)[0], _stack_samples(B)[0])


def _pair_angle_ratio_traces(a, b) -> float:
    """_pair_angle_ratio from the traces of equally strided samples of A and B."""
    n = len(a)
    d_pair = median(np.abs(a - b))
    # a - roll(b, n // 2), without the rolled copy
    h = n // 2
    d = np.empty(n)
    np.subtract(a[:h], b[n - h:], out=d[:h])
    np.subtract(a[h:], b[:n - h], out=d[h:])
    d_shift = median(np.abs(d, out=d))
    if d_shift < 1e-12:   # every motion turns by the same angle: the test cannot tell, trust the order
        return 0.0
    return d_pair / d_shift


def _solve_pairwise(A, B, method, diag, opencv_max_motions):
    if method == "kronecker":
        return _kronecker_one_step(A, B)
    if method == "kronecker-2step":
        X, extra = _kronecker_two_step(A, B)
        diag.update(extra)
        return X
    if len(A) > opencv_max_motions:
        raise InputError(f"method {method}: OpenCV forms all pairs of the {len(A) + 1} chained "
                         f"poses ({(len(A) + 1) * len(A) // 2} motions); expected at most "
                         f"{opencv_max_motions} motions (opencv_max_motions)")
    P, C = chain_poses_from_motions(A, B)
    return opencv_hand_eye(P, C, method)


# --------------------------------------------------------------------------------- entry point

@_single_blas_thread
def solve_axxb(A, B, method: str = "new-mean", tx: str = "least-squares",
               mean_variant: str = "second-order", *, paired: bool | None = None,
               min_eig_gap: float = MIN_EIG_GAP, min_axis_spread_deg: float = MIN_AXIS_SPREAD_DEG,
               guard_ratio: float = GUARD_RATIO,
               opencv_max_motions: int = OPENCV_MAX_MOTIONS, converge: bool = False,
               axis_scatter: dict | None = None) -> AXXBResult:
    """Solve A X = X B.  A (n,4,4) robot motions, B (m,4,4) camera motions -> AXXBResult.

    `method` is one of METHODS.  The Batch family (`new-mean`, `batch`) uses only the two sets' means
    and covariances (m may differ from n; the order of B is not used for the answer).  `new-mean`
    is the paper's closed form unless `converge`: then each closed-form new mean is the start of
    the Batch iteration, run to its fixed point (`mean_steps_A/B` in the diagnostics; typically
    10-30 steps on real wide clouds, where the closed form's translation bias reaches tens of mm
    and the converged means are exactly equivariant, docs/solvers.md).  `tx` chooses
    the translation equations ("least-squares" over all 9, or the original "three-equations"), and the
    candidate rotation is chosen by the mean-axis rule, guarded: all four candidates are scored by a
    consistency cost (the AX = XB rotation residual of the pairs when `paired`; otherwise the
    covariance relation) and the best replaces the rule's pick when the rule's cost is more than
    `guard_ratio` times larger.  `paired=None` (default) means: paired when len(A) == len(B) and the
    pairs look meaningful, i.e. A[k] and B[k] turn by similar angles (`pair_angle_ratio` <= 0.5 in
    the diagnostics: median mismatch of the rotations' traces over that of B shifted by n/2).
    The diagnostics keep every candidate's cost, the rule's and the chosen index, `cost_gap_ratio`
    (second-best / best cost: small means an ambiguous answer), the eigenvalues of S_A11, S_B11 with
    their relative gaps, how far each mean is from the Batch condition (`mean_condition_*`), and
    (paired) AX = XB residual RMS / max (`residual_*`, over at most RESIDUAL_SAMPLE motions).

    Pairwise methods need len(A) == len(B) with A[k] corresponding to B[k].  OpenCV's methods get the
    absolute poses chained from the motions (chain_poses_from_motions) and form all O(n^2) pairs of
    them, so they refuse more than `opencv_max_motions` motions.  `axis_scatter`: the
    rotation_axis_scatter of A where the caller has it already (solve_poses: observability).

    Raises SolveError (with figures) for fewer than 3 motions, all rotations about one axis, and
    (Batch family) nearly equal eigenvalues of the rotation covariance S11.
    """
    if method not in METHODS:
        raise InputError(f"method: expected one of {', '.join(METHODS)}, got '{method}'")
    if tx not in TX_MODES:
        raise InputError(f"tx: expected one of {', '.join(TX_MODES)}, got '{tx}'")
    if mean_variant not in MEAN_VARIANTS:
        raise InputError(f"mean_variant: expected one of {', '.join(MEAN_VARIANTS)}, "
                         f"got '{mean_variant}'")
    # The new mean's weighted sums read every entry, so they test finiteness for free (and they
    # come first, so a NaN is reported as before, ahead of any other check).
    nm = method == "new-mean"
    info = {}
    A = _as_stack(A, "A", finite=not nm)
    stats_A, samples_A = _stack_pass(A, "A", nm, mean_variant, converge, info)
    B = _as_stack(B, "B", finite=not nm)
    stats_B, samples_B = _stack_pass(B, "B", nm, mean_variant, converge, info)
    _check_motions(A, B)
    same = len(A) == len(B)
    pair_ratio = _pair_angle_ratio_traces(samples_A[0], samples_B[0]) if same else None
    if paired is None:
        # Pairs are "meaningful" when each A[k] turns by about the angle of B[k] (the angle is
        # invariant under conjugation by X, so this needs no X): compared with B shifted by n/2.
        paired = same and pair_ratio <= 0.5
    if (paired or method not in BATCH_FAMILY) and not same:
        raise InputError(f"method {method}{' (paired)' if paired else ''}: expected as many camera "
                         f"motions as robot motions, got {len(A)} and {len(B)}")
    sample = (samples_A[1], samples_B[1]) if (paired or method not in BATCH_FAMILY) else None
    if method in BATCH_FAMILY:
        X, diag = _solve_batch_family(A, B, method, tx, mean_variant, paired, min_eig_gap,
                                      min_axis_spread_deg, guard_ratio,
                                      stats=(stats_A, stats_B) if nm else None, sample=sample,
                                      axis_scatter=axis_scatter)
        if nm:
            diag.update(info, mean_converged=bool(converge))
    else:
        _check_axes(A, min_axis_spread_deg, sc=axis_scatter)
        diag = {"n_A": int(len(A)), "n_B": int(len(B)), "paired": True}
        try:
            X = _solve_pairwise(A, B, method, diag, opencv_max_motions)
        except np.linalg.LinAlgError as exc:
            raise SolveError(f"method {method}: the linear system is singular ({exc})",
                             {"n": int(len(A))}) from None
    if pair_ratio is not None:
        diag["pair_angle_ratio"] = float(pair_ratio)
    if sample is not None:
        diag.update(_residual_summary(sample, X))
    return AXXBResult(X=X, method=method, diagnostics=diag)


def _axes_clearly_spread(A, min_axis_spread_deg: float) -> bool:
    """True when the motions A pass _check_axes with a margin far above rounding (the same
    angles and axes as rotation_axis_scatter, read from the antisymmetric parts without so3_log
    except within 1e-3 rad of pi); False where the full check must decide (it raises or passes)."""
    F = A.reshape(len(A), 16)
    anti = np.stack([F[:, 9] - F[:, 6], F[:, 2] - F[:, 8], F[:, 4] - F[:, 1]], axis=1)
    s = np.sqrt(np.einsum("ij,ij->i", anti, anti))
    cos = np.clip(0.5 * (F[:, 0] + F[:, 5] + F[:, 10] - 1.0), -1.0, 1.0)
    theta = np.arctan2(0.5 * s, cos)
    if np.any((theta > 0.5 * MIN_ROTATION_RAD) & (theta < 2.0 * MIN_ROTATION_RAD)):
        return False                        # too close to the turning threshold to call here
    turning = theta > MIN_ROTATION_RAD
    if turning.sum() < 2:
        return False
    axes = anti[turning] / np.where(s > 0.0, s, 1.0)[turning, None]
    near_pi = theta[turning] > np.pi - 1e-3
    if near_pi.any():                       # the antisymmetric part vanishes near pi
        w = se3.so3_log(A[turning][near_pi][:, :3, :3])
        axes[near_pi] = w / np.linalg.norm(w, axis=1, keepdims=True)
    lam = np.clip(np.linalg.eigvalsh(axes.T @ axes / len(axes)), 0.0, None)
    spread = math.degrees(math.atan(math.sqrt(lam[1] / lam[2]))) if lam[2] > 0 else 0.0
    return spread > min_axis_spread_deg * (1.0 + 1e-6) + 1e-9


@_single_blas_thread
def solve_axxb_x(A, B, method: str = "kronecker-2step", *,
                 min_axis_spread_deg: float = MIN_AXIS_SPREAD_DEG,
                 opencv_max_motions: int = OPENCV_MAX_MOTIONS) -> np.ndarray:
    """solve_axxb(A, B, method).X for the pairwise methods, with the same input and degeneracy
    errors but none of the diagnostics (pair-angle ratio, residual summary, the axis figures of
    motions that clearly pass): the convention check solves 20 interpretations and reads only X.
    The Batch family goes through solve_axxb (its checks are its answer's)."""
    if method not in METHODS or method in BATCH_FAMILY:
        return solve_axxb(A, B, method=method, min_axis_spread_deg=min_axis_spread_deg,
                          opencv_max_motions=opencv_max_motions).X
    A = _as_stack(A, "A")
    B = _as_stack(B, "B")
    _check_motions(A, B)
    if len(A) != len(B):
        raise InputError(f"method {method}: expected as many camera "
                         f"motions as robot motions, got {len(A)} and {len(B)}")
    if not _axes_clearly_spread(A, min_axis_spread_deg):
        _check_axes(A, min_axis_spread_deg)
    try:
        X = _solve_pairwise(A, B, method, {}, opencv_max_motions)
    except np.linalg.LinAlgError as exc:
        raise SolveError(f"method {method}: the linear system is singular ({exc})",
                         {"n": int(len(A))}) from None
    return AXXBResult(X=X, method=method).X

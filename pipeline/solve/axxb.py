"""Hand-eye solvers for A X = X B: the new mean, the Batch method, Kronecker and OpenCV's methods.

Frames and units: `A[k]` are robot motions and `B[k]` camera motions with `A X = X B`
(docs/conventions.md: eye-in-hand `A_ij = inv(T_base_tcp[j]) @ T_base_tcp[i]`,
`B_ij = T_cam_board[j] @ inv(T_cam_board[i])`, `X = T_tcp_cam`).  Poses are float64 4x4; the
solvers are unit-agnostic (metres in, metres out; millimetres in, millimetres out) except where a
figure is labelled `_mm`, which assumes metres.  Twists are `[omega; v]` (rotation first).

The mathematics is in docs/solvers.md; the means and covariances are pipeline.solve.means, OpenCV's
methods pipeline.solve.opencv.  `solve_axxb`: the Batch family (`new-mean`, `batch`) works on the
two sets as distributions and never uses the order of B (A and B may differ in length); the
pairwise methods (`kronecker`, `kronecker-2step` and OpenCV's five) need A[k] and B[k] to
correspond.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from pipeline.core import se3
from pipeline.core.errors import InputError, SolveError
from pipeline.solve.means import (MEAN_VARIANTS, as_stack, batch_mean_of_stack,
                                  covariance_and_mean_twist, iterate_mean, log_relative,
                                  new_mean_of_stack)
from pipeline.solve.opencv import (OPENCV_MAX_MOTIONS, OPENCV_METHODS, chain_poses_from_motions,
                                   opencv_hand_eye)

METHODS = ("new-mean", "batch", "kronecker", "kronecker-2step") + OPENCV_METHODS
BATCH_FAMILY = ("new-mean", "batch")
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

CENTRED_MEAN_DEG = 1e-4     # both means turn less than this: clouds centred on their mean
_RATIO_CAP = 1e12           # cost ratios are capped so diagnostics stay finite plain floats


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
        if err > 1e-6 or np.linalg.det(X[:3, :3]) <= 0:
            raise ValueError(f"AXXBResult.X: expected a rotation block, got |R^T R - I| = {err:.3g}")
        object.__setattr__(self, "X", X)


_BLOCK_MASKS = np.zeros((16, 2))
_BLOCK_MASKS[[0, 1, 2, 4, 5, 6, 8, 9, 10], 0] = 1.0
_BLOCK_MASKS[[3, 7, 11], 1] = 1.0


# --------------------------------------------------------------------------- degeneracy checks

def rotation_axis_scatter(A, omega=None) -> dict:
    """Figures of how the motions' rotation axes spread (for the "all about one axis" check).

    `axis_scatter_eigenvalues`: ascending eigenvalues of mean(n n^T) over the unit axes of the motions
    that turn more than MIN_ROTATION_RAD (they sum to 1; a single axis gives [0, 0, 1]);
    `axis_spread_deg` = atan(sqrt(l2 / l3)), about the RMS angle of the axes from their main direction
    in the best second direction; `rotation_deg_min/median/max`; `n_rotating`; `n`.
    `omega`: the rotation vectors of A where already computed.
    """
    A = as_stack(A, "A")
    if omega is None:
        omega = se3.so3_log(A[:, :3, :3])
    theta = np.linalg.norm(omega, axis=1)
    turning = theta > MIN_ROTATION_RAD
    out = {"n": int(len(A)), "n_rotating": int(turning.sum()),
           "rotation_deg_min": float(np.degrees(theta.min())),
           "rotation_deg_median": float(np.degrees(np.median(theta))),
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


# The four sign patterns D_k of the candidates R_k = Q_A D_k Q_B^T (times sign(det Q_A det Q_B)).
_FLIPS = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], dtype=float)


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
    res = C @ se3.skew(y) - D
    norm = (np.sqrt((D * D).sum(axis=(1, 2)))
            + np.sqrt((C * C).sum(axis=(1, 2)) * (y * y).sum(axis=1)) + 1e-300)
    return (Rs @ y[:, :, None])[..., 0], np.sqrt((res * res).sum(axis=(1, 2))) / norm


def _covariance_costs(Rs, ts, S_A, S_B, R_MA, R_MB) -> np.ndarray:
    """Dimensionless inconsistency of each candidate X = (Rs[k], ts[k]) with M_A X = X M_B
    (rotation) and Sigma_A = Ad(X) Sigma_B Ad(X)^T (blocks 12 and 22, each scaled by its natural
    size so the cost does not depend on the length unit): (k,)."""
    Ad = np.zeros((len(Rs), 6, 6))
    Ad[:, :3, :3] = Ad[:, 3:, 3:] = Rs
    Ad[:, 3:, :3] = se3.skew(ts) @ Rs
    D = S_A - Ad @ S_B @ Ad.transpose(0, 2, 1)
    # Floored where a block is zero (motions without translation): its square stays above 0.
    n11 = max(math.sqrt(float((S_A[:3, :3] ** 2).sum())), 1e-150)
    n22 = max(math.sqrt(float((S_A[3:, 3:] ** 2).sum())), 1e-150)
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
    """What the pair test, the paired guard and the residual figures read of one stack: every
    `ceil(len / PAIR_SAMPLE)`-th motion as (k, 16) contiguous rows, and their rotation traces
    (_pair_angle_ratio)."""
    n = len(T)
    F = T.reshape(n, 16)
    step = -(-n // PAIR_SAMPLE)
    rows = F if step == 1 else F[::step].copy()
    return rows @ _TRACE, rows


def _axes(R):
    """Unit rotation axes (zero vectors for the identity) and angles (deg, a list) of rotations
    (k, 3, 3), from one so3_log call (most of its cost is per call, not per rotation)."""
    w = se3.so3_log(R)
    theta = np.linalg.norm(w, axis=1)
    return w / np.where(theta > 0, theta, 1.0)[:, None], np.degrees(theta).tolist()


def _norm(v) -> float:
    return float(np.linalg.norm(v))


def _stack_statistics(T, method, mean_variant, name=None):
    """(M, Sigma, mean twist) of one stack: its mean (new mean or Batch mean), then at once its
    covariance about M.  `name`: the new mean's finiteness test."""
    M = (new_mean_of_stack(T, None, mean_variant, name=name) if method == "new-mean"
         else batch_mean_of_stack(T, None))
    S, mt = covariance_and_mean_twist(T, M)
    return M, S, mt


def _stack_pass(T, name, new_mean_stats: bool, mean_variant, converge: bool = False,
                info: dict | None = None):
    """solve_axxb's reads of one stack: the new mean (first: it also tests finiteness; or
    as_stack's sum did), the samples of _stack_samples, then the covariance.
    -> (stats or None, samples).

    `converge`: the new mean is the start of the Batch iteration (iterate_mean), run to its
    fixed point; `info` receives `mean_steps_<name>` and how far the closed form was from it."""
    if not new_mean_stats:
        return None, _stack_samples(T)
    M = new_mean_of_stack(T, None, mean_variant, name=name)
    samples = _stack_samples(T)
    if converge:
        M0 = M
        M, steps = iterate_mean(T, M0, None, what=f"the mean of {name} started at the new mean")
        if info is not None:
            info[f"mean_steps_{name}"] = int(steps)
            info[f"mean_closed_form_moved_rot_deg_{name}"] = float(np.degrees(
                se3.rotation_angle_from_frobenius(np.linalg.norm(M[:3, :3] - M0[:3, :3]))))
            info[f"mean_closed_form_moved_trans_{name}"] = _norm(M[:3, 3] - M0[:3, 3])
    return (M, *covariance_and_mean_twist(T, M)), samples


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
        w = log_relative(as_stack(T, "T"))[:3]
        return np.einsum("in,jn,kn->ijk", w, w, w) / w.shape[1]

    a, b = m3(A), m3(B)
    b = np.einsum("ia,jb,kc,abc->ijk", R, R, R, b)
    return float(np.linalg.norm(a - b) / (np.linalg.norm(a) + np.linalg.norm(b) + 1e-300))


def _guarded_candidate(A, B, M_A, M_B, S_A, S_B, Q_A, Q_B, tx, paired, guard_ratio, sample):
    """The four candidates R_k = Q_A D_k Q_B^T with their translations; the mean-axis rule's pick
    unless the guard's consistency cost says another is `guard_ratio` times better.
    -> (X, figures of the choice)."""
    R_MA, R_MB = M_A[:3, :3], M_B[:3, :3]
    (n_A, n_B), (ang_A, ang_B) = _axes(np.stack([R_MA, R_MB]))
    sdet = 1.0 if np.linalg.det(Q_A) * np.linalg.det(Q_B) >= 0 else -1.0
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
    return se3.make_T(Rs[chosen], ts[chosen]), {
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
    # magnitude: an evenly strided sample of at most PAIR_SAMPLE pairs decides as well as all.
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
        N += Lf.T @ Lf                # one BLAS product
        r += np.einsum("nki,nk->i", L[:, 9:, :], tA)
    sol = np.linalg.solve(N, r)
    R = se3.project_to_so3(sol[:9].reshape(3, 3, order="F"))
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
    if np.linalg.det(Rv) < 0:
        Rv = -Rv
    R = se3.project_to_so3(Rv)
    return se3.make_T(R, _translation_given_rotation(A, B, R)), {"kron_eigengap": float(
        (lam[-1] - lam[-2]) / (2.0 * n))}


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
    L = np.einsum("ac,db->cdab", se3.inv(X), X).reshape(16, 16)
    D = FA @ L
    D -= FB
    D *= D
    sq = D @ _BLOCK_MASKS                      # squared norms of the rotation and translation blocks
    rot = np.degrees(se3.rotation_angle_from_frobenius(np.sqrt(sq[:, 0])))
    return rot, 1000.0 * np.sqrt(sq[:, 1])


def _residual_summary(sample, X) -> dict:
    """RMS and max AX = XB residuals over every motion, or over the evenly strided sample of at most
    PAIR_SAMPLE of them from _pair_sample (`residual_n` says how many): these are diagnostics,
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


def _pair_angle_ratio(a, b) -> float:
    """median |c(A_k) - c(B_k)| / median |c(A_k) - c(B_(k + n/2))| from the rotation traces
    c (a monotone function of the angle, invariant under conjugation by X) of equally strided
    samples of A and B (_stack_samples: at most PAIR_SAMPLE, plenty for a median): about 0 for
    corresponding motions (noise only), about 1 for unrelated (shuffled, misaligned) ones."""
    # Both medians from one call (its cost is per call at these sizes).
    d_pair, d_shift = np.median(np.abs(a - np.stack([b, np.roll(b, len(b) // 2)])), axis=1)
    if d_shift < 1e-12:   # every motion turns by the same angle: the test cannot tell, trust the order
        return 0.0
    return float(d_pair / d_shift)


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
    (paired) AX = XB residual RMS / max (`residual_*`, over at most PAIR_SAMPLE motions).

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
    A = as_stack(A, "A", finite=not nm)
    stats_A, samples_A = _stack_pass(A, "A", nm, mean_variant, converge, info)
    B = as_stack(B, "B", finite=not nm)
    stats_B, samples_B = _stack_pass(B, "B", nm, mean_variant, converge, info)
    _check_motions(A, B)
    same = len(A) == len(B)
    pair_ratio = _pair_angle_ratio(samples_A[0], samples_B[0]) if same else None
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

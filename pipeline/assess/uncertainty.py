"""How far to trust X: bootstrap over samples and leave-one-out influence per sample.

Frames and units: `T_base_tcp` (n,4,4) and `T_cam_board` (n,4,4) are the paired samples (metres);
`X` is the unknown of the setup (`T_tcp_cam` or `T_base_cam`).  Deviations of a re-solved `X_b` from
the chosen `X` are taken in X's own frame: rotation `log(R_X^T R_b)` in degrees, translation
`t_b - t_X` in millimetres.

Why half-samples without replacement rather than the classic resample-with-replacement: a repeated
sample yields an identity motion pair, which several closed-form solvers (axis-angle based ones) cannot
digest.  Drawing m of n samples without replacement and scaling the deviations by sqrt(m / (n - m))
gives the same first-order spread as the full-sample estimator (for m = n/2 the scale is 1), the
classic "half-sampling" estimate of variance.  The reported figures are the `level` quantile (95 %
by default) of the deviation norms, so "rotation_deg: 0.05" reads "X is within 0.05 deg of the
truth with 95 % confidence".  Resampling images cannot see an error every image shares; the one
that matters most, the intrinsics (a principal-point error tilts every ray alike and goes straight
into the rotation of X), enters through the optional `camera_poses` hook, which re-estimates the
subset's board poses under intrinsics drawn from their standard deviations in each re-solve.  Other
shared errors (robot kinematics, board print scale) are not in the figure, and the method string
says what was drawn.

Randomness is seeded and passed in (`rng`); the pure core takes a `solve(T_base_tcp, T_cam_board) ->
X` callable so any solver can be used, or a `solve_many` that re-solves every resample at once.
`chain_solver_many` is the one the pipeline uses: the answer solve_poses reports is its closed form
polished by the chain least squares (pipeline.solve.motions.refine_chain), and that least
squares, whose minimum does not depend on where it starts, is re-solved here for all resamples
together by Gauss-Newton with its exact Jacobian (agreeing with refine_chain to ~1e-8 deg and
~1e-7 mm).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from pipeline.core import se3
from pipeline.core.errors import HandEyeError, SolveError
from pipeline.core.setup import Setup
from pipeline.solve.motions import chain_weights, refine_chain_many, solve_poses

Solve = Callable[[np.ndarray, np.ndarray], np.ndarray]
# solve_many(T_base_tcp (B,m,4,4), T_cam_board (B,m,4,4)) -> X (B,4,4), NaN where a re-solve failed:
# the same estimator as `solve`, run over every resample at once.
SolveMany = Callable[[np.ndarray, np.ndarray], np.ndarray]


@dataclass(frozen=True)
class Uncertainty:
    """Bootstrap spread of X. Figures in degrees and millimetres at `level` confidence."""

    rotation_deg: float
    translation_mm: float
    level: float
    count: int               # re-solves that succeeded
    failed: int              # re-solves that raised (too few or degenerate samples)
    subsample: int           # samples per re-solve
    seed: int | None
    scale: float             # sqrt(m / (n - m)) applied to every deviation
    rotation_std_deg: tuple  # per axis of X's frame
    translation_std_mm: tuple
    covariance: np.ndarray   # 6x6 of [rot_deg(3), trans_mm(3)]
    rotation_samples_deg: np.ndarray = field(repr=False)     # scaled deviation norms
    translation_samples_mm: np.ndarray = field(repr=False)
    common: str | None = None   # what was drawn per re-solve beyond the samples (e.g. intrinsics)

    def __post_init__(self):
        if not (0.0 < self.level < 1.0):
            raise ValueError(f"level must be in (0, 1), got {self.level}")
        if self.count < 2:
            raise ValueError(f"need at least 2 successful re-solves, got {self.count}")

    def as_dict(self) -> dict:
        """The `uncertainty` block of the result file."""
        return {
            "rotation_deg": float(self.rotation_deg),
            "translation_mm": float(self.translation_mm),
            "method": (f"bootstrap: {self.count} re-solves on half-samples without replacement "
                       f"({self.subsample} of each data set), deviations scaled by "
                       f"{self.scale:.3f}, {100 * self.level:.0f}% quantile of the deviation norm; "
                       + (f"sample noise and {self.common}" if self.common else "sample noise only")),
            "level": float(self.level),
            "count": int(self.count),
            "failed": int(self.failed),
            "subsample": int(self.subsample),
            "seed": self.seed,
            "also_drawn": self.common,
            "rotation_std_deg": [float(v) for v in self.rotation_std_deg],
            "translation_std_mm": [float(v) for v in self.translation_std_mm],
            "covariance_rot_deg_trans_mm": np.asarray(self.covariance).tolist(),
        }


def bootstrap(T_base_tcp: np.ndarray, T_cam_board: np.ndarray, X: np.ndarray, solve: Solve,
              count: int = 200, rng: np.random.Generator | None = None, seed: int | None = None,
              level: float = 0.95, subsample: int | None = None, progress=None,
              camera_poses: Callable[[np.random.Generator, np.ndarray], np.ndarray] | None = None,
              camera_note: str | None = None, solve_many: SolveMany | None = None) -> Uncertainty:
    """Re-solve on `count` random subsets of the samples; spread of the answers around `X`.

    `camera_poses(rng, idx) -> (m, 4, 4)`, when given, supplies the board poses of the subset `idx`
    re-estimated under a random draw of whatever is common to every image (the intrinsics), so
    that error shared by all samples, which resampling alone cannot see, enters the spread;
    `camera_note` says in words what it draws.  `progress`, when given, is called with no argument
    after each re-solve (a progress bar hook).  `solve_many`, when given, replaces `solve`: the
    subsets (and their redrawn board poses) are drawn exactly as for `solve`, in the same order from
    the same `rng`, and then re-solved all at once; a hook that also has `sample(rng)` and
    `poses(idx (B, m), draws (B, k))` (pipeline.assess.chain.FirstOrderPoses) then has only its
    random draw taken per subset and the board poses of every subset computed together.
    """
    T_base_tcp = np.asarray(T_base_tcp, dtype=float)
    T_cam_board = np.asarray(T_cam_board, dtype=float)
    n = len(T_base_tcp)
    if n != len(T_cam_board):
        raise ValueError(f"{n} robot poses but {len(T_cam_board)} board poses")
    if n < 4:
        raise SolveError("too few samples for a bootstrap", {"samples": n, "needed": 4})
    if rng is None:
        rng = np.random.default_rng(seed)
    m = subsample if subsample is not None else max(3, (n + 1) // 2)
    if not (3 <= m < n):
        raise ValueError(f"subsample must be in [3, n) = [3, {n}), got {m}")
    scale = float(np.sqrt(m / (n - m)))
    draws = _Subsets(T_cam_board, n, m, rng, camera_poses)
    if solve_many is not None:
        devs, failed = _resolve_together(T_base_tcp, X, draws, int(count), solve_many, progress)
    else:
        devs, failed = _resolve_each(T_base_tcp, X, draws, int(count), solve, progress)
    if len(devs) < 2:
        raise SolveError("bootstrap re-solves failed", {"succeeded": len(devs), "failed": failed})
    D = scale * np.asarray(devs)
    rot_norm = np.linalg.norm(D[:, :3], axis=1)
    trans_norm = np.linalg.norm(D[:, 3:], axis=1)
    # Spread about zero (the chosen X), not about the bootstrap mean: a subset bias counts too.
    cov = D.T @ D / len(D)
    return Uncertainty(
        rotation_deg=float(np.quantile(rot_norm, level)),
        translation_mm=float(np.quantile(trans_norm, level)),
        level=level, count=len(devs), failed=failed, subsample=m, seed=seed, scale=scale,
        rotation_std_deg=tuple(np.sqrt(np.diag(cov)[:3])),
        translation_std_mm=tuple(np.sqrt(np.diag(cov)[3:])),
        covariance=cov, rotation_samples_deg=rot_norm, translation_samples_mm=trans_norm,
        common=camera_note)


@dataclass(frozen=True)
class _Subsets:
    """The bootstrap's draws: m of the n samples without replacement from `rng`, and their board
    poses (T_cam_board[idx], or the camera hook's redraw of them from the same `rng`)."""

    T_cam_board: np.ndarray
    n: int
    m: int
    rng: np.random.Generator
    camera_poses: Callable | None

    def draw(self) -> np.ndarray:
        return np.sort(self.rng.choice(self.n, size=self.m, replace=False))

    def board_poses(self, idx: np.ndarray) -> np.ndarray:
        if self.camera_poses is None:
            return self.T_cam_board[idx]
        return self.camera_poses(self.rng, idx)

    def draw_all(self, count: int) -> tuple[np.ndarray, np.ndarray]:
        """(idx (count, m), board poses (count, m, 4, 4)): `count` draws, from `rng` in the order
        draw-then-board-poses of one at a time.  A hook with `sample(rng)` and `poses(idx, draws)`
        (the intrinsics draws) has only its random draw taken per subset, the poses computed for
        all subsets at once afterwards."""
        hook = self.camera_poses
        batched = hook is not None and hasattr(hook, "sample") and hasattr(hook, "poses")
        idxs, drawn = [], []
        for _ in range(count):
            idxs.append(self.draw())
            if batched:
                drawn.append(hook.sample(self.rng))
            elif hook is not None:
                drawn.append(hook(self.rng, idxs[-1]))
        idx = np.asarray(idxs, dtype=int).reshape(count, self.m)
        if hook is None:
            return idx, self.T_cam_board[idx]
        if batched:
            return idx, np.asarray(hook.poses(idx, np.asarray(drawn, float)), float)
        return idx, np.asarray(drawn, float)


def _resolve_together(T_base_tcp, X, draws: _Subsets, count: int, solve_many: SolveMany,
                      progress):
    """Every subset drawn first, then one `solve_many` over all: (deviations, failures)."""
    if count <= 0:
        return [], 0
    idx, C = draws.draw_all(count)
    Xs = np.asarray(solve_many(T_base_tcp[idx], C))
    ok = np.all(np.isfinite(Xs.reshape(len(Xs), -1)), axis=1)
    if progress is not None:
        for _ in range(count):
            progress()
    return se3.deviation_deg_mm(X, Xs[ok]), int(np.count_nonzero(~ok))


def _resolve_each(T_base_tcp, X, draws: _Subsets, count: int, solve: Solve, progress):
    """One `solve` per subset; a subset that raises or gives no finite answer counts as failed:
    (deviations, failures)."""
    devs, failed = [], 0
    for _ in range(count):
        idx = draws.draw()
        try:
            X_b = solve(T_base_tcp[idx], draws.board_poses(idx))
            if X_b is None or not np.all(np.isfinite(X_b)):
                raise SolveError("non-finite answer")
            devs.append(se3.deviation_deg_mm(X, X_b))
        except (HandEyeError, np.linalg.LinAlgError, ValueError):
            # A subset can be degenerate where the whole set is not: count it, do not stop.
            failed += 1
        if progress is not None:
            progress()
    return devs, failed


@dataclass(frozen=True)
class Influence:
    """Leave-one-out: how far X moves when sample i is left out (deg, mm); NaN where it failed."""

    rotation_deg: np.ndarray     # (n,)
    translation_mm: np.ndarray   # (n,)
    names: tuple
    order: np.ndarray            # indices, most influential first (by a combined score)

    def __post_init__(self):
        if len(self.rotation_deg) != len(self.translation_mm) or len(self.names) != len(self.rotation_deg):
            raise ValueError("influence arrays must have one entry per sample")

    def as_list(self) -> list[dict]:
        return [{"image": self.names[i], "rotation_deg": _f(self.rotation_deg[i]),
                 "translation_mm": _f(self.translation_mm[i])} for i in range(len(self.names))]


def _f(v):
    v = float(v)
    return v if np.isfinite(v) else None


def leave_one_out(T_base_tcp: np.ndarray, T_cam_board: np.ndarray, X: np.ndarray, solve: Solve,
                  names=None, progress=None, solve_many: SolveMany | None = None) -> Influence:
    """Re-solve without each sample in turn; the shift of X says which samples matter most
    (`solve_many`, when given, re-solves all n leave-one-out sets at once)."""
    n = len(T_base_tcp)
    names = tuple(names) if names is not None else tuple(str(i) for i in range(n))
    rot = np.full(n, np.nan)
    trans = np.full(n, np.nan)
    keep = np.ones(n, dtype=bool)
    if solve_many is not None and n >= 2:
        idx = np.broadcast_to(np.arange(n), (n, n))[~np.eye(n, dtype=bool)].reshape(n, n - 1)
        Xs = np.asarray(solve_many(np.asarray(T_base_tcp, float)[idx], np.asarray(T_cam_board, float)[idx]))
        ok = np.all(np.isfinite(Xs.reshape(n, -1)), axis=1)
        d = se3.deviation_deg_mm(X, Xs[ok])
        rot[ok], trans[ok] = np.linalg.norm(d[:, :3], axis=1), np.linalg.norm(d[:, 3:], axis=1)
        for _ in range(n if progress is not None else 0):
            progress()
    for i in range(n if solve_many is None or n < 2 else 0):
        keep[:] = True
        keep[i] = False
        try:
            d = se3.deviation_deg_mm(X, solve(np.asarray(T_base_tcp)[keep], np.asarray(T_cam_board)[keep]))
            rot[i], trans[i] = np.linalg.norm(d[:3]), np.linalg.norm(d[3:])
        except (HandEyeError, np.linalg.LinAlgError, ValueError):
            pass
        if progress is not None:
            progress()
    # Combine the two units by their own medians so neither dominates by its unit alone.
    r_s = rot / (np.nanmedian(rot) if np.any(np.isfinite(rot)) and np.nanmedian(rot) > 0 else 1.0)
    t_s = trans / (np.nanmedian(trans) if np.any(np.isfinite(trans)) and np.nanmedian(trans) > 0 else 1.0)
    score = np.nan_to_num(np.maximum(r_s, t_s), nan=np.inf)
    return Influence(rotation_deg=rot, translation_mm=trans, names=names,
                     order=np.argsort(-score, kind="stable"))


def working_distance_m(T_cam_board: np.ndarray) -> float:
    """Median camera-to-board distance: where a rotation error turns into millimetres."""
    return float(np.median(np.linalg.norm(np.asarray(T_cam_board)[:, :3, 3], axis=1)))


def error_at_distance_mm(rotation_deg: float, translation_mm: float, distance_m: float) -> float:
    """Bound on the position error of a point `distance_m` in front of the camera."""
    return float(translation_mm + 1000.0 * distance_m * np.radians(rotation_deg))


def default_solver(setup: Setup | str, method: str = "new-mean", pair_scheme: str | None = None) -> Solve:
    """solve(T_base_tcp, T_cam_board) -> X through pipeline.solve.motions.solve_poses, one method
    only."""
    def solve(T_base_tcp, T_cam_board):
        kw = {} if pair_scheme is None else {"pair_scheme": pair_scheme}
        return solve_poses(T_base_tcp, T_cam_board, setup=setup, method=method, others=False,
                           **kw).X

    return solve


# ------------------------------------------------------------------- the chain estimator, batched

def chain_solver_many(setup: Setup | str, X0: np.ndarray, W0: np.ndarray,
                      noise=None) -> SolveMany:
    """solve_many(T_base_tcp (B,m,4,4), T_cam_board (B,m,4,4)) -> X (B,4,4) by the chain least
    squares (`refine_chain_many`) started at the full-sample (X0, W0); NaN where it did not converge.

    This is the estimator solve_poses reports (its closed form refined by the same objective), so
    re-solving with it spreads exactly what the reported X is; the closed-form start of each subset
    changes only where the iteration starts, not the minimum it reaches.  `noise`
    (pipeline.solve.motions.PoseNoise, the full sample's estimate): the maximum-likelihood
    objective the answer ended on, every resample weighted by that noise model (the plug-in
    weights: a half-sample of a dozen poses estimates three noise levels too poorly to weight by
    its own).
    """
    setup = Setup.parse(setup)

    def solve_many(T_base_tcp, T_cam_board):
        P = setup.robot_side(T_base_tcp)
        w = None if noise is None else chain_weights(np.asarray(T_cam_board, float), X0, noise)
        X, _, ok = refine_chain_many(P, T_cam_board, X0, W0, weights=w)
        X[~ok] = np.nan
        return X

    return solve_many


# ------------------------------------------------------ errors common to many samples (systematic)
#
# The half-sample bootstrap treats every sample's error as its own.  An error that varies smoothly
# over the workspace (robot kinematics: joint offsets, link lengths; wrong intrinsics; a board not
# flat) is shared by neighbouring samples: it biases X, and no resampling of samples sees it.  What
# does see it is the workspace split into groups of neighbouring poses: X re-solved without each
# group in turn (the delete-a-group jackknife) moves by what that part of the workspace pulls, and
# where the errors are independent that spread equals the bootstrap's.  Its excess over the
# bootstrap is the shared part, carried into the stated covariance.

SYSTEMATIC_DOMINATES = 2.0      # group spread / sample-noise spread above this: unexplained error
# The zero of the joint whose axis X hangs from (the first joint, base z, eye-to-hand; the last,
# flange z, eye-in-hand) is off by this much (1 sigma, degrees) on a factory-calibrated arm: that
# offset turns X about the axis and leaves every residual as it is, so no data show it.
ROBOT_JOINT_ZERO_DEG = 0.05
# Likewise the length of the link X hangs from (the base's height eye-to-hand, the flange's offset
# eye-in-hand): off by this much per axis (1 sigma, millimetres), it shifts X and nothing else.
ROBOT_LINK_MM = 0.3
_NORM_DRAWS = 4000


@dataclass(frozen=True)
class GroupSpread:
    """The delete-a-group jackknife: `covariance` (6x6, [rot_deg, trans_mm] about the chosen X),
    the groups' sizes, and how many re-solves failed."""

    covariance: np.ndarray
    sizes: tuple
    failed: int

    @property
    def groups(self) -> int:
        return len(self.sizes)


def group_spread(T_base_tcp, T_cam_board, X, labels, solve: Solve,
                 solve_many: SolveMany | None = None) -> GroupSpread | None:
    """X re-solved without each group of `labels` in turn; V = (1/g) sum_j (h_j - 1) d_j d_j^T
    with h_j = n / n_j and d_j the deviation of the re-solve from X (the delete-a-group
    jackknife for unequal groups; (g-1)/g sum d_j d_j^T for equal ones).  None with fewer than
    3 successful re-solves."""
    P = np.asarray(T_base_tcp, float)
    C = np.asarray(T_cam_board, float)
    labels = np.asarray(labels)
    n = len(P)
    terms, sizes, failed = [], [], 0
    for j in np.unique(labels):
        keep = labels != j
        try:
            if solve_many is not None:
                Xj = np.asarray(solve_many(P[keep][None], C[keep][None]))[0]
            else:
                Xj = solve(P[keep], C[keep])
            if Xj is None or not np.all(np.isfinite(Xj)):
                raise SolveError("non-finite answer")
        except (HandEyeError, np.linalg.LinAlgError, ValueError):
            failed += 1
            continue
        nj = int((~keep).sum())
        d = se3.deviation_deg_mm(X, Xj)
        terms.append((n / nj - 1.0) * np.outer(d, d))
        sizes.append(nj)
    if len(terms) < 3:
        return None
    return GroupSpread(np.sum(terms, axis=0) / len(terms), tuple(sizes), failed)


def joint_zero_term(X: np.ndarray, sigma_deg: float = ROBOT_JOINT_ZERO_DEG) -> np.ndarray:
    """The 6-vector [rot_deg, trans_mm] (X's frame) by which a zero offset of `sigma_deg` of the
    joint about the z axis of X's parent frame (base eye-to-hand, flange eye-in-hand) turns X:
    X' = Rz(d) X, so log(R_X^T R') = d R_X^T z and t' - t = d z x t_X."""
    X = np.asarray(X, float)
    z = np.array([0.0, 0.0, 1.0])
    d = np.radians(sigma_deg)
    return np.concatenate([sigma_deg * X[:3, :3].T @ z, 1000.0 * d * np.cross(z, X[:3, 3])])


def link_length_covariance(sigma_mm: float = ROBOT_LINK_MM) -> np.ndarray:
    """6x6 [rot_deg, trans_mm]: X's translation shifted isotropically by `sigma_mm` per axis."""
    M = np.zeros((6, 6))
    M[3:, 3:] = sigma_mm ** 2 * np.eye(3)
    return M


def norm_quantile(cov3: np.ndarray, level: float, seed: int = 0) -> float:
    """The `level` quantile of |v| for v ~ N(0, cov3) (3x3), by seeded draws."""
    w = np.linalg.eigvalsh(0.5 * (cov3 + cov3.T))
    z = np.random.default_rng(seed).normal(size=(_NORM_DRAWS, 3)) * np.sqrt(np.clip(w, 0, None))
    return float(np.quantile(np.linalg.norm(z, axis=1), level))


def psd_part(M: np.ndarray) -> np.ndarray:
    """The positive semi-definite part of a symmetric matrix (negative eigenvalues dropped)."""
    w, V = np.linalg.eigh(0.5 * (M + M.T))
    return (V * np.clip(w, 0, None)) @ V.T


def _ratio(a: np.ndarray, b: np.ndarray) -> float:
    """sqrt(trace a / trace b): how many times one spread is another (rotation or translation)."""
    return float(np.sqrt(np.trace(a) / max(np.trace(b), 1e-300)))


def with_systematic(u: Uncertainty, spread: GroupSpread | None, model_terms: dict | None = None,
                    model_covariances: dict | None = None) -> dict:
    """The uncertainty block with the errors common to many samples carried in.

    The stated covariance is the bootstrap's (sample noise) plus the positive part of the group
    spread's excess over it, scaled by (t_{g-1} / z)^2 for the few groups it rests on, plus each of
    `model_terms` ({name: 6-vector deviation of X it may cause}, e.g. the camera scale) and of
    `model_covariances` ({name: 6x6 covariance it adds}, e.g. the robot's link lengths).  The
    figures are the `level` quantiles of the norms under that covariance, never below the
    bootstrap's.  `systematic` says how much of the spread the sample noise does not explain."""
    from scipy.stats import norm, t as student_t

    out = u.as_dict()
    boot = np.asarray(u.covariance, float)
    total = boot.copy()
    sysd: dict = {"groups": None, "group_spread_ratio_rotation": None,
                  "group_spread_ratio_translation": None}
    parts = ["sample noise"] + ([u.common] if u.common else [])
    if spread is not None:
        V = np.asarray(spread.covariance, float)
        g = spread.groups
        inflate = (float(student_t.ppf(0.5 + u.level / 2, g - 1)) / float(norm.ppf(0.5 + u.level / 2))) ** 2
        excess = np.zeros((6, 6))
        excess[:3, :3] = psd_part(V[:3, :3] - boot[:3, :3])
        excess[3:, 3:] = psd_part(V[3:, 3:] - boot[3:, 3:])
        total += inflate * excess
        sysd.update(groups=g, group_sizes=list(spread.sizes), group_failed=spread.failed,
                    group_spread_ratio_rotation=_ratio(V[:3, :3], boot[:3, :3]),
                    group_spread_ratio_translation=_ratio(V[3:, 3:], boot[3:, 3:]),
                    inflation=inflate)
        parts.append(f"errors shared by neighbouring poses (X re-solved without each of {g} "
                     "workspace groups in turn, its excess over the bootstrap added)")
    for name, d in (model_terms or {}).items():
        d = np.asarray(d, float)
        total += np.outer(d, d)
        parts.append(name)
    for name, M in (model_covariances or {}).items():
        total += np.asarray(M, float)
        parts.append(name)
    sysd["model_terms"] = {k: [float(v) for v in d] for k, d in (model_terms or {}).items()}
    # No rotation is further than 180 deg: a larger quantile (a term such as the other reading of
    # a direction tie) says the rotation could be anything, which 180 says too.
    rot = min(max(u.rotation_deg, norm_quantile(total[:3, :3], u.level)), 180.0)
    tr = max(u.translation_mm, norm_quantile(total[3:, 3:], u.level, seed=1))
    ratio = max(sysd["group_spread_ratio_rotation"] or 0.0,
                sysd["group_spread_ratio_translation"] or 0.0)
    sysd["unexplained_ratio"] = ratio if spread is not None else None
    sysd["dominates"] = bool(spread is not None and ratio > SYSTEMATIC_DOMINATES)
    out.update(
        rotation_deg=float(rot), translation_mm=float(tr),
        method=(f"bootstrap: {u.count} re-solves on half-samples without replacement "
                f"({u.subsample} of each data set), deviations scaled by {u.scale:.3f}; figures: "
                f"the {100 * u.level:.0f}% quantile of the deviation norm under the covariance "
                "of " + "; ".join(parts)),
        sample_noise={"rotation_deg": float(u.rotation_deg),
                      "translation_mm": float(u.translation_mm)},
        systematic=sysd,
        rotation_std_deg=[float(v) for v in np.sqrt(np.diag(total)[:3])],
        translation_std_mm=[float(v) for v in np.sqrt(np.diag(total)[3:])],
        covariance_rot_deg_trans_mm=total.tolist())
    return out

"""Pairing and solving at a known clock offset: the robot stream sampled at camera stamps plus the
offset, and hand-eye X from camera-defined lag pairs at it (`solve_at_offset`, `LagProblem`).

Convention (docs/solvers.md, section 9): `t_robot = t_cam + offset_s`.  Frames and units
(docs/conventions.md): `T_base_tcp` robot poses on the robot clock, `T_cam_board` board poses on
the camera clock, metres, radians, seconds.  Eye-in-hand `X = T_tcp_cam`,
`A_ij = inv(T_base_tcp[j]) @ T_base_tcp[i]`, `B_ij = T_cam_board[j] @ inv(T_cam_board[i])`,
`A X = X B`; eye-to-hand `X = T_base_cam`, the same with `T_base_tcp` replaced by its inverse.
Estimating the offset is pipeline.associate.timesync, which fits it with `LagProblem`.

Pure core: no I/O, no printing.
"""

from __future__ import annotations

import numpy as np

from pipeline.associate.interpolate import PoseTable, default_max_gap_s, interpolate_poses
from pipeline.core import se3
from pipeline.core.errors import SyncError
from pipeline.core.motion import camera_motions, lag_pairs, robot_motions, screw_invariants
from pipeline.core.setup import Setup
from pipeline.solve.axxb import solve_axxb


# ------------------------------------------------------------------------------- interpolation

def smooth_poses(T: np.ndarray, t_s: np.ndarray, half_window_s: float) -> np.ndarray:
    """Symmetric moving average of a high-rate pose stream over +-half_window_s (no time shift).

    Rotations are averaged in the tangent space of each centre sample, translations linearly; near
    the ends the window shrinks symmetrically, so no sample is moved in time.  Encoder noise of the
    robot would otherwise enter the offset through the slope of the interpolation.
    """
    T = np.asarray(T, dtype=float)
    t_s = np.asarray(t_s, dtype=float)
    n = len(T)
    if half_window_s <= 0 or n < 3:
        return T.copy()
    w = int(np.floor(half_window_s / float(np.median(np.diff(t_s)))))
    if w < 1:
        return T.copy()
    idx = np.arange(n)
    R = T[:, :3, :3]
    acc_w = np.zeros((n, 3))
    acc_t = T[:, :3, 3].copy()
    cnt = np.ones(n)
    alive = np.ones(n, dtype=bool)
    tol = 1.01 * half_window_s
    Rt = np.swapaxes(R, -1, -2)
    for k in range(1, w + 1):
        # Samples k before and k after enter together, and only while both lie within the time
        # window (a gap in the log stops the window on both sides), so the average stays centred.
        lo, hi = np.clip(idx - k, 0, n - 1), np.clip(idx + k, 0, n - 1)
        alive &= (idx - k >= 0) & (idx + k <= n - 1) & (t_s[hi] - t_s <= tol) & (t_s - t_s[lo] <= tol)
        a = alive[:, None]
        # log(R_i^T R_i-k) = -log(R_i-k^T R_i): the step back is the step ahead of sample i - k,
        # so one log per sample and lag.
        ahead = np.zeros((n, 3))
        ahead[:n - k] = se3.so3_log(Rt[:n - k] @ R[k:])
        back = np.zeros((n, 3))
        back[k:] = -ahead[:n - k]
        acc_w += np.where(a, back + ahead, 0.0)
        acc_t += np.where(a, T[lo, :3, 3] + T[hi, :3, 3], 0.0)
        cnt += 2.0 * alive
    return se3.make_T(R @ se3.so3_exp(acc_w / cnt[:, None]), acc_t / cnt[:, None])


def pair_at_offset(T_base_tcp, robot_t_s, cam_t_s, offset_s: float, max_gap_s: float | None = None,
                   table: PoseTable | None = None):
    """Robot poses `T_base_tcp` at camera stamps + offset: `(T (m, 4, 4), valid (m,))`.  `table`:
    the stream's `PoseTable`, where the caller queries it at many offsets."""
    tq = np.asarray(cam_t_s, float) + offset_s
    it = (table.interpolate(tq, max_gap_s) if table is not None
          else interpolate_poses(T_base_tcp, robot_t_s, tq, max_gap_s))
    return it.T, it.keep


# ---------------------------------------------------------------------------------- motions

def motion_residuals(X: np.ndarray, A: np.ndarray, B: np.ndarray):
    """AX = XB residuals per motion: rotation `log(R_A R_X R_B^T R_X^T)` (rad) and translation
    `R_A t_X + t_A - R_X t_B - t_X` (m), each (k, 3)."""
    RX, tX = X[:3, :3], X[:3, 3]
    RA, tA, RB, tB = A[:, :3, :3], A[:, :3, 3], B[:, :3, :3], B[:, :3, 3]
    k = len(RA)
    # The products with R_X as single (3k, 3) @ (3, 3) matrix products: a stack times one matrix
    # broadcasts to k small products, twice as slow on a fit's thousand motions per evaluation.
    Q = np.swapaxes((RB.reshape(-1, 3) @ RX.T).reshape(k, 3, 3), -1, -2)     # R_X R_B^T
    rot = se3.so3_log(RA @ (Q.reshape(-1, 3) @ RX.T).reshape(k, 3, 3))
    trans = (RA.reshape(-1, 3) @ tX).reshape(k, 3) + tA - tB @ RX.T - tX
    return rot, trans


def robust_sigma(x: np.ndarray, floor: float) -> float:
    """1.4826 times the median absolute deviation of x (a normal spread), at least `floor`."""
    x = np.asarray(x, dtype=float).ravel()
    return max(1.4826 * float(np.median(np.abs(x - np.median(x)))), floor)


def window_mask(cam_t_s, robot_t_s, lo_s, hi_s, max_gap_s: float | None = None):
    """Camera samples whose robot-time stays inside the log, and clear of gaps in it (bracketing
    samples more than `max_gap_s` apart, default 3x the median interval), for every offset in
    [lo_s, hi_s]."""
    inside = (cam_t_s + lo_s >= robot_t_s[0]) & (cam_t_s + hi_s <= robot_t_s[-1])
    dt = np.diff(robot_t_s)
    if max_gap_s is None:
        max_gap_s = default_max_gap_s(robot_t_s)      # the interpolation's own rule
    for k in np.flatnonzero(dt > max_gap_s):
        # [t + lo, t + hi] touches the open gap (t_k, t_k+1)
        inside &= ~((cam_t_s + hi_s > robot_t_s[k]) & (cam_t_s + lo_s < robot_t_s[k + 1]))
    return inside


# ------------------------------------------------------------------------------- solve helpers


class LagProblem:
    """AX = XB on camera-defined lag pairs over a fixed sample set, the robot sampled at stamps + o.

    The sample set is fixed for every offset in [lo_s, hi_s] (all inside the log, clear of gaps),
    so the cost is a smooth function of the offset rather than one whose terms come and go.
    Outlier motions (flipped board poses, stray samples) are screened before the linear start by
    the X-free invariants (rotation angle, screw pitch) and after each fit by their residuals.
    """

    def __init__(self, T_base_tcp, robot_t_s, T_cam_board, cam_t_s, setup, lags_s, lo_s, hi_s,
                 keep=None, table: PoseTable | None = None):
        self.T_base_tcp, self.robot_t_s = T_base_tcp, robot_t_s
        # Built once: every residual of the fits queries the robot stream at a new offset.
        self.table = table if table is not None else PoseTable(T_base_tcp, robot_t_s)
        self._A_cache: dict = {}
        self.cam_t_s, self.setup = cam_t_s, Setup(setup)
        mask = window_mask(cam_t_s, robot_t_s, lo_s, hi_s)
        if keep is not None:                # the samples left by screen_gross
            mask &= np.asarray(keep, bool)
        self.pairs = lag_pairs(cam_t_s, lags_s, mask=mask)
        if len(self.pairs) < 10:
            raise SyncError("too few camera lag pairs inside the robot log to align the clocks",
                            dict(lag_pairs=len(self.pairs), lags_s=list(lags_s),
                                 samples_inside_log=int(mask.sum())))
        self.used = np.unique(self.pairs)
        self.B = camera_motions(T_cam_board, self.pairs)
        self.lo_s, self.hi_s = lo_s, hi_s

    def A_at(self, o: float) -> np.ndarray:
        """Robot motions of the lag pairs at offset `o` (read only: the last few are kept, for a
        numerical Jacobian moves X six times at one offset)."""
        o = float(o)
        A = self._A_cache.get(o)
        if A is None:
            Tr = np.broadcast_to(np.eye(4), (len(self.cam_t_s), 4, 4)).copy()
            Tr[self.used], _ = pair_at_offset(self.T_base_tcp, self.robot_t_s,
                                              self.cam_t_s[self.used], o, table=self.table)
            A = robot_motions(self.setup.robot_side(Tr), self.pairs)
            A.flags.writeable = False
            if len(self._A_cache) >= 8:
                self._A_cache.pop(next(iter(self._A_cache)))
            self._A_cache[o] = A
        return A

    def consistent(self, o: float, cut: float = 5.0) -> np.ndarray:
        """Pairs whose rotation angle and screw pitch agree between robot and camera (X-free)."""
        ang_A, _, pitch_A = screw_invariants(self.A_at(o))
        ang_B, _, pitch_B = screw_invariants(self.B)
        d_ang = ang_A - ang_B
        ok = np.abs(d_ang - np.median(d_ang)) <= cut * robust_sigma(d_ang, 1e-5)
        big = np.minimum(ang_A, ang_B) > np.radians(5.0)
        if big.sum() >= 10:
            d_p = (pitch_A - pitch_B)[big]
            ok[big] &= np.abs(d_p - np.median(d_p)) <= cut * robust_sigma(d_p, 1e-6)
        return ok if ok.sum() >= 10 else np.ones(len(ok), bool)

    def kronecker(self, o: float):
        """Linear start: Kronecker on the invariant-consistent pairs."""
        ok = self.consistent(o)
        return solve_axxb(self.A_at(o)[ok], self.B[ok], method="kronecker").X, ok

    def _unpack(self, q, X0, o0, free_offset):
        X = se3.make_T(se3.so3_exp(q[:3]) @ X0[:3, :3], X0[:3, 3] + q[3:6])
        return X, (float(np.clip(o0 + q[6], self.lo_s, self.hi_s)) if free_offset else o0)

    def _normalised(self, X, o, sig, rows, A=None):
        r, t = motion_residuals(X, self.A_at(o)[rows] if A is None else A[rows], self.B[rows])
        return np.concatenate([(r / sig[0]).ravel(), (t / sig[1]).ravel()])

    def fit(self, X0: np.ndarray, o0: float, free_offset: bool = True, inliers=None,
            passes: int = 2, cut: float = 5.0):
        """Least squares over X (and the offset, bounded to [lo_s, hi_s]) from (X0, o0).

        Rotation and translation residuals are each divided by their robust noise level; a soft-L1
        loss tempers stray motions, and after each pass motions whose residual norm exceeds `cut`
        noise levels are set aside.  Returns `(X, offset, inliers, (sigma_rot, sigma_trans))`.
        """
        from scipy.optimize import least_squares   # heavy: only runs paired by time reach it

        A_fixed = None if free_offset else self.A_at(o0)
        rows = np.ones(len(self.pairs), bool) if inliers is None else np.asarray(inliers, bool)
        n_par = 7 if free_offset else 6
        lb, ub = np.full(n_par, -np.inf), np.full(n_par, np.inf)
        if free_offset:
            lb[6], ub[6] = self.lo_s - o0, self.hi_s - o0
        q = np.zeros(n_par)
        X, o = X0, o0
        for _ in range(passes):
            rr, tt = motion_residuals(X, self.A_at(o)[rows], self.B[rows])
            sig = (robust_sigma(rr, 1e-6), robust_sigma(tt, 1e-7))

            def residual(p, rows=rows, sig=sig):
                Xp, op = self._unpack(p, X0, o0, free_offset)
                return self._normalised(Xp, op, sig, rows, A_fixed)

            q = least_squares(residual, q, bounds=(lb, ub), method="trf", loss="soft_l1",
                              f_scale=3.0, x_scale=np.full(n_par, 1e-3)).x
            X, o = self._unpack(q, X0, o0, free_offset)
            rr, tt = motion_residuals(X, self.A_at(o), self.B)
            sig = (robust_sigma(rr[rows], 1e-6), robust_sigma(tt[rows], 1e-7))
            # chi(3) exceeds 5 with probability ~1e-4: what lies beyond is not noise.
            keep = ((np.linalg.norm(rr, axis=1) / sig[0] <= cut)
                    & (np.linalg.norm(tt, axis=1) / sig[1] <= cut))
            if keep.sum() >= 10:
                rows = keep
        return X, o, rows, sig

    def offset_spread(self, X, o, rows, sig, bootstrap: int, block_s: float, seed: int):
        """Standard deviation of the offset: Jacobian, sample-clustered sandwich, block bootstrap.

        The Jacobian (7 parameters, central differences) is taken on the inlier motions with
        linear residuals.  Lag pairs share samples and trajectory errors are smooth in time, so the
        bootstrap resamples whole time blocks of motions and applies one Gauss-Newton step each.
        Returns `(std_jacobian, std_sandwich, std_bootstrap, n_blocks, n_draws)`.
        """
        steps = np.r_[np.full(3, 1e-5), np.full(3, 1e-6), 1e-5]   # rad, m, s
        r0 = self._normalised(X, o, sig, rows)
        J = np.empty((len(r0), 7))
        for k in range(7):
            dq = np.zeros(7)
            dq[k] = steps[k]
            # Offset steps unclipped (a derivative, not a move), hence free_offset=False here.
            Xp, _ = self._unpack(dq, X, o, False)
            Xm, _ = self._unpack(-dq, X, o, False)
            J[:, k] = (self._normalised(Xp, o + dq[6], sig, rows)
                       - self._normalised(Xm, o - dq[6], sig, rows)) / (2 * steps[k])
        dof = max(len(r0) - 7, 1)
        s2 = float(r0 @ r0) / dof
        try:
            std_jac = float(np.sqrt(max(s2 * np.linalg.inv(J.T @ J)[6, 6], 0.0)))
        except np.linalg.LinAlgError:
            std_jac = float("inf")
        t_pair = self.cam_t_s[self.pairs[rows, 0]]
        blk = np.floor((t_pair - t_pair.min()) / block_s).astype(int)
        n_blk = int(blk.max()) + 1
        # Residual rows: 3 rotation per pair (pair-major), then 3 translation per pair.
        row_blk = np.concatenate([np.repeat(blk, 3), np.repeat(blk, 3)])
        rng = np.random.default_rng(seed)
        deltas = []
        if bootstrap > 0 and n_blk >= 3:
            # A draw weights whole blocks, so its normal equations are sums of the blocks' own
            # (J_b^T J_b, J_b^T r_b), each taken once instead of over every residual per draw.
            H_blk = np.zeros((n_blk, 7, 7))
            g_blk = np.zeros((n_blk, 7))
            np.add.at(H_blk, row_blk, J[:, :, None] * J[:, None, :])
            np.add.at(g_blk, row_blk, J * r0[:, None])
            for _ in range(bootstrap):
                counts = np.bincount(rng.integers(0, n_blk, n_blk), minlength=n_blk).astype(float)
                try:
                    deltas.append(np.linalg.solve(np.tensordot(counts, H_blk, 1),
                                                  -(counts @ g_blk))[6])
                except np.linalg.LinAlgError:
                    continue
        std_bs = float(np.std(deltas)) if len(deltas) >= 10 else float("nan")
        # Sandwich with camera samples as clusters: each motion's score counts for both of its
        # samples, so motions sharing a sample (and its pose noise and stamp jitter) correlate.
        k = int(rows.sum())
        P = self.pairs[rows]
        Jr = J * r0[:, None]
        u = Jr[:3 * k].reshape(k, 3, 7).sum(1) + Jr[3 * k:].reshape(k, 3, 7).sum(1)  # per motion
        G = np.zeros((len(self.cam_t_s), 7))
        np.add.at(G, P[:, 0], u)
        np.add.at(G, P[:, 1], u)
        # G^T G counts each motion's own term twice and each sharing couple once: subtract one.
        meat = G.T @ G - u.T @ u
        try:
            Hinv = np.linalg.inv(J.T @ J)
            V = Hinv @ meat @ Hinv
            std_sw = float(np.sqrt(max(V[6, 6], 0.0)))
        except np.linalg.LinAlgError:
            std_sw = float("nan")
        return std_jac, std_sw, std_bs, n_blk, len(deltas)


def solve_at_offset(T_base_tcp, robot_t_s, T_cam_board, cam_t_s, offset_s: float,
                    setup: Setup = Setup.EYE_IN_HAND, lags_s=(0.5, 1.0), method: str = "lsq",
                    robot_smooth_s: float = 0.01, table: PoseTable | None = None):
    """Hand-eye X from camera lag pairs with the robot sampled at camera stamps + `offset_s`.

    `method` is "lsq" (Kronecker start, then the same robust least squares over X as
    `estimate_offset` uses, with the offset held fixed) or any `pipeline.solve.METHODS` name.
    `robot_smooth_s` as in `estimate_offset`.  `table`: the `PoseTable` of `T_base_tcp` as given,
    where the caller has it (only with `robot_smooth_s` 0: the poses are then used as given).
    Returns `(X, pairs)`.  "Paired with the true offset" comparisons call this with the truth.
    """
    if table is not None and robot_smooth_s > 0:
        raise ValueError("a PoseTable is of the poses as given: pass robot_smooth_s=0 with it")
    robot_t_s = np.asarray(robot_t_s, float)
    T_base_tcp = smooth_poses(np.asarray(T_base_tcp, float), robot_t_s, robot_smooth_s)
    T_cam_board = np.asarray(T_cam_board, float)
    cam_t_s = np.asarray(cam_t_s, float)
    prob = LagProblem(T_base_tcp, robot_t_s, T_cam_board, cam_t_s, setup, lags_s, offset_s,
                      offset_s, table=table)
    if method == "lsq":
        X0, ok = prob.kronecker(offset_s)
        X, _, _, _ = prob.fit(X0, offset_s, free_offset=False, inliers=ok)
        return X, prob.pairs
    return solve_axxb(prob.A_at(offset_s), prob.B, method=method).X, prob.pairs

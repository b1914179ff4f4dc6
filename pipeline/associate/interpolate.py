"""Poses of a timed stream at other times: the one interpolation every stage uses.

Frames and units: any stack of poses `T` (n, 4, 4) (robot `T_base_tcp` as a rule), metres; times in
seconds on the stream's own clock.  Rotation by slerp between the bracketing samples, translation
linearly.  Never extrapolates: a query before the first or after the last sample is refused, and so
is one whose bracketing samples lie more than `max_gap_s` apart (a hole in the log), unless it hits
a sample exactly.  Refused rows hold the nearest sample, never an interpolation across the gap.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.core import se3
from pipeline.core.errors import SyncError


@dataclass(frozen=True)
class Interpolated:
    """Poses at query times: `T` (m, 4, 4), `keep` (m,) bool, `reasons` {query index: why it was
    refused}, `gap_s` (m,) the length of each query's bracket, `max_gap_s` the limit applied."""

    T: np.ndarray
    keep: np.ndarray
    reasons: dict
    gap_s: np.ndarray
    max_gap_s: float


def slerp_poses(T: np.ndarray, t_s: np.ndarray, t_query: np.ndarray):
    """The interpolation core: for each query the bracketing samples k, k+1 of the sorted times
    `t_s` (an exact hit uses the sample as the left end), slerp on rotation and linear on
    translation with the fraction clipped to [0, 1] (a zero-length bracket takes its left sample).
    Returns `(T_q (m,4,4), span_s (m,))`, span the bracket's length; no validity judged here.
    For many query sets on one stream, `PoseTable` builds the per-interval terms once."""
    k, u, span = _brackets(t_s, t_query)
    R0, R1 = T[k, :3, :3], T[k + 1, :3, :3]
    dR = se3.so3_exp(u[:, None] * se3.so3_log(np.swapaxes(R0, -1, -2) @ R1))
    p = (1.0 - u)[:, None] * T[k, :3, 3] + u[:, None] * T[k + 1, :3, 3]
    return se3.make_T(R0 @ dR, p), span


def _brackets(t_s, t_query):
    """(left sample k, fraction u in [0, 1], bracket length) of each query."""
    n = len(t_s)
    k = np.clip(np.searchsorted(t_s, t_query, side="right") - 1, 0, n - 2)
    t0, t1 = t_s[k], t_s[k + 1]
    span = t1 - t0
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.where(span > 0, (t_query - t0) / np.where(span > 0, span, 1.0), 0.0)
    return k, np.clip(np.nan_to_num(u), 0.0, 1.0), span


class PoseTable:
    """`slerp_poses` on one stream for many query sets: the rotation log of every interval
    `log(R_k^T R_k+1)` taken once, so a query costs one exponential instead of a log and an
    exponential (the offset searches query the robot stream at a few hundred offsets).  The
    same numbers as `slerp_poses`, which computes those logs per query."""

    def __init__(self, T: np.ndarray, t_s: np.ndarray):
        self.T = np.asarray(T, dtype=float)
        self.t_s = np.asarray(t_s, dtype=float)
        _check_stream(self.t_s)
        self.max_gap_s = default_max_gap_s(self.t_s)
        self.R, self.p = self.T[:, :3, :3], self.T[:, :3, 3]
        self.log_step = se3.so3_log(np.swapaxes(self.R[:-1], -1, -2) @ self.R[1:])
        self._quat = None           # the samples' quaternions, at the first rotation_quats

    def rotations(self, t_query) -> np.ndarray:
        """(m, 3, 3) rotations at the queries (as `slerp_poses` returns them)."""
        k, u, _ = _brackets(self.t_s, np.asarray(t_query, dtype=float))
        return self.R[k] @ se3.so3_exp(u[:, None] * self.log_step[k])

    def rotation_quats(self, t_query) -> np.ndarray:
        """(m, 4) the rotations of `rotations` as unit quaternions [qx, qy, qz, qw] (either sign):
        the sample's quaternion times that of the interval's rotation scaled by the fraction.
        A quarter of the arithmetic of the matrices, for the offset grids' rotation angles."""
        if self._quat is None:
            self._quat = se3.quat_xyzw_from_so3(self.R)
        k, u, _ = _brackets(self.t_s, np.asarray(t_query, dtype=float))
        w = u[:, None] * self.log_step[k]
        half = 0.5 * np.sqrt(np.einsum("ka,ka->k", w, w))
        # sin(half) / (2 half), its series below 1e-4 rad (exact to double precision there)
        small = half < 1e-4
        s = np.where(small, 0.5 - half * half / 12.0,
                     np.sin(half) / (2.0 * np.where(small, 1.0, half)))
        ex, ey, ez, ew = w[:, 0] * s, w[:, 1] * s, w[:, 2] * s, np.cos(half)
        x, y, z, qw = self._quat[k].T
        return np.stack([qw * ex + x * ew + y * ez - z * ey,
                         qw * ey - x * ez + y * ew + z * ex,
                         qw * ez + x * ey - y * ex + z * ew,
                         qw * ew - x * ex - y * ey - z * ez], axis=-1)

    def poses(self, t_query):
        """`slerp_poses(T, t_s, t_query)`: `(T_q (m, 4, 4), span_s (m,))`."""
        k, u, span = _brackets(self.t_s, np.asarray(t_query, dtype=float))
        R = self.R[k] @ se3.so3_exp(u[:, None] * self.log_step[k])
        return se3.make_T(R, (1.0 - u)[:, None] * self.p[k] + u[:, None] * self.p[k + 1]), span

    def interpolate(self, t_query, max_gap_s: float | None = None) -> Interpolated:
        """`interpolate_poses(T, t_s, t_query, max_gap_s)` from the table."""
        tq = np.atleast_1d(np.asarray(t_query, dtype=float))
        Tq, span = self.poses(tq)
        return _judged(self.T, self.t_s, tq, Tq, span,
                       self.max_gap_s if max_gap_s is None else max_gap_s)


def default_max_gap_s(t_s: np.ndarray) -> float:
    """3x the median positive sample interval: the largest bracket taken as continuous log."""
    d = np.diff(np.asarray(t_s, dtype=float))
    d = d[d > 0]
    return 3.0 * float(np.median(d)) if d.size else 0.0


def interpolate_poses(T, t_s, t_query, max_gap_s: float | None = None) -> Interpolated:
    """Poses of the stream `(T, t_s)` at `t_query` (the same clock as `t_s`); see the module
    docstring for what is refused.  `max_gap_s` defaults to `default_max_gap_s(t_s)`."""
    T = np.asarray(T, dtype=float)
    t_s = np.asarray(t_s, dtype=float)
    tq = np.atleast_1d(np.asarray(t_query, dtype=float))
    _check_stream(t_s)
    Tq, span = slerp_poses(T, t_s, tq)
    return _judged(T, t_s, tq, Tq, span, max_gap_s)


def _check_stream(t_s) -> None:
    n = len(t_s)
    if n < 2:
        raise SyncError(f"interpolation needs at least 2 timed samples, got {n}", {"n": n})
    if np.any(np.diff(t_s) < 0):
        raise SyncError("interpolation needs non-decreasing sample times")


def _judged(T, t_s, tq, Tq, span, max_gap_s) -> Interpolated:
    """The refusals of `interpolate_poses` applied to interpolated poses `Tq` (modified: refused
    rows hold the nearest sample)."""
    n = len(t_s)
    if max_gap_s is None:
        max_gap_s = default_max_gap_s(t_s)
    k = np.clip(np.searchsorted(t_s, tq, side="right") - 1, 0, n - 2)
    finite = np.isfinite(tq)
    before = finite & (tq < t_s[0])
    after = finite & (tq > t_s[-1])
    hit = finite & ((tq == t_s[k]) | (tq == t_s[k + 1]))
    gap = finite & ~before & ~after & ~hit & (span > max_gap_s)
    reasons = {}
    for i in np.flatnonzero(~finite | before | after | gap):
        if not finite[i]:
            reasons[int(i)] = "query time is not a finite number"
        elif before[i]:
            reasons[int(i)] = (f"before the robot log ({t_s[0] - tq[i]:.4f} s before its first "
                               "sample); no extrapolation")
        elif after[i]:
            reasons[int(i)] = (f"after the robot log ({tq[i] - t_s[-1]:.4f} s after its last "
                               "sample); no extrapolation")
        else:
            reasons[int(i)] = (f"robot samples around it are {span[i]:.4f} s apart (max gap "
                               f"{max_gap_s:.4f} s)")
        j = int(np.clip(np.argmin(np.abs(t_s - tq[i])) if finite[i] else 0, 0, n - 1))
        Tq[i] = T[j]
    keep = np.ones(len(tq), dtype=bool)
    keep[list(reasons)] = False
    return Interpolated(Tq, keep, reasons, span, float(max_gap_s))

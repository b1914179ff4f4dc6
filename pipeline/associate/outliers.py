"""Gross outliers: samples no reading of the files can make consistent, found before anything votes.

The convention check (pipeline.poses.conventions) and the setup decision vote over all pairs for
the reading of the files (direction, units, rotation form, setup) that makes them consistent.  One
wild sample -- a robot row kilometres away (a digit slipped: `y = 32794` instead of `0.32794`), a
board pose flipped by PnP, a row whose rotation jumped -- can outvote every good one and pick a
wrong reading.  This stage comes first and only drops what is wrong under *every* reading, with
tests that are scale-free (no threshold in metres, so m and mm files alike) and blind to the
direction of either file and to the setup:

1. position spread, per side: a sample whose translation lies farther from the median of all
   than `SPREAD_FACTOR` times the typical distance (the median distance, and at least a tenth of
   the median translation's length, so a tight cluster does not make every neighbour an outlier);
2. the rigid invariant no convention changes: the rotation angle of the robot motion between two
   samples equals that of the camera motion (conjugate motions, `A = X B X^-1`; the angle is the
   same for a motion and its inverse and under any X, so for either file direction and setup).
   A sample whose median angle mismatch to all others exceeds `ANGLE_FACTOR` times the median of
   those medians, and `MIN_ANGLE_DEG`, breaks rigidity with every other sample: a gross jump.

Only a minority may go (`MAX_FRACTION`): where more samples look wrong, the files are read wrong
as a whole and the convention check must say so; nothing is dropped.  Finer faults (a few mispaired
samples) are left to the pair check (pipeline.associate.pair_check), after the conventions.

Frames and units: `T_base_tcp` and `T_cam_board` (n, 4, 4) exactly as the files were read (any
direction, any units); angles in degrees in the figures.  Pure core: no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from pipeline.core import se3
from pipeline.core.reasons import Reason
from pipeline.associate.pair_check import per_sample_quantile

SPREAD_FACTOR = 20.0
ANGLE_FACTOR = 10.0
MIN_ANGLE_DEG = 10.0
MAX_FRACTION = 0.25
MIN_SAMPLES = 6             # fewer: no median to speak of
MAX_PARTNERS = 64           # motions per sample for the invariant test (seeded subset beyond)


@dataclass(frozen=True)
class OutlierCheck:
    """`keep` (n,) and a Reason per dropped sample (None for the kept), with the figures."""

    keep: np.ndarray
    reasons: list
    figures: dict = field(default_factory=dict)

    @property
    def dropped(self) -> int:
        return int((~self.keep).sum())


def _spread_outliers(t: np.ndarray, side: str) -> dict[int, str]:
    """{index: why} of translations far outside the spread of the others (`t` (n, 3))."""
    centre = np.median(t, axis=0)
    d = np.linalg.norm(t - centre, axis=1)
    scale = max(np.median(d), 0.1 * np.median(np.linalg.norm(t, axis=1)))
    if not scale > 0:
        return {}
    far = np.flatnonzero(d > SPREAD_FACTOR * scale)
    return {int(i): f"its {side} position lies {d[i]:.4g} (file units) from the median position, "
                    f"{d[i] / scale:.3g} times the typical distance {scale:.3g}" for i in far}


def _partner_pairs(n: int) -> np.ndarray:
    """(k, 2) rows (i, j), i > j: every pair, or for large n each sample with MAX_PARTNERS others
    (drawn with the seeded generator)."""
    if n - 1 <= MAX_PARTNERS:
        i, j = np.tril_indices(n, -1)
        return np.stack([i, j], axis=1)
    rng = np.random.default_rng(0)
    # Drawn among the n - 1 others by position (the k-th other of i is k, or k + 1 from i on).
    k = np.array([rng.choice(n - 1, MAX_PARTNERS, replace=False) for _ in range(n)],
                 dtype=np.int64)                                           # (n, MAX_PARTNERS)
    others = k + (k >= np.arange(n)[:, None])
    i = np.repeat(np.arange(n, dtype=np.int64), MAX_PARTNERS)
    j = others.reshape(-1)
    # The distinct rows (i > j) in np.unique(..., axis=0)'s order, from one integer key each.
    key = np.unique(np.maximum(i, j) * n + np.minimum(i, j))
    return np.stack([key // n, key % n], axis=1)


def _angle_scores(T_base_tcp: np.ndarray, T_cam_board: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """Per sample, the median over its motions to the other samples (those in `ok`) of
    |angle(A) - angle(B)| in degrees; NaN outside `ok`."""
    idx = np.flatnonzero(ok)
    pairs = _partner_pairs(len(idx))
    # The angles of A = inv(P_j) P_i and B = C_j inv(C_i) from the rotations alone (the angle of
    # R_j^T R_i without the motions' products: every sample has up to MAX_PARTNERS of them).
    P, C = T_base_tcp[idx, :3, :3], T_cam_board[idx, :3, :3]
    i, j = pairs[:, 0], pairs[:, 1]
    diff = np.degrees(np.abs(se3.relative_angle_rad(P[j], P[i])
                             - se3.relative_angle_rad(C[j], C[i])))
    scores = np.full(len(T_base_tcp), np.nan)
    scores[idx] = per_sample_quantile(diff, pairs, len(idx))
    return scores


def find_gross_outliers(T_base_tcp, T_cam_board) -> OutlierCheck:
    """The samples wrong under every reading of the files (module docstring), or none."""
    R = np.asarray(T_base_tcp, dtype=float)
    C = np.asarray(T_cam_board, dtype=float)
    n = len(R)
    keep = np.ones(n, dtype=bool)
    reasons: list = [None] * n
    if n < MIN_SAMPLES:
        return OutlierCheck(keep, reasons, {"checked": False, "samples": n})
    why = _spread_outliers(R[:, :3, 3], "robot")
    for i, w in _spread_outliers(C[:, :3, 3], "camera").items():
        why.setdefault(i, w)
    ok = np.ones(n, dtype=bool)
    ok[list(why)] = False
    scores = _angle_scores(R, C, ok) if ok.sum() >= MIN_SAMPLES else np.full(n, np.nan)
    typical = np.nanmedian(scores) if np.isfinite(scores).any() else float("nan")
    limit = max(ANGLE_FACTOR * typical, MIN_ANGLE_DEG) if np.isfinite(typical) else np.inf
    for i in np.flatnonzero(np.nan_to_num(scores, nan=-1.0) > limit):
        why[int(i)] = (f"its motions to the other samples turn the robot and the camera by angles "
                       f"{scores[i]:.3g} deg apart (median), {scores[i] / max(typical, 1e-12):.3g} "
                       f"times the typical {typical:.3g} deg: no rigid mounting explains it")
    figures = {"checked": True, "samples": n, "angle_mismatch_deg_median": typical,
               "angle_limit_deg": limit, "flagged": len(why)}
    if len(why) > MAX_FRACTION * n:
        figures["note"] = (f"{len(why)} of {n} samples look wrong: the reading of the files as a "
                           "whole, not single samples; nothing dropped here")
        return OutlierCheck(keep, reasons, figures)
    for i, w in why.items():
        keep[i] = False
        reasons[i] = Reason("gross-outlier", w)
    return OutlierCheck(keep, reasons, figures)


def drop_gross_outliers(camera, pairs):
    """(camera side, pairs) without the gross outliers among the paired samples: each dropped
    camera sample keeps the Reason `gross-outlier`, so it is listed, not lost.  `camera` is a
    pipeline.run.inputs.CameraSide, `pairs` the pipeline.associate.pairing.Pairing of its usable
    samples (as `run.pairs` holds them before the convention check)."""
    check = find_gross_outliers(pairs.T_base_tcp, pairs.T_cam_board)
    if check.dropped == 0:
        return camera, pairs
    why = {int(c): r for c, r in zip(pairs.camera_index, check.reasons) if r is not None}
    used = camera.samples.used_index
    keep = [int(i) not in why for i in used]
    reasons = [why.get(int(i)) for i in used]
    return replace(camera, samples=camera.samples.drop(keep, reasons)), pairs.subset(check.keep)

"""Is each robot pose paired with the right camera observation?  A check before any solve.

For a correct pair of samples (i, j) the robot motion `A_ij` and the camera motion `B_ij` are
conjugate, `A = X B inv(X)`, so two of their invariants agree whatever X is:
  - the rotation angle, `angle(R_A) == angle(R_B)`;
  - the translation along the screw axis, `n_A . t_A == n_B . t_B` (`n` the unit rotation axis:
    `n_A = R_X n_B` and `n_A^T (I - R_A) = 0` cancel X out).
Wrong correspondences (shuffled, shifted or mis-named pairs) break both.  Both invariants are the
same under inversion of the robot poses, so the check does not depend on the setup (eye-in-hand vs
eye-to-hand); a units mistake (mm vs m) shows up in the pitch.

Frames and units (docs/conventions.md): `T_base_tcp` and `T_cam_board` (n, 4, 4), metres, radians
inside; `A_ij = inv(T_base_tcp[j]) @ T_base_tcp[i]`, `B_ij = T_cam_board[j] @ inv(T_cam_board[i])`.

Pure core: no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.core import se3
from pipeline.core.errors import SyncError
from pipeline.core.motion import relative_motions
from pipeline.core.reasons import Reason
from pipeline.core.setup import SETUPS

VERDICTS = ("ok", "suspect", "wrong")


@dataclass(frozen=True)
class PairCheck:
    """Outcome of `check_pairing`.

    `verdict`: "ok" (inconsistent motions within `max_bad_fraction`), "suspect" (a few samples,
    listed in `suspects`, explain the inconsistencies: drop them), "wrong" (the correspondence as a
    whole is broken).  Per motion (k,): `pairs`, `angle_diff_deg`, `pitch_diff_mm` (NaN where the
    angle is too small for a reliable axis), `motion_bad`.  Per sample (n,): `suspicion`, the
    fraction of that sample's motions that are inconsistent.
    """

    verdict: str
    n_samples: int
    n_motions: int
    bad_fraction: float
    pairs: np.ndarray
    angle_diff_deg: np.ndarray
    pitch_diff_mm: np.ndarray
    motion_bad: np.ndarray
    suspicion: np.ndarray
    suspects: tuple
    message: str
    figures: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.verdict not in VERDICTS:
            raise ValueError(f"verdict must be one of {VERDICTS}, got {self.verdict!r}")
        if len(self.suspicion) != self.n_samples or len(self.motion_bad) != self.n_motions:
            raise ValueError("per-sample / per-motion arrays disagree with their counts")
        if not 0.0 <= self.bad_fraction <= 1.0:
            raise ValueError("bad_fraction must lie in [0, 1]")

    @property
    def ok(self) -> bool:
        return self.verdict == "ok"

    def keep_mask(self):
        """`(keep, reasons)` dropping the suspects (the dedup filter convention)."""
        keep = np.ones(self.n_samples, dtype=bool)
        reasons: list = [None] * self.n_samples
        for i in self.suspects:
            keep[i] = False
            reasons[i] = Reason("pairing-suspect", f"{100 * self.suspicion[i]:.0f} % of its motions "
                                "break the rotation-angle / screw-pitch invariants")
        return keep, reasons


def screw_invariants(T_motion: np.ndarray):
    """Rotation angle (rad), unit axis and translation along the axis (m) of motions (k, 4, 4)."""
    w = se3.so3_log(T_motion[:, :3, :3])
    ang = np.linalg.norm(w, axis=-1)
    axis = w / np.maximum(ang, 1e-12)[:, None]
    pitch = np.einsum("ki,ki->k", axis, T_motion[:, :3, 3])
    return ang, axis, pitch


def _default_pairs(n: int, max_pairs: int, rng) -> np.ndarray:
    i, j = np.triu_indices(n, k=1)
    pairs = np.stack([i, j], axis=1)
    if len(pairs) > max_pairs:
        pairs = pairs[np.sort(rng.choice(len(pairs), max_pairs, replace=False))]
    return pairs


def check_pairing(T_base_tcp, T_cam_board, setup: str = "eye-in-hand", pairs=None, *,
                  rot_tol_deg: float = 1.0, trans_tol_m: float = 0.005,
                  min_angle_deg: float = 5.0, max_bad_fraction: float = 0.1,
                  suspect_threshold: float = 0.5, max_suspect_fraction: float = 0.2,
                  max_pairs: int = 20000, seed: int = 0, on_fail: str = "raise") -> PairCheck:
    """Compare conjugation invariants of the robot and camera motions of paired samples.

    A motion is inconsistent when its rotation angles differ by more than `rot_tol_deg`, or (for
    motions of at least `min_angle_deg`, where the axis is well defined) its screw pitches differ by
    more than `trans_tol_m + |t| * rot_tol / angle` (the axis error grows as the angle shrinks).
    `pairs` (k, 2) of sample indices defaults to all pairs (a seeded subset above `max_pairs`).
    `setup` is accepted for symmetry with the solvers; the invariants do not depend on it.
    `on_fail="raise"` raises SyncError (exit 3) with figures on the verdict "wrong", so a pipeline
    never solves a broken correspondence silently; `"return"` hands back the verdict instead.
    """
    if on_fail not in ("raise", "return"):
        raise ValueError(f"on_fail must be 'raise' or 'return', got {on_fail!r}")
    if setup not in SETUPS:
        raise ValueError(f"setup must be eye-in-hand or eye-to-hand, got {setup!r}")
    Tr, Tc = _paired_stacks(T_base_tcp, T_cam_board)
    n = len(Tr)
    rng = np.random.default_rng(seed)
    pairs = _default_pairs(n, max_pairs, rng) if pairs is None else np.asarray(pairs, dtype=int)
    d_ang, d_pitch, big, bad = _inconsistent_motions(Tr, Tc, pairs, rot_tol_deg, trans_tol_m,
                                                     min_angle_deg)
    per_sample_n = np.bincount(pairs.ravel(), minlength=n).astype(float)
    per_sample_bad = np.bincount(pairs[bad].ravel(), minlength=n).astype(float)
    suspicion = np.where(per_sample_n > 0, per_sample_bad / np.maximum(per_sample_n, 1), 0.0)
    bad_fraction = float(bad.mean()) if len(bad) else 0.0
    verdict, suspects = _verdict(pairs, bad, bad_fraction, suspicion, max_bad_fraction,
                                 suspect_threshold, max_suspect_fraction)
    figures = dict(n_samples=n, n_motions=int(len(pairs)), bad_fraction=bad_fraction,
                   median_angle_diff_deg=float(np.degrees(np.median(d_ang))),
                   median_pitch_diff_mm=(float(1000 * np.nanmedian(d_pitch)) if big.any()
                                         else None),
                   rot_tol_deg=rot_tol_deg, trans_tol_mm=1000 * trans_tol_m,
                   samples_over_half_suspect=int(np.sum(suspicion > suspect_threshold)))
    message = _message(verdict, bad_fraction, len(pairs), len(suspects), n)
    result = PairCheck(verdict=verdict, n_samples=n, n_motions=int(len(pairs)),
                       bad_fraction=bad_fraction, pairs=pairs,
                       angle_diff_deg=np.degrees(d_ang), pitch_diff_mm=1000 * d_pitch,
                       motion_bad=bad, suspicion=suspicion, suspects=suspects, message=message,
                       figures=figures)
    if verdict == "wrong" and on_fail == "raise":
        err = SyncError(message, figures)
        err.check = result
        raise err
    return result


def _paired_stacks(T_base_tcp, T_cam_board):
    """Both stacks as (n, 4, 4) float arrays of equal length n >= 3."""
    Tr = np.asarray(T_base_tcp, dtype=float)
    Tc = np.asarray(T_cam_board, dtype=float)
    n = len(Tr)
    if Tr.shape != (n, 4, 4) or Tc.shape != (n, 4, 4):
        raise ValueError(f"expected two (n, 4, 4) stacks of equal length, got {Tr.shape}, "
                         f"{Tc.shape}")
    if n < 3:
        raise SyncError(f"pairing check needs at least 3 samples, got {n}")
    return Tr, Tc


def _inconsistent_motions(Tr, Tc, pairs, rot_tol_deg, trans_tol_m, min_angle_deg):
    """Per motion: |angle difference| (rad), |pitch difference| (m; NaN where either angle is
    below `min_angle_deg`), whether both angles reach it (`big`), and whether the motion breaks
    either invariant beyond its tolerance."""
    A, B = relative_motions(Tr, Tc, pairs)
    ang_A, _, pitch_A = screw_invariants(A)
    ang_B, _, pitch_B = screw_invariants(B)
    d_ang = np.abs(ang_A - ang_B)
    tol_rot = np.radians(rot_tol_deg)
    big = np.minimum(ang_A, ang_B) >= np.radians(min_angle_deg)
    tnorm = np.maximum(np.linalg.norm(A[:, :3, 3], axis=-1), np.linalg.norm(B[:, :3, 3], axis=-1))
    pitch_tol = trans_tol_m + tnorm * tol_rot / np.maximum(np.minimum(ang_A, ang_B), 1e-9)
    d_pitch = np.where(big, np.abs(pitch_A - pitch_B), np.nan)
    bad = (d_ang > tol_rot) | (big & (d_pitch > pitch_tol))
    return d_ang, d_pitch, big, bad


def _verdict(pairs, bad, bad_fraction, suspicion, max_bad_fraction, suspect_threshold,
             max_suspect_fraction):
    """("ok" | "suspect" | "wrong", suspects): suspects are the few samples (at most
    `max_suspect_fraction` of them) whose removal leaves a consistent rest."""
    if bad_fraction <= max_bad_fraction:
        return "ok", ()
    n = len(suspicion)
    cand = np.flatnonzero(suspicion > suspect_threshold)
    clean = ~np.isin(pairs, cand).any(axis=1)
    rest_bad = float(bad[clean].mean()) if clean.any() else 1.0
    if 0 < len(cand) <= max_suspect_fraction * n and rest_bad <= max_bad_fraction:
        return "suspect", tuple(int(c) for c in cand)
    return "wrong", ()


def _message(verdict: str, bad_fraction: float, n_motions: int, n_suspects: int, n: int) -> str:
    if verdict == "ok":
        return (f"pairing consistent: {100 * bad_fraction:.1f} % of {n_motions} motions break "
                f"the invariants")
    if verdict == "suspect":
        return (f"{n_suspects} of {n} samples look mis-paired (their motions break the "
                f"invariants); the rest is consistent")
    return (f"image-pose correspondence looks wrong: {100 * bad_fraction:.0f} % of "
            f"{n_motions} motions have robot and camera rotation angles or screw pitches "
            f"that disagree (shuffled or shifted pairs, wrong time offset, or mm vs m)")

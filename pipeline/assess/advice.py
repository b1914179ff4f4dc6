"""What to do next when the verdict is not good: concrete steps computed from the data.

Pure functions of the paired samples and the trust figures.  Frames and units: `T_base_tcp` (n,4,4),
`T_cam_board` (n,4,4), X (`T_tcp_cam` or `T_base_cam`), metres inside; figures in degrees and
millimetres as their names say.

Three kinds of step, each naming the figure it would change and what the model predicts for it:

1. **Rotation axes.**  The robot motions' rotation axes (in the TCP frame eye-in-hand, the base
   frame eye-to-hand: the frame `A = inv(P[j]) @ P[i]` lives in) are scattered as the eigenvalues of
   their angle-weighted scatter matrix say; the least-excited direction is the missing axis.  A few
   hypothetical views tilted about each principal direction (about the board, so it stays in view)
   are added to a linearised model of the chain least squares, and the best is proposed.
2. **Working distance.**  Board poses get noisier with distance (rotation ~ d, depth ~ d^2); the same
   model with the noise scaled says at which distance the target would be met.
3. **The view that moves X most** (leave-one-out), the views with the largest chain reprojection,
   too few samples, and a setup that was only inferred from the data.

The model: for each sample the chain residual `e_i = log(inv(W) @ Q[i] @ X @ C[i])` (Q the robot
side of the setup, W the constant board pose), whitened by the residuals' own RMS in rotation and
translation; the covariance of X is the X block of `inv(J^T J)`.  Predictions are the measured
(bootstrap) figure times the ratio of the model's spread after and before the change, so they
inherit the bootstrap's calibration; they ignore robot-pose errors and say so.
"""

from __future__ import annotations

import numpy as np

from pipeline.assess.uncertainty import error_at_distance_mm
from pipeline.core import se3
from pipeline.core.motion import motion_pairs, robot_motions
from pipeline.core.setup import Setup
from pipeline.core.stats import median

MODEL_NOTE = ("linearised chain model, noise taken from the residuals; robot-pose errors and "
              "errors common to every view are not modelled")
TILT_DEG = 20.0              # tilt of a proposed view about the missing axis
REFERENCE_VIEWS = 3          # stations a proposed tilt starts from (two views each: +- tilt)
MAX_AXIS_SAMPLES = 150       # samples whose pairwise motions give the axis scatter
AXIS_NAMES = ("x", "y", "z")


# ------------------------------------------------------------------------------------ rotation axes

def rotation_coverage(T_base_tcp, setup: str) -> dict:
    """The robot motions' rotation-axis scatter: eigenvalues (ascending, sum 1), the principal
    directions (rows, in the motion frame), the missing axis and the motion angles (deg)."""
    P = Setup(setup).robot_side(np.asarray(T_base_tcp, float))
    if len(P) > MAX_AXIS_SAMPLES:
        P = P[np.linspace(0, len(P) - 1, MAX_AXIS_SAMPLES).round().astype(int)]
    A = robot_motions(P, motion_pairs(len(P)))
    w = se3.so3_log(A[:, :3, :3])
    ang = np.linalg.norm(w, axis=1)
    keep = ang > np.radians(0.5)
    axes = w[keep] / ang[keep, None]
    weight = np.sin(ang[keep] / 2.0) ** 2
    S = np.einsum("k,ki,kj->ij", weight, axes, axes) / max(float(weight.sum()), 1e-300)
    lam, vec = np.linalg.eigh(S)
    frame = "TCP" if setup == "eye-in-hand" else "base"
    missing = vec[:, 0] * np.sign(vec[np.argmax(np.abs(vec[:, 0])), 0])
    return {"frame": frame, "eigenvalues": lam.tolist(), "directions": vec.T.tolist(),
            "missing_axis": missing.tolist(), "missing_axis_name": axis_name(missing, frame),
            "missing_share": float(lam[0]),
            "rotation_deg_median": float(np.degrees(median(ang))) if ang.size else 0.0,
            "rotation_deg_max": float(np.degrees(ang.max())) if ang.size else 0.0}


def axis_name(v, frame: str) -> str:
    """'the TCP's z axis' for a direction near a frame axis, else the components."""
    v = np.asarray(v, float) / np.linalg.norm(v)
    k = int(np.argmax(np.abs(v)))
    comp = "(" + ", ".join(f"{x:+.2f}" for x in v) + ")"
    if abs(v[k]) >= 0.9:
        return f"the {frame} frame's {AXIS_NAMES[k]} axis {comp}"
    return f"the {frame}-frame direction {comp}"


# ------------------------------------------------------------------------------------ the model

def _world(Q, X, C) -> np.ndarray:
    """The constant pose the chain closes on, as the chordal mean of Q[i] X C[i]."""
    Wi = Q @ X @ C
    return se3.make_T(se3.project_to_so3(Wi[:, :3, :3].mean(axis=0)), Wi[:, :3, 3].mean(axis=0))


def _residuals(Q, X, C, W, dx=None, dw=None) -> np.ndarray:
    Xp = X if dx is None else X @ se3.se3_exp(dx)
    Wp = W if dw is None else W @ se3.se3_exp(dw)
    return se3.se3_log(se3.inv(Wp) @ Q @ Xp @ C)


def _jacobian(Q, X, C, W, eps=1e-6) -> np.ndarray:
    """(n, 6, 12): d e_i / d [dX, dW] by central differences."""
    J = np.zeros((len(Q), 6, 12))
    for k in range(12):
        d = np.zeros(6)
        d[k % 6] = eps
        args = ({"dx": d}, {"dx": -d}) if k < 6 else ({"dw": d}, {"dw": -d})
        J[:, :, k] = (_residuals(Q, X, C, W, **args[0]) - _residuals(Q, X, C, W, **args[1])) / (2 * eps)
    return J


def noise_of(Q, X, C, W) -> tuple[float, float]:
    """(rotation rad, translation m): RMS of the chain residuals, floored."""
    e = _residuals(Q, X, C, W)
    return (max(float(np.sqrt(np.mean(np.sum(e[:, :3] ** 2, axis=1)) / 3)), 1e-6),
            max(float(np.sqrt(np.mean(np.sum(e[:, 3:] ** 2, axis=1)) / 3)), 1e-7))


def spread(J, sigma_r, sigma_t) -> tuple[float, float]:
    """(rotation, translation) standard spread of X (rad, m) from stacked Jacobians (n, 6, 12)."""
    s = np.r_[np.full(3, sigma_r), np.full(3, sigma_t)]
    Jw = (J / s[None, :, None]).reshape(-1, 12)
    cov = np.linalg.pinv(Jw.T @ Jw)
    return float(np.sqrt(max(np.trace(cov[:3, :3]), 0.0))), float(np.sqrt(max(np.trace(cov[3:6, 3:6]), 0.0)))


def proposed_views(T_base_tcp, X, W, setup: str, axis, tilt_deg: float = TILT_DEG,
                   stations: int = REFERENCE_VIEWS) -> tuple[np.ndarray, np.ndarray]:
    """(T_base_tcp, T_cam_board) of views tilted +-tilt about `axis` (in the motion frame) about the
    board, from `stations` evenly spaced existing views: what the camera would see there."""
    P = np.asarray(T_base_tcp, float)
    Pn = []
    for i in np.linspace(0, len(P) - 1, min(stations, len(P))).round().astype(int):
        ref = P[i]
        if setup == "eye-in-hand":
            u, c = ref[:3, :3] @ np.asarray(axis, float), W[:3, 3]
        else:
            u, c = np.asarray(axis, float), (ref @ W)[:3, 3]
        for sgn in (1.0, -1.0):
            R = se3.so3_exp(u / np.linalg.norm(u) * np.radians(sgn * tilt_deg))
            M = se3.make_T(R, c - R @ c)
            Pn.append(M @ ref)
    Pn = np.asarray(Pn)
    Cn = se3.inv(X) @ se3.inv(Setup(setup).robot_side(Pn)) @ W
    return Pn, Cn


# ------------------------------------------------------------------------------------ distance

def distance_for_target(J, sigma_r, sigma_t, rotation_deg, translation_mm, distance_m,
                        target_mm, low_m: float = 0.1) -> dict:
    """The largest working distance (between `low_m` and now) at which the at-distance error
    would meet `target_mm`, with board-pose noise scaled (rotation ~ d, translation ~ d^2)."""
    r0, t0 = spread(J, sigma_r, sigma_t)

    def predict(d):
        s = d / distance_m
        r1, t1 = spread(J, sigma_r * s, sigma_t * s * s)
        rot, tr = rotation_deg * r1 / r0, translation_mm * t1 / t0
        return rot, tr, error_at_distance_mm(rot, tr, d)

    grid = np.linspace(distance_m, low_m, 60) if distance_m > low_m else np.array([distance_m])
    best = None
    for d in grid:
        rot, tr, at = predict(float(d))
        if at <= target_mm:
            best = (float(d), rot, tr, at)
            break
    close = predict(low_m)
    return {"distance_m": None if best is None else best[0],
            "predicted_rotation_deg": None if best is None else best[1],
            "predicted_translation_mm": None if best is None else best[2],
            "predicted_at_distance_mm": None if best is None else best[3],
            "closest_m": low_m, "closest_at_mm": close[2]}


# ------------------------------------------------------------------------------------ the steps

def _step(kind, action, figure, now, predicted, unit, why) -> dict:
    return {"kind": kind, "action": action, "figure": figure,
            "now": None if now is None else float(now),
            "predicted": None if predicted is None else float(predicted), "unit": unit, "why": why}


def axis_steps(T_base_tcp, T_cam_board, X, setup, rotation_deg, translation_mm, distance_m,
               coverage: dict) -> list[dict]:
    """Views tilted about each principal direction of the rotation axes, best first: what the
    model predicts for the error at the working distance after adding them."""
    P, C, X = np.asarray(T_base_tcp, float), np.asarray(T_cam_board, float), np.asarray(X, float)
    Q = Setup(setup).robot_side(P)
    W = _world(Q, X, C)
    sr, st = noise_of(Q, X, C, W)
    r0, t0 = spread(_jacobian(Q, X, C, W), sr, st)
    now = error_at_distance_mm(rotation_deg, translation_mm, distance_m)
    out = []
    for k, axis in enumerate(np.asarray(coverage["directions"])):
        Pn, Cn = proposed_views(P, X, W, setup, axis)
        J = _jacobian(np.concatenate([Q, Setup(setup).robot_side(Pn)]), X, np.concatenate([C, Cn]), W)
        r1, t1 = spread(J, sr, st)
        rot, tr = rotation_deg * r1 / r0, translation_mm * t1 / t0
        name = axis_name(axis, coverage["frame"])
        share = coverage["eigenvalues"][k]
        out.append(_step(
            "rotation-axis",
            f"add {len(Pn)} views tilted +-{TILT_DEG:g} deg about {name}, turning about the board so "
            f"it stays in view ({100 * share:.2g} % of the motions' rotation is about this axis now)",
            "error at the working distance", now, error_at_distance_mm(rot, tr, distance_m), "mm",
            f"model: rotation uncertainty {rotation_deg:.3g} -> {rot:.3g} deg, translation "
            f"{translation_mm:.3g} -> {tr:.3g} mm"))
    return sorted(out, key=lambda s: s["predicted"])


def min_view_distance_m(board_extent_m: float, fx_px: float, width_px: float,
                        fill: float = 0.8) -> float:
    """The closest distance at which the board's longest side spans at most `fill` of the image
    width (pinhole: extent * fx / d pixels)."""
    return float(board_extent_m) * float(fx_px) / (fill * float(width_px))


def distance_step(T_base_tcp, T_cam_board, X, setup, rotation_deg, translation_mm, distance_m,
                  target_mm, low_m: float = 0.1) -> dict:
    P, C, X = np.asarray(T_base_tcp, float), np.asarray(T_cam_board, float), np.asarray(X, float)
    Q = Setup(setup).robot_side(P)
    W = _world(Q, X, C)
    sr, st = noise_of(Q, X, C, W)
    d = distance_for_target(_jacobian(Q, X, C, W), sr, st, rotation_deg, translation_mm, distance_m,
                            target_mm, low_m=low_m)
    now = error_at_distance_mm(rotation_deg, translation_mm, distance_m)
    if d["distance_m"] is not None:
        return _step("distance", f"bring the board to about {d['distance_m']:.2f} m from the camera "
                     f"(now {distance_m:.2f} m), with the same kind of motions",
                     "error at the working distance", now, d["predicted_at_distance_mm"], "mm",
                     f"board poses are more precise closer (model: rotation noise ~ d, depth noise ~ "
                     f"d^2); target {target_mm:g} mm")
    return _step("distance", f"bringing the board to {d['closest_m']:.2f} m (now {distance_m:.2f} m; "
                 f"closer, it would no longer fit the view) would not meet the {target_mm:g} mm "
                 "target alone: change the motions as well", "error at the working distance", now,
                 d["closest_at_mm"], "mm", "model: rotation noise ~ d, depth noise ~ d^2")


def sample_steps(names, influence, chain_px, reprojection_px, good_reprojection_px) -> list[dict]:
    """The view that moves X most when left out, and the views the chain fits worst."""
    out = []
    inf = [r for r in (influence or []) if r.get("translation_mm") is not None]
    if len(inf) >= 3:
        top = max(inf, key=lambda r: r["translation_mm"])
        med = float(median([r["translation_mm"] for r in inf]))
        out.append(_step("influence", f"check view {top['image']}: leaving it out moves X by "
                         f"{top['translation_mm']:.3g} mm and {top.get('rotation_deg') or 0:.3g} deg "
                         f"(median view {med:.3g} mm); retake it if its photo or pose is doubtful",
                         "X shift when left out", top["translation_mm"], None, "mm",
                         "leave-one-out influence"))
    px = np.asarray([np.nan if v is None else v for v in (chain_px or [])], float)
    if reprojection_px is not None and reprojection_px > good_reprojection_px and np.isfinite(px).any():
        worst = [names[i] for i in np.argsort(-np.nan_to_num(px, nan=-1))[:3]]
        out.append(_step("reprojection", f"the chain fits views {', '.join(worst)} worst: check their "
                         "robot poses (taken while moving? paired with the right image?) and the "
                         "intrinsics", "chain reprojection RMS", reprojection_px,
                         None, "px", f"good <= {good_reprojection_px:g} px"))
    return out


def next_steps(T_base_tcp, T_cam_board, X, setup: str, *, uncertainty: dict, working_distance_m,
               thresholds: dict, level: str, names=None, influence=None, chain_px=None,
               reprojection_px=None, samples_used=None, setup_source: str | None = None,
               min_distance_m: float | None = None) -> dict:
    """Long because it gathers every kind of step: the advice block of the result.

    {rotation_coverage, steps: [{kind, action, figure, now, predicted, unit, why}], model}; steps
    only when the verdict is not good (the coverage always).  `min_distance_m`: the closest
    working distance at which the board still fits the view (min_view_distance_m)."""
    P = np.asarray(T_base_tcp, float)
    out = {"rotation_coverage": rotation_coverage(P, setup), "steps": [], "model": MODEL_NOTE}
    if level == "good":
        return out
    rot, tr = uncertainty.get("rotation_deg"), uncertainty.get("translation_mm")
    d = float(working_distance_m or 0.0) or 1.0
    target = float(thresholds.get("good_at_distance_mm", 3.0))
    steps = []
    if rot is not None and tr is not None and len(P) >= 3:
        axes = axis_steps(P, T_cam_board, X, setup, rot, tr, d, out["rotation_coverage"])
        steps.append(axes[0])
        steps.append(distance_step(P, T_cam_board, X, setup, rot, tr, d, target,
                                   low_m=max(0.1, float(min_distance_m or 0.0))))
    n_good = int(thresholds.get("min_samples_good", 8))
    if samples_used is not None and samples_used < n_good:
        steps.append(_step("samples", f"add at least {n_good - samples_used} views (now "
                           f"{samples_used})", "samples used", samples_used, n_good, "",
                           f"good >= {n_good}"))
    steps += sample_steps(list(names or []), influence, chain_px, reprojection_px,
                          float(thresholds.get("good_reprojection_px", 1.0)))
    if level == "unreliable" and setup_source and str(setup_source).startswith("data"):
        other = "eye-to-hand" if setup == "eye-in-hand" else "eye-in-hand"
        steps.append(_step("setup", f"the setup ({setup}) was inferred from the data, not stated: if "
                           f"the camera is {'fixed' if other == 'eye-to-hand' else 'on the robot'}, "
                           f"rerun with --setup {other} and compare the uncertainty",
                           "uncertainty (rotation)", rot, None, "deg", "setup not stated"))
    out["steps"] = steps
    return out

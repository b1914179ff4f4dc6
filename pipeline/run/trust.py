"""The assessment stages: how far to trust X, the same for every command.

Uncertainty by bootstrap over the samples (with images whose intrinsics were estimated, the
intrinsics are drawn too), per-sample influence by leave-one-out, and with images the whole chain
in pixels (corner reprojection through robot pose, X and the board pose) and a refinement of X on
it, reported beside the answer.  The verdict (pipeline.assess.verdict) combines them.

Units: degrees and millimetres in figures, metres in poses, pixels in `_px` figures.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.assess import uncertainty as unc
from pipeline.assess.advice import min_view_distance_m, next_steps
from pipeline.assess.verdict import Thresholds, judge
from pipeline.core import se3
from pipeline.core.errors import InputError, SolveError
from pipeline.core.fileio import plain, read_yaml
from pipeline.run.cache import Progress, StageRunner, yaml_product
from pipeline.run.config import CalibrationConfig, UncertaintyOptions
from pipeline.solve.groups import workspace_groups
from pipeline.solve.motions import PoseNoise
from pipeline.solve.robust import chain_residuals
from pipeline.solve.scale import scaled

MAX_SLOW_INFLUENCE = 200     # leave-one-out one re-solve at a time only up to this many samples


@dataclass(frozen=True)
class Assessment:
    uncertainty: dict             # the result's uncertainty block
    spread: dict                  # bootstrap samples and influence, for the report
    influence: list | None
    refinement: dict | None
    reprojection: dict | None     # chain reprojection summary (RMS, median, max px)
    chain_px: list | None         # per used sample
    working_distance_m: float
    verdict: dict
    ground_truth: dict | None
    advice: dict | None = None    # next steps computed from the data (pipeline.assess.advice)


def _solvers(setup, sol):
    """(solve, solve_many): the estimator that produced X, one resample at a time and batched."""
    solve = unc.default_solver(setup, sol.method)
    many = None
    ref = (sol.diagnostics or {}).get("refinement", {})
    if ref.get("applied"):
        # X is the chain least squares (the closed form polished; maximum likelihood with the
        # noise model it estimated): re-solve that same estimator on every resample at once,
        # started at the full-sample answer.
        noise = PoseNoise(*ref["noise_model"]) if ref.get("noise_model") else None
        many = unc.chain_solver_many(setup, sol.X, np.asarray(sol.T_world_board, float), noise)
    return solve, many


def _draws(camera_side, samples, scale: float = 1.0):
    from pipeline.assess.chain import FirstOrderPoses, intrinsics_draws

    # Only intrinsics estimated here have a known spread; a camera file's are taken as exact.
    if not camera_side.from_images or camera_side.intrinsics is None or \
            not str(camera_side.intrinsics.get("source", "")).startswith("estimated"):
        return None, None
    dets = [camera_side.detections[n] for n in samples.names]
    draw = intrinsics_draws(camera_side.camera, camera_side.intrinsics.get("std") or {}, dets,
                            samples.T_cam_board)
    if draw is not None and scale != 1.0:
        if not isinstance(draw, FirstOrderPoses):
            return None, None       # fisheye: PnP per draw knows only the stated board size
        draw = draw.scaled(scale)
    note = ("intrinsics (fx, fy, cx, cy) drawn from their standard deviations, board poses "
            "re-estimated (first-order update of each view's PnP minimum)") if draw else None
    return draw, note


def applied_scale(sol) -> float:
    """The camera scale the solve answered with (1 unless measure_scale applied one)."""
    cs = (sol.diagnostics or {}).get("camera_scale") or {}
    return float(cs["scale"]) if cs.get("applied") else 1.0


def _scale_terms(sol) -> dict:
    """The camera scale's deviation term for the stated covariance (solve.robust.measure_scale)."""
    cs = (sol.diagnostics or {}).get("camera_scale") or {}
    d = cs.get("deviation_term")
    if not d:
        return {}
    return {f"the camera scale (fitted {cs['scale']:.4g} +- {cs['half_width_95']:.2g}, "
            f"{'applied' if cs.get('applied') else 'kept at 1'})": np.asarray(d, float)}


def _tie_terms(assoc, sol) -> dict:
    """A camera direction the data left to the default (a convention tie): the other reading's
    answer as a term. Reading both files inverted turns P X C = W into inv(P) W inv(C) = X, so
    that answer is the board's world pose W of this one, exactly (pipeline.poses.conventions)."""
    ties = (assoc.conventions or {}).get("ties") or []
    if not any(isinstance(t, dict) and t.get("what") == "camera direction" for t in ties):
        return {}
    return {"the camera direction left to the default (the other reading's answer, both files "
            "inverted)": se3.deviation_deg_mm(sol.X, np.asarray(sol.T_world_board, float))}


def _chain_noise(assoc, sol, camera_side, C) -> dict:
    """With photos: the whole-chain residuals against the PnP noise of each view and the robot's
    repeatability (pipeline.assess.chain.chain_against_noise); {} otherwise."""
    if not camera_side.from_images or camera_side.camera is None:
        return {}
    from pipeline.assess.chain import chain_against_noise, pnp_pose_noise

    s = assoc.samples
    dets = [camera_side.detections[n] for n in s.names]
    rot_v, tr_v = pnp_pose_noise(camera_side.camera, dets, s.T_cam_board)
    k = applied_scale(sol)
    P = assoc.setup.robot_side(s.T_base_tcp)
    rot, tr = chain_residuals(P, C, sol.X, np.asarray(sol.T_world_board, float))
    return chain_against_noise(rot, tr, rot_v, tr_v * k ** 2)


def estimate_uncertainty(cfg: UncertaintyOptions, assoc, sol, camera_side, prog: Progress) -> dict:
    """Bootstrap, the workspace groups' spread and leave-one-out; the `uncertainty` block says
    how (or why not)."""

    samples = assoc.samples
    names = samples.names
    P, C = samples.T_base_tcp, scaled(samples.T_cam_board, applied_scale(sol))
    if assoc.pairing.get("by") == "none":
        return {"uncertainty": {"rotation_deg": None, "translation_mm": None,
                                "method": "pair-by none (resampling needs pairs)"}}
    if cfg.bootstrap_count == 0 or len(names) < 4:
        return {"uncertainty": {"rotation_deg": None, "translation_mm": None,
                                "method": "not estimated (bootstrap count 0 or fewer than 4 samples)"}}
    solve, many = _solvers(assoc.setup, sol)
    draw, note = _draws(camera_side, samples, applied_scale(sol))
    out = {}
    try:
        u = unc.bootstrap(P, C, sol.X, solve, count=cfg.bootstrap_count, seed=cfg.seed,
                          progress=prog.task("bootstrap", cfg.bootstrap_count), camera_poses=draw,
                          camera_note=note, solve_many=many)
        spread = unc.group_spread(P, C, sol.X, workspace_groups(P, C, cfg.seed), solve, many) \
            if len(names) >= 9 else None
        terms = {**_scale_terms(sol), **_tie_terms(assoc, sol),
                 f"the robot's joint zero ({unc.ROBOT_JOINT_ZERO_DEG:g} deg, 1 sigma, assumed) "
                 "about the axis X hangs from": unc.joint_zero_term(sol.X)}
        covs = {f"the robot's link length to X ({unc.ROBOT_LINK_MM:g} mm per axis, 1 sigma, "
                "assumed)": unc.link_length_covariance()}
        out["uncertainty"] = unc.with_systematic(u, spread, terms, covs)
        noise = _chain_noise(assoc, sol, camera_side, C)
        if noise:
            out["uncertainty"]["systematic"]["chain_vs_noise"] = noise
        out["bootstrap_rotation_deg"] = u.rotation_samples_deg        # plain() lists them
        out["bootstrap_translation_mm"] = u.translation_samples_mm
    except SolveError as exc:
        out["uncertainty"] = {"rotation_deg": None, "translation_mm": None,
                              "method": f"bootstrap failed: {exc}"}
    if many is not None or len(names) <= MAX_SLOW_INFLUENCE:
        inf = unc.leave_one_out(P, C, sol.X, solve, names=names,
                                progress=prog.task("leave-one-out", len(names)), solve_many=many)
        out["influence"] = inf.as_list()
        out["influence_order"] = [names[i] for i in inf.order]
    prog.stop()
    return plain(out)


def reprojection(cfg: CalibrationConfig, runner: StageRunner, assoc, sol, camera_side):
    """(per-sample chain RMS px, summary, refinement block) with images; (None, None, None) without."""
    if not camera_side.from_images:
        return None, None, None
    from pipeline.assess.chain import chain_reprojection, refine_reprojection   # cv2: images only

    names = assoc.samples.names
    dets = camera_side.detections
    k = applied_scale(sol)       # a board-size finding: the board's corners at the fitted size
    obj = [k * np.asarray(dets[n].object_points_m, float) for n in names]
    uv = [np.asarray(dets[n].corners_px, float) for n in names]
    P = assoc.samples.T_base_tcp
    W = np.asarray(sol.T_world_board, float)
    chain = chain_reprojection(camera_side.camera, obj, uv, P, sol.X, W, assoc.setup)
    summary = None
    if np.any(np.isfinite(chain)):
        summary = {"what": "board corners reprojected through robot pose, X and the board's world "
                           "pose, per used image (RMS px)",
                   "rms": float(np.sqrt(np.nanmean(chain ** 2))),
                   "median": float(np.nanmedian(chain)), "max": float(np.nanmax(chain))}
    refinement = None
    if cfg.refine:
        def compute():
            r = refine_reprojection(camera_side.camera, obj, uv, P, sol.X, W, assoc.setup)
            return plain({
                "what": "least squares over X and the board pose minimising corner reprojection "
                        "error through the whole chain (robot poses and intrinsics fixed, soft-L1 "
                        "loss at 1 px); reported beside the answer, not chosen over it",
                "matrix": r["X"], "T_world_board": r["T_world_board"],
                "rms_before_px": r["rms_before_px"], "rms_after_px": r["rms_after_px"],
                "rotation_deg_from_chosen": float(se3.rotation_error_deg(sol.X, r["X"])),
                "translation_mm_from_chosen": float(se3.translation_error_mm(sol.X, r["X"])),
                "evaluations": r["evaluations"], "message": r["message"]})
        refinement = runner.run("refine", (runner.keys["solve"], camera_side.key), compute,
                                yaml_product("refinement.yaml", lambda d: d, lambda d: d))
    return chain, summary, refinement


def ground_truth(cfg: CalibrationConfig, X: np.ndarray, setup, uncertainty: dict,
                 refinement: dict | None) -> dict | None:
    """The answer's distance from the config's ground truth (or published reference)."""
    if cfg.ground_truth is None:
        return None
    gt = read_yaml(cfg.ground_truth)
    if not isinstance(gt, dict) or "matrix" not in gt:
        raise InputError("expected a ground-truth mapping with 'matrix'", path=str(cfg.ground_truth),
                         field="matrix")
    if gt.get("setup") not in (None, setup):
        raise InputError(f"ground truth is for setup '{gt.get('setup')}', the data say "
                         f"'{setup}'", path=str(cfg.ground_truth), field="setup")
    T = se3.check_transform(gt["matrix"], "ground_truth.matrix")
    out = {"path": str(cfg.ground_truth), "kind": str(gt.get("kind") or "ground truth"),
           "matrix": T.tolist(), "rotation_deg": float(se3.rotation_error_deg(T, X)),
           "translation_mm": float(se3.translation_error_mm(T, X))}
    u_rot, u_tr = uncertainty.get("rotation_deg"), uncertainty.get("translation_mm")
    out["covered_by_uncertainty"] = bool(u_rot is not None and out["rotation_deg"] <= u_rot and
                                         out["translation_mm"] <= u_tr)
    if refinement is not None:
        R = np.asarray(refinement["matrix"], float)
        out["refined_rotation_deg"] = float(se3.rotation_error_deg(T, R))
        out["refined_translation_mm"] = float(se3.translation_error_mm(T, R))
    return out


def assess(cfg: CalibrationConfig, options: UncertaintyOptions, runner: StageRunner, assoc, sol,
           camera_side, prog: Progress) -> Assessment:
    """Uncertainty (a cached stage), the chain in pixels, the verdict and the ground truth."""
    unc_doc = runner.run("uncertainty", (runner.keys["solve"], options, camera_side.key),
                         lambda: estimate_uncertainty(options, assoc, sol, camera_side, prog),
                         yaml_product("uncertainty.yaml", lambda d: d, lambda d: d))
    chain, summary, refinement = reprojection(cfg, runner, assoc, sol, camera_side)
    u = dict(unc_doc["uncertainty"])
    wd = unc.working_distance_m(assoc.samples.T_cam_board)
    chosen = "refined" if "refined" in (sol.answers or {}) else sol.method
    distances = {m: d for m, d in (sol.distances or {}).items() if m != chosen}
    verdict = judge(rotation_deg=u.get("rotation_deg"), translation_mm=u.get("translation_mm"),
                    working_distance_m=wd, samples_used=len(assoc.samples.used),
                    solver_distances=distances, observability=sol.observability,
                    reprojection_px=None if summary is None else summary["rms"],
                    thresholds=Thresholds(**cfg.thresholds), conventions=assoc.conventions,
                    consensus=(sol.diagnostics or {}).get("consensus"),
                    systematic=u.get("systematic"),
                    camera_scale=(sol.diagnostics or {}).get("camera_scale"))
    chain_px = None if chain is None else plain(chain)
    return Assessment(
        advice=advise(assoc, sol, u, wd, verdict, unc_doc.get("influence"), chain_px, summary,
                      camera_side),
        uncertainty=u,
        spread={k: unc_doc.get(k) for k in ("bootstrap_rotation_deg", "bootstrap_translation_mm",
                                            "influence_order")},
        influence=unc_doc.get("influence"), refinement=refinement, reprojection=summary,
        chain_px=chain_px, working_distance_m=wd,
        verdict=verdict.as_dict(),
        ground_truth=ground_truth(cfg, sol.X, assoc.setup, u, refinement))


def _closest_view_m(camera_side, names) -> float | None:
    """With photos: the distance at which the board would just fill the view (pinhole)."""
    if not camera_side.from_images or camera_side.camera is None:
        return None
    det = next((camera_side.detections[n] for n in names
                if getattr(camera_side.detections.get(n), "object_points_m", None) is not None), None)
    if det is None:
        return None
    obj = np.asarray(det.object_points_m, float)
    K = np.asarray(camera_side.camera.K, float)
    width = getattr(camera_side.camera, "width", None)
    if not width:
        return None
    return min_view_distance_m(float(np.ptp(obj[:, :2], axis=0).max()), K[0, 0], float(width))


def advise(assoc, sol, uncertainty: dict, working_distance_m, verdict, influence, chain_px,
           reprojection, camera_side=None) -> dict | None:
    """The next steps (pipeline.assess.advice) for this run's samples and figures; None where the
    samples cannot carry the model (fewer than 3)."""
    s = assoc.samples
    if len(s.names) < 3:
        return None
    try:
        return _next_steps(assoc, sol, uncertainty, working_distance_m, verdict, influence,
                           chain_px, reprojection, camera_side)
    except (np.linalg.LinAlgError, ValueError, FloatingPointError):
        return None      # advice is a help, never a reason for a run to fail


def _next_steps(assoc, sol, uncertainty, working_distance_m, verdict, influence, chain_px,
                reprojection, camera_side):
    s = assoc.samples
    return plain(next_steps(
        s.T_base_tcp, s.T_cam_board, sol.X, assoc.setup, uncertainty=uncertainty,
        working_distance_m=working_distance_m, thresholds=dict(vars(verdict.thresholds)),
        level=verdict.level,
        names=s.names, influence=influence, chain_px=chain_px,
        reprojection_px=None if reprojection is None else reprojection.get("rms"),
        samples_used=len(s.names), setup_source=(assoc.conventions or {}).get("setup_source"),
        min_distance_m=None if camera_side is None else _closest_view_m(camera_side, s.names)))

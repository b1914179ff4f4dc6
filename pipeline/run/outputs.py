"""The last stages: the result file and the report, from what the earlier stages produced.

The result's fixed keys and layout are pipeline.output.result's (docs/result.md); this module only
gathers the context every command passes it, so `handeye solve` and `handeye calibrate` write the
same blocks: samples used and dropped with their reasons, the pairing and time offset, the
conventions decided, the uncertainty, the verdict, and the data the report is rebuilt from.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from pipeline.core.fileio import sha256_file
from pipeline.output.integration import (FILES, OTHER_SOURCE, UR_CONTROLLER, Frames, file_name,
                                         integration_block, write_integration)
from pipeline.output.result import report_data_path, write_result_document
from pipeline.poses.columns import UR_RTDE_FORMAT
from pipeline.run.inputs import THUMBNAILS


RESULT_CANDIDATES = 6     # convention candidates kept in the result (all of them in samples.yaml)


def conventions_block(conventions: dict | None) -> dict | None:
    """The convention check's evidence, with its cheapest candidates (a CSV that leaves the
    rotation form open has a hundred; the full list stays in the work folder's samples.yaml)."""
    if conventions is None:
        return None
    cands = sorted(conventions.get("candidates") or [],
                   key=lambda r: r.get("cost") if isinstance(r.get("cost"), (int, float)) else float("inf"))
    return {**conventions, "candidates": cands[:RESULT_CANDIDATES], "candidates_total": len(cands)}


def samples_block(samples) -> dict:
    return {"count_used": len(samples.used), "count_dropped": len(samples.dropped),
            "used": samples.names,
            "dropped": [{"name": s.name, "code": s.reason.code, "detail": s.reason.detail}
                        for s in samples.dropped],
            "reasons": samples.reason_counts()}


def _image_rows(assoc, sol, trust, camera_side) -> list:
    # pair-by none has no per-sample board deviations (no pairs): those rows get None.
    used = {n: i for i, n in enumerate(assoc.samples.names) if i < len(sol.board_rot_deg)}
    chain = trust.chain_px
    rows = []
    for s in assoc.samples:
        i = used.get(s.name)
        row = {"image": s.name, "used": s.used, "reason": None if s.used else str(s.reason),
               "rms_px": s.rms_px, "chain_rms_px": None if chain is None or i is None else chain[i],
               "board_rot_deg": None if i is None else float(sol.board_rot_deg[i]),
               "board_trans_mm": None if i is None else float(sol.board_trans_mm[i]),
               # the report draws the used samples' poses only (a stream drops hundreds)
               "T_base_tcp": s.T_base_tcp if s.used else None,
               "T_cam_board": s.T_cam_board if s.used else None, "t_s": s.t_s}
        d = (camera_side.detections or {}).get(s.name)
        if d is not None:
            row["detected"] = bool(d.ok)
            row["detection_reason"] = None if d.reason is None else str(d.reason)
            row["image_size"] = None if d.image_size is None else list(d.image_size)
            if d.ok and d.corners_px is not None:
                row["corners_px"] = np.round(np.asarray(d.corners_px, float), 2)
        rows.append(row)
    return rows


def report_data(cfg, assoc, sol, trust, camera_side, result_dir: Path) -> dict:
    """What `handeye report` needs beyond the result's own blocks (numpy values still in it:
    pipeline.output.result.build_result makes the whole result plain once)."""
    images_dir = thumbs = None
    if cfg.images is not None:
        images_dir = {"absolute": str(cfg.images),
                      "relative_to_result": os.path.relpath(cfg.images, result_dir)}
    # The detector's thumbnails: a folder's, or a bag's frames (which have no images_dir).
    if (cfg.images is not None or cfg.bag is not None) and (result_dir / THUMBNAILS).is_file():
        thumbs = {"absolute": str(result_dir / THUMBNAILS), "relative_to_result": THUMBNAILS}
    return {
        "images_dir": images_dir, "thumbnails": thumbs,
        "images": _image_rows(assoc, sol, trust, camera_side),
        "working_distance_m": trust.working_distance_m,
        "residual_rot_deg": sol.residual_rot_deg, "residual_trans_mm": sol.residual_trans_mm,
        "bootstrap_rotation_deg": trust.spread.get("bootstrap_rotation_deg"),
        "bootstrap_translation_mm": trust.spread.get("bootstrap_translation_mm"),
        "T_world_board": sol.T_world_board, "pairing": assoc.pairing,
        "speed_trace": assoc.speed_trace}


def integration_of(cfg, sol, assoc, result_path: Path, inputs: dict | None = None) -> dict:
    """The result's `integration` block (pipeline.output.integration) for the config's frames."""
    return integration_block(sol.X, assoc.setup, frames_of(cfg, robot_format(inputs)), result_path,
                             cfg.name)


def robot_format(inputs: dict | None) -> str | None:
    """The robot pose file's format as read (`ur_rtde-csv`, ...), from the result's inputs."""
    return (((inputs or {}).get("robot_poses") or {}).get("form") or {}).get("format")


def frames_of(cfg, robot_format: str | None = None):
    """The frame names of the integrator outputs: the config's `frames`; where it leaves the robot
    frames open and the robot pose is the tf chain `robot_frames: BASE:TOOL` of a bag, those.
    Where `frames.source` is open, a ur_rtde recording (`actual_TCP_pose_*` columns: what a UR
    controller reports, and what `handeye capture` writes) says the poses came from a UR
    controller; a bag's tf chain or any other file, that they are in the frames named."""
    frames = {k: v for k, v in (cfg.frames or {}).items() if v is not None}
    tf_chain = getattr(cfg, "robot_frames", None)
    if tf_chain and ":" in tf_chain:
        base, tool = tf_chain.split(":", 1)
        frames = {"base": base, "tool": tool, "source": OTHER_SOURCE, **frames}
    if robot_format == UR_RTDE_FORMAT:
        frames = {"source": UR_CONTROLLER, **frames}
    return Frames.from_mapping(frames)


def write_outputs(path: Path, sol, ctx: dict, cfg) -> dict:
    """The result file (with its report data beside it) and the ready-to-use integration files;
    the result document as written."""
    doc = write_result_document(path, sol, **ctx)
    write_integration(sol.X, sol.setup, frames_of(cfg, robot_format(ctx.get("inputs"))), cfg.name,
                      path)
    return doc


def side_files(path: Path) -> list[Path]:
    """The files written beside the result (report data, integration outputs) that exist."""
    cands = [report_data_path(path)] + [path.parent / file_name(path, f) for f in FILES]
    return [c for c in cands if c.is_file()]


def result_context(cfg, robot, camera_side, assoc, sol, trust, result_dir: Path,
                   result_path: Path | None = None) -> dict:
    """Everything `pipeline.output.result.write_result` is given besides the solution."""
    result_path = result_path if result_path is not None else result_dir / "handeye.yaml"
    inputs = {**robot.inputs, **camera_side.inputs}
    if cfg.source is not None:
        inputs["config"] = {"path": str(cfg.source), "sha256": sha256_file(cfg.source)}
    if cfg.ground_truth is not None:
        inputs["ground_truth"] = {"path": str(cfg.ground_truth), "sha256": sha256_file(cfg.ground_truth)}
    ctx = dict(uncertainty=trust.uncertainty, time_offset_s=assoc.time_offset_s,
               verdict=trust.verdict, samples=samples_block(assoc.samples),
               pairing=assoc.pairing,
               time_offset=None if assoc.time_offset is None else assoc.time_offset.as_dict(),
               conventions=conventions_block(assoc.conventions), pair_check=assoc.pair_check,
               view_ambiguities=assoc.view_ambiguities,
               influence=trust.influence, refinement=trust.refinement,
               intrinsics=camera_side.intrinsics, board=camera_side.board, inputs=inputs,
               ground_truth=trust.ground_truth, working_distance_m=trust.working_distance_m,
               calibration_name=cfg.name,
               method_fallback=(sol.diagnostics or {}).get("method_fallback"),
               advice=trust.advice,
               integration=integration_of(cfg, sol, assoc, result_path, inputs),
               report_data=report_data(cfg, assoc, sol, trust, camera_side, result_dir))
    if trust.reprojection is not None:
        ctx["reprojection_px"] = trust.reprojection
    if cfg.description:
        ctx["description"] = cfg.description
    return {k: v for k, v in ctx.items() if v is not None or k in ("time_offset_s",)}

"""`handeye solve`: hand-eye from pose pairs only (robot poses + camera/board poses, no images).

Read both files, pair them, check which conventions make the data consistent, solve, write the
result YAML and print a short summary.  Wiring only: every step is a pipeline function.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from .app import app


def _echo_err(msg: str) -> None:
    typer.echo(msg, err=True)


def _warn_if_mean_disagrees(sol, np) -> None:
    """The Batch family ignores the pairing; when the pairwise solvers agree with one another
    but not with it, say so with the figures (seen on moveit's real pairs: ~95 mm)."""
    if sol.method not in ("new-mean", "batch"):
        return
    answers = {m: np.asarray(T, float) for m, T in (sol.answers or {}).items()
               if T is not None and m not in ("new-mean", "batch")}
    if len(answers) < 2:
        return
    t = np.stack([T[:3, 3] for T in answers.values()])
    centre = np.median(t, axis=0)
    among_mm = 1000.0 * float(np.max(np.linalg.norm(t - centre, axis=1)))
    off_mm = 1000.0 * float(np.linalg.norm(np.asarray(sol.X, float)[:3, 3] - centre))
    if off_mm > 10.0 and off_mm > 3.0 * among_mm:
        _echo_err(f"handeye: WARNING: {sol.method} lies {off_mm:.1f} mm from the median of the "
                  f"{len(answers)} pairwise solvers, which agree within {among_mm:.1f} mm; "
                  "compare --method park")


@app.command("solve")
def solve(
    robot_poses: Path = typer.Option(..., "--robot-poses", help="Robot pose file (T_base_tcp)."),
    camera_poses: Optional[Path] = typer.Option(
        None, "--camera-poses", help="Camera/board pose file (T_cam_board); may be omitted for a "
                                     "file of [robot, camera] pairs."),
    setup: Optional[str] = typer.Option(
        None, "--setup", help="eye-in-hand | eye-to-hand (default: from the data, assuming the "
                              "robot file holds T_base_tcp)."),
    method: Optional[str] = typer.Option(
        None, "--method", help="Solver name, or 'all' (default: new-mean, polished on the pairs)."),
    refine: Optional[bool] = typer.Option(
        None, "--refine/--no-refine",
        help="Polish the closed-form answer by least squares over all samples' chains (default: on "
             "when --method is not given, so a named method gives exactly that method's answer)."),
    pair_by: Optional[str] = typer.Option(None, "--pair-by", help="index | name | time."),
    units: Optional[str] = typer.Option(None, "--units", help="Robot file units: m | mm."),
    rotation: Optional[str] = typer.Option(None, "--rotation", help="Robot file rotation form."),
    inverted: Optional[bool] = typer.Option(None, "--inverted/--not-inverted",
                                            help="The robot file holds T_tcp_base."),
    time_column: Optional[str] = typer.Option(None, "--time-column", help="Robot time column."),
    camera_units: Optional[str] = typer.Option(None, "--camera-units", help="m | mm."),
    camera_rotation: Optional[str] = typer.Option(None, "--camera-rotation"),
    camera_inverted: Optional[bool] = typer.Option(None, "--camera-inverted/--camera-not-inverted",
                                                   help="The camera file holds T_board_cam."),
    image_times: Optional[Path] = typer.Option(
        None, "--image-times", help="Sidecar CSV image,host_time; or a folder of the images, "
                                    "timed by their EXIF DateTimeOriginal."),
    image_time_pattern: Optional[str] = typer.Option(
        None, "--image-time-pattern", help="Times from the camera sample names: a regex with a "
                                           "group 't', or 'last-number'."),
    offset_s: float = typer.Option(0.0, "--offset-s", help="t_robot = t_cam + offset_s."),
    max_gap_s: Optional[float] = typer.Option(None, "--max-gap-s"),
    check: bool = typer.Option(True, "--check/--no-check",
                               help="Check the conventions against the data (default on)."),
    output: Path = typer.Option(Path("handeye.yaml"), "-o", "--output", help="Result YAML."),
) -> None:
    """Solve the hand-eye transform from pose pairs and write RESULT.yaml."""
    import numpy as np

    from pipeline.core import se3
    from pipeline.poses.conventions import check_series
    from pipeline.core.errors import InputError
    from pipeline.associate.pairing import pair, read_image_times
    from pipeline.poses.readers import read_poses
    from pipeline.output.result import sha256_file, write_result

    if setup is not None and setup not in ("eye-in-hand", "eye-to-hand"):
        raise InputError(f"expected --setup eye-in-hand or eye-to-hand, got '{setup}'",
                         field="setup")
    from pipeline.solve.motions import ROBOT_WORLD_METHODS
    from pipeline.solve.axxb import METHODS

    known = tuple(METHODS) + tuple(ROBOT_WORLD_METHODS)
    # The default path is the new mean polished on the pairs, falling back to Kronecker where the
    # closed form cannot determine X; a named method gives exactly that method's answer or exit 3.
    default_path = method is None
    if refine is None:
        refine = default_path
    method = method or "new-mean"
    if method != "all" and method not in known:
        raise InputError(f"expected --method one of {', '.join(known)} or all, got '{method}'",
                         field="method")
    robot = read_poses(robot_poses, "robot", units=units, rotation=rotation, inverted=inverted,
                       time_column=time_column)
    cam_path = camera_poses if camera_poses is not None else robot_poses
    if camera_poses is None and not robot.form["format"].endswith("-pairs"):
        raise InputError("expected --camera-poses (the robot file holds no [robot, camera] pairs)",
                         path=str(robot_poses), field="camera-poses")
    camera = read_poses(cam_path, "camera", units=camera_units, rotation=camera_rotation,
                        inverted=camera_inverted)
    cam_t = times_src = None
    if image_times is not None or image_time_pattern is not None:
        if camera.names is None:
            raise InputError("image times need named camera samples (an 'image' column)",
                             path=str(cam_path), field="image")
    if image_times is not None and Path(image_times).is_dir():
        from pipeline.associate.pairing import image_times_from_exif

        files = {f.stem.lower(): f for f in Path(image_times).iterdir() if f.is_file()}
        missing = [nm for nm in camera.names if nm.lower() not in files]
        if missing:
            raise InputError(f"expected an image for camera sample '{missing[0]}'",
                             path=str(image_times))
        cam_t, times_src = image_times_from_exif([files[nm.lower()] for nm in camera.names])
    elif image_times is not None:
        cam_t, times_src = read_image_times(image_times, camera.names)
    elif image_time_pattern is not None:
        from pipeline.associate.pairing import image_times_from_names

        cam_t, times_src = image_times_from_names(
            camera.names, None if image_time_pattern == "last-number" else image_time_pattern)
    p = pair(robot, camera, pair_by=pair_by, camera_t_s=cam_t, times_source=times_src,
             offset_s=offset_s, max_gap_s=max_gap_s)
    if len(p) < 3:
        raise InputError(f"expected at least 3 robot/camera pairs after pairing, got {len(p)} "
                         f"({p.source})", path=str(cam_path))
    typer.echo(f"read {len(robot)} robot poses ({robot.form['format']}), {len(camera)} camera poses "
               f"({camera.form['format']}); {len(p)} pairs by {p.by} ({p.source})")
    for k, why in list(p.reasons.items())[:5]:
        typer.echo(f"  dropped {k}: {why}")

    explicit = {"units": units, "rotation": rotation, "inverted": inverted,
                "camera_units": camera_units, "camera_rotation": camera_rotation,
                "camera_inverted": camera_inverted, "setup": setup}
    conventions = None
    pair_check = None
    if check:
        from pipeline.associate.pair_check import check_pairing

        try:
            rep = check_series(robot, camera, p, setup=setup, explicit=explicit)
        except InputError:
            # No interpretation fitting may mean broken pairs rather than conventions: the pair
            # check's invariants (rotation angle, screw pitch) ignore direction and setup.
            pc = check_pairing(p.T_base_tcp, p.T_cam_board, on_fail="return")
            if pc.verdict == "wrong":
                check_pairing(p.T_base_tcp, p.T_cam_board, on_fail="raise")
            raise
        for w in rep.warnings:
            _echo_err(f"handeye: {w}")
        typer.echo(rep.describe())
        for note in rep.notes:
            typer.echo(f"  {note}")
        T_base_tcp, T_cam_board, final_setup = rep.T_base_tcp, rep.T_cam_board, rep.setup
        conventions = rep.summary()
        # Shuffled or shifted pairs: SyncError (exit 3) with figures, never a silent solve.
        pc = check_pairing(T_base_tcp, T_cam_board, final_setup, on_fail="raise")
        keep, why = pc.keep_mask()
        pair_check = {"verdict": pc.verdict, "message": pc.message, "figures": pc.figures}
        if pc.verdict == "suspect":
            typer.echo(f"pair check: {pc.message}; dropping them")
            names = p.names or [str(i) for i in p.camera_index]
            for i in np.flatnonzero(~keep):
                p.reasons[names[i]] = why[i]
            T_base_tcp, T_cam_board = T_base_tcp[keep], T_cam_board[keep]
        else:
            typer.echo(f"pair check: {pc.message}")
    else:
        T_base_tcp, T_cam_board = p.T_base_tcp, p.T_cam_board
        final_setup = setup or "eye-in-hand"

    from pipeline.solve.motions import solve_poses

    sol = solve_poses(T_base_tcp, T_cam_board, setup=final_setup, method=method, others=True,
                      refine=refine, fallback="kronecker" if default_path else None)
    fb = sol.diagnostics.get("method_fallback")
    if fb:
        _echo_err(f"handeye: note: {fb['requested']} could not determine X ({fb['reason']}); "
                  f"started from {fb['used']} instead")

    inputs = {"robot_poses": {"path": str(robot_poses), "form": robot.form},
              "camera_poses": {"path": str(cam_path), "form": camera.form}}
    for key, path in (("robot_poses", robot_poses), ("camera_poses", cam_path)):
        if Path(path).is_file():
            inputs[key]["sha256"] = sha256_file(path)
    samples = {"used": int(len(T_base_tcp)), "dropped": [{"sample": str(k), "reason": v}
                                           for k, v in p.reasons.items()]}
    ctx = dict(inputs=inputs, samples=samples, pairing=p.summary(),
               time_offset_s=p.offset_s if p.by == "time" else None)
    if conventions is not None:
        ctx["conventions"] = conventions
        ctx["pair_check"] = pair_check
    written = write_result(output, sol, **ctx)

    X = np.asarray(sol.X, dtype=float)
    refined = "refined" in (sol.answers or {})
    typer.echo(f"{sol.name} ({final_setup}, method {sol.method}"
               f"{', polished on the pose chains' if refined else ''}):")
    with np.printoptions(precision=6, suppress=True):
        for row in X:
            typer.echo("  " + "  ".join(f"{v: .6f}" for v in row))
    t_mm = 1000.0 * X[:3, 3]
    typer.echo(f"  translation_mm = [{t_mm[0]:.2f}, {t_mm[1]:.2f}, {t_mm[2]:.2f}]; "
               f"ur_pose = {se3.ur_pose_string_from_T(X)}")
    rr = np.asarray([] if sol.residual_rot_deg is None else sol.residual_rot_deg, float)
    rt = np.asarray([] if sol.residual_trans_mm is None else sol.residual_trans_mm, float)
    if np.size(rr):
        typer.echo(f"  AX=XB residuals: rotation median {np.median(rr):.3f} deg, translation "
                   f"median {np.median(rt):.2f} mm over {np.size(rr)} motions")
    dists = getattr(sol, "distances", None) or {}
    chosen = "refined" if refined else sol.method
    spread = [(m, d) for m, d in dists.items() if d and "rotation_deg" in d and m != chosen]
    if spread:
        worst_r = max(spread, key=lambda md: md[1]["rotation_deg"])
        worst_t = max(spread, key=lambda md: md[1]["translation_mm"])
        typer.echo(f"  solver spread ({len(spread)} others): up to {worst_r[1]['rotation_deg']:.3f} "
                   f"deg ({worst_r[0]}), {worst_t[1]['translation_mm']:.2f} mm ({worst_t[0]})")
        _warn_if_mean_disagrees(sol, np)
    typer.echo(f"wrote {written}")

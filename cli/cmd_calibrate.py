"""`handeye calibrate` (the whole pipeline, one or many configurations) and `handeye report`.

Options and printing only: the options become config overrides (validated with the config itself,
pipeline.run.config) and the work is pipeline.run.calibration.run_calibration / run.batch.run_batch.
No numpy/cv2 at import time (`handeye --help` stays instant).
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import List, Optional

import typer

from pipeline.bags.paths import bag_path, is_bag
from pipeline.core.errors import InputError

from .app import app
from .options import (BootstrapOpt, FrameBaseOpt, FrameCameraOpt, FrameSourceOpt, FrameToolOpt,
                      InvertedOpt, MethodOpt, OffsetSOpt, PairByOpt, PolishOpt, RotationOpt, SeedOpt,
                      SetupOpt, StrictOpt, UnitsOpt, given)


def _say(msg: str) -> None:
    typer.echo(msg, err=True)


def _resolved(p: Path | None) -> str | None:
    return None if p is None else str(p.resolve())


def _bag_mapping(p: Path, board) -> dict:
    """A bag's config (the board is checked where the bag's images are read: a bag whose camera
    side is a pose topic needs none)."""
    from pipeline.run.config import plain_name

    return {"bag": str(p.resolve()), "board": _resolved(board), "name": plain_name(p.resolve().stem)}


def _images_dir_mapping(p: Path, board: Path, robot_poses: Path) -> dict:
    from pipeline.run.config import plain_name

    return {"images": str(p.resolve()), "board": str(board.resolve()),
            "robot_poses": {"path": str(robot_poses.resolve())}, "name": plain_name(p.resolve().name)}


def _configs_of(inputs: List[Path]) -> list:
    from pipeline.run.config import find_configs, is_config_file

    configs = []
    for p in inputs:
        if p.is_dir():
            configs.extend([p / "config.yaml"] if (p / "config.yaml").is_file() else find_configs(p))
        elif is_config_file(p):
            configs.append(p)
        else:
            raise InputError("expected a calibration config YAML or a folder of them", path=str(p))
    if not configs:
        raise InputError("expected images, a config.yaml, or calibration config files in the "
                         "folder; found none", path=str(inputs[0]))
    return configs


def _single_config(p: Path, board, robot_poses, overrides: dict):
    """The one config `p` names (a config file, a session folder or an images folder), or None
    when `p` is a folder of configs (batch)."""
    from pipeline.run.config import config_from_mapping, load_config
    from pipeline.run.inputs import IMAGE_EXTS

    if not p.exists():
        raise InputError("expected a config YAML, an images folder, a session folder or a folder "
                         "of configs; nothing is there", path=str(p))
    if is_bag(p):
        return config_from_mapping(_bag_mapping(bag_path(p), board), Path.cwd(), overrides=overrides)
    if not p.is_dir() or (p / "config.yaml").is_file():     # a file (a FIFO is refused unread)
        return load_config(p, overrides=overrides)      # a config file or a capture session
    has_images = any(q.suffix.lower() in IMAGE_EXTS for q in p.iterdir() if q.is_file())
    if has_images or robot_poses is not None or board is not None:
        if board is None or robot_poses is None:
            raise InputError("an images folder needs --board BOARD.yaml and --robot-poses FILE",
                             path=str(p))
        return config_from_mapping(_images_dir_mapping(p, board, robot_poses), Path.cwd(),
                                   overrides=overrides)
    return None


@app.command("calibrate")
def calibrate_cmd(
    inputs: List[Path] = typer.Argument(..., metavar="CONFIG.yaml|IMAGES_DIR|SESSION_DIR|BAG|FOLDER...",
                                        help="CONFIG.yaml, IMAGES_DIR, SESSION_DIR (with "
                                        "config.yaml), a ROS bag (.bag file or ROS 2 bag folder), "
                                        "or a folder of configs / several configs (batch)."),
    out: Optional[Path] = typer.Option(None, "-o", "--out", help="Output folder (default "
                                       "./out/<name>; batch: ./out)."),
    board: Optional[Path] = typer.Option(None, "--board", help="Board YAML (needed with IMAGES_DIR; "
                                         "replaces a config's `board`)."),
    robot_poses: Optional[Path] = typer.Option(None, "--robot-poses", help="Robot pose file (needed "
                                               "with IMAGES_DIR; replaces a config's)."),
    camera: Optional[Path] = typer.Option(None, "--camera", help="Camera intrinsics YAML (else "
                                          "estimated from the images)."),
    setup: SetupOpt = None,
    method: MethodOpt = None,
    pair_by: PairByOpt = None,
    offset_s: OffsetSOpt = None,
    units: UnitsOpt = None,
    rotation: RotationOpt = None,
    inverted: InvertedOpt = None,
    bootstrap: BootstrapOpt = None,
    seed: SeedOpt = None,
    strict: StrictOpt = False,
    no_report: bool = typer.Option(False, "--no-report", help="Skip report.html."),
    no_refine: bool = typer.Option(False, "--no-refine", help="Skip the reprojection refinement "
                                   "over X and the board pose (reported beside the answer)."),
    polish: PolishOpt = None,
    progress: Optional[bool] = typer.Option(None, "--progress/--no-progress",
                                            help="Progress bars (default: when stderr is a terminal)."),
    frame_base: FrameBaseOpt = None,
    frame_tool: FrameToolOpt = None,
    frame_camera: FrameCameraOpt = None,
    frame_source: FrameSourceOpt = None,
    image_topic: Optional[str] = typer.Option(None, "--image-topic", help="Bag: the image topic "
                                              "(default: the only one)."),
    robot_frames: Optional[str] = typer.Option(None, "--robot-frames", help="Bag: tf frames "
                                               "BASE:TOOL of the robot pose (default: the only pair "
                                               "the tf tree suggests)."),
    robot_pose_topic: Optional[str] = typer.Option(None, "--robot-pose-topic", help="Bag: a "
                                                   "PoseStamped/TransformStamped topic of T_base_tcp "
                                                   "instead of tf."),
    camera_pose_topic: Optional[str] = typer.Option(None, "--camera-pose-topic", help="Bag: a "
                                                    "PoseStamped/TransformStamped topic of "
                                                    "T_cam_board instead of the images."),
    camera_info: Optional[bool] = typer.Option(None, "--camera-info/--no-camera-info",
                                               help="Bag: take the intrinsics from the bag's "
                                               "camera_info (default), or estimate them."),
    jobs: Optional[int] = typer.Option(None, "--jobs", "-j", min=1, help="Batch: configs run at "
                                       "once, each in its own process (default: the cores)."),
    shard: Optional[str] = typer.Option(None, "--shard", metavar="K/N", help="Batch: run only "
                                        "the K-th of N shares of the configs (a CI matrix job); "
                                        "`handeye summary` merges the shards' summaries."),
):
    """Run the whole pipeline: detect -> intrinsics -> board poses -> pair -> solve -> result+report."""
    from pipeline.run.calibration import Outputs, run_calibration

    from .summary import print_run

    if progress is None:
        progress = sys.stderr.isatty()
    overrides = {
        "setup": setup, "method": method, "pair_by": pair_by, "camera": _resolved(camera),
        "board": _resolved(board), "bootstrap": given(count=bootstrap, seed=seed),
        "refine": False if no_refine else None, "polish": polish, "offset_s": offset_s,
        "robot_poses": given(units=units, rotation=rotation, inverted=inverted,
                             path=_resolved(robot_poses)),
        "frames": given(base=frame_base, tool=frame_tool, camera=frame_camera,
                        source=frame_source),
        "image_topic": image_topic, "robot_frames": robot_frames,
        "robot_pose_topic": robot_pose_topic, "camera_pose_topic": camera_pose_topic,
        "use_camera_info": camera_info}
    from pipeline.run.batch import default_jobs, parse_shard

    shard_kn = parse_shard(shard) if shard is not None else None
    single = _single_config(inputs[0], board, robot_poses, overrides) if len(inputs) == 1 else None
    if single is not None and shard_kn is not None:
        raise InputError("--shard splits a batch (a folder of configs, or several); this is one "
                         "calibration", field="--shard")
    if single is not None:
        out_dir = out if out is not None else Path.cwd() / "out" / single.name
        return print_run(run_calibration(single, Outputs.folder(out_dir, report=not no_report),
                                         progress=progress, echo=_say if progress else None),
                         strict)
    return _batch(_configs_of(inputs), out if out is not None else Path.cwd() / "out", overrides,
                  progress, not no_report, jobs if jobs is not None else default_jobs(), shard_kn)


def _batch(configs, out_dir: Path, overrides: dict, progress: bool, report: bool, jobs: int = 1,
           shard=None) -> int:
    from pipeline.run.batch import run_batch, share_of
    from pipeline.run.cache import Progress

    from .summary import batch_text, failed_line

    # One job: each config draws its stages' bars, and a failure is said as it happens.  More:
    # workers draw nothing (their bars would tear one another), this process draws one bar over
    # the configs and says each failure above it as its row comes in.
    with Progress(progress) as bars:
        tick = bars.task("configs", len(share_of(configs, shard))) if jobs > 1 else (lambda: None)

        def on_row(row, done, total):
            if not row.passed:
                bars.say(failed_line(row))
            tick()

        rows = run_batch(configs, out_dir, progress=progress and jobs == 1, overrides=overrides,
                         report=report, jobs=jobs, shard=shard, on_row=on_row)
    typer.echo(batch_text(rows, out_dir))
    n_bad = sum(not r.passed for r in rows)
    return 3 if n_bad else 0


@app.command("report")
def report_cmd(
    result: Path = typer.Argument(..., help="A handeye.yaml result file."),
    out: Optional[Path] = typer.Option(None, "-o", "--out", help="HTML file (default report.html "
                                       "beside the result)."),
):
    """Rebuild report.html from a result file alone."""
    from pipeline.output.report import write_report

    path = write_report(result, out)
    typer.echo(str(path))
    return 0

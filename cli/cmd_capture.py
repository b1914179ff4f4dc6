"""`handeye capture`: live recording from a UR robot (RTDE) and a camera into a session folder.
Heavy imports (numpy, cv2, ur_rtde) happen inside the command only."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Optional

import typer

from .app import app
from .options import WrittenSetupOpt


@app.command("capture")
def capture(
    robot: str = typer.Option(..., "--robot", help="controller address (RTDE port 30004)"),
    camera: Optional[str] = typer.Option(
        None, "--camera",
        help="device index, stream URL, video file, image-sequence pattern (img_%03d.png), or a folder "
             "another program writes images into; omit to record the robot only"),
    out: Path = typer.Option(..., "-o", "--out", help="session folder"),
    trigger: str = typer.Option("still", "--trigger", help="still | interval | key (Enter)"),
    interval_s: float = typer.Option(1.0, "--interval-s", help="seconds between frames (interval)"),
    still_s: float = typer.Option(1.0, "--still-s", help="rest time before a frame (still)"),
    duration_s: Optional[float] = typer.Option(None, "--duration-s", help="stop after this long"),
    board: Optional[Path] = typer.Option(None, "--board", help="board YAML, copied into the session"),
    intrinsics: Optional[Path] = typer.Option(
        None, "--intrinsics", help="camera intrinsics (OpenCV or ROS YAML), copied into the session"),
    resume: bool = typer.Option(False, "--resume", help="append to an existing session"),
    setup: WrittenSetupOpt = "eye-in-hand",
    method: Optional[str] = typer.Option(
        None, "--method", help="solver written into the session config; default: none named, so "
                               "calibrate takes its default solver path"),
    frequency: float = typer.Option(-1.0, "--frequency", help="RTDE rate, Hz (-1: controller default)"),
    connect_timeout_s: float = typer.Option(5.0, "--connect-timeout-s"),
    link_timeout_s: Optional[float] = typer.Option(
        None, "--link-timeout-s", help="end the capture once the robot link has been down this long "
                                       "(default: reconnect until stopped)"),
    quiet: bool = typer.Option(False, "--quiet", help="no live status line"),
    plan: bool = typer.Option(False, "--plan", help="plan the poses from the data and drive the arm "
                                                    "there (URScript on port 30002; docs/capture.md)"),
    plan_only: bool = typer.Option(False, "--plan-only",
                                   help="write the planned poses (poses.csv, plan.script) without moving"),
    poses: int = typer.Option(20, "--poses", min=1, help="at most this many views (--plan)"),
    max_speed: float = typer.Option(0.1, "--max-speed", help="TCP speed cap, m/s (at most 0.5)"),
    max_rot_speed: float = typer.Option(0.3, "--max-rot-speed", help="TCP rotation speed cap, rad/s"),
    max_accel: float = typer.Option(0.3, "--max-accel", help="TCP acceleration cap, m/s^2"),
    max_tilt_deg: float = typer.Option(35.0, "--max-tilt-deg",
                                       help="largest turn of the tool from the start orientation"),
    workspace: Optional[Path] = typer.Option(
        None, "--workspace", help="YAML box the TCP must stay in: min: [x, y, z], max: [x, y, z] "
                                  "(metres, robot base frame); required with --plan / --plan-only"),
    arm: str = typer.Option("ur5e", "--arm", help="UR model for the reach check: ur3e, ur5, ur5e, "
                                                  "ur10e, ur16e"),
    auto: bool = typer.Option(False, "--auto/--confirm",
                              help="--confirm (default): show each move and wait for Enter; --auto: "
                                   "move without asking"),
    start_pose: Optional[str] = typer.Option(
        None, "--start-pose", help="--plan-only: the current TCP pose x,y,z,rx,ry,rz (m, rotation "
                                   "vector); default: read over RTDE"),
    distance_m: float = typer.Option(0.35, "--distance-m", min=0.05,
                                     help="--plan-only: camera-to-board distance to plan for"),
):
    """Record robot poses (every controller sample) and camera frames; Ctrl-C ends it cleanly.
    The folder then runs with `handeye calibrate SESSION_DIR`. With --plan, handeye chooses the
    poses and moves the arm (docs/capture.md); with --plan-only it writes them for the pendant."""
    if plan or plan_only:
        return _planned(robot, camera, out, board, intrinsics, resume, setup, method, poses, max_speed,
                        max_rot_speed, max_accel, max_tilt_deg, workspace, arm, auto, plan_only,
                        start_pose, distance_m, still_s, connect_timeout_s, quiet)
    from pipeline.capture.recorder import run_capture
    from pipeline.capture.status import format_status

    tty = sys.stderr.isatty()

    def status(s):
        line = format_status(s)
        if tty:
            sys.stderr.write("\r" + line[:200] + "\033[K")
        else:
            sys.stderr.write(line + "\n")
        sys.stderr.flush()

    summary = run_capture(robot, camera, out, trigger=trigger, interval_s=interval_s, still_s=still_s,
                          duration_s=duration_s, board=board, intrinsics=intrinsics, resume=resume,
                          setup=setup, method=method, frequency=frequency,
                          connect_timeout_s=connect_timeout_s, link_timeout_s=link_timeout_s,
                          on_status=None if quiet else status, status_every_s=0.5 if tty else 5.0)
    if not quiet and tty:
        sys.stderr.write("\n")
    typer.echo(summary_line(summary))
    if not (out / "board.yaml").is_file():
        typer.echo("handeye: note: no --board given; add `board:` to the session's config.yaml "
                   "before `handeye calibrate`", err=True)
    return 0


def summary_line(s) -> str:
    """What a capture wrote, as one line: the rows against the controller ticks of the window
    (the requested duration when that ended it), the gaps (the largest first), how it ended."""
    share = "n/a" if s.expected_ticks <= 0 else f"{s.fraction_present * 100:.1f} %"
    if s.requested_s is not None and s.ended_by == "duration":
        window = f"{s.requested_s:g} s requested"
    else:
        window = f"{s.duration_s:.2f} s recorded" + (
            "" if s.requested_s is None else f" of the {s.requested_s:g} s requested")
    gaps = sorted(s.gaps, key=lambda g: -g.gap_s)
    text = ", ".join(f"{g.kind} {g.gap_s:.2f}s" for g in gaps[:5]) or "none"
    if len(gaps) > 5:
        text += f" and {len(gaps) - 5} more ({sum(g.gap_s for g in gaps):.2f}s in all)"
    return (f"session {s.session}: {s.samples} samples written, covering {s.span_s:.2f} s of controller "
            f"time at {s.rate_hz:.0f} Hz ({share} of the {s.expected_ticks} controller ticks in the "
            f"{window}), {s.frames} frames, {s.segments} segment(s), gaps: {text}, safety stops: "
            f"{s.safety_stops}; ended by {s.ended_by}")


def _limits(workspace, arm, max_speed, max_rot_speed, max_accel, max_tilt_deg):
    from pipeline.capture.kinematics import ARMS
    from pipeline.capture.planner import Limits, Workspace
    from pipeline.core.errors import InputError
    if workspace is None:
        raise InputError("--plan and --plan-only need --workspace BOX.yaml (min: [x, y, z], max: "
                         "[x, y, z], metres): no pose outside it is ever sent", field="--workspace")
    if arm not in ARMS:
        raise InputError(f"unknown arm {arm!r}; one of {', '.join(ARMS)}", field="--arm")
    return Limits(Workspace.load(workspace), ARMS[arm], max_speed, max_rot_speed, max_accel,
                  max_tilt_deg=max_tilt_deg)


def _read_start_pose(robot: str, start_pose):
    from pipeline.core import se3
    if start_pose is not None:
        return se3.T_from_ur_pose_string(start_pose, field="--start-pose")
    from pipeline.capture.motion.drive import read_tcp_pose
    return read_tcp_pose(robot)


def _planned(robot, camera, out, board, intrinsics, resume, setup, method, poses, max_speed,
             max_rot_speed, max_accel, max_tilt_deg, workspace, arm, auto, plan_only, start_pose,
             distance_m, still_s, connect_timeout_s, quiet):
    limits = _limits(workspace, arm, max_speed, max_rot_speed, max_accel, max_tilt_deg)
    if plan_only:
        from pipeline.capture.motion.drive import pendant_program
        from pipeline.capture.planner import blind_plan
        from pipeline.core import se3
        from pipeline.core.fileio import write_text_atomic
        T0 = _read_start_pose(robot, start_pose)
        kept, refused = blind_plan(T0, setup, limits, distance_m, poses)
        out.mkdir(parents=True, exist_ok=True)
        # ur_rtde's recording columns: the format itself says metres and rotation vector.
        head = ",".join(f"actual_TCP_pose_{i}" for i in range(6)) + "\n"
        rows = "".join(",".join(f"{v:.9f}" for v in se3.ur_pose_from_T(T)) + "\n" for T in kept)
        write_text_atomic(out / "poses.csv", head + rows)
        write_text_atomic(out / "plan.script", pendant_program(kept, limits, T0))
        note = ", ".join(f"{k}: {v}" for k, v in sorted(refused.items())) or "none"
        typer.echo(f"planned {len(kept)} poses -> {out / 'poses.csv'} and {out / 'plan.script'} "
                   f"(refused: {note}); nothing was moved")
        return 0
    from pipeline.capture.guided import run_guided
    from pipeline.run.guided import session_verdict

    def confirm(text: str) -> bool:
        try:
            reply = input(f"{text}\n  Enter: move, q: stop > ")
        except EOFError:            # no terminal to answer (closed stdin): nothing moves
            return False
        return reply.strip().lower() not in ("q", "n", "no", "quit")

    say = (lambda s: None) if quiet else (lambda s: typer.echo(s, err=True))
    s = run_guided(robot, camera, out, board=board, intrinsics=intrinsics, limits=limits, setup=setup,
                   max_poses=poses, auto=auto, confirm=confirm, verdict=session_verdict, resume=resume,
                   still_s=still_s, connect_timeout_s=connect_timeout_s, say=say, method=method)
    typer.echo(f"session {s.session}: {s.samples} views used, {s.frames} frames and {s.moves} moves "
               f"this run; ended by {s.ended_by}: {s.why}")
    return 0 if s.ended_by in ("verdict-good", "poses", "plan-exhausted", "declined") else 1

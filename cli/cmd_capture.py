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
):
    """Record robot poses (every controller sample) and camera frames; Ctrl-C ends it cleanly.
    The folder then runs with `handeye calibrate SESSION_DIR`."""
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

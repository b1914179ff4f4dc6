"""`handeye bag BAG`: what a ROS bag holds -- topics, message counts, rates and the tf frame tree --
so that a user can pick `--image-topic` and `--robot-frames` (pipeline.bags.reader.summarize).

Options and printing only; no numpy/cv2/rosbags at import time (`handeye --help` stays instant).
"""

from __future__ import annotations

import sys
from pathlib import Path

import typer

from .app import app


@app.command("bag")
def bag_cmd(
    bag: Path = typer.Argument(..., help="A ROS 1 .bag file or a ROS 2 bag folder (sqlite3 or mcap)."),
):
    """Topics, counts, rates and the tf tree of a ROS bag, and the choices `handeye calibrate BAG`
    would make from them."""
    from pipeline.bags.reader import IMAGE_TYPES, POSE_TYPES, summarize

    s = summarize(bag)
    typer.echo(s.text())
    images = [t.name for t in s.topics if t.msgtype in IMAGE_TYPES]
    poses = [t.name for t in s.topics if t.msgtype in POSE_TYPES]
    robots = [f"{b}:{t}" for b, t in s.tf.robot_candidates()] + poses
    typer.echo("")
    typer.echo(f"image topics (--image-topic): {', '.join(images) or 'none'}")
    typer.echo(f"robot pose candidates (--robot-frames BASE:TOOL / --robot-pose-topic): "
               f"{', '.join(robots) or 'none'}")
    # A pose topic serves the camera side only where there are no photos, or where it is named.
    typer.echo(f"camera pose candidates (--camera-pose-topic, the board in the camera): "
               f"{', '.join(poses) or 'none'}")
    sys.stdout.flush()
    return 0

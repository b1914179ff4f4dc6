"""`handeye poses FILE`: what a pose file holds as this tool reads it (form, count, assumptions).

The formats and options are described in docs/pose-formats.md; fixtures/poses/ holds an example of
each, and fixtures/bad/poses.yaml the one-line error each malformed file gives (exit 2)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from .app import app


@app.command("poses")
def poses(
    file: Path = typer.Argument(..., help="Pose file or folder of one-pose files."),
    kind: str = typer.Option("robot", "--kind", help="robot (T_base_tcp) or camera (T_cam_board)."),
    units: Optional[str] = typer.Option(None, "--units", help="m or mm (default: from magnitudes)."),
    rotation: Optional[str] = typer.Option(
        None, "--rotation", help="rotvec | quat-xyzw | quat-wxyz | euler-<order>-deg|rad | matrix."),
    inverted: Optional[bool] = typer.Option(
        None, "--inverted/--not-inverted", help="The file holds T_tcp_base (robot) / T_board_cam."),
    time_column: Optional[str] = typer.Option(None, "--time-column", help="e.g. host_time."),
    show: int = typer.Option(1, "--show", help="How many poses to print (UR form, metres)."),
    as_json: bool = typer.Option(False, "--json", help="Print the form as JSON instead."),
) -> None:
    """Read a pose file and say what was read: format, count, units, rotation form, direction,
    times, names, and what was assumed."""
    import numpy as np

    from pipeline.core import se3
    from pipeline.poses.readers import describe, read_poses

    s = read_poses(file, kind=kind, units=units, rotation=rotation, inverted=inverted,
                   time_column=time_column)
    if as_json:
        from pipeline.core.fileio import plain

        typer.echo(json.dumps({"source": s.source, "kind": s.kind, "form": plain(s.form.as_dict())},
                              indent=2))
        return
    typer.echo(describe(s))
    with np.printoptions(precision=6, suppress=True):
        for i in range(min(max(show, 0), len(s))):
            label = s.names[i] if s.names else str(i)
            typer.echo(f"  {s.name}[{label}] = {se3.ur_pose_string_from_T(getattr(s, s.name)[i])}")

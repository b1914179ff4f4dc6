"""The Typer application objects. Kept free of heavy imports so `handeye --help` is instant:
command modules import numpy, OpenCV and ur_rtde inside the command bodies only."""

from typing import Annotated, Optional

import typer

app = typer.Typer(
    name="handeye",
    help="Hand-eye calibration: board photos + robot poses -> T_tcp_cam (eye-in-hand) or "
         "T_base_cam (eye-to-hand), with a result file and a report that says how far to trust it.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,  # plain click help: rich's help formatter costs ~0.2 s of imports
)

bench_app = typer.Typer(help="Benchmarks: print tables, write CSV and PNG plots.", no_args_is_help=True,
                        rich_markup_mode=None)
app.add_typer(bench_app, name="bench")


# The frame names of the integrator outputs, shared by `calibrate` and `solve` (config `frames`).
FrameBase = Annotated[Optional[str], typer.Option(
    "--frame-base", help="Robot base frame name in the ROS/MoveIt outputs (default base_link).")]
FrameTool = Annotated[Optional[str], typer.Option(
    "--frame-tool", help="Robot tool frame name (default tool0).")]
FrameCamera = Annotated[Optional[str], typer.Option(
    "--frame-camera", help="Camera optical frame name (default camera_color_optical_frame).")]


def frames_option(base, tool, camera) -> dict | None:
    """The --frame-* options as the `frames` override (None: none given)."""
    d = {k: v for k, v in (("base", base), ("tool", tool), ("camera", camera)) if v is not None}
    return d or None

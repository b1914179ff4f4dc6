"""`handeye intrinsics` and `handeye simulate` (registered on `cli.app.app` at import).

Heavy modules (numpy, cv2, the pipeline) are imported inside the commands so `--help` stays instant.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from pipeline.core.errors import InputError

from .app import app
from .options import BoardOpt, NoCacheOpt, WorkersOpt, WrittenSetupOpt


@app.command("intrinsics")
def intrinsics_cmd(
    images_dir: Annotated[Path, typer.Argument(help="Folder of board photos from one camera.")],
    board: BoardOpt,
    output: Path = typer.Option(..., "-o", "--output", help="Camera YAML to write."),
    model: str = typer.Option("radtan5", "--model", help="radtan5 | rational | fisheye."),
    fix_aspect: bool = typer.Option(False, "--fix-aspect", help="Keep fx/fy = 1."),
    zero_tangential: bool = typer.Option(False, "--zero-tangential", help="Fix p1 = p2 = 0."),
    reject_sigma: float = typer.Option(3.0, "--reject-sigma",
                                       help="Outlier views: RMS above median + this many robust sigmas "
                                            "(0 disables)."),
    form: str = typer.Option("opencv", "--form", help="Output form: opencv (FileStorage YAML) | ros."),
    workers: WorkersOpt = None,
    no_cache: NoCacheOpt = False,
) -> int:
    """Estimate the camera intrinsics from board photos; per-view RMS, rejected views, coverage."""
    from pipeline.images.board import load_board
    from pipeline.images.camera import MODELS, write_camera
    from pipeline.images.detect_folder import detect_folder
    from pipeline.images.imagefile import list_images
    from pipeline.images.intrinsics import calibrate_intrinsics
    from pipeline.run.cache import Progress

    if model not in MODELS:
        raise InputError(f"expected one of {', '.join(MODELS)}, got {model!r}", field="--model")
    if form not in ("opencv", "ros"):
        raise InputError(f"expected opencv or ros, got {form!r}", field="--form")
    spec = load_board(board)
    with Progress(True) as bars:
        dets = detect_folder(images_dir, spec, workers=workers, cache_dir=False if no_cache else None,
                             on_image=bars.task("detecting", len(list_images(images_dir)[0])))
    res = calibrate_intrinsics(dets, model=model, fix_aspect=fix_aspect,
                               zero_tangential=zero_tangential,
                               reject_sigma=reject_sigma if reject_sigma > 0 else None)
    cam = res.camera
    write_camera(output, cam, form=form)
    std = res.std
    def pm(k):
        return f" +- {std[k]:.2f}" if k in std else ""
    print(f"{len(res.per_view_rms_px)} views used, {len(res.rejected)} left out; "
          f"RMS {cam.rms_px:.3f} px; corner coverage {100 * res.coverage:.0f} % of a "
          f"{res.coverage_grid[0]}x{res.coverage_grid[1]} grid")
    print(f"fx {cam.fx:.2f}{pm('fx')}  fy {cam.fy:.2f}{pm('fy')}  cx {cam.cx:.2f}{pm('cx')}  "
          f"cy {cam.cy:.2f}{pm('cy')}  ({cam.width}x{cam.height}, {cam.model})")
    print("dist " + " ".join(f"{v:.5g}" for v in cam.dist))
    worst = sorted(res.per_view_rms_px.items(), key=lambda kv: -kv[1])[:3]
    print("worst views: " + ", ".join(f"{k} {v:.3f} px" for k, v in worst))
    for name, reason in sorted(res.rejected.items()):
        print(f"  left out {name}: {reason}")
    if res.coverage < 0.3:
        print("warning: corners cover less than 30 % of the image; distortion is poorly constrained "
              "near the edges (move the board into the corners)")
    print(f"wrote {output}")
    return 0


@app.command("simulate")
def simulate_cmd(
    output: Path = typer.Option(..., "-o", "--output", help="Folder to write the data set into."),
    seed: int = typer.Option(0, "--seed", help="Random seed (same seed, same files)."),
    render: bool = typer.Option(False, "--render/--no-render", help="Render the board photos too."),
    setup: WrittenSetupOpt = "eye-in-hand",
    n: int = typer.Option(20, "--n", help="Number of views."),
    board: Optional[Path] = typer.Option(None, "--board", "-b", help="Board YAML (default: ChArUco "
                                                                     "8x6, 30/22 mm, DICT_5X5_100)."),
    camera: Optional[Path] = typer.Option(None, "--camera", help="Camera YAML (default: 960x600)."),
    robot_noise_deg: float = typer.Option(0.0, "--robot-noise-deg", help="Robot pose noise, deg per axis."),
    robot_noise_mm: float = typer.Option(0.0, "--robot-noise-mm", help="Robot pose noise, mm per axis."),
    camera_noise_deg: float = typer.Option(0.0, "--camera-noise-deg",
                                           help="Camera pose noise (without --render), deg per axis."),
    camera_noise_mm: float = typer.Option(0.0, "--camera-noise-mm",
                                          help="Camera pose noise (without --render), mm per axis."),
    estimate_camera: bool = typer.Option(False, "--estimate-camera",
                                         help="Leave camera.yaml out of config.yaml (intrinsics estimated)."),
    size: str = typer.Option("960x600", "--size", help="Image size WxH of the default camera."),
    image_format: str = typer.Option("png", "--format", help="png | jpg (quality 95, ~4x smaller)."),
) -> int:
    """Write a synthetic hand-eye data set with ground truth (poses; photos with --render)."""
    from pipeline.core.setup import Setup
    from pipeline.images.camera import read_camera
    from pipeline.sim.simulate import default_camera, simulate_dataset

    setup = Setup.parse(setup, field="--setup")
    if n < 3:
        raise InputError(f"expected at least 3 views, got {n}", field="--n")
    if min(robot_noise_deg, robot_noise_mm, camera_noise_deg, camera_noise_mm) < 0:
        raise InputError("noise levels must be >= 0", field="--robot-noise-deg")
    if image_format not in ("png", "jpg"):
        raise InputError(f"expected png or jpg, got {image_format!r}", field="--format")
    try:
        w, h = (int(v) for v in size.lower().split("x"))
        if not (64 <= w <= 8192 and 64 <= h <= 8192):
            raise ValueError
    except ValueError:
        raise InputError(f"expected WIDTHxHEIGHT such as 960x600 (64..8192), got {size!r}",
                         field="--size") from None
    cam = default_camera(w, h)
    if camera is not None:
        cam = read_camera(camera)
        if cam.image_size is None:
            raise InputError("the camera file gives no image size (image_width, image_height)",
                             path=str(camera))
    progress = None
    if render:
        def progress(i, total):
            print(f"\rrendered {i}/{total}", end="" if i < total else "\n", flush=True)
    ds = simulate_dataset(output, seed=seed, setup=setup, n=n, render=render,
                          board=board, camera=cam,
                          robot_noise=(robot_noise_deg, robot_noise_mm),
                          camera_noise=(camera_noise_deg, camera_noise_mm),
                          config_camera=not estimate_camera, image_format=image_format,
                          progress=progress)
    t = ds.truth
    print(f"wrote {output}: {n} views, {setup}, seed {seed}; files: "
          + ", ".join(sorted(p.name for p in ds.files.values())))
    print(f"true {t.name} translation (m): " + " ".join(f"{v:.4f}" for v in t.X[:3, 3]))
    return 0

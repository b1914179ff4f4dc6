"""`handeye calibrate` (the whole pipeline, one or many configurations) and `handeye report`.

Wiring and formatting only: the work is pipeline.calibrate.run_calibration / run_batch and
pipeline.report.write_report.  No numpy/cv2 at import time (`handeye --help` stays instant).
"""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from .app import app


def _say(msg: str) -> None:
    typer.echo(msg, err=True)


@app.command("calibrate")
def calibrate_cmd(
    inputs: List[Path] = typer.Argument(..., metavar="CONFIG.yaml|IMAGES_DIR|SESSION_DIR|FOLDER...",
                                        help="CONFIG.yaml, IMAGES_DIR, SESSION_DIR (with "
                                        "config.yaml), or a folder of configs / several configs "
                                        "(batch)."),
    out: Optional[Path] = typer.Option(None, "-o", "--out", help="Output folder (default "
                                       "./out/<name>; batch: ./out)."),
    board: Optional[Path] = typer.Option(None, "--board", help="Board YAML (with IMAGES_DIR)."),
    robot_poses: Optional[Path] = typer.Option(None, "--robot-poses", help="Robot pose file."),
    camera: Optional[Path] = typer.Option(None, "--camera", help="Camera intrinsics YAML (else "
                                          "estimated from the images)."),
    setup: Optional[str] = typer.Option(None, "--setup", help="eye-in-hand | eye-to-hand."),
    method: Optional[str] = typer.Option(None, "--method", help="Solver name, or 'all'."),
    pair_by: Optional[str] = typer.Option(None, "--pair-by", help="index | name | time."),
    units: Optional[str] = typer.Option(None, "--units", help="Robot file units m | mm."),
    rotation: Optional[str] = typer.Option(None, "--rotation", help="Robot file rotation form."),
    inverted: Optional[bool] = typer.Option(None, "--inverted/--not-inverted",
                                            help="The robot file holds T_tcp_base."),
    bootstrap: Optional[int] = typer.Option(None, "--bootstrap", help="Bootstrap re-solves "
                                            "(default 200; 0 = none)."),
    seed: Optional[int] = typer.Option(None, "--seed", help="Bootstrap seed."),
    strict: bool = typer.Option(False, "--strict", help="Exit 3 when the verdict is unreliable "
                                "(always so in batch mode)."),
    no_report: bool = typer.Option(False, "--no-report", help="Skip report.html."),
    no_refine: bool = typer.Option(False, "--no-refine", help="Skip the final reprojection "
                                   "refinement over X and the board pose."),
    progress: Optional[bool] = typer.Option(None, "--progress/--no-progress",
                                            help="Progress bars (default: when stderr is a terminal)."),
):
    """Run the whole pipeline: detect -> intrinsics -> board poses -> pair -> solve -> result+report."""
    import sys
    from dataclasses import replace

    from pipeline.run.calibrate import (config_from_mapping, find_configs, has_images, is_config_file,
                                    load_config, run_batch, run_calibration, summary_text)
    from pipeline.core.errors import InputError

    if progress is None:
        progress = sys.stderr.isatty()
    overrides = {k: v for k, v in (("setup", setup), ("method", method), ("pair_by", pair_by))
                 if v is not None}

    def apply(cfg):
        kw = dict(overrides)
        if bootstrap is not None:
            kw["bootstrap_count"] = int(bootstrap)
        if seed is not None:
            kw["seed"] = int(seed)
        if camera is not None:
            kw["camera"] = camera.resolve()
        if no_refine:
            kw["refine"] = False
        return replace(cfg, **kw) if kw else cfg

    configs: list[Path] = []
    single = None
    if len(inputs) > 1:
        for p in inputs:
            if p.is_dir():
                found = find_configs(p) if not (p / "config.yaml").exists() else [p / "config.yaml"]
                configs.extend(found)
            elif is_config_file(p):
                configs.append(p)
            else:
                raise InputError("expected a calibration config YAML or a folder of them", path=str(p))
    else:
        p = inputs[0]
        if not p.exists():
            raise InputError("expected a config YAML, an images folder, a session folder or a "
                             "folder of configs; nothing is there", path=str(p))
        if p.is_file():
            single = apply(load_config(p))
        elif (p / "config.yaml").is_file() and robot_poses is None:
            single = apply(load_config(p))                       # a capture session
        elif has_images(p) or robot_poses is not None or board is not None:
            if board is None or robot_poses is None:
                raise InputError("an images folder needs --board BOARD.yaml and --robot-poses FILE",
                                 path=str(p))
            data = {"setup": setup or "eye-in-hand", "images": str(p.resolve()),
                    "board": str(board.resolve()),
                    "robot_poses": {"path": str(robot_poses.resolve()), "units": units,
                                    "rotation": rotation, "inverted": inverted},
                    "method": method or "new-mean", "pair_by": pair_by, "name": p.resolve().name}
            if camera is not None:
                data["camera"] = str(camera.resolve())
            single = apply(config_from_mapping(data, Path.cwd()))
        else:
            configs = find_configs(p)
            if not configs:
                raise InputError("expected images, a config.yaml, or calibration config files in "
                                 "the folder; found none", path=str(p))

    if single is not None:
        out_dir = out if out is not None else Path.cwd() / "out" / single.name
        run = run_calibration(single, out_dir, progress=progress, echo=_say if progress else None,
                              report=not no_report)
        typer.echo(summary_text(run))
        if strict and run.verdict.get("level") == "unreliable":
            return 3
        return 0

    out_dir = out if out is not None else Path.cwd() / "out"
    if overrides or bootstrap is not None or seed is not None or camera is not None:
        _say("handeye: note: --setup/--method/--pair-by/--camera/--bootstrap/--seed apply to "
             "single runs only; batch uses each config as written")
    rows = run_batch(configs, out_dir, progress=progress, echo=None)
    w = max([len(r.name) for r in rows] + [4])
    typer.echo(f"{'name':<{w}}  {'verdict':<10}  {'rot_deg':>8}  {'trans_mm':>9}  {'samples':>7}  "
               f"{'vs truth':>16}  note")
    for r in rows:
        truth = (f"{r.gt_rotation_deg:.3f}d {r.gt_translation_mm:.2f}mm"
                 if r.gt_rotation_deg is not None else "")
        rot = f"{r.rotation_deg:.3g}" if r.rotation_deg is not None else "-"
        tr = f"{r.translation_mm:.3g}" if r.translation_mm is not None else "-"
        typer.echo(f"{r.name:<{w}}  {r.status:<10}  {rot:>8}  {tr:>9}  {str(r.samples_used or '-'):>7}  "
                   f"{truth:>16}  {r.error or ''}")
    n_bad = sum(r.status not in ("good", "usable") for r in rows)
    typer.echo(f"{len(rows)} calibrations, {len(rows) - n_bad} passed, {n_bad} failed; summary: "
               f"{out_dir / 'summary.json'}, {out_dir / 'summary.csv'}")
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

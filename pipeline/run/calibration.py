"""The spine: one calibration, stage after stage, the same for every command.

    read robot poses --+
                       +--> pair, conventions & setup, clock offset, filters   (run.pairs)
    camera side -------+      --> solve --> assess --> result --> report
    (images: detect -> intrinsics -> board poses; or a camera pose file)      (run.inputs)

`handeye calibrate` (config file, images folder, capture session, batch) and `handeye solve`
(pose pairs only) differ only in which inputs they give and where the outputs go: a work folder
keeps every stage's product and lets a rerun reuse what still holds (run.cache), `handeye solve`
writes its result file alone.  Frames and units: docs/conventions.md; the result: docs/result.md.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from pipeline.run.cache import Product, Progress, StageRunner, yaml_product
from pipeline.run.config import CalibrationConfig
from pipeline.run.inputs import read_camera_side, read_robot
from pipeline.run.pairs import Association, associate

# Used where the default solver (the new mean) cannot determine X but the motions do.
FALLBACK_METHOD = "kronecker"


@dataclass(frozen=True)
class Outputs:
    """Where a run writes: the result file, the work folder of stage products (None: none kept),
    and the report (None: no report)."""

    result: Path
    work_dir: Path | None = None
    report: Path | None = None

    @classmethod
    def folder(cls, out_dir: str | os.PathLike, report: bool = True) -> "Outputs":
        d = Path(out_dir).resolve()
        return cls(d / "handeye.yaml", d, d / "report.html" if report else None)


@dataclass
class CalibrationRun:
    """What one run produced: the result document as written, and how each stage went."""

    config: CalibrationConfig
    outputs: Outputs
    result: dict
    association: Association
    stages: dict = field(default_factory=dict)      # stage -> "computed" | "reused"
    seconds: float = 0.0

    @property
    def result_path(self) -> Path:
        return self.outputs.result

    @property
    def report_path(self) -> Path | None:
        return self.outputs.report

    @property
    def out_dir(self) -> Path | None:
        return self.outputs.work_dir

    @property
    def verdict(self) -> dict:
        return self.result.get("verdict") or {}

    @property
    def ground_truth_error(self) -> dict | None:
        return self.result.get("ground_truth")


def association_key(cfg: CalibrationConfig) -> tuple:
    """Every option the association stages read."""
    return (None if cfg.setup is None else cfg.setup.value, cfg.pair_by, cfg.offset_s, cfg.max_gap_s,
            cfg.check_conventions, cfg.pair_check, cfg.dedup, cfg.robot_poses.read_options(),
            None if cfg.camera_poses is None else cfg.camera_poses.read_options(),
            cfg.camera_scale)


def solve_samples(cfg: CalibrationConfig, assoc: Association):
    """The solve stage: every solver on the used samples; the answer is the named method's, or on
    the default path the new mean polished on the pose chains, starting from Kronecker where the
    new mean cannot determine X (the result says so)."""
    from pipeline.solve.motions import solve_poses

    s = assoc.samples

    def solve(P, C):
        return solve_poses(P, C, setup=assoc.setup.value, method=cfg.solve_method,
                           others=True, refine=cfg.polish_closed_form,
                           fallback=FALLBACK_METHOD if cfg.default_method_path else None)

    if cfg.default_method_path:
        # The robust solve: a consensus over samples first, gross outliers dropped (solve.robust).
        from pipeline.solve.robust import solve_with_consensus
        return solve_with_consensus(s.T_base_tcp, s.T_cam_board, assoc.setup.value, solve)
    return solve(s.T_base_tcp, s.T_cam_board)


def _without_outliers(assoc: Association, sol) -> Association:
    """The association with the robust solve's gross outliers dropped (their Reasons kept)."""
    from dataclasses import replace

    from pipeline.solve.robust import drop_outliers

    samples = drop_outliers(assoc.samples, sol)
    return assoc if samples is assoc.samples else replace(assoc, samples=samples)


def _result_product(path: Path) -> Product:
    from pipeline.output.result import read_result

    def save(doc, folder):
        return [os.path.relpath(path, folder)]      # written by write_result already

    return Product(save, lambda folder: read_result(path))


def run_calibration(cfg: CalibrationConfig, outputs: Outputs | str | os.PathLike, *,
                    progress: bool = False, echo: Callable[[str], None] | None = None,
                    report: bool = True) -> CalibrationRun:
    """Run (or resume) one calibration; `outputs` an Outputs, or a folder (the calibrate layout)."""
    from pipeline.run.outputs import result_context
    from pipeline.run.trust import assess
    from pipeline.solve.motions import HandEyeSolution

    t_start = time.perf_counter()
    if not isinstance(outputs, Outputs):
        outputs = Outputs.folder(outputs, report=report)
    runner = StageRunner(outputs.work_dir)
    say = echo or (lambda s: None)
    with Progress(progress) as prog:
        robot = read_robot(cfg)
        if cfg.images is not None:
            say("detecting the board in the images")
        camera = read_camera_side(cfg, runner, progress)
        assoc = runner.run("pairs", (robot.key, camera.key, association_key(cfg)),
                           lambda: associate(cfg, robot, camera),
                           yaml_product("samples.yaml", Association.as_doc, Association.from_doc))
        for w in assoc.warnings:
            say(f"warning: {w}")
        sol = runner.run("solve", (runner.keys["pairs"], cfg.solve_method, cfg.polish_closed_form,
                                   cfg.default_method_path), lambda: solve_samples(cfg, assoc),
                         yaml_product("solution.yaml", HandEyeSolution.as_dict,
                                      HandEyeSolution.from_dict))
        assoc = _without_outliers(assoc, sol)
        fb = (sol.diagnostics or {}).get("method_fallback")
        if fb:
            say(f"{fb['requested']} could not determine X ({fb['reason']}); using {fb['used']}")
        trust = assess(cfg, runner, assoc, sol, camera, prog)
        result_dir = outputs.result.parent
        ctx = result_context(cfg, robot, camera, assoc, sol, trust, result_dir)
        doc = runner.run("result", (runner.keys["uncertainty"], runner.keys.get("refine"),
                                    cfg.thresholds, cfg.name, str(cfg.ground_truth), ctx["inputs"]),
                         lambda: _write(outputs.result, sol, ctx),
                         _result_product(outputs.result) if outputs.work_dir else None)
        if outputs.report is not None:
            _report(runner, outputs)
    return CalibrationRun(config=cfg, outputs=outputs, result=doc, association=assoc,
                          stages=dict(runner.events), seconds=time.perf_counter() - t_start)


def _write(path: Path, sol, ctx: dict) -> dict:
    from pipeline.output.result import read_result, write_result

    write_result(path, sol, **ctx)
    return read_result(path)


def _report(runner: StageRunner, outputs: Outputs):
    from pipeline.core.fileio import sha256_file
    from pipeline.output.report import write_report

    def compute():
        write_report(outputs.result, outputs.report)
        return True

    runner.run("report", (sha256_file(outputs.result),), compute,
               Product(lambda _, folder: [os.path.relpath(outputs.report, folder)],
                       lambda folder: True) if outputs.work_dir else None)

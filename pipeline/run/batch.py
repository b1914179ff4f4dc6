"""Batch mode: many configs, each through the same spine into its own subfolder, one summary.

Used by `handeye calibrate FOLDER` and by CI over fixture data: every config gives one row (its
verdict and figures, or the error that stopped it with its exit code); `summary.json` and
`summary.csv` are written beside the subfolders.
"""

from __future__ import annotations

import csv
import io
import json
from dataclasses import asdict, dataclass
from pathlib import Path

from pipeline.core.errors import HandEyeError
from pipeline.core.fileio import make_dirs, plain, write_text_atomic
from pipeline.run.calibration import run_calibration
from pipeline.run.config import load_config


@dataclass
class BatchRow:
    name: str
    config: str
    status: str            # good | usable | unreliable | failed
    rotation_deg: float | None = None
    translation_mm: float | None = None
    samples_used: int | None = None
    result: str | None = None
    error: str | None = None
    exit_code: int = 0
    gt_rotation_deg: float | None = None
    gt_translation_mm: float | None = None
    method: str | None = None
    note: str | None = None

    @property
    def passed(self) -> bool:
        return self.status in ("good", "usable")


def _row(name: str, cpath: Path, run) -> BatchRow:
    u = run.result.get("uncertainty") or {}
    gt = run.ground_truth_error or {}
    fb = run.result.get("method_fallback")
    return BatchRow(name=name, config=str(cpath), status=run.verdict.get("level", "failed"),
                    rotation_deg=u.get("rotation_deg"), translation_mm=u.get("translation_mm"),
                    samples_used=(run.result.get("samples") or {}).get("count_used"),
                    result=str(run.result_path), gt_rotation_deg=gt.get("rotation_deg"),
                    gt_translation_mm=gt.get("translation_mm"), method=run.result.get("method"),
                    note=None if not fb else f"{fb['requested']} could not answer; {fb['used']} used")


def run_batch(configs: list[Path], out_dir: Path, progress: bool = False, echo=None,
              overrides: dict | None = None, report: bool = True) -> list[BatchRow]:
    """Every config into its own subfolder of `out_dir` (named after the config's `name`, made
    unique); one row each, failures included.  `overrides` apply to every config."""
    rows = []
    seen: dict[str, int] = {}
    for cpath in configs:
        try:
            cfg = load_config(cpath, overrides=overrides)
        except HandEyeError as exc:
            rows.append(BatchRow(name=cpath.stem, config=str(cpath), status="failed", error=str(exc),
                                 exit_code=exc.exit_code))
            continue
        seen[cfg.name] = seen.get(cfg.name, 0) + 1
        sub = cfg.name if seen[cfg.name] == 1 else f"{cfg.name}-{seen[cfg.name]}"
        try:
            rows.append(_row(cfg.name, cpath, run_calibration(cfg, out_dir / sub, progress=progress,
                                                              echo=echo, report=report)))
        except HandEyeError as exc:
            rows.append(BatchRow(name=cfg.name, config=str(cpath), status="failed", error=str(exc),
                                 exit_code=exc.exit_code))
    write_batch_summary(rows, out_dir)
    return rows


def write_batch_summary(rows: list[BatchRow], out_dir: Path):
    make_dirs(out_dir)
    doc = {"calibrations": [asdict(r) for r in rows], "passed": all(r.passed for r in rows)}
    write_text_atomic(out_dir / "summary.json", json.dumps(plain(doc), indent=1))
    fields = list(BatchRow.__dataclass_fields__)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=fields)
    w.writeheader()
    for r in rows:
        w.writerow(asdict(r))
    write_text_atomic(out_dir / "summary.csv", buf.getvalue())

"""Batch mode: many configs, each through the same spine into its own subfolder, one summary.

Used by `handeye calibrate FOLDER` and by CI over fixture data: every config gives one row (its
verdict and figures, or the error that stopped it with its exit code); `summary.json` and
`summary.csv` are written beside the subfolders.  Configs run in `jobs` worker processes at once
(`--jobs`); `shard=(k, n)` (`--shard K/N`, a CI matrix job) runs every n-th config from the k-th
on, named as in the whole batch, and `merge_summaries` (`handeye summary DIR...`) joins the
shards' summaries into the one table the whole batch gives.
"""

from __future__ import annotations

import csv
import io
import json
import multiprocessing as mp
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import MISSING, asdict, dataclass, fields
from pathlib import Path
from typing import Callable

from pipeline.core.errors import HandEyeError, InputError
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
    index: int = 0         # the config's place in the whole batch (shards' rows merge by it)

    @property
    def passed(self) -> bool:
        return self.status in ("good", "usable")


def _row(name: str, cpath: Path, run, index: int) -> BatchRow:
    u = run.result.get("uncertainty") or {}
    gt = run.ground_truth_error or {}
    fb = run.result.get("method_fallback")
    return BatchRow(name=name, config=str(cpath), status=run.verdict.get("level", "failed"),
                    rotation_deg=u.get("rotation_deg"), translation_mm=u.get("translation_mm"),
                    samples_used=(run.result.get("samples") or {}).get("count_used"),
                    result=str(run.result_path), gt_rotation_deg=gt.get("rotation_deg"),
                    gt_translation_mm=gt.get("translation_mm"), method=run.result.get("method"),
                    note=None if not fb else f"{fb['requested']} could not answer; {fb['used']} used",
                    index=index)


def default_jobs() -> int:
    """The cores this process may use (`--jobs`'s default)."""
    from pipeline.images.detect_folder import usable_cores    # imports cv2: not for pose batches

    return usable_cores()


def parse_shard(text: str) -> tuple[int, int]:
    """'K/N' (1 <= K <= N) -> (K, N); InputError naming --shard otherwise."""
    k, _, n = str(text).partition("/")
    try:
        k_i, n_i = int(k), int(n)
    except ValueError:
        k_i = n_i = 0
    if not 1 <= k_i <= n_i:
        raise InputError(f"expected K/N with 1 <= K <= N (this job's share of the batch), got "
                         f"'{text}'", field="--shard")
    return k_i, n_i


def share_of(items: list, shard: tuple[int, int] | None) -> list:
    """The items shard (k, n) runs: the k-th, (k+n)-th, ... (1-based); all of them for None."""
    if shard is None:
        return list(items)
    k, n = shard
    return list(items[k - 1::n])


def _planned(configs: list[Path], overrides) -> list[tuple]:
    """(index, config path, subfolder or None, the error loading it) of every config: names are
    made unique over the whole batch, so a shard's subfolders are the whole run's."""
    plan, seen = [], {}
    for i, cpath in enumerate(configs):
        try:
            name = load_config(cpath, overrides=overrides).name
        except HandEyeError as exc:
            plan.append((i, cpath, None, exc))
            continue
        seen[name] = seen.get(name, 0) + 1
        plan.append((i, cpath, name if seen[name] == 1 else f"{name}-{seen[name]}", None))
    return plan


def _run_one(index, cpath, sub, out_dir, overrides, report, progress=False, echo=None) -> BatchRow:
    """One config of the batch into out_dir/sub: its row (a failed row for a HandEyeError)."""
    try:
        cfg = load_config(cpath, overrides=overrides)
    except HandEyeError as exc:
        return BatchRow(name=cpath.stem, config=str(cpath), status="failed", error=str(exc),
                        exit_code=exc.exit_code, index=index)
    try:
        return _row(cfg.name, cpath, run_calibration(cfg, out_dir / sub, progress=progress,
                                                     echo=echo, report=report), index)
    except HandEyeError as exc:
        return BatchRow(name=cfg.name, config=str(cpath), status="failed", error=str(exc),
                        exit_code=exc.exit_code, index=index)


def _run_one_in_worker(*args) -> BatchRow:
    """`_run_one` in a batch worker: its detection pool (where its share of the cores is more
    than one) ends with the config, since a worker cannot exit while that pool's processes live."""
    from pipeline.images.detect_folder import shutdown_pools    # imports cv2, as detection does

    try:
        return _run_one(*args)
    finally:
        shutdown_pools()


def run_batch(configs: list[Path], out_dir: Path, progress: bool = False, echo=None,
              overrides: dict | None = None, report: bool = True, jobs: int = 1,
              shard: tuple[int, int] | None = None,
              on_row: Callable[[BatchRow, int, int], None] | None = None) -> list[BatchRow]:
    """Every config into its own subfolder of `out_dir` (named after the config's `name`, made
    unique); one row each, failures included, in the configs' order.  `overrides` apply to every
    config.  `jobs` > 1: that many worker processes, each running one config at a time (the
    stages' progress bars only with one job: workers draw none).  `shard=(k, n)`: only the
    configs k, k+n, k+2n, ... (1-based).  `on_row(row, done, total)` is called in this process
    as each config's row comes in (in the order they finish), a batch progress bar's tick."""
    plan = share_of(_planned(configs, overrides), shard)
    rows: list[BatchRow] = []

    def arrived(row: BatchRow):
        rows.append(row)
        if on_row is not None:
            on_row(row, len(rows), len(plan))

    todo = []
    for index, cpath, sub, err in plan:
        if err is not None:
            arrived(BatchRow(name=cpath.stem, config=str(cpath), status="failed",
                             error=str(err), exit_code=err.exit_code, index=index))
        else:
            todo.append((index, cpath, sub))
    jobs = max(1, min(int(jobs), len(todo)))
    if jobs == 1:
        for i, c, s in todo:
            arrived(_run_one(i, c, s, out_dir, overrides, report, progress, echo))
    else:
        # Workers forked from a forkserver that imported the spine (numpy, scipy, the stages)
        # once: neither a re-import per worker (spawn) nor a fork of this process's threads.
        ctx = mp.get_context("forkserver" if "forkserver" in mp.get_all_start_methods()
                             else "spawn")
        if ctx.get_start_method() == "forkserver":
            ctx.set_forkserver_preload(["numpy", "pipeline.run.batch"])
        from pipeline.images.detect_folder import share_cores, usable_cores

        with ProcessPoolExecutor(jobs, mp_context=ctx, initializer=share_cores,
                                 initargs=(max(1, usable_cores() // jobs),)) as pool:
            futures = [pool.submit(_run_one_in_worker, i, c, s, out_dir, overrides, report)
                       for i, c, s in todo]
            for f in as_completed(futures):
                arrived(f.result())                     # a bug in a worker raises here
    rows.sort(key=lambda r: r.index)
    write_batch_summary(rows, out_dir, shard=shard, total=len(configs))
    return rows


def write_batch_summary(rows: list[BatchRow], out_dir: Path, shard: tuple[int, int] | None = None,
                        total: int | None = None):
    """summary.json (the rows, `passed`, and for a shard `shard` "K/N" and the batch's
    `configs_total`) and summary.csv (the rows) in `out_dir`."""
    make_dirs(out_dir)
    doc = {"calibrations": [asdict(r) for r in rows], "passed": all(r.passed for r in rows)}
    if shard is not None:
        doc.update(shard=f"{shard[0]}/{shard[1]}", configs_total=total)
    write_text_atomic(out_dir / "summary.json", json.dumps(plain(doc), indent=1))
    names = [f.name for f in fields(BatchRow)]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=names)
    w.writeheader()
    for r in rows:
        w.writerow(asdict(r))
    write_text_atomic(out_dir / "summary.csv", buf.getvalue())


def read_batch_summary(folder: Path) -> dict:
    """A batch's summary.json: {"rows": [BatchRow], "shard": "K/N" or None, "configs_total"}."""
    path = Path(folder) / "summary.json"
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError("expected a batch output folder with summary.json (written by "
                         "`handeye calibrate FOLDER`), found none", path=str(path)) from None
    except (OSError, ValueError) as exc:
        raise InputError(f"expected a batch summary (JSON), could not read it ({exc})",
                         path=str(path)) from None
    calibrations = doc.get("calibrations") if isinstance(doc, dict) else None
    if not isinstance(calibrations, list):
        raise InputError("expected a batch summary: an object with a 'calibrations' list",
                         path=str(path), field="calibrations")
    known = {f.name for f in fields(BatchRow)}
    needed = [f.name for f in fields(BatchRow) if f.default is MISSING]
    rows = []
    for i, r in enumerate(calibrations):
        lacking = [k for k in needed if not isinstance(r, dict) or k not in r]
        if lacking:
            raise InputError(f"expected each calibration to have {', '.join(needed)}; "
                             f"calibrations[{i}] lacks {', '.join(lacking)}", path=str(path),
                             field=f"calibrations[{i}]")
        rows.append(BatchRow(**{k: v for k, v in r.items() if k in known}))
    return {"rows": rows, "shard": doc.get("shard"), "configs_total": doc.get("configs_total")}


def merge_summaries(folders: list[Path]) -> list[BatchRow]:
    """The rows of several batch summaries as one table.  Shards of one batch (`--shard K/N`)
    merge into the whole batch's order; InputError where a row comes twice (a shard given twice,
    or shards of different splits), the shards are of different batches, a config of the batch
    is in none of them, or shards and whole batches are mixed.  Whole batches are
    listed one after another, in the order given."""
    docs = [(Path(f), read_batch_summary(f)) for f in folders]
    shards = [d["shard"] is not None for _, d in docs]
    if not any(shards):
        return [r for _, d in docs for r in d["rows"]]
    if not all(shards):
        whole = next(f for (f, _), s in zip(docs, shards) if not s)
        raise InputError("expected only shards (--shard K/N) or only whole batches, got both",
                         path=str(whole / "summary.json"))
    totals = {d["configs_total"] for _, d in docs}
    if len(totals) > 1:
        raise InputError(f"expected shards of one batch, found batches of {sorted(totals)} configs",
                         path=str(docs[0][0]))
    rows, where = [], {}
    for folder, d in docs:
        for r in d["rows"]:
            if r.index in where:
                raise InputError(f"config {r.index + 1} ({r.name}) is in two summaries (also in "
                                 f"{where[r.index]})", path=str(folder / "summary.json"))
            where[r.index] = folder
            rows.append(r)
    rows.sort(key=lambda r: r.index)
    total = totals.pop()
    if total is not None and len(rows) != total:
        missing = sorted(set(range(total)) - set(where))
        raise InputError(f"expected all {total} configs of the batch, {len(missing)} missing "
                         f"(configs {', '.join(str(i + 1) for i in missing[:10])}"
                         f"{', ...' if len(missing) > 10 else ''}): a shard not given or not run",
                         path=str(docs[0][0] / "summary.json"))
    return rows

"""The end-to-end speed benchmark behind `handeye bench pipeline` (wall-clock seconds).

On one rendered eye-in-hand set (default 30 views of 1280x720, made once by
`pipeline.bench.data.ensure_dataset` and kept in the output folder) it measures side by side, in
one process, each repeated and reported as medians:

(a) the bare OpenCV calls the pipeline needs (pipeline.bench.bare_script.bare_calls): per image
    `cv2.imread` + `CharucoDetector.detectBoard`, then one `cv2.calibrateCamera` on those
    detections, then `cv2.solvePnP` per image;
(b) the full `handeye calibrate` (pipeline.run.calibration.run_calibration) on the same data, cold: a fresh
    OUT_DIR, so no detection cache and no stage to reuse; the detection pool, started by an untimed
    first run, stays up (as in any process that detects twice), and its first start is measured
    apart in a new process through the public folder detection and printed beside;

the ratio (b)/(a) against the target 1.5, the pipeline's time per stage (from its stages.json; the
rest, reading inputs and writing files between stages, as "other"), a warm rerun (every stage
reused) against the cold run, and the wall time of `handeye --help` in a fresh interpreter.
In-process runs share this interpreter's imports; so the same comparison is also made once per
round in fresh processes (`handeye calibrate` against a script doing the bare calls, imports
included on both sides).  The
bare detection decodes as `cv2.imread(path)` does (colour), as the pipeline's detector does; the
bare calls with a grey decode are timed too and printed beside.
Rounds alternate the order of (a) and (b) because the load of a shared machine drifts.

The pure parts (`summarise`, `format_report`) take and return plain data; `run_bench` is the shell
that renders, runs and writes `bench_pipeline.json` and `bench_pipeline.csv` into the folder.
"""

from __future__ import annotations

import json
import os
import shutil
import statistics
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

from pipeline.bench.bare_script import bare_calls
from pipeline.bench.children import child_env, handeye_command
from pipeline.bench.data import ensure_dataset
from pipeline.core.fileio import write_text_atomic
from pipeline.images.board import load_board
from pipeline.images.detect_folder import detect_folder, usable_cores
from pipeline.run.calibration import run_calibration
from pipeline.run.config import load_config

TARGETS = {"pipeline_vs_bare": 1.5, "help_s": 0.3}
BARE_SCRIPT = Path(__file__).with_name("bare_script.py")
STAGE_ORDER = ("detect", "intrinsics", "board_poses", "pairs", "solve", "uncertainty", "refine",
               "result", "report")


# ------------------------------------------------------------------------------------ (b) pipeline

def pool_first_start_s(dataset: Path) -> float:
    """Seconds the detection pool's first start adds, in this process: the set's images detected
    through the pool twice (`detect_folder` with workers = the usable cores, at least 2), the
    first run less the second (the first starts the forkserver and its workers)."""
    spec = load_board(dataset / "board.yaml")
    workers = max(2, min(usable_cores(), 8))

    def run():
        t0 = time.perf_counter()
        detect_folder(dataset / "images", spec, workers=workers, cache_dir=False)
        return time.perf_counter() - t0

    first = run()
    return first - run()


def pipeline_run(dataset: Path, run_dir: Path, bootstrap: int | None = None,
                 fresh: bool = True) -> dict:
    """One `handeye calibrate` of the set into `run_dir` (emptied first when `fresh`): total
    seconds, seconds per stage (computed stages only) and what each stage did."""
    if fresh and run_dir.exists():
        shutil.rmtree(run_dir)
    t0 = time.perf_counter()
    cfg = load_config(dataset / "config.yaml")
    if bootstrap is not None:
        cfg = replace(cfg, bootstrap_count=int(bootstrap))
    run = run_calibration(cfg, run_dir)
    total = time.perf_counter() - t0
    data = json.loads((run_dir / "stages.json").read_text())
    stages = {k: float(v.get("seconds", 0.0)) for k, v in data["stages"].items()
              if run.stages.get(k) == "computed"}
    gt = run.ground_truth_error or {}
    return {"total_s": total, "stages_s": stages, "events": dict(run.stages),
            "verdict": run.verdict.get("level"),
            "gt_rotation_deg": gt.get("rotation_deg"), "gt_translation_mm": gt.get("translation_mm"),
            "covered": gt.get("covered_by_uncertainty")}


_POOL_SCRIPT = ("import sys; from pathlib import Path; "
                "from pipeline.bench.pipeline import pool_first_start_s; "
                "print(pool_first_start_s(Path(sys.argv[1])))")


def _pool_first_start_in_a_new_process(dataset: Path) -> float:
    r = subprocess.run([sys.executable, "-c", _POOL_SCRIPT, str(dataset)], capture_output=True,
                       text=True, env=child_env(), check=False)
    try:
        return float(r.stdout.strip().splitlines()[-1])
    except (ValueError, IndexError):
        return float("nan")


def fresh_process_seconds(dataset: Path, run_dir: Path, bootstrap: int | None = None) -> dict:
    """Wall times in fresh interpreters, as a user meets them: `handeye calibrate` (imports, pool
    start, every stage) against a script doing the bare calls (its imports included), and the
    pool's first start-up in a new process (forkserver and workers; imports excluded)."""
    if run_dir.exists():
        shutil.rmtree(run_dir)
    cmd = handeye_command() + ["calibrate", str(dataset / "config.yaml"), "-o", str(run_dir),
                               "--no-progress"]
    if bootstrap is not None:
        cmd += ["--bootstrap", str(int(bootstrap))]
    env = child_env()
    t0 = time.perf_counter()
    rp = subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env, check=False)
    pipe = time.perf_counter() - t0
    t0 = time.perf_counter()
    rb = subprocess.run([sys.executable, str(BARE_SCRIPT), "--calls", str(dataset)],
                        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env, check=False)
    bare = time.perf_counter() - t0
    pool = _pool_first_start_in_a_new_process(dataset)
    # A run that failed timed nothing worth comparing: say so rather than print a ratio.
    return {"pipeline_s": pipe, "bare_s": bare, "pool_first_start_s": pool,
            "ok": rp.returncode == 0 and rb.returncode == 0 and (run_dir / "handeye.yaml").is_file()}


def help_seconds(repeats: int = 5) -> list[float]:
    """Wall times of `handeye --help` in fresh interpreters."""
    cmd, env = handeye_command() + ["--help"], child_env()
    out = []
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env, check=False)
        out.append(time.perf_counter() - t0)
    return out


# ------------------------------------------------------------------------------------ pure parts

def _med(v):
    return float(statistics.median(v)) if v else float("nan")


def summarise(bare_runs: list[dict], pipe_runs: list[dict], warm_runs: list[dict],
              help_s: list[float], pool_s: list[float], meta: dict,
              fresh_runs: list[dict] | None = None) -> dict:
    """Medians, ratios, verdicts and the per-stage breakdown of the pipeline's cold runs."""
    bare = {k: _med([r[k] for r in bare_runs]) for k in ("detect_s", "calibrate_s", "pnp_s", "total_s")}
    pipe = _med([r["total_s"] for r in pipe_runs])
    names = [s for s in STAGE_ORDER if any(s in r["stages_s"] for r in pipe_runs)]
    names += sorted({s for r in pipe_runs for s in r["stages_s"]} - set(names))
    stages = {s: _med([r["stages_s"].get(s, 0.0) for r in pipe_runs]) for s in names}
    other = _med([r["total_s"] - sum(r["stages_s"].values()) for r in pipe_runs])
    pool = _med(pool_s)
    warm = _med([r["total_s"] for r in warm_runs])
    ratio = pipe / bare["total_s"] if bare["total_s"] > 0 else float("nan")
    ratio_pool = (pipe + pool) / bare["total_s"] if bare["total_s"] > 0 else float("nan")
    h = _med(help_s)
    fresh = None
    if fresh_runs:
        fp, fb = _med([r["pipeline_s"] for r in fresh_runs]), _med([r["bare_s"] for r in fresh_runs])
        fresh = {"pipeline_s": fp, "bare_s": fb, "ratio": fp / fb if fb > 0 else float("nan"),
                 "pool_first_start_s": _med([r["pool_first_start_s"] for r in fresh_runs]),
                 "ok": all(r.get("ok", True) for r in fresh_runs)}
    return {
        "fresh_process": fresh,
        **meta,
        "bare_s": bare, "pipeline_s": pipe, "pipeline_runs_s": [r["total_s"] for r in pipe_runs],
        "bare_runs_s": [r["total_s"] for r in bare_runs],
        "stages_s": stages, "other_s": other, "pool_startup_s": pool,
        "ratio": ratio, "ratio_with_pool_startup": ratio_pool,
        "target_ratio": TARGETS["pipeline_vs_bare"],
        "pass_ratio": bool(ratio <= TARGETS["pipeline_vs_bare"]),
        "warm_s": warm, "cold_vs_warm": pipe / warm if warm > 0 else float("nan"),
        "warm_events": warm_runs[-1]["events"] if warm_runs else {},
        "help_s": h, "help_runs_s": list(help_s), "target_help_s": TARGETS["help_s"],
        "pass_help": bool(h < TARGETS["help_s"]),
        "last_run": {k: pipe_runs[-1][k] for k in ("verdict", "gt_rotation_deg",
                                                   "gt_translation_mm", "covered")},
    }


def format_report(s: dict) -> str:
    """Plain-text tables of a summary."""
    b = s["bare_s"]
    L = [f"handeye bench pipeline: {s['n']} images {s['size'][0]}x{s['size'][1]}, "
         f"{s['repeats']} repeats (medians), load {s.get('load', '?')}",
         "",
         "(a) bare OpenCV                    seconds",
         f"  detection (imread+detectBoard) {b['detect_s']:9.3f}",
         f"  calibrateCamera                {b['calibrate_s']:9.3f}",
         f"  solvePnP per image             {b['pnp_s']:9.3f}",
         f"  sum                            {b['total_s']:9.3f}",
         "",
         "(b) handeye calibrate, cold       seconds   share",
         ]
    tot = s["pipeline_s"]
    for k, v in s["stages_s"].items():
        L.append(f"  {k:<30}{v:9.3f}  {100 * v / tot:5.1f}%" if tot > 0 else f"  {k:<30}{v:9.3f}")
    L.append(f"  {'other (reading, hashing, I/O)':<30}{s['other_s']:9.3f}  "
             f"{100 * s['other_s'] / tot:5.1f}%" if tot > 0 else "")
    L.append(f"  total                          {tot:9.3f}")
    L.append(f"  plus detection pool start      {s['pool_startup_s']:9.3f}  (its first start in a new "
             "process, measured on its own: the cold runs reuse the running pool)")
    L.append("")
    L.append(f"ratio pipeline / bare   {s['ratio']:.2f}x (target <= {s['target_ratio']}x): "
             f"{'PASS' if s['pass_ratio'] else 'FAIL'};  with the pool's first start "
             f"{s['ratio_with_pool_startup']:.2f}x")
    if s.get("bare_grey_decode_s"):
        L.append(f"                        (bare with grey decode {s['bare_grey_decode_s']:.3f} s: "
                 f"{s['ratio_vs_bare_grey_decode']:.2f}x); cold runs "
                 + ", ".join(f"{t:.3f}" for t in s["pipeline_runs_s"]) + " s; bare "
                 + ", ".join(f"{t:.3f}" for t in s["bare_runs_s"]) + " s")
    f = s.get("fresh_process")
    if f:
        L.append(f"fresh processes         handeye calibrate {f['pipeline_s']:.3f} s vs bare script "
                 f"{f['bare_s']:.3f} s (imports included): {f['ratio']:.2f}x; detection pool's "
                 f"first start in a new process {f['pool_first_start_s']:.3f} s"
                 + ("" if f.get("ok", True) else "  [A FRESH RUN FAILED: figures not comparable]"))
    L.append(f"warm rerun              {s['warm_s']:.3f} s, cold/warm {s['cold_vs_warm']:.1f}x "
             f"(stages: {', '.join(sorted(set(s['warm_events'].values()))) or '-'})")
    L.append(f"handeye --help          {s['help_s']:.3f} s (target < {s['target_help_s']} s): "
             f"{'PASS' if s['pass_help'] else 'FAIL'}")
    lr = s.get("last_run") or {}
    if lr.get("gt_rotation_deg") is not None:
        L.append(f"answer vs truth         {lr['gt_rotation_deg']:.3g} deg, "
                 f"{lr['gt_translation_mm']:.3g} mm; covered by the uncertainty: {lr['covered']}; "
                 f"verdict {lr['verdict']}")
    return "\n".join(L)


# ------------------------------------------------------------------------------------ the shell

def run_bench(out_dir: str | os.PathLike, n: int = 30, size: tuple[int, int] = (1280, 720),
              repeats: int = 3, seed: int = 0, help_repeats: int = 5, bootstrap: int | None = None,
              fresh: bool = True, echo=None) -> dict:
    """Render (once), measure, write `bench_pipeline.json` / `.csv` into `out_dir`; the summary."""
    say = echo or (lambda m: None)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    say(f"data set: {n} images {size[0]}x{size[1]} (rendered once, kept in {out / 'dataset'})")
    ds = ensure_dataset(out, n=n, size=size, seed=seed)
    bare_runs, pipe_runs, warm_runs, pool_s, fresh_runs, bare_grey = [], [], [], [], [], []
    bare_calls(ds)                                    # page the images and OpenCV in once
    pipeline_run(ds, out / "run", bootstrap=bootstrap)  # and start the detection pool, untimed
    for k in range(max(1, repeats)):
        say(f"round {k + 1}/{repeats}")
        order = ("bare", "pipe") if k % 2 == 0 else ("pipe", "bare")
        for what in order:
            if what == "bare":
                bare_runs.append(bare_calls(ds))
                bare_grey.append(bare_calls(ds, grey=True)["total_s"])
            else:
                pipe_runs.append(pipeline_run(ds, out / "run", bootstrap=bootstrap, fresh=True))
        warm_runs.append(pipeline_run(ds, out / "run", bootstrap=bootstrap, fresh=False))
        if fresh:
            fresh_runs.append(fresh_process_seconds(ds, out / "run_fresh", bootstrap=bootstrap))
            pool_s.append(fresh_runs[-1]["pool_first_start_s"])
        else:
            pool_s.append(_pool_first_start_in_a_new_process(ds))
    say("handeye --help")
    help_s = help_seconds(help_repeats)
    try:
        load = f"{os.getloadavg()[0]:.2f}"
    except (AttributeError, OSError):
        load = "?"
    meta = {"n": int(n), "size": [int(size[0]), int(size[1])], "repeats": int(repeats),
            "seed": int(seed), "load": load, "bootstrap": bootstrap}
    summary = summarise(bare_runs, pipe_runs, warm_runs, help_s, pool_s, meta, fresh_runs)
    summary["pipeline_runs"] = pipe_runs
    summary["bare_grey_decode_s"] = _med(bare_grey)
    summary["ratio_vs_bare_grey_decode"] = summary["pipeline_s"] / summary["bare_grey_decode_s"]
    write_outputs(out, summary)
    return summary


def write_outputs(out: Path, summary: dict) -> list[Path]:
    j = out / "bench_pipeline.json"
    write_text_atomic(j, json.dumps(summary, indent=1, default=float))
    rows = ["what,seconds"]
    rows += [f"bare.{k},{v:.6f}" for k, v in summary["bare_s"].items()]
    rows += [f"pipeline.{k},{v:.6f}" for k, v in summary["stages_s"].items()]
    rows += [f"pipeline.other,{summary['other_s']:.6f}", f"pipeline.total,{summary['pipeline_s']:.6f}",
             f"pipeline.pool_startup,{summary['pool_startup_s']:.6f}",
             f"pipeline.warm_total,{summary['warm_s']:.6f}", f"help,{summary['help_s']:.6f}"]
    c = out / "bench_pipeline.csv"
    write_text_atomic(c, "\n".join(rows) + "\n")
    return [j, c]

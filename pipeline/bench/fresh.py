"""`handeye bench pipeline --fresh-process`: what a user pays, in whole fresh processes.

Each pair runs `handeye calibrate CONFIG` with its defaults (every solver, the bootstrap, the
verdict, the report) and the bare-OpenCV script `pipeline/bench/bare_script.py` (decode, ChArUco
detection, calibrateCamera, solvePnP, calibrateHandEye, write a YAML) as two new interpreters, one
after the other, the order alternating between pairs because a shared machine's load drifts.  Both
are timed in CPU seconds (user + system, of the process and of every process it started: this
process becomes a child subreaper, so detection workers and their forkserver are reaped here and
their CPU counted) and in wall seconds.  `handeye --help` is timed the same way.

Each pair also runs the bare script with OPENBLAS_NUM_THREADS=1 (the strict baseline: handeye
runs its own OpenBLAS on one thread, which a user's plain script does not), reported beside the
ratio; the target is judged against the bare script as a user runs it.

Before the pairs, one discarded run of each warms the page cache and writes the byte-code caches
(pipeline.bench.children runs the children).

The pure parts (`summarise_fresh`, `format_fresh`) take and return plain data; `run_fresh` is the
shell.
"""

from __future__ import annotations

import json
import os
import shutil
import statistics
import sys
from pathlib import Path

from pipeline.bench.children import become_subreaper, child_env, handeye_command, timed
from pipeline.bench.data import bench_configs
from pipeline.core.fileio import write_text_atomic

BARE_SCRIPT = Path(__file__).with_name("bare_script.py")
TARGETS = {"example": 1.5, "rendered": 1.3, "help_cpu_s": 0.15}


def run_pairs(config: Path, out_dir: Path, pairs: int = 5, help_runs: int = 5, echo=None) -> dict:
    """`pairs` interleaved (handeye calibrate, bare script) runs on `config`, plus `--help` runs;
    the raw figures."""
    say = echo or (lambda m: None)
    subreaper = become_subreaper()
    env = child_env()
    out_dir.mkdir(parents=True, exist_ok=True)

    def handeye():
        run = out_dir / "run"
        if run.exists():
            shutil.rmtree(run)
        return timed(handeye_command() + ["calibrate", str(config), "-o", str(run), "--no-progress"],
                     env)

    def bare(e=env):
        return timed([sys.executable, str(BARE_SCRIPT), str(config), str(out_dir / "bare.yaml")], e)

    # The strict baseline: the bare script on one BLAS thread too, as handeye runs itself.
    env_one = {**env, "OPENBLAS_NUM_THREADS": "1"}
    handeye(), bare(), bare(env_one)                   # warm the caches; not counted
    runs = []
    for k in range(pairs):
        say(f"pair {k + 1}/{pairs}")
        if k % 2 == 0:
            h, b, b1 = handeye(), bare(), bare(env_one)
        else:
            b1, b, h = bare(env_one), bare(), handeye()
        runs.append({"handeye": h, "bare": b, "bare_one_blas": b1})
    helps = [timed(handeye_command() + ["--help"], env) for _ in range(help_runs)]
    return {"runs": runs, "help": helps, "subreaper": subreaper, "config": str(config)}


def _med(v):
    return float(statistics.median(v)) if v else float("nan")


def summarise_fresh(raw: dict, target: float) -> dict:
    """Medians, the ratio of the medians, the spread of the per-pair ratios, and the verdicts."""
    runs = raw["runs"]
    ok = all(r["handeye"]["returncode"] == 0 and r["bare"]["returncode"] == 0 for r in runs)
    out = {"pairs": len(runs), "ok": ok, "target": target, "subreaper": raw.get("subreaper"),
           "config": raw.get("config")}
    for what in ("cpu_s", "wall_s"):
        h = [r["handeye"][what] for r in runs]
        b = [r["bare"][what] for r in runs]
        ratios = sorted(x / y for x, y in zip(h, b) if y > 0)
        b1 = [r["bare_one_blas"][what] for r in runs if "bare_one_blas" in r]
        out[what] = {"handeye": _med(h), "bare": _med(b),
                     "ratio": _med(h) / _med(b) if _med(b) > 0 else float("nan"),
                     "pair_ratio_min": ratios[0] if ratios else float("nan"),
                     "pair_ratio_max": ratios[-1] if ratios else float("nan"),
                     "bare_one_blas": _med(b1),
                     "ratio_one_blas": _med(h) / _med(b1) if b1 and _med(b1) > 0 else float("nan")}
    help_cpu = _med([r["cpu_s"] for r in raw["help"]])
    out["help"] = {"cpu_s": help_cpu, "wall_s": _med([r["wall_s"] for r in raw["help"]]),
                   "target_cpu_s": TARGETS["help_cpu_s"], "pass": bool(help_cpu < TARGETS["help_cpu_s"])}
    out["pass"] = bool(ok and out["cpu_s"]["ratio"] <= target)
    return out


def format_fresh(s: dict) -> str:
    """Plain-text report of a summary."""
    L = [f"fresh processes, {s['pairs']} interleaved pairs (medians), {s['config']}"]
    for what, label in (("cpu_s", "CPU seconds"), ("wall_s", "wall seconds")):
        f = s[what]
        L.append(f"  {label:<13} handeye calibrate {f['handeye']:.3f}  bare script {f['bare']:.3f}  "
                 f"ratio {f['ratio']:.2f}x (pairs {f['pair_ratio_min']:.2f}-{f['pair_ratio_max']:.2f}x)")
        if f.get("bare_one_blas") == f.get("bare_one_blas"):          # not NaN
            L.append(f"  {'':<13} bare script on one BLAS thread {f['bare_one_blas']:.3f}  "
                     f"ratio {f['ratio_one_blas']:.2f}x")
    L.append(f"  CPU ratio target <= {s['target']}x: {'PASS' if s['pass'] else 'FAIL'}"
             + ("" if s["ok"] else "  [A RUN FAILED: figures not comparable]")
             + ("" if s.get("subreaper") else "  [worker processes may be uncounted: no subreaper]"))
    h = s["help"]
    L.append(f"  handeye --help {h['cpu_s']:.3f} s CPU, {h['wall_s']:.3f} s wall (target < "
             f"{h['target_cpu_s']} s CPU): {'PASS' if h['pass'] else 'FAIL'}")
    return "\n".join(L)


def run_fresh(out_dir: str | os.PathLike, which: str = "both", pairs: int = 5, n: int = 30,
              echo=None) -> dict:
    """The example set and/or the rendered set (n views 1280x720); writes bench_fresh.json."""
    out = Path(out_dir)
    result = {name: summarise_fresh(run_pairs(cfg, out / name, pairs, echo=echo), TARGETS[name])
              for name, cfg in bench_configs(out, which, n).items()}
    write_text_atomic(out / "bench_fresh.json", json.dumps(result, indent=1, default=float))
    return result

"""`handeye bench pipeline --fresh-process --stages`: where a fresh `handeye calibrate` spends its CPU.

Each run is `handeye calibrate CONFIG -o OUT --no-progress` in a new interpreter, as a user runs
it, under `python -X importtime`; nothing in it is patched.  Afterwards:
  - each computed stage's CPU seconds come from OUT/stages.json (StageRunner records them; a
    stage's figure includes the imports it triggers, and not its pool workers' CPU);
  - the process's own CPU (user + system) from its rusage, and its children's (the detection
    pool's forkserver and workers: this process becomes their subreaper) apart;
  - the interpreter's own start-up from a bare `python -c` timed the same way;
  - "outside the stages" is the rest of the process: the command line's imports, parsing, the
    config, the summary it prints;
  - the imports from the `-X importtime` lines, by top-level package (wall time of each module's
    own execution, in every process of the tree: the pool's forkserver imports too).
`format_stages` prints the medians over the runs.

The bare script (`pipeline/bench/bare_script.py --times`) reports its own steps beside it: its
imports, each OpenCV call it makes, and detection as what is left of its main.
"""

from __future__ import annotations

import json
import os
import resource
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

from pipeline.bench.children import (become_subreaper, child_env, children, handeye_command,
                                     reap_all)
from pipeline.bench.data import bench_configs

# The StageRunner stages of a calibration, in the order they run.
STAGES = ("detect", "intrinsics", "board_poses", "pairs", "solve", "refine", "uncertainty",
          "result", "report")
BARE_SCRIPT = Path(__file__).with_name("bare_script.py")
BARE_CALLS = ("imread", "calibrateCamera", "solvePnP", "calibrateHandEye")
W = 58                                                  # width of the label column
_START_UP = "import time; print(time.process_time())"


def parse_importtime(stderr: str) -> dict[str, float]:
    """Seconds of `python -X importtime` output by top-level package: each module's own time
    (not its nested imports'), so numpy's time counts for numpy whoever imported it."""
    out: dict[str, float] = {}
    for line in stderr.splitlines():
        if not line.startswith("import time:"):
            continue
        try:
            own, _, name = line[len("import time:"):].split("|")
            us = float(own)
        except ValueError:
            continue                                    # the header line
        top = name.strip().split(".")[0]
        out[top] = out.get(top, 0.0) + us * 1e-6
    return out


def _run_child(cmd: list[str], env: dict, stderr_path: Path) -> tuple[int, float, float, float]:
    """(exit code, the process's own CPU, its descendants' CPU, wall seconds) of one child
    running `cmd`."""
    keep = children()
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    with open(stderr_path, "w") as err:
        p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err, env=env)
        _, status, own = os.wait4(p.pid, 0)
    wall = time.perf_counter() - t0
    p.returncode = os.waitstatus_to_exitcode(status)
    reap_all(keep)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    total = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    own_cpu = own.ru_utime + own.ru_stime
    return p.returncode, own_cpu, max(total - own_cpu, 0.0), wall


def start_up_s(env: dict) -> float:
    """CPU seconds a fresh interpreter has spent when its first line runs."""
    p = subprocess.run([sys.executable, "-c", _START_UP], capture_output=True, text=True, env=env,
                       check=False)
    try:
        return float(p.stdout.strip())
    except ValueError:
        return float("nan")


def child(config: Path, run: Path, env: dict) -> dict:
    """One fresh `handeye calibrate` of `config` into `run`: its figures (see the module docstring)."""
    stderr_path = run.with_name(run.name + ".stderr")
    cmd = ([sys.executable, "-X", "importtime"] + handeye_command()[1:]
           + ["calibrate", str(config), "-o", str(run), "--no-progress"])
    code, own, children, wall = _run_child(cmd, env, stderr_path)
    stderr = stderr_path.read_text()
    if code != 0:
        lines = [ln for ln in stderr.splitlines() if not ln.startswith("import time:")]
        return {"code": code, "error": (lines or ["?"])[-1]}
    log = json.loads((run / "stages.json").read_text())["stages"]
    stages = {name: float(log[name]["cpu_seconds"]) for name in STAGES if name in log}
    interpreter = start_up_s(env)
    imports = parse_importtime(stderr)
    return {"code": code, "interpreter": interpreter, "stages": stages,
            "outside_stages": own - interpreter - sum(stages.values()),
            "imports": imports, "imports_total": sum(imports.values()),
            "process_cpu": own, "children_cpu": children, "wall_s": wall,
            "missing": [name for name in STAGES if name not in stages]}


def run_stages(config: Path, out_dir: Path, runs: int = 3, env: dict | None = None) -> list[dict]:
    """`runs` fresh processes of `child` after one discarded run (it warms the page cache and
    writes the byte-code caches); their figures."""
    become_subreaper()
    env = env or child_env()
    out_dir.mkdir(parents=True, exist_ok=True)
    res = []
    for _ in range(runs + 1):
        run = out_dir / "stages-run"
        if run.exists():
            shutil.rmtree(run)
        res.append(child(config, run, env))
    return res[1:]


def run_bare(config: Path, out_dir: Path, runs: int = 3, env: dict | None = None) -> dict:
    """Medians of `runs` fresh processes of the bare script, by the steps it times itself."""
    env = env or child_env()
    out_dir.mkdir(parents=True, exist_ok=True)
    got = []
    for _ in range(runs):
        p = subprocess.run([sys.executable, str(BARE_SCRIPT), str(config), str(out_dir / "bare.yaml"),
                            "--times"], capture_output=True, text=True, env=env, check=False)
        try:
            got.append(json.loads((p.stdout.strip().splitlines() or [""])[-1]))
        except json.JSONDecodeError:
            pass

    def med(get):
        v = [get(r) for r in got]
        return float(statistics.median(v)) if v else float("nan")

    out = {k: med(lambda r, k=k: r[k]) for k in ("interpreter", "imports", "main", "detect_and_rest",
                                                 "process_cpu")}
    out["calls"] = {n: med(lambda r, n=n: r["calls"][n]) for n in BARE_CALLS}
    out["runs"] = len(got)
    return out


def run_stages_sets(out_dir: str | Path, which: str = "both", runs: int = 3, n: int = 30) -> dict:
    """The stage summary of the committed example and/or the rendered set (as --set chooses)."""
    out = Path(out_dir)
    res = {}
    for name, cfg in bench_configs(out, which, n).items():
        res[name] = summarise_stages(run_stages(cfg, out / name, runs))
        res[name]["bare"] = run_bare(cfg, out / name, runs)
    return res


def summarise_stages(runs: list[dict]) -> dict:
    """Medians over the runs of each figure (runs that failed are left out)."""
    ok = [r for r in runs if "stages" in r]

    def med(get):
        v = [get(r) for r in ok]
        return float(statistics.median(v)) if v else float("nan")

    out = {"runs": len(ok), "failed": len(runs) - len(ok),
           "errors": [r.get("error", "?") for r in runs if "stages" not in r]}
    for key in ("interpreter", "outside_stages", "imports_total", "process_cpu", "children_cpu"):
        out[key] = med(lambda r, k=key: r[k])
    out["stages"] = {name: med(lambda r, s=name: r["stages"].get(s, 0.0)) for name in STAGES}
    packages = {k for r in ok for k in r["imports"]}
    out["imports"] = {k: med(lambda r, k=k: r["imports"].get(k, 0.0)) for k in sorted(packages)}
    out["missing"] = sorted({m for r in ok for m in r.get("missing", [])})
    return out


def format_stages(s: dict, top_imports: int = 8) -> str:
    """The median CPU seconds by stage, and the imports by package."""
    L = [f"CPU seconds by stage, median of {s['runs']} fresh processes "
         f"(process {s['process_cpu']:.3f} + children {s['children_cpu']:.3f}; "
         f"all imports {s['imports_total']:.3f})",
         f"  {'stage':<{W}}{'CPU s':>8}"]

    def row(label, value, depth=1):
        L.append(f"  {'  ' * (depth - 1)}{label:<{W - 2 * (depth - 1)}}{value:8.3f}")

    row("interpreter start-up", s["interpreter"])
    row("outside the stages (cli imports, parse, config, summary)", s["outside_stages"])
    for name in STAGES:
        if name not in s["missing"]:
            row(name, s["stages"][name])
    if s["missing"]:
        L.append(f"  (not computed, so not timed: {', '.join(s['missing'])})")
    if s.get("failed"):
        L.append(f"  ({s['failed']} runs failed: {'; '.join(s['errors'])})")
    L.append(f"  {'imports by package (wall, -X importtime)':<{W}}{'s':>8}")
    for name, v in sorted(s["imports"].items(), key=lambda kv: -kv[1])[:top_imports]:
        row(name, v, 2)
    b = s.get("bare")
    if b and b.get("runs"):
        c = b["calls"]
        L.append(f"  bare script, median of {b['runs']}: {b['process_cpu']:.3f} s CPU = interpreter "
                 f"{b['interpreter']:.3f} + imports (cv2, numpy, yaml) {b['imports']:.3f} + imread "
                 f"{c['imread']:.3f} + detection and the rest {b['detect_and_rest']:.3f} + "
                 f"calibrateCamera {c['calibrateCamera']:.3f} + solvePnP {c['solvePnP']:.3f} + "
                 f"calibrateHandEye {c['calibrateHandEye']:.3f}")
    return "\n".join(L)

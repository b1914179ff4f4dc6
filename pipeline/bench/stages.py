"""`handeye bench pipeline --fresh-process --stages`: where a fresh `handeye calibrate` spends its CPU.

Each run is a new interpreter running this file as a script (so that no package of the project is
imported before the clock starts) that wraps the calibration's stage
functions with CPU-time counters (time.process_time: every thread of the process), times every
module import by its loader (the outermost import only, so nested imports are not counted twice)
and then runs `handeye calibrate CONFIG -o OUT --no-progress` through the command line as a user
would.  A stage's figure includes the imports it triggers; the `imports` column says how much of
it they were.  `format_stages` prints the medians over the runs, nested stages indented under
their parent.

The bare script (`pipeline/bench/bare_script.py`) is broken down the same way beside it
(`bare_child`): its imports, each OpenCV call it makes, and detection as what is left of its main.

The stage list names module attributes looked up at call time (`module:function`); a stage whose
function is gone is reported as missing rather than failing the benchmark.
"""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

# (label, "module:function", depth) in the order they run; depth indents the printout.
STAGES = (
    ("robot poses", "pipeline.run.calibration:read_robot", 1),
    ("camera side", "pipeline.run.calibration:read_camera_side", 1),
    ("detect", "pipeline.run.inputs:_detect", 2),
    ("intrinsics", "pipeline.run.inputs:_intrinsics", 2),
    ("board poses", "pipeline.run.inputs:_board_poses", 2),
    ("associate", "pipeline.run.calibration:associate", 1),
    ("solve", "pipeline.run.calibration:solve_samples", 1),
    ("assess", "pipeline.run.calibration:assess", 1),
    ("uncertainty", "pipeline.run.trust:estimate_uncertainty", 2),
    ("reprojection", "pipeline.run.trust:reprojection", 2),
    ("advice", "pipeline.run.trust:advise", 2),
    ("result context", "pipeline.run.calibration:result_context", 1),
    ("write result", "pipeline.run.calibration:_write", 1),
    ("report", "pipeline.run.calibration:_report", 1),
)


class _ImportClock:
    """A meta-path finder that times each outermost module execution, charged to the stage that
    is running when the import happens."""

    def __init__(self):
        self.depth = 0
        self.total = 0.0
        self.by_stage: dict[str, float] = {}
        self.stage = "start-up"

    def find_spec(self, name, path=None, target=None):
        import importlib.machinery

        for finder in sys.meta_path:
            if finder is self or not hasattr(finder, "find_spec"):
                continue
            spec = finder.find_spec(name, path, target)
            if spec is not None:
                break
        else:
            return None
        loader = spec.loader
        if loader is None or not hasattr(loader, "exec_module") or \
                isinstance(loader, importlib.machinery.BuiltinImporter):
            return spec
        spec.loader = _TimedLoader(loader, self)
        return spec


class _TimedLoader:
    def __init__(self, inner, clock: _ImportClock):
        self.inner, self.clock = inner, clock

    def create_module(self, spec):
        return self.inner.create_module(spec)

    def exec_module(self, module):
        c = self.clock
        c.depth += 1
        t = time.process_time() if c.depth == 1 else 0.0
        try:
            self.inner.exec_module(module)
        finally:
            if c.depth == 1:
                dt = time.process_time() - t
                c.total += dt
                c.by_stage[c.stage] = c.by_stage.get(c.stage, 0.0) + dt
            c.depth -= 1

    def __getattr__(self, name):
        return getattr(self.inner, name)


def _wrap(spec: str, label: str, acc: dict, clock: _ImportClock) -> bool:
    import importlib

    mod_name, fn_name = spec.split(":")
    mod = importlib.import_module(mod_name)
    fn = getattr(mod, fn_name, None)
    if fn is None:
        return False

    def timed(*a, **k):
        outer, clock.stage = clock.stage, label
        t = time.process_time()
        try:
            return fn(*a, **k)
        finally:
            acc[label] = acc.get(label, 0.0) + time.process_time() - t
            clock.stage = outer

    setattr(mod, fn_name, timed)
    return True


def child(config: str, out: str) -> None:
    """Run in a fresh interpreter: time one `handeye calibrate` by stage; print JSON on stdout."""
    import importlib
    import resource

    t_start = time.process_time()          # the interpreter's own start-up
    clock = _ImportClock()
    sys.meta_path.insert(0, clock)
    clock.stage = "cli imports"
    t0 = time.process_time()
    cli_main = importlib.import_module("cli.main")
    t_cli = time.process_time() - t0
    acc: dict[str, float] = {}
    clock.stage = "stage modules"
    t0 = time.process_time()
    missing = [label for label, spec, _ in STAGES if not _wrap(spec, label, acc, clock)]
    t_mods = time.process_time() - t0
    clock.stage = "cli (parse, config, summary)"
    t0 = time.process_time()
    code = cli_main.main(["calibrate", config, "-o", out, "--no-progress"])
    t_main = time.process_time() - t0
    sys.meta_path.remove(clock)
    ru, rc = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    top = sum(acc.get(label, 0.0) for label, _, depth in STAGES if depth == 1)
    print(json.dumps({"code": code, "interpreter": t_start, "cli_imports": t_cli,
                      "stage_modules": t_mods, "main": t_main, "cli_rest": t_main - top,
                      "stages": acc, "imports": clock.by_stage, "imports_total": clock.total,
                      "process_cpu": ru.ru_utime + ru.ru_stime,
                      "children_cpu": rc.ru_utime + rc.ru_stime, "missing": missing}))


BARE_CALLS = ("imread", "calibrateCamera", "solvePnP", "calibrateHandEye")


def bare_child(config: str, out: str) -> None:
    """Run in a fresh interpreter: the bare script's CPU by step (its imports, each OpenCV call
    it makes; detection is what is left of its main); print JSON on stdout."""
    import importlib
    import resource

    t_start = time.process_time()
    t0 = time.process_time()
    import cv2  # noqa: F401  (the script's own imports, timed apart)
    import numpy  # noqa: F401
    import yaml  # noqa: F401
    t_imports = time.process_time() - t0
    acc = {name: 0.0 for name in BARE_CALLS}

    def timed(name, fn):
        def call(*a, **k):
            t = time.process_time()
            try:
                return fn(*a, **k)
            finally:
                acc[name] += time.process_time() - t
        return call

    for name in BARE_CALLS:
        setattr(cv2, name, timed(name, getattr(cv2, name)))
    bare = importlib.import_module("pipeline.bench.bare_script")
    t0 = time.process_time()
    bare.main(config, out)
    t_main = time.process_time() - t0
    ru = resource.getrusage(resource.RUSAGE_SELF)
    print(json.dumps({"interpreter": t_start, "imports": t_imports, "main": t_main, "calls": acc,
                      "detect_and_rest": t_main - sum(acc.values()),
                      "process_cpu": ru.ru_utime + ru.ru_stime}))


def run_bare(config: Path, out_dir: Path, runs: int = 3, env: dict | None = None) -> dict:
    """Medians of `runs` fresh processes of `bare_child`."""
    from pipeline.bench.fresh import child_env

    env = env or child_env()
    out_dir.mkdir(parents=True, exist_ok=True)
    got = []
    for _ in range(runs):
        p = subprocess.run([sys.executable, __file__, "--bare", str(config), str(out_dir / "bare.yaml")],
                           capture_output=True, text=True, env=env, check=False)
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


def run_stages(config: Path, out_dir: Path, runs: int = 3, env: dict | None = None) -> list[dict]:
    """`runs` fresh processes of `child`; their figures."""
    import shutil

    from pipeline.bench.fresh import child_env

    env = env or child_env()
    res = []
    for _ in range(runs):
        run = out_dir / "stages-run"
        if run.exists():
            shutil.rmtree(run)
        p = subprocess.run([sys.executable, __file__, str(config), str(run)], capture_output=True,
                           text=True, env=env, check=False)
        line = (p.stdout.strip().splitlines() or [""])[-1]
        try:
            res.append(json.loads(line))
        except json.JSONDecodeError:
            res.append({"code": p.returncode, "error": (p.stderr.strip().splitlines() or ["?"])[-1]})
    return res


def run_stages_sets(out_dir: str | Path, which: str = "both", runs: int = 3, n: int = 30) -> dict:
    """The stage summary of the committed example and/or the rendered set (as --set chooses)."""
    from pipeline.bench.fresh import bench_configs

    out = Path(out_dir)
    sets = bench_configs(out, which, n)
    res = {}
    for name, cfg in sets.items():
        res[name] = summarise_stages(run_stages(cfg, out / name, runs))
        res[name]["bare"] = run_bare(cfg, out / name, runs)
    return res


def summarise_stages(runs: list[dict]) -> dict:
    """Medians over the runs of each figure (runs that failed are left out)."""
    ok = [r for r in runs if "stages" in r]

    def med(get):
        v = [get(r) for r in ok]
        return float(statistics.median(v)) if v else float("nan")

    out = {"runs": len(ok), "failed": len(runs) - len(ok)}
    for key in ("interpreter", "cli_imports", "stage_modules", "cli_rest", "imports_total",
                "process_cpu", "children_cpu"):
        out[key] = med(lambda r, k=key: r[k])
    out["stages"] = {label: med(lambda r, lb=label: r["stages"].get(lb, 0.0)) for label, _, _ in STAGES}
    labels = {k for r in ok for k in r["imports"]}
    out["imports"] = {k: med(lambda r, k=k: r["imports"].get(k, 0.0)) for k in sorted(labels)}
    out["missing"] = sorted({m for r in ok for m in r.get("missing", [])})
    return out


def format_stages(s: dict) -> str:
    """The median CPU seconds by stage, with the imports each stage triggered."""
    imp = s["imports"]
    L = [f"CPU seconds by stage, median of {s['runs']} fresh processes "
         f"(process {s['process_cpu']:.3f} + children {s['children_cpu']:.3f}; "
         f"all imports {s['imports_total']:.3f})",
         f"  {'stage':<34}{'CPU s':>8}{'imports':>9}"]

    def row(label, value, depth=1, key=None):
        L.append(f"  {'  ' * (depth - 1)}{label:<{34 - 2 * (depth - 1)}}{value:8.3f}"
                 f"{imp.get(key or label, 0.0):9.3f}")

    row("interpreter start-up", s["interpreter"])
    row("cli imports (typer, commands)", s["cli_imports"], key="cli imports")
    row("stage modules imported", s["stage_modules"], key="stage modules")
    row("cli (parse, config, summary)", s["cli_rest"], key="cli (parse, config, summary)")
    for label, _, depth in STAGES:
        row(label, s["stages"][label], depth)
    if s["missing"]:
        L.append(f"  (not found, so not timed: {', '.join(s['missing'])})")
    b = s.get("bare")
    if b and b.get("runs"):
        c = b["calls"]
        L.append(f"  bare script, median of {b['runs']}: {b['process_cpu']:.3f} s CPU = interpreter "
                 f"{b['interpreter']:.3f} + imports (cv2, numpy, yaml) {b['imports']:.3f} + imread "
                 f"{c['imread']:.3f} + detection and the rest {b['detect_and_rest']:.3f} + "
                 f"calibrateCamera {c['calibrateCamera']:.3f} + solvePnP {c['solvePnP']:.3f} + "
                 f"calibrateHandEye {c['calibrateHandEye']:.3f}")
    return "\n".join(L)


if __name__ == "__main__":
    # the script's own folder holds bench/pipeline.py, which would shadow the package
    sys.path[0] = str(Path(__file__).resolve().parents[2])
    if sys.argv[1] == "--bare":
        bare_child(sys.argv[2], sys.argv[3])
    else:
        child(sys.argv[1], sys.argv[2])

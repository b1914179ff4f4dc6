"""`handeye bench speed`: time per solve vs the number of motions, for every method, in one run.

Wall time by `time.perf_counter`, median of `repeats` timed calls after `warmup` untimed ones, on the
paper's data (pipeline.bench.data, normal). Slow methods can be capped at a smaller n (the cap is
printed; OpenCV's methods by default, as they build absolute poses per motion). Ratios are measured
side by side in the same process, the targets' in CPU time: a loaded machine's waits for a core
fall unevenly on a long and a short call, so wall-time ratios move with the load.

Targets (issue 2), checked and printed PASS/FAIL with the measured figure:
  new-mean solve of 100,000 motions within 150 ms;
  at 10,000 motions the new-mean solve at least 5x faster than the converged Batch solve, in CPU
  time (the wall-time ratio, printed beside, grows with the machine's load);
  `new_mean` alone on 100,000 poses within 20 ms;
  the new mean's means and logs of A and B within 10x one read pass over them (CPU time).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import numpy as np

from pipeline.bench import (SolveFn, Table, Written, available_methods, call_solver, default_solver,
                            fmt, machine_load, save_plots, write_csv)
from pipeline.bench.data import PaperDataConfig, make_paper_data, trial_rng
from pipeline.solve.means import (batch_mean, covariance_and_mean_twist, new_mean,
                                  new_mean_of_stack)

OPENCV_METHODS = ("tsai", "park", "horaud", "andreff", "daniilidis")
CSV_COLUMNS = ("kind", "method", "n", "repeat", "time_ms", "status")
SUMMARY_COLUMNS = ("kind", "method", "n", "repeats", "time_ms_median", "time_ms_min", "status")
TARGET_COLUMNS = ("target", "measured", "limit", "unit", "passed")


def all_method_variants() -> tuple[str, ...]:
    """Every method of pipeline.solve, the new mean in its three variants."""
    out = []
    for m in available_methods():
        if m == "new-mean":
            out += ["new-mean:second-order", "new-mean:first-order", "new-mean:exact-log"]
        else:
            out.append(m)
    return tuple(out)


def _default_caps() -> dict:
    # OpenCV's methods get poses chained from the motions and form all O(n^2) pairs of them:
    # seconds at n = 1000 (pipeline.solve refuses more than OPENCV_MAX_MOTIONS).
    return {m: 100 for m in OPENCV_METHODS}


@dataclass(frozen=True)
class SpeedConfig:
    """Settings of the speed benchmark. Defaults in brackets.

    ns             motion counts [(100, 1000, 10000, 100000)]
    methods        solver labels [every method of pipeline.solve.axxb.METHODS, the new mean in its 3
                   variants]
    caps           {method: largest n run} [OpenCV's five methods: 100]
    repeats        timed calls per (method, n), the median is reported [5]
    warmup         untimed calls first [1]
    budget_s       stop repeating a (method, n) once its timed calls took this long (>= 1 call) [5 s]
    seed           data seed [0]
    target_repeats timed calls for each target check [7]
    target_sizes   (large n, ratio n) of the target checks [(100000, 10000): the issue's figures;
                   other sizes are for tests of the harness and are labelled as such]
    """

    ns: tuple[int, ...] = (100, 1_000, 10_000, 100_000)
    methods: tuple[str, ...] = field(default_factory=all_method_variants)
    caps: dict = field(default_factory=_default_caps)
    repeats: int = 5
    warmup: int = 1
    budget_s: float = 5.0
    seed: int = 0
    target_repeats: int = 7
    target_sizes: tuple[int, int] = (100_000, 10_000)

    def __post_init__(self):
        if not self.ns or min(self.ns) < 3:
            raise ValueError(f"ns must be motion counts >= 3, got {self.ns}")
        if self.repeats < 1 or self.target_repeats < 1:
            raise ValueError("repeats must be >= 1")

    @staticmethod
    def quick(**kw) -> "SpeedConfig":
        """Seconds: up to 10,000 motions, 2 repeats; the targets still measured at their n."""
        base = dict(ns=(100, 1_000, 10_000), repeats=2, target_repeats=3, budget_s=1.0,
                    caps={**_default_caps(), "batch": 10_000})
        base.update(kw)
        return SpeedConfig(**base)


@dataclass(frozen=True)
class SpeedResult:
    config: SpeedConfig
    rows: tuple[dict, ...]          # raw: one per timed call (or one per skipped/refused cell)
    targets: tuple[dict, ...]
    load: tuple[str, str] = ("", "")  # machine load at the start and the end of the run

    def summary(self) -> list[dict]:
        out = {}
        for r in self.rows:
            key = (r["kind"], r["method"], r["n"])
            out.setdefault(key, []).append(r)
        res = []
        for (kind, m, n), rs in out.items():
            t = [r["time_ms"] for r in rs if r["status"] == "ok"]
            res.append(dict(kind=kind, method=m, n=n, repeats=len(t),
                            time_ms_median=float(np.median(t)) if t else math.nan,
                            time_ms_min=float(np.min(t)) if t else math.nan,
                            status="ok" if t else rs[0]["status"]))
        return res

    def median(self, method: str, n: int, kind: str = "solve") -> float:
        for s in self.summary():
            if s["kind"] == kind and s["method"] == method and s["n"] == n:
                return s["time_ms_median"]
        return math.nan


def _time_solver(solve, label, A, B, repeats, warmup, budget_s):
    """Timed calls of one solver: list of (time_ms, status)."""
    for _ in range(warmup):
        X, _, status = call_solver(solve, label, A, B)
        if status != "ok":
            return [(math.nan, status)]
    out, spent = [], 0.0
    for _ in range(repeats):
        _, ms, status = call_solver(solve, label, A, B)
        if status != "ok":
            return [(math.nan, status)]
        out.append((ms, "ok"))
        spent += ms / 1e3
        if spent >= budget_s:
            break
    return out


def _time_fn(fn, repeats, warmup):
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append((time.perf_counter() - t0) * 1e3)
    return ts


def _data(n: int, seed: int):
    return make_paper_data(PaperDataConfig(n_samples=n), trial_rng(seed, 30, n))


def run_speed(cfg: SpeedConfig = SpeedConfig(), solve: SolveFn | None = None,
              means: dict | None = None, progress=None) -> SpeedResult:
    """`means`: {"new_mean": fn(T, variant=...), "batch_mean": fn(T)}; default pipeline.solve's."""
    solve = solve or default_solver()
    load_start = machine_load()
    if means is None:
        means = {"new_mean": new_mean, "batch_mean": batch_mean}
    rows = []
    for i, n in enumerate(cfg.ns):
        d = _data(n, cfg.seed)
        for m in cfg.methods:
            cap = cfg.caps.get(m, cfg.caps.get(m.split(":")[0]))
            if cap is not None and n > cap:
                rows.append(dict(kind="solve", method=m, n=n, repeat=0, time_ms=math.nan,
                                 status=f"capped at n={cap}"))
                continue
            for k, (ms, status) in enumerate(_time_solver(solve, m, d.A, d.B, cfg.repeats,
                                                          cfg.warmup, cfg.budget_s)):
                rows.append(dict(kind="solve", method=m, n=n, repeat=k, time_ms=ms, status=status))
        # The means alone, on the n camera motions as poses.
        for v in ("second-order", "first-order", "exact-log"):
            for k, ms in enumerate(_time_fn(lambda: means["new_mean"](d.B, variant=v),
                                            cfg.repeats, cfg.warmup)):
                rows.append(dict(kind="mean", method=f"new_mean:{v}", n=n, repeat=k, time_ms=ms,
                                 status="ok"))
        cap = cfg.caps.get("batch")
        if cap is None or n <= cap:
            for k, ms in enumerate(_time_fn(lambda: means["batch_mean"](d.B),
                                            min(cfg.repeats, 3), cfg.warmup)):
                rows.append(dict(kind="mean", method="batch_mean", n=n, repeat=k, time_ms=ms,
                                 status="ok"))
        if progress:
            progress(i + 1, len(cfg.ns) + 1)
    targets = check_targets(cfg, solve, means)
    if progress:
        progress(len(cfg.ns) + 1, len(cfg.ns) + 1)
    return SpeedResult(config=cfg, rows=tuple(rows), targets=tuple(targets),
                       load=(load_start, machine_load()))


def check_targets(cfg: SpeedConfig, solve: SolveFn, means: dict) -> list[dict]:
    """The four targets, each measured on its own data in this run."""
    reps, out = cfg.target_repeats, []
    n_big, n_ratio = cfg.target_sizes
    d_big = _data(n_big, cfg.seed)
    t = _time_solver(solve, "new-mean:second-order", d_big.A, d_big.B, reps, 1, 1e9)
    ms = float(np.median([x for x, _ in t]))
    out.append(dict(target=f"new-mean solve, {n_big:,} motions", measured=ms, limit=150.0,
                    unit="ms", passed=bool(ms <= 150.0)))
    d_ratio = _data(n_ratio, cfg.seed)
    # Interleaved calls, so a load change on the shared machine hits both sides of the ratio, and
    # CPU time of this process as in stats_over_read: the waits for a core fall far more often on
    # the long Batch call than on the short new-mean one, so the wall ratio grows with the load
    # and would pass on a busy machine what fails on an idle one (it is printed beside).
    cpu_n, cpu_b, wall_n, wall_b = [], [], [], []
    for k in range(reps + 1):
        c0 = time.process_time()
        a = call_solver(solve, "new-mean:second-order", d_ratio.A, d_ratio.B)[1]
        c1 = time.process_time()
        b = call_solver(solve, "batch", d_ratio.A, d_ratio.B)[1]
        c2 = time.process_time()
        if k:                                  # the first round is the warm-up
            cpu_n.append(c1 - c0)
            cpu_b.append(c2 - c1)
            wall_n.append(a)
            wall_b.append(b)
    ratio = float(np.median(cpu_b) / np.median(cpu_n))
    wall = float(np.median(wall_b) / np.median(wall_n))
    out.append(dict(target=f"batch / new-mean solve time, {n_ratio:,} motions", measured=ratio,
                    limit=5.0, unit="x (at least; CPU time)", passed=bool(ratio >= 5.0),
                    note=f"batch / new-mean at {n_ratio:,} motions in wall time: {fmt(wall)}x "
                         f"(medians {fmt(float(np.median(wall_b)))} / "
                         f"{fmt(float(np.median(wall_n)))} ms; it grows with the load)"))
    tm = _time_fn(lambda: means["new_mean"](d_big.B, variant="second-order"), reps, 1)
    ms = float(np.median(tm))
    out.append(dict(target=f"new_mean alone, {n_big:,} poses", measured=ms, limit=20.0,
                    unit="ms", passed=bool(ms <= 20.0)))
    ratio, _, _ = stats_over_read(d_big.A, d_big.B, reps)
    out.append(dict(target=f"new mean's means and logs of A and B, {n_big:,} motions",
                    measured=ratio, limit=STATS_OVER_READ, unit="x one read pass",
                    passed=bool(ratio <= STATS_OVER_READ)))
    return out


STATS_OVER_READ = 10.0


def stats_over_read(A: np.ndarray, B: np.ndarray, repeats: int) -> tuple[float, float, float]:
    """(ratio, ms, ms) of the new mean's statistics of both sets (the means, then the logs about
    them: covariance and mean twist, what the Batch-family solve reads) against one read pass
    over the same bytes (a sum of each stack), median of interleaved calls.  CPU time of this
    process (`time.process_time`): on a shared machine wall time counts the waits for a core,
    which fall unevenly on a 50 ms and a 1 ms call."""
    A, B = np.ascontiguousarray(A, dtype=float), np.ascontiguousarray(B, dtype=float)

    def stats():
        for T in (A, B):
            covariance_and_mean_twist(T, new_mean_of_stack(T, None, "second-order", name="T"))

    def read():
        return A.sum() + B.sum()

    ts, tr = [], []
    for k in range(max(3, repeats) + 1):
        t0 = time.process_time()
        stats()
        t1 = time.process_time()
        read()
        t2 = time.process_time()
        if k:
            ts.append(t1 - t0)
            tr.append(t2 - t1)
    ms_s, ms_r = 1e3 * float(np.median(ts)), 1e3 * float(np.median(tr))
    return ms_s / ms_r, ms_s, ms_r


def speed_tables(res: SpeedResult) -> list[Table]:
    cfg = res.config
    summ = {(s["kind"], s["method"], s["n"]): s for s in res.summary()}
    nm = "new-mean:second-order"

    def cell(kind, m, n):
        s = summ.get((kind, m, n))
        if s is None:
            return "-"
        if s["status"] != "ok":
            return s["status"].split(":")[0] if s["status"].startswith("refused") else s["status"]
        return fmt(s["time_ms_median"])

    rows = []
    ref_n = 10_000 if 10_000 in cfg.ns else max(cfg.ns)
    for m in cfg.methods:
        r = res.median(m, ref_n) / res.median(nm, ref_n) if m != nm else 1.0
        rows.append((m, *[cell("solve", m, n) for n in cfg.ns], fmt(r)))
    caps = [f"{m} capped at n={c}" for m, c in cfg.caps.items()
            if any(n > c for n in cfg.ns) and any(x.split(":")[0] == m or x == m
                                                   for x in cfg.methods)]
    t1 = Table(title=f"solve time (ms, median of up to {cfg.repeats} after {cfg.warmup} warm-up) "
                     "vs number of motions",
               headers=("method", *[f"n={n:,}" for n in cfg.ns], f"x new-mean @{ref_n:,}"),
               rows=tuple(rows), notes=tuple(caps))
    mrows = []
    for m in ("new_mean:second-order", "new_mean:first-order", "new_mean:exact-log", "batch_mean"):
        mrows.append((m, *[cell("mean", m, n) for n in cfg.ns]))
    t2 = Table(title="the means alone (ms) on n poses", headers=("function", *[f"n={n:,}"
                                                                              for n in cfg.ns]),
               rows=tuple(mrows))
    trows = tuple((t["target"], fmt(t["measured"]), f"{'>=' if 'least' in t['unit'] else '<='} "
                   f"{fmt(t['limit'])} {t['unit'].split(' ')[0]}", "PASS" if t["passed"] else "FAIL")
                  for t in res.targets)
    t3 = Table(title="targets (issue 2), measured in this run", headers=("target", "measured",
                                                                        "limit", "result"),
               rows=trows, notes=(f"wall time on a shared machine: {res.load[0]} at the start, "
                                  f"{res.load[1]} at the end of the run",)
               + tuple(t["note"] for t in res.targets if t.get("note"))
               + (() if cfg.target_sizes == (100_000, 10_000) else
                  ("target sizes differ from the issue's (100,000 / 10,000): a harness check only",)))
    return [t1, t2, t3]


def plot_speed(res: SpeedResult, plt):
    fig, axes = plt.subplots(1, 2, figsize=(13, 5), layout="constrained")
    for kind, ax, title in (("solve", axes[0], "solve_axxb"), ("mean", axes[1], "means alone")):
        methods = sorted({s["method"] for s in res.summary() if s["kind"] == kind},
                         key=lambda m: (not m.startswith("new"), m))
        ax.set_prop_cycle(color=plt.cm.tab20.colors[:max(1, len(methods))])
        for m in methods:
            pts = sorted((s["n"], s["time_ms_median"]) for s in res.summary()
                         if s["kind"] == kind and s["method"] == m and s["status"] == "ok")
            if pts:
                ax.plot(*zip(*pts), marker="o", ms=3, label=m)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("number of motions / poses")
        ax.set_ylabel("time (ms, median)")
        ax.set_title(title)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    axes[0].axhline(150, color="r", ls=":", lw=0.8)
    axes[1].axhline(20, color="r", ls=":", lw=0.8)
    return fig


def write_speed(res: SpeedResult, out_dir) -> Written:
    out = Path(out_dir)
    c1 = write_csv(out / "speed.csv", res.rows, CSV_COLUMNS)
    c2 = write_csv(out / "speed_summary.csv", res.summary(), SUMMARY_COLUMNS)
    c3 = write_csv(out / "speed_targets.csv", res.targets, TARGET_COLUMNS)
    png, notes = save_plots((partial(plot_speed, res), out / "speed.png"))
    return Written(csv=(c1, c2, c3), png=png, notes=notes)

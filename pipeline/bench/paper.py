"""`handeye bench paper`: the paper's experiment (the new mean's paper, see docs/solvers.md),
measured side by side.

Normal and uniform data sets of equal covariance (pipeline.bench.data), each method run on 1%, 10%,
..., 100% of the samples of every trial; per solve: rotation error (deg), translation error (mm)
against the ground-truth X, and wall time (ms, perf_counter, after a warm-up call per method).
The paper's own figures (100% of the samples, normal data) are printed beside ours; the paper states
no units, sample count or noise level, so we read its figures as deg / mm / ms and say so.

Pure core `run_paper` (no I/O), `paper_tables` (formatted, not printed), shell `write_paper`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from functools import cached_property, partial
from pathlib import Path

import numpy as np

from . import (OPENCV_LABELS, OPENCV_NOTE, SolveFn, Table, Written, call_solver, default_solver, errors_of, fmt,
               machine_load, nanmedian, save_plots, write_csv)
from .data import DISTRIBUTIONS, PaperDataConfig, make_paper_data, trial_rng

DEFAULT_FRACTIONS = (0.01, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)
DEFAULT_METHODS = ("new-mean:second-order", "new-mean:first-order", "new-mean:exact-log",
                   "batch", "kronecker")

# The paper's figures at 100% of the samples, normal data. Units are not stated in the paper.
# Times: new mean 2115; Batch is 1947 more, Kronecker 143 more.
PAPER_FIGURES = {
    "new-mean:second-order": {"translation": 0.26, "rotation": 0.92, "time": 2115.0},
    "batch": {"translation": 5.61, "rotation": 10.17, "time": 2115.0 + 1947.0},
    "kronecker": {"translation": 0.73, "rotation": 1.48, "time": 2115.0 + 143.0},
}
PAPER_NOTE = ("the paper states no units, sample count or noise level: its figures are shown as "
              "printed (read here as deg / mm / ms) and compare in ratio only")

def paper_figures(method: str) -> dict:
    """The paper's figures for a method label ('new-mean' means its default, second-order)."""
    return PAPER_FIGURES.get("new-mean:second-order" if method == "new-mean" else method, {})


CSV_COLUMNS = ("distribution", "fraction", "n_used", "trial", "method", "rotation_deg",
               "translation_mm", "time_ms", "status")
SUMMARY_COLUMNS = ("distribution", "fraction", "n_used", "method", "trials", "failed",
                   "rotation_deg_median", "translation_mm_median", "time_ms_median",
                   "rotation_deg_p90", "translation_mm_p90")


@dataclass(frozen=True)
class PaperConfig:
    """Settings of the paper benchmark (defaults finish in a few minutes on 2 cores).

    data           the data set model; its `distribution` is replaced by each of `distributions`
    distributions  ("normal", "uniform")
    fractions      shares of `data.n_samples` given to each solver [1%, 10%, ..., 100%]
    trials         independent data sets per distribution [30]
    seed           base seed; trial k of distribution d uses default_rng([seed, d, k]) [0]
    methods        solver labels; "new-mean:<variant>" passes mean_variant [all 3 variants, batch,
                   kronecker]
    """

    data: PaperDataConfig = field(default_factory=PaperDataConfig)
    distributions: tuple[str, ...] = DISTRIBUTIONS
    fractions: tuple[float, ...] = DEFAULT_FRACTIONS
    trials: int = 30
    seed: int = 0
    methods: tuple[str, ...] = DEFAULT_METHODS

    def __post_init__(self):
        if self.trials < 1:
            raise ValueError(f"trials must be >= 1, got {self.trials}")
        if not self.fractions or not all(0 < f <= 1 for f in self.fractions):
            raise ValueError(f"fractions must be in (0, 1], got {self.fractions}")
        for d in self.distributions:
            if d not in DISTRIBUTIONS:
                raise ValueError(f"distribution must be one of {DISTRIBUTIONS}, got {d!r}")
        if not self.methods:
            raise ValueError("no methods to run")

    @staticmethod
    def quick(**kw) -> "PaperConfig":
        """A run of a few seconds: 200 samples, 3 fractions, 3 trials."""
        base = dict(data=PaperDataConfig(n_samples=200), fractions=(0.1, 0.5, 1.0), trials=3)
        base.update(kw)
        return PaperConfig(**base)


@dataclass(frozen=True)
class PaperResult:
    config: PaperConfig
    rows: tuple[dict, ...]
    load: tuple[str, str] = ("", "")  # machine load at the start and the end of the run

    def summary(self) -> list[dict]:
        """Medians (and 90th percentiles) per distribution, fraction and method."""
        return [dict(s) for s in self._summary]

    @cached_property
    def _summary(self) -> tuple[dict, ...]:
        out = []
        groups: dict[tuple, list[dict]] = {}
        for r in self.rows:
            groups.setdefault((r["distribution"], r["fraction"], r["method"]), []).append(r)
        for (dist, frac, method), rs in groups.items():
            rot = np.array([r["rotation_deg"] for r in rs], float)
            tra = np.array([r["translation_mm"] for r in rs], float)
            ok = np.isfinite(rot)
            out.append(dict(
                distribution=dist, fraction=frac, n_used=rs[0]["n_used"], method=method,
                trials=len(rs), failed=int((~ok).sum()),
                rotation_deg_median=nanmedian(rot), translation_mm_median=nanmedian(tra),
                time_ms_median=nanmedian(r["time_ms"] for r in rs),
                rotation_deg_p90=float(np.percentile(rot[ok], 90)) if ok.any() else math.nan,
                translation_mm_p90=float(np.percentile(tra[ok], 90)) if ok.any() else math.nan))
        return tuple(out)

    def at(self, distribution: str, fraction: float, method: str) -> dict | None:
        for s in self._summary:
            if (s["distribution"] == distribution and math.isclose(s["fraction"], fraction)
                    and s["method"] == method):
                return s
        return None


def n_used(n_samples: int, fraction: float) -> int:
    return max(1, int(round(fraction * n_samples)))


def run_paper(cfg: PaperConfig = PaperConfig(), solve: SolveFn | None = None,
              progress=None) -> PaperResult:
    """Run the experiment; `progress(done, total)` is called after each data set if given."""
    solve = solve or default_solver()
    load_start = machine_load()
    # Warm-up: one untimed call per method (imports, caches) on a small data set.
    warm = make_paper_data(replace(cfg.data, n_samples=min(50, cfg.data.n_samples)),
                           trial_rng(cfg.seed, 99, 99))
    for m in cfg.methods:
        call_solver(solve, m, warm.A, warm.B)
    rows = []
    total, done = len(cfg.distributions) * cfg.trials, 0
    for di, dist in enumerate(cfg.distributions):
        dcfg = replace(cfg.data, distribution=dist)
        for trial in range(cfg.trials):
            data = make_paper_data(dcfg, trial_rng(cfg.seed, di, trial))
            for frac in cfg.fractions:
                k = n_used(dcfg.n_samples, frac)
                # The samples are independent draws, so the first k are a random subset.
                A, B = data.A[:k], data.B[:k]
                for m in cfg.methods:
                    X, ms, status = call_solver(solve, m, A, B)
                    rot, tra = errors_of(data.X, X)
                    rows.append(dict(distribution=dist, fraction=float(frac), n_used=k, trial=trial,
                                     method=m, rotation_deg=rot, translation_mm=tra, time_ms=ms,
                                     status=status))
            done += 1
            if progress:
                progress(done, total)
    return PaperResult(config=cfg, rows=tuple(rows), load=(load_start, machine_load()))


def _ratio(a: float, b: float) -> float:
    return a / b if (math.isfinite(a) and math.isfinite(b) and b > 0) else math.nan


def paper_tables(res: PaperResult) -> list[Table]:
    """Ours beside the paper at the full share, the ratios to the new mean, and the error against
    the share of the samples per distribution."""
    cfg = res.config
    full = max(cfg.fractions)
    ref_dist = "normal" if "normal" in cfg.distributions else cfg.distributions[0]
    nm = next((m for m in cfg.methods if m.startswith("new-mean")), None)
    for preferred in ("new-mean", "new-mean:second-order"):
        if preferred in cfg.methods:
            nm = preferred
    tables = [_beside_the_paper(res, ref_dist, full)]
    if nm is not None:
        tables.append(_ratio_table(res, ref_dist, full, nm))
    return tables + [_share_table(res, dist) for dist in cfg.distributions]


def _beside_the_paper(res: PaperResult, ref_dist: str, full: float) -> Table:
    """1. ours vs the paper at 100% (normal)."""
    cfg = res.config
    rows = []
    for m in cfg.methods:
        s = res.at(ref_dist, full, m)
        p = paper_figures(m)
        rows.append((m, fmt(s["rotation_deg_median"]), fmt(p.get("rotation", math.nan)),
                     fmt(s["translation_mm_median"]), fmt(p.get("translation", math.nan)),
                     fmt(s["time_ms_median"]), fmt(p.get("time", math.nan)),
                     f"{s['failed']}/{s['trials']}"))
    n_full = n_used(cfg.data.n_samples, full)
    return Table(
        title=f"paper experiment: {int(round(100 * full))}% of the samples (n={n_full}), "
              f"{ref_dist} data, medians over {cfg.trials} trials - ours beside the paper's",
        headers=("method", "rot deg", "paper rot", "trans mm", "paper trans", "time ms",
                 "paper time", "failed"),
        rows=tuple(rows),
        notes=(PAPER_NOTE, "data: " + replace(cfg.data, distribution=ref_dist).describe(),
               f"times: wall clock per solve after a warm-up call; {res.load[0]} at the start, "
               f"{res.load[1]} at the end of the run")
        + ((OPENCV_NOTE,) if any(m in OPENCV_LABELS for m in cfg.methods) else ()))


def _ratio_table(res: PaperResult, ref_dist: str, full: float, nm: str) -> Table:
    """2. ratios measured side by side in this run vs the paper's ratios."""
    base = res.at(ref_dist, full, nm)
    rrows = []
    for m in res.config.methods:
        if m == nm:
            continue
        s = res.at(ref_dist, full, m)
        p, pn = paper_figures(m), PAPER_FIGURES["new-mean:second-order"]
        rrows.append((f"{m} / {nm}",
                      fmt(_ratio(s["rotation_deg_median"], base["rotation_deg_median"])),
                      fmt(_ratio(p["rotation"], pn["rotation"])) if p else "-",
                      fmt(_ratio(s["translation_mm_median"], base["translation_mm_median"])),
                      fmt(_ratio(p["translation"], pn["translation"])) if p else "-",
                      fmt(_ratio(s["time_ms_median"], base["time_ms_median"])),
                      fmt(_ratio(p["time"], pn["time"])) if p else "-"))
    return Table(
        title="ratios to the new mean (>1: the other method has the larger error / takes longer)",
        headers=("ratio", "rot", "paper rot", "trans", "paper trans", "time", "paper time"),
        rows=tuple(rrows), notes=tuple(verdicts(res, ref_dist, full, nm)))


def _share_table(res: PaperResult, dist: str) -> Table:
    """3. error vs share of the samples, for one distribution."""
    cfg = res.config
    rows = []
    for frac in cfg.fractions:
        cells = []
        for m in cfg.methods:
            s = res.at(dist, frac, m)
            cell = f"{fmt(s['rotation_deg_median'])} / {fmt(s['translation_mm_median'])}"
            if s["failed"]:
                cell += f" ({s['failed']} failed)"
            cells.append(cell)
        rows.append((f"{100 * frac:g}%", str(n_used(cfg.data.n_samples, frac)), *cells))
    return Table(
        title=f"{dist} data: median rotation deg / translation mm vs share of the samples",
        headers=("share", "n", *cfg.methods), rows=tuple(rows))


def verdicts(res: PaperResult, dist: str, frac: float, nm: str) -> list[str]:
    """Plain sentences about who wins, computed from this run's medians (whichever way they fall)."""
    out = []
    base = res.at(dist, frac, nm)
    for m in res.config.methods:
        if m == nm or m.startswith("new-mean"):
            continue
        s = res.at(dist, frac, m)
        for key, unit, name in (("rotation_deg_median", "deg", "rotation"),
                                ("translation_mm_median", "mm", "translation")):
            a, b = s[key], base[key]
            if not (math.isfinite(a) and math.isfinite(b)):
                continue
            if abs(a - b) <= 0.02 * max(a, b):
                out.append(f"{name}: {m} and {nm} about equal ({fmt(a)} vs {fmt(b)} {unit})")
                continue
            who = m if a < b else nm
            out.append(f"{name}: {who} is more accurate ({m} {fmt(a)} vs {nm} {fmt(b)} {unit}, "
                       f"{fmt(max(a, b) / min(a, b))}x)")
        ta, tb = s["time_ms_median"], base["time_ms_median"]
        if math.isfinite(ta) and math.isfinite(tb) and tb > 0:
            out.append(f"time: {m} takes {fmt(ta / tb)}x the time of {nm} "
                       f"({fmt(ta)} vs {fmt(tb)} ms per solve)")
    return out


def plot_paper(res: PaperResult, plt):
    """Figure: rows = distributions, columns = rotation error, translation error, time; medians
    with the 25-75% band, versus the share of the samples."""
    cfg = res.config
    nd = len(cfg.distributions)
    fig, axes = plt.subplots(nd, 3, figsize=(15, 4.2 * nd), squeeze=False, layout="constrained")
    for i, dist in enumerate(cfg.distributions):
        for j, (key, label) in enumerate((("rotation_deg", "rotation error (deg)"),
                                          ("translation_mm", "translation error (mm)"),
                                          ("time_ms", "time per solve (ms)"))):
            ax = axes[i, j]
            for m in cfg.methods:
                xs, med, lo, hi = [], [], [], []
                for frac in cfg.fractions:
                    v = np.array([r[key] for r in res.rows if r["distribution"] == dist
                                  and r["method"] == m and math.isclose(r["fraction"], frac)], float)
                    v = v[np.isfinite(v)]
                    if v.size:
                        xs.append(100 * frac)
                        med.append(np.median(v))
                        lo.append(np.percentile(v, 25))
                        hi.append(np.percentile(v, 75))
                if xs:
                    line, = ax.plot(xs, med, marker="o", ms=3, label=m)
                    ax.fill_between(xs, lo, hi, color=line.get_color(), alpha=0.15)
            ax.set_yscale("log")
            ax.set_xlabel("share of the samples (%)")
            ax.set_ylabel(label)
            ax.set_title(f"{dist} data")
            ax.grid(True, which="both", alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    fig.suptitle(f"paper experiment: {cfg.data.n_samples} samples, {cfg.trials} trials")
    return fig


def write_paper(res: PaperResult, out_dir) -> Written:
    out = Path(out_dir)
    c1 = write_csv(out / "paper.csv", res.rows, CSV_COLUMNS)
    c2 = write_csv(out / "paper_summary.csv", res.summary(), SUMMARY_COLUMNS)
    png, notes = save_plots((partial(plot_paper, res), out / "paper.png"))
    return Written(csv=(c1, c2), png=png, notes=notes)

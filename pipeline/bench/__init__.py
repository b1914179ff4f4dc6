"""Benchmarks of the hand-eye solvers: the paper's experiment, association stress tests, speed.

Each benchmark is a pure core (`run_*`: seeded data in, a frozen result with raw rows out; no I/O,
no printing), a summary into plain `Table`s (the CLI renders them with rich), and a thin shell
(`write_*`) that writes the raw rows as CSV and the plots as PNG into an output folder, atomically.

Units everywhere in results: rotation errors in degrees, translation errors in millimetres, times in
milliseconds, offsets in milliseconds. Ground truth and solver inputs are metres and radians.

This module holds only the helpers the benchmarks share (matplotlib, the optional `bench` extra,
only where a plot is drawn).
"""

from __future__ import annotations

import csv
import math
import os
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np

from pipeline.core.errors import HandEyeError
from pipeline.core.se3 import rotation_error_deg, translation_error_mm
from pipeline.solve.axxb import METHODS, solve_axxb

# The solver signature the benchmarks call: solve(A, B, method=..., **options) -> object with .X.
SolveFn = Callable[..., object]


@dataclass(frozen=True)
class Table:
    """A printable table: a title, column headers, rows of already formatted cells, and notes."""

    title: str
    headers: tuple[str, ...]
    rows: tuple[tuple[str, ...], ...]
    notes: tuple[str, ...] = ()

    def __post_init__(self):
        for r in self.rows:
            if len(r) != len(self.headers):
                raise ValueError(f"table {self.title!r}: row {r!r} has {len(r)} cells, "
                                 f"expected {len(self.headers)}")

    def plain(self) -> str:
        """Fixed-width text rendering (used when rich is not wanted, and in tests)."""
        widths = [max([len(h)] + [len(r[i]) for r in self.rows]) for i, h in enumerate(self.headers)]
        line = "  ".join(h.ljust(w) for h, w in zip(self.headers, widths))
        out = [self.title, line, "-" * len(line)]
        out += ["  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(r, widths)))
                for r in self.rows]
        out += [f"  note: {n}" for n in self.notes]
        return "\n".join(out)


def default_solver() -> SolveFn:
    """The project's `pipeline.solve.axxb.solve_axxb`."""
    return solve_axxb


def available_methods() -> tuple[str, ...]:
    """The solver names of `pipeline.solve.axxb.METHODS`."""
    return tuple(METHODS)


# Method labels: "new-mean" alone means variant second-order; "new-mean:first-order" etc. name the
# variant explicitly. The benchmarks pass the variant through solve_axxb(mean_variant=...).
NEW_MEAN_VARIANTS = ("second-order", "first-order", "exact-log")
CORRESPONDENCE_FREE = ("new-mean", "batch")
OPENCV_LABELS = ("tsai", "park", "horaud", "andreff", "daniilidis")
OPENCV_NOTE = ("OpenCV's methods are fed absolute poses chained from the motions "
               "(pipeline.solve.opencv.chain_poses_from_motions); with independently drawn motions the "
               "chain wanders metres and the noise accumulates along it, so their errors here "
               "measure that adapter on motion data, not OpenCV on a real pose sequence")


def split_label(label: str) -> tuple[str, dict]:
    """'new-mean:exact-log' -> ('new-mean', {'mean_variant': 'exact-log'}); others unchanged."""
    if ":" in label:
        method, variant = label.split(":", 1)
        return method, {"mean_variant": variant}
    return label, {}


def is_correspondence_free(label: str) -> bool:
    return split_label(label)[0] in CORRESPONDENCE_FREE


def call_solver(solve: SolveFn, label: str, A: np.ndarray, B: np.ndarray):
    """Run one solve and time it. Returns (X or None, time_ms, status).

    A solver that refuses the data (any HandEyeError, e.g. a degenerate cloud) is a result, not a
    crash: status carries its message and X is None. Bugs (other exceptions) propagate.
    """
    method, opts = split_label(label)
    t0 = time.perf_counter()
    try:
        res = solve(A, B, method=method, **opts)
    except HandEyeError as exc:
        return None, (time.perf_counter() - t0) * 1e3, f"refused: {exc}"
    dt = (time.perf_counter() - t0) * 1e3
    X = np.asarray(getattr(res, "X", res), dtype=float)
    if X.shape != (4, 4) or not np.all(np.isfinite(X)):
        return None, dt, "non-finite answer"
    return X, dt, "ok"


def errors_of(X_true: np.ndarray, X_est: np.ndarray | None) -> tuple[float, float]:
    """(rotation error deg, translation error mm); NaN when there is no answer."""
    if X_est is None:
        return math.nan, math.nan
    return float(rotation_error_deg(X_true, X_est)), float(translation_error_mm(X_true, X_est))


def nanmedian(values: Iterable[float]) -> float:
    v = np.asarray(list(values), dtype=float)
    v = v[np.isfinite(v)]
    return float(np.median(v)) if v.size else math.nan


def machine_load() -> str:
    """'load 2.31 on 2 cores' (1-minute load average): context for every wall-time figure."""
    try:
        la = os.getloadavg()[0]
    except (OSError, AttributeError):
        return "load unknown"
    return f"load {la:.2f} on {os.cpu_count()} cores"


def fmt(x: float, digits: int = 3) -> str:
    """Compact number for tables: NaN -> '-', large numbers without decimals."""
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    ax = abs(x)
    if ax >= 1000:
        return f"{x:.0f}"
    if ax >= 100:
        return f"{x:.1f}"
    if ax >= 1 or ax == 0:
        return f"{x:.{min(digits, 3)}g}" if ax < 10 else f"{x:.2f}"
    return f"{x:.{digits}g}"


# ----------------------------------------------------------------------------------------- files

def _atomic_target(path: Path):
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    return Path(tmp)


def write_csv(path: Path | str, rows: Sequence[dict], columns: Sequence[str]) -> Path:
    """Write dict rows with exactly `columns` (in that order) atomically; floats at full precision."""
    path = Path(path)
    tmp = _atomic_target(path)
    try:
        with open(tmp, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(columns), extrasaction="raise")
            w.writeheader()
            for r in rows:
                w.writerow({c: r.get(c, "") for c in columns})
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


PLOTS_SKIPPED = "plots skipped: matplotlib is not installed (pip install 'handeye[bench]')"


def pyplot():
    """matplotlib.pyplot on the Agg backend (no display needed); None where matplotlib is missing
    (it is the optional `bench` extra)."""
    try:
        import matplotlib
    except ImportError:
        return None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def save_plots(*plots: tuple[Callable, Path]) -> tuple[tuple[Path, ...], tuple[str, ...]]:
    """Draw each `(draw(plt) -> figure, path)` and save it as PNG atomically: `(paths, notes)`;
    no paths and the note PLOTS_SKIPPED where matplotlib is not installed."""
    plt = pyplot()
    if plt is None:
        return (), (PLOTS_SKIPPED,)
    paths = []
    for draw, path in plots:
        fig = draw(plt)
        path = Path(path)
        tmp = _atomic_target(path)
        try:
            fig.savefig(tmp, format="png", dpi=110, bbox_inches="tight")
            os.replace(tmp, path)
        finally:
            plt.close(fig)
            if tmp.exists():
                tmp.unlink()
        paths.append(path)
    return tuple(paths), ()


@dataclass(frozen=True)
class Written:
    """Files a benchmark shell wrote."""

    csv: tuple[Path, ...] = ()
    png: tuple[Path, ...] = ()
    notes: tuple[str, ...] = ()

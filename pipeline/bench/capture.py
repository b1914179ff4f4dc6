"""`handeye bench capture`: the real-time soak of `handeye capture` against the simulated controller.

The simulated UR controller (fixtures/rtde_sim.py, run as a child process from a source checkout)
streams at its real rate (500 Hz e-Series, 125 Hz CB3) on a loopback address; `run_capture` records
it for `duration_s` through the real ur_rtde client in the real link worker, on the real clock.
What it measures depends on the machine and its load, which is why it is a benchmark and not a
test (tests/test_capture.py runs the same code in lock-step on a virtual clock, exactly).

Figures (from the session's own files, not from the recorder's counters): samples written, the
controller ticks in the recorded window, the kept-tick ratio (samples / ticks), the ticks lost in
runs (1, 2-5, 6-25, more than 25 in a row: the client keeps only the newest of several buffered
packages, so short runs are normal at 500 Hz), the gaps longer than 50 ms (start, end, largest),
and the clock map's latency. Target: a kept-tick ratio of at least `target_ratio` (0.95), printed
PASS/FAIL with the figure and the machine's load.

Pure core: `tick_figures` (timestamps -> runs of lost ticks), `capture_tables`; shell:
`run_capture_bench` (simulator + capture + reading the session back), `write_capture` (CSV).
"""

from __future__ import annotations

import os
import select
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from pipeline.bench import Table, Written, fmt, machine_load, write_csv
from pipeline.capture.recorder import run_capture
from pipeline.capture.session import read_robot_csv
from pipeline.core.errors import InputError

ROOT = Path(__file__).resolve().parents[2]
SIM_MODULE = "fixtures.rtde_sim"
FIGURE_COLUMNS = ("figure", "value", "unit")
GAP_COLUMNS = ("kind", "start_s", "start_host_time", "end_host_time", "gap_s")
RUN_BINS = ((1, 1), (2, 5), (6, 25), (26, None))


@dataclass(frozen=True)
class CaptureBenchConfig:
    """Settings of the capture soak. Defaults in brackets.

    duration_s     seconds recorded [10; quick 3]
    version        simulated controller: e-series (500 Hz) or cb3 (125 Hz) [e-series]
    host           loopback address the simulator listens on (port 30004) [127.0.0.61]
    target_ratio   kept-tick ratio to reach [0.95]
    """

    duration_s: float = 10.0
    version: str = "e-series"
    host: str = "127.0.0.61"
    target_ratio: float = 0.95

    def __post_init__(self):
        if not 0 < self.duration_s <= 3600:
            raise ValueError(f"duration_s must be in (0, 3600] s, got {self.duration_s}")
        if self.version not in ("e-series", "cb3"):
            raise ValueError(f"version must be e-series or cb3, got {self.version!r}")
        if not 0 < self.target_ratio <= 1:
            raise ValueError(f"target_ratio must be in (0, 1], got {self.target_ratio}")

    @staticmethod
    def quick() -> "CaptureBenchConfig":
        return CaptureBenchConfig(duration_s=3.0)


@dataclass(frozen=True)
class CaptureBenchResult:
    config: CaptureBenchConfig
    figures: dict                 # name -> (value, unit)
    gaps: list = field(default_factory=list)     # CaptureSummary.gaps, + start_s into the window
    load: str = ""


def tick_figures(timestamps: np.ndarray, segments: np.ndarray, rate_hz: float) -> dict:
    """Runs of lost ticks between consecutive rows of a segment: {'1': n, '2-5': n, ...} and the
    ticks lost in all."""
    out = {_bin_name(b): 0 for b in RUN_BINS}
    lost = 0
    for s in np.unique(segments):
        ts = timestamps[segments == s]
        if len(ts) < 2 or rate_hz <= 0:
            continue
        missing = np.round(np.diff(ts) * rate_hz).astype(np.int64) - 1
        for m in missing[missing > 0]:
            lost += int(m)
            for b in RUN_BINS:
                if m >= b[0] and (b[1] is None or m <= b[1]):
                    out[_bin_name(b)] += 1
    out["lost"] = lost
    return out


def _bin_name(b) -> str:
    return str(b[0]) if b[0] == b[1] else (f"{b[0]}-{b[1]}" if b[1] else f">{b[0] - 1}")


def _start_simulator(cfg: CaptureBenchConfig, clock_start: float):
    """The simulator as a child process; returns it once it listens."""
    if not (ROOT / "fixtures" / "rtde_sim.py").is_file():
        raise InputError("the capture benchmark runs the simulated controller of a source checkout "
                         "(fixtures/rtde_sim.py), which this installation lacks", path=str(ROOT))
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    proc = subprocess.Popen([sys.executable, "-m", SIM_MODULE, "--host", cfg.host, "--version",
                             cfg.version, "--clock-start", repr(clock_start)], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 30.0
    while time.monotonic() < deadline and proc.poll() is None:
        if select.select([proc.stdout], [], [], 0.1)[0]:
            if proc.stdout.readline().startswith("listening"):
                return proc
    err = proc.stderr.read() if proc.poll() is not None else ""
    _stop(proc)
    raise InputError(f"the simulated controller did not start on {cfg.host}:30004 ({err.strip()[-200:]})",
                     field="--host")


def _stop(proc):
    if proc.poll() is None:
        proc.kill()
    proc.wait(timeout=10)
    for s in (proc.stdout, proc.stderr):
        s.close()


def run_capture_bench(cfg: CaptureBenchConfig) -> CaptureBenchResult:
    """Start the simulator, record `cfg.duration_s` on the real clock, read the session back."""
    load = machine_load()
    proc = _start_simulator(cfg, time.time() - 1000.0)
    try:
        with tempfile.TemporaryDirectory(prefix="handeye-bench-capture-") as tmp:
            s = run_capture(cfg.host, None, Path(tmp) / "session", duration_s=cfg.duration_s)
            d = read_robot_csv(Path(tmp) / "session" / "robot.csv")
    finally:
        _stop(proc)
    ts, seg = d["timestamp"], d["segment"]
    runs = tick_figures(ts, seg, s.rate_hz)
    kept = len(ts) / s.expected_ticks if s.expected_ticks else float("nan")
    gaps = sorted(s.gaps, key=lambda g: -g.gap_s)
    figures = {
        "samples written": (len(ts), ""), "controller ticks in the window": (s.expected_ticks, ""),
        "kept-tick ratio": (kept, ""), "rate": (s.rate_hz, "Hz"), "window": (s.duration_s, "s"),
        "controller time covered": (s.span_s, "s"), "ticks lost": (runs["lost"], ""),
        **{f"runs of {k} lost ticks": (runs[k], "") for k in (_bin_name(b) for b in RUN_BINS)},
        "gaps over 50 ms": (len(gaps), ""),
        "largest gap": (gaps[0].gap_s * 1e3 if gaps else 0.0, "ms"),
        "segments": (s.segments, ""),
        "latency median": (s.clock["segments"][-1]["latency_median_ms"] if s.clock["segments"]
                           else float("nan"), "ms"),
    }
    gaps = [dict(asdict(g), start_s=g.start_host_time - s.window_start) for g in gaps]
    return CaptureBenchResult(cfg, figures, gaps, load)


def capture_tables(res: CaptureBenchResult) -> list[Table]:
    cfg = res.config
    rows = tuple((name, fmt(float(v)) if isinstance(v, float) else str(v), unit)
                 for name, (v, unit) in res.figures.items())
    kept = res.figures["kept-tick ratio"][0]
    ok = kept == kept and kept >= cfg.target_ratio
    notes = (f"target: kept-tick ratio >= {cfg.target_ratio:g}: {'PASS' if ok else 'FAIL'} "
             f"({kept:.4f}); {res.load}",
             "the ur_rtde client applies only the newest of several buffered packages: single lost "
             "ticks are the link, not the recorder")
    out = [Table(f"capture soak: {cfg.version}, {cfg.duration_s:g} s on the real clock",
                 ("figure", "value", "unit"), rows, notes)]
    if res.gaps:
        out.append(Table("gaps over 50 ms (largest first)", ("kind", "start (s into the window)", "gap (ms)"),
                         tuple((g["kind"], fmt(g["start_s"]), fmt(g["gap_s"] * 1e3))
                               for g in res.gaps[:20])))
    return out


def write_capture(res: CaptureBenchResult, out: Path | str) -> Written:
    out = Path(out)
    figs = [{"figure": k, "value": v, "unit": u} for k, (v, u) in res.figures.items()]
    return Written(csv=(write_csv(out / "capture.csv", figs, FIGURE_COLUMNS),
                        write_csv(out / "capture_gaps.csv", res.gaps, GAP_COLUMNS)))

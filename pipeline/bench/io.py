"""`handeye bench io`: how fast a long robot log is read, beside a bare read and numpy.loadtxt.

A seeded ur_rtde recording (`timestamp,host_time,actual_TCP_pose_0..5`, 500 Hz, metres and
rotation vectors, about 100 bytes a row) of the size asked is written once; then, side by side in
one run, the median CPU seconds (`time.process_time`, this process) of: the bare read (bytes in,
UTF-8 decoded), `numpy.loadtxt` on the same file, `read_poses` (pipeline.poses.readers, what
`handeye poses` and every stage use: the whole-column reader, the checks, the series built), the
row-by-row reader on the same text (parse only: the path every file falls back on), and the whole
`handeye poses FILE` process as a user runs it (pipeline.bench.children) beside a bare
`python -c "numpy.loadtxt(FILE)"` process.  Throughput in MB/s (10^6 bytes) of the file.

The bad pose files of fixtures/bad/poses.yaml are then read and each message compared with the
one the manifest records (fragment, line, field), and the big log's poses, times and form read
whole are compared with the row-by-row reader's: the same decisions, the same errors.

Pure core (`run_io` returns rows; the log is written to a temporary folder) and a shell
(`write_io`: CSV).
"""

from __future__ import annotations

import statistics
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from pipeline.bench import Table, Written, fmt, machine_load, write_csv
from pipeline.bench.children import ROOT, child_env, handeye_command, timed
from pipeline.core.errors import InputError

TARGET_MB_S = 100.0
RTDE_HEADER = ("timestamp,host_time," + ",".join(f"actual_TCP_pose_{i}" for i in range(6)))
_ROW_FMT = "%.6f,%.6f,%.9f,%.9f,%.9f,%.9f,%.9f,%.9f"


@dataclass(frozen=True)
class IoConfig:
    """size_mb   the robot log's size, MB (10^6 bytes) [100; quick 5]
    repeats     timed reads of each reader (the median is reported) [3; quick 2]
    row_repeats timed reads by the row-by-row reader (seconds each at 100 MB) [1]
    seed        the trajectory's seed [0]
    bad_manifest the bad files' manifest [fixtures/bad/poses.yaml of this checkout]"""

    size_mb: float = 100.0
    repeats: int = 3
    row_repeats: int = 1
    seed: int = 0
    bad_manifest: Path = ROOT / "fixtures" / "bad" / "poses.yaml"

    def __post_init__(self):
        if not self.size_mb > 0 or self.repeats < 1 or self.row_repeats < 0:
            raise ValueError(f"expected size_mb > 0, repeats >= 1, row_repeats >= 0, got "
                             f"{self.size_mb}, {self.repeats}, {self.row_repeats}")

    @classmethod
    def quick(cls) -> "IoConfig":
        return cls(size_mb=5.0, repeats=2)


def write_robot_log(path: Path, size_bytes: int, seed: int = 0, rate_hz: float = 500.0) -> int:
    """A ur_rtde recording of about `size_bytes` at `rate_hz`: a smooth seeded sweep of the TCP.
    Returns the number of rows."""
    rng = np.random.default_rng(seed)
    n = max(10, int(size_bytes / 100))
    freq = rng.uniform(0.05, 0.3, 6)
    phase = rng.uniform(0, 2 * np.pi, 6)
    amp = np.array([0.2, 0.2, 0.1, 0.3, 0.3, 0.3])
    centre = np.array([0.4, 0.0, 0.4, 2.2, 0.3, -0.2])
    with open(path, "w", encoding="ascii") as fh:
        fh.write(RTDE_HEADER + "\n")
        for lo in range(0, n, 100_000):
            k = np.arange(lo, min(n, lo + 100_000))
            t = 100.0 + k / rate_hz
            pose = centre + amp * np.sin(2 * np.pi * freq * t[:, None] + phase)
            np.savetxt(fh, np.column_stack([t, t + 1234.5, pose]), fmt=_ROW_FMT)
    return n


def _cpu(fn, repeats: int):
    """(median CPU seconds, the last result) of `repeats` calls."""
    times, out = [], None
    for _ in range(repeats):
        t0 = time.process_time()
        out = fn()
        times.append(time.process_time() - t0)
    return statistics.median(times), out


def check_bad_files(manifest: Path) -> list[dict]:
    """Each case of the bad pose files' manifest read by `read_poses`: did it raise InputError
    with the recorded fragment, line and field?  One dict per case."""
    from pipeline.poses.readers import read_poses

    doc = yaml.safe_load(Path(manifest).read_text(encoding="utf-8"))
    folder = Path(manifest).parent / doc["folder"]
    out = []
    for case in doc["cases"]:
        row = dict(file=case["file"], expect=case["expect"], ok=False, message="")
        try:
            read_poses(folder / case["file"], **(case.get("options") or {}))
            row["message"] = "read without an error"
        except InputError as exc:
            row["message"] = str(exc)
            row["ok"] = (case["expect"] in str(exc)
                         and ("line" not in case or exc.line == case["line"])
                         and ("field" not in case or exc.field == case["field"]))
        out.append(row)
    return out


def _same_raw(a, b) -> bool:
    """Two RawPoses hold the same decisions: format, values, lines, times and what was stated."""
    return (a.fmt == b.fmt and a.rot_kind == b.rot_kind and a.rot_default == b.rot_default
            and a.rot_stated == b.rot_stated and a.t_field == b.t_field and a.units == b.units
            and list(a.lines) == list(b.lines) and a.notes == b.notes
            and np.array_equal(a.pos, b.pos) and np.array_equal(a.rot, b.rot)
            and (a.t is None) == (b.t is None) and (a.t is None or np.array_equal(a.t, b.t)))


def run_io(cfg: IoConfig = IoConfig()) -> dict:
    """The timings (rows of reader, median CPU s, MB/s, x bare read), the bad-file checks, and
    whether the log read whole equals the row-by-row reading."""
    from pipeline.poses.readers import read_poses
    from pipeline.poses.text import parse_text, read_pose_source, read_text

    load_start = machine_load()
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "robot_log.csv"
        n_rows = write_robot_log(log, int(cfg.size_mb * 1e6), cfg.seed)
        mb = log.stat().st_size / 1e6
        rows = []

        def add(name, seconds, note=""):
            rows.append(dict(reader=name, cpu_s=seconds, mb_s=mb / seconds if seconds > 0 else
                             float("inf"), note=note))

        bare, _ = _cpu(lambda: log.read_bytes().decode("utf-8"), cfg.repeats)
        add("bare read (bytes + UTF-8 decode)", bare)
        lt, _ = _cpu(lambda: np.loadtxt(log, delimiter=",", skiprows=1), cfg.repeats)
        add("numpy.loadtxt", lt)
        rp, series = _cpu(lambda: read_poses(log, kind="robot"), cfg.repeats)
        add("read_poses (whole columns; `handeye poses`)", rp, f"{len(series)} poses")
        text = read_text(log)
        whole = parse_text(log, read_pose_source(log))      # as read_poses reads it
        same = None
        if cfg.row_repeats:
            rr, by_row = _cpu(lambda: parse_text(log, text, whole_columns=False), cfg.row_repeats)
            add("row by row (the fallback reader; parse only)", rr)
            same = _same_raw(whole, by_row)
        # The two whole processes interleaved, so a change of load hits both alike.
        bare_script = [sys.executable, "-c", "import numpy; numpy.loadtxt("
                       f"{str(log)!r}, delimiter=',', skiprows=1)"]
        runs, bare_runs = [], []
        for _ in range(cfg.repeats):
            runs.append(timed(handeye_command() + ["poses", str(log)], child_env()))
            bare_runs.append(timed(bare_script, child_env()))
        for name, rs in (("`handeye poses FILE` (whole process)", runs),
                         ("`python -c \"numpy.loadtxt(FILE)\"` (whole process)", bare_runs)):
            add(name, statistics.median(r["cpu_s"] for r in rs),
                f"exit {rs[-1]['returncode']}, wall "
                f"{fmt(statistics.median(r['wall_s'] for r in rs))} s")
    for r in rows:
        r["x_bare"] = r["cpu_s"] / bare if bare > 0 else float("nan")
    bad = check_bad_files(cfg.bad_manifest) if Path(cfg.bad_manifest).is_file() else []
    return dict(rows=rows, bad=bad, same_as_rows=same, size_mb=mb, n_rows=n_rows,
                load=f"{load_start} at the start, {machine_load()} at the end",
                read_poses_mb_s=mb / rp if rp > 0 else float("inf"))


def io_tables(res: dict) -> list[Table]:
    rows = tuple((r["reader"], fmt(r["cpu_s"]), fmt(r["mb_s"]), fmt(r["x_bare"]), r["note"])
                 for r in res["rows"])
    ok = res["read_poses_mb_s"] >= TARGET_MB_S
    notes = [f"{'PASS' if ok else 'FAIL'}: read_poses at {fmt(res['read_poses_mb_s'])} MB/s CPU "
             f"(target >= {fmt(TARGET_MB_S)} MB/s) on a {fmt(res['size_mb'])} MB ur_rtde log "
             f"({res['n_rows']} rows)", f"machine load: {res['load']}"]
    procs = {r["reader"]: r["cpu_s"] for r in res["rows"] if "whole process" in r["reader"]}
    if len(procs) == 2:
        cli, bare = procs.values()
        notes.append(f"`handeye poses FILE` takes {fmt(cli / bare)}x the CPU of the bare loadtxt "
                     "process")
    if res["same_as_rows"] is not None:
        notes.append(("PASS" if res["same_as_rows"] else "FAIL") + ": the log read whole holds the "
                     "row-by-row reader's poses, times, lines and form")
    bad = res["bad"]
    if bad:
        n_ok = sum(b["ok"] for b in bad)
        notes.append(f"{'PASS' if n_ok == len(bad) else 'FAIL'}: {n_ok}/{len(bad)} bad pose files "
                     "give the manifest's message, line and field")
        notes += [f"  differs: {b['file']}: {b['message']}" for b in bad if not b["ok"]]
    else:
        notes.append("bad pose files: manifest not found, not checked")
    return [Table("Reading a robot log: median CPU seconds, side by side",
                  ("reader", "CPU s", "MB/s", "x bare read", "note"), rows, tuple(notes))]


def write_io(res: dict, out_dir) -> Written:
    out = Path(out_dir)
    p1 = write_csv(out / "bench_io.csv", res["rows"], ("reader", "cpu_s", "mb_s", "x_bare", "note"))
    p2 = write_csv(out / "bench_io_bad_files.csv", res["bad"], ("file", "ok", "expect", "message"))
    return Written(csv=(p1, p2), png=(), notes=())

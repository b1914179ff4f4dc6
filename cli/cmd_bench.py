"""`handeye bench paper|association|speed|capture|bag|sweep|io|batch`: run a benchmark, print its
tables, write CSV + PNG.

Wiring only: the benchmarks live in pipeline/bench/ (pure cores + file shells). numpy, matplotlib
(optional: the `bench` extra) and OpenCV are imported inside the command bodies so `handeye --help` stays instant.
"""

from __future__ import annotations

import json
import math
import sys
from dataclasses import replace
from pathlib import Path
from typing import Annotated, Optional

import typer

from pipeline.core.errors import InputError

from .app import bench_app

OutOpt = Annotated[Optional[Path], typer.Option("-o", "--out", help="Output folder "
                                                "[default: bench-out/<name>].")]
QuickOpt = Annotated[bool, typer.Option("--quick", help="A small run of a few seconds.")]
SeedOpt = Annotated[int, typer.Option("--seed", help="Base seed of all random data.")]
PlainOpt = Annotated[bool, typer.Option("--plain", help="Plain-text tables instead of rich.")]
MethodsOpt = Annotated[Optional[str], typer.Option(
    "--methods", help="Comma-separated solver labels, or 'all'; 'new-mean:<variant>' picks the mean "
                      "variant (second-order, first-order, exact-log).")]


def _list(text: str | None, kind, field: str):
    """'a,b,c' -> tuple of kind; InputError naming the option on bad input."""
    if text is None:
        return None
    try:
        vals = tuple(kind(x.strip()) for x in text.split(",") if x.strip())
    except ValueError:
        raise InputError(f"expected a comma-separated list of {kind.__name__}, got {text!r}",
                         field=field) from None
    if not vals:
        raise InputError(f"expected at least one value, got {text!r}", field=field)
    return vals


def _methods(text: str | None):
    from pipeline.bench import NEW_MEAN_VARIANTS, available_methods

    if text is not None and text.strip() == "all":
        from pipeline.bench.speed import all_method_variants
        return all_method_variants()
    ms = _list(text, str, "--methods")
    if ms is None:
        return None
    have = available_methods()
    for m in ms:
        base, _, variant = m.partition(":")
        if base not in have or (variant and (base != "new-mean" or variant not in NEW_MEAN_VARIANTS)):
            raise InputError(f"expected solver labels among {', '.join(have)} (new-mean:"
                             f"{'|'.join(NEW_MEAN_VARIANTS)}), got {m!r}", field="--methods")
    return ms


def _config(factory, **kw):
    """Build a frozen config; its validation errors become InputError (exit 2)."""
    try:
        return factory(**kw)
    except (ValueError, TypeError) as exc:
        raise InputError(str(exc), field="options") from None


def _print_tables(tables, plain: bool) -> None:
    if plain:
        for t in tables:
            typer.echo(t.plain())
            typer.echo("")
        return
    from rich.console import Console
    from rich.table import Table as RichTable

    console = Console()
    if not console.is_terminal:
        console = Console(width=200)
    for t in tables:
        rt = RichTable(title=t.title, title_justify="left", caption_justify="left",
                       caption="\n".join(t.notes) if t.notes else None)
        for i, h in enumerate(t.headers):
            rt.add_column(h, justify="left" if i == 0 else "right")
        for r in t.rows:
            rt.add_row(*[_style(c) for c in r])
        console.print(rt)
        console.print()


def _style(cell: str) -> str:
    if cell == "PASS":
        return "[green]PASS[/green]"
    if cell == "FAIL":
        return "[red]FAIL[/red]"
    return cell.replace("[", r"\[")


def _written(w) -> None:
    for p in (*w.csv, *w.png):
        typer.echo(f"wrote {p}")
    for note in w.notes:
        typer.echo(note)


def _progress(label: str):
    """A one-line counter on stderr when it is a terminal (silent in pipes and tests)."""
    if not sys.stderr.isatty():
        return None

    def report(done, total):
        print(f"\r{label}: {done}/{total}", end="" if done < total else "\n", file=sys.stderr,
              flush=True)
    return report


def _data_kw(samples, noise_rot_deg, noise_trans_mm, base):

    kw = {}
    if samples is not None:
        kw["n_samples"] = samples
    if noise_rot_deg is not None:
        kw["noise_rot_rad"] = math.radians(noise_rot_deg)
    if noise_trans_mm is not None:
        kw["noise_trans_m"] = noise_trans_mm / 1000.0
    try:
        return replace(base, **kw)
    except ValueError as exc:
        raise InputError(str(exc), field="options") from None


@bench_app.command("paper")
def bench_paper(
    trials: Annotated[Optional[int], typer.Option(
        help="Trials per distribution [30; quick 3].")] = None,
    samples: Annotated[Optional[int], typer.Option(
        help="Samples per data set [1000; quick 200].")] = None,
    fractions: Annotated[Optional[str], typer.Option(
        help="Comma-separated shares of the samples [0.01,0.1,...,1].")] = None,
    noise_rot_deg: Annotated[Optional[float], typer.Option(
        help="Sensor noise on B, rotation std per axis, deg [0.1].")] = None,
    noise_trans_mm: Annotated[Optional[float], typer.Option(
        help="Sensor noise on B, translation std per axis, mm [1].")] = None,
    methods: MethodsOpt = None,
    seed: SeedOpt = 0,
    out: OutOpt = None,
    quick: QuickOpt = False,
    plain: PlainOpt = False,
):
    """The paper's experiment: normal and uniform clouds, 1%..100% of the samples, errors and times,
    the paper's figures printed beside ours."""
    from pipeline.bench.paper import PaperConfig, paper_tables, run_paper, write_paper

    base = PaperConfig.quick() if quick else PaperConfig()
    kw = dict(data=_data_kw(samples, noise_rot_deg, noise_trans_mm, base.data), seed=seed,
              trials=trials if trials is not None else base.trials,
              fractions=_list(fractions, float, "--fractions") or base.fractions,
              methods=_methods(methods) or base.methods)
    cfg = _config(PaperConfig, **kw)
    res = run_paper(cfg, progress=_progress("bench paper: data sets"))
    w = write_paper(res, out or Path("bench-out") / "paper")
    _print_tables(paper_tables(res), plain)
    _written(w)


@bench_app.command("association")
def bench_association(
    trials: Annotated[Optional[int], typer.Option(help="Base data sets [5; quick 2].")] = None,
    samples: Annotated[Optional[int], typer.Option(
        help="Samples per data set [1000; quick 200].")] = None,
    noise_rot_deg: Annotated[Optional[float], typer.Option(
        help="Sensor noise on B, rotation std per axis, deg [0.1].")] = None,
    noise_trans_mm: Annotated[Optional[float], typer.Option(
        help="Sensor noise on B, translation std per axis, mm [1].")] = None,
    shuffle: Annotated[Optional[str], typer.Option(
        help="Comma-separated shares of B permuted [0,0.1,0.25,0.5,0.75,1].")] = None,
    shift: Annotated[Optional[str], typer.Option(
        help="Comma-separated shifts of B in samples [0,1,2,5,10,20,50].")] = None,
    drop: Annotated[Optional[str], typer.Option(
        help="Comma-separated shares dropped from each side [0,0.01,0.05,0.1,0.2,0.5].")] = None,
    no_async: Annotated[bool, typer.Option(
        "--no-async", help="Leave out the asynchronous-stream (time offset) section.")] = False,
    streams: Annotated[Optional[int], typer.Option(
        help="Asynchronous recordings with drawn settings (robot 125-1000 Hz, camera 10-60 Hz, "
             "offsets +-200 ms, jitter, dropped frames) instead of the grid [0: the grid; 200: "
             "issue 10's acceptance].")] = None,
    methods: MethodsOpt = None,
    seed: SeedOpt = 0,
    out: OutOpt = None,
    quick: QuickOpt = False,
    plain: PlainOpt = False,
):
    """Shuffled, shifted and dropped pairs: where the correspondence-free solvers keep working and the
    pairwise ones fail; plus time offsets of simulated asynchronous streams."""

    from pipeline.bench.association import (AssociationConfig, association_tables,
                                            run_association, write_association)

    base = AssociationConfig.quick() if quick else AssociationConfig()
    kw = dict(data=_data_kw(samples, noise_rot_deg, noise_trans_mm, base.data), seed=seed,
              trials=trials if trials is not None else base.trials,
              shuffle_levels=_list(shuffle, float, "--shuffle") or base.shuffle_levels,
              shift_levels=_list(shift, int, "--shift") or base.shift_levels,
              drop_levels=_list(drop, float, "--drop") or base.drop_levels,
              methods=_methods(methods) or base.methods, run_async=not no_async,
              async_cfg=base.async_cfg if not streams else replace(base.async_cfg, draws=streams))
    cfg = _config(AssociationConfig, **kw)
    res = run_association(cfg, progress=_progress("bench association: data sets"))
    w = write_association(res, out or Path("bench-out") / "association")
    _print_tables(association_tables(res), plain)
    _written(w)


@bench_app.command("speed")
def bench_speed(
    ns: Annotated[Optional[str], typer.Option(
        help="Comma-separated motion counts [100,1000,10000,100000; quick up to 10000].")] = None,
    repeats: Annotated[Optional[int], typer.Option(help="Timed calls per cell [5; quick 2].")] = None,
    opencv_cap: Annotated[Optional[int], typer.Option(
        help="Largest n for OpenCV's methods (O(n^2) pairs inside) [100].")] = None,
    batch_cap: Annotated[Optional[int], typer.Option(
        help="Largest n for the Batch method [none; quick 10000].")] = None,
    methods: MethodsOpt = None,
    seed: SeedOpt = 0,
    out: OutOpt = None,
    quick: QuickOpt = False,
    plain: PlainOpt = False,
):
    """Time per solve vs the number of motions for every method, and the speed targets PASS/FAIL."""
    from pipeline.bench.speed import OPENCV_METHODS, SpeedConfig, run_speed, speed_tables, write_speed

    base = SpeedConfig.quick() if quick else SpeedConfig()
    caps = dict(base.caps)
    if opencv_cap is not None:
        caps.update({m: opencv_cap for m in OPENCV_METHODS})
    if batch_cap is not None:
        caps["batch"] = batch_cap
    kw = dict(ns=_list(ns, int, "--ns") or base.ns, seed=seed, caps=caps,
              repeats=repeats if repeats is not None else base.repeats,
              methods=_methods(methods) or base.methods, target_repeats=base.target_repeats,
              budget_s=base.budget_s)
    cfg = _config(SpeedConfig, **kw)
    res = run_speed(cfg, progress=_progress("bench speed: sizes"))
    w = write_speed(res, out or Path("bench-out") / "speed")
    _print_tables(speed_tables(res), plain)
    _written(w)


@bench_app.command("capture")
def bench_capture(
    duration_s: Annotated[Optional[float], typer.Option(
        "--duration-s", help="Seconds recorded [10; quick 3].")] = None,
    version: Annotated[str, typer.Option(
        help="Simulated controller: e-series (500 Hz) or cb3 (125 Hz).")] = "e-series",
    host: Annotated[str, typer.Option(
        help="Loopback address the simulator listens on (port 30004).")] = "127.0.0.61",
    out: OutOpt = None,
    quick: QuickOpt = False,
    plain: PlainOpt = False,
):
    """The real-time capture soak: `handeye capture` against the simulated controller at its real
    rate; prints the kept-tick ratio (PASS/FAIL against 0.95), the lost-tick runs and the gaps."""
    from pipeline.bench.capture import (CaptureBenchConfig, capture_tables, run_capture_bench,
                                        write_capture)

    base = CaptureBenchConfig.quick() if quick else CaptureBenchConfig()
    cfg = _config(CaptureBenchConfig, duration_s=duration_s if duration_s is not None else base.duration_s,
                  version=version, host=host, target_ratio=base.target_ratio)
    res = run_capture_bench(cfg)
    w = write_capture(res, out or Path("bench-out") / "capture")
    _print_tables(capture_tables(res), plain)
    _written(w)
@bench_app.command("bag")
def bench_bag(
    size_mb: Annotated[float, typer.Option("--size-mb", help="Bag size in MB (10^6 bytes) [2000].")] = 2000.0,
    kind: Annotated[str, typer.Option("--kind", help="ros1 | sqlite3 | mcap [mcap].")] = "mcap",
    width: Annotated[int, typer.Option("--width", help="Image width, px [1920].")] = 1920,
    height: Annotated[int, typer.Option("--height", help="Image height, px [1200].")] = 1200,
    tmp: Annotated[Optional[Path], typer.Option("--tmp", help="Folder for the temporary bags "
                                                "[the system's temporary folder].")] = None,
    seed: SeedOpt = 0,
    out: OutOpt = None,
):
    """Peak memory of `handeye calibrate BAG` on a large bag (and on one an eighth of its size)."""
    from pipeline.bench.bag import BagBenchConfig, format_report, run_bag_bench

    cfg = _config(BagBenchConfig, size_bytes=int(size_mb * 1e6), kind=kind, width=width,
                  height=height, seed=seed)
    res = run_bag_bench(cfg, tmp, echo=lambda m: typer.echo(m, err=True))
    typer.echo(format_report(res))
    folder = out or Path("bench-out") / "bag"
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "bench_bag.json").write_text(json.dumps(res, indent=1))
    typer.echo(f"wrote {folder / 'bench_bag.json'}")
@bench_app.command("sweep")
def bench_sweep(
    count: Annotated[int, typer.Option("--count", help="Simulated sequences.")] = 500,
    bootstrap: Annotated[int, typer.Option(
        "--bootstrap", help="Bootstrap re-solves per sequence (the stated uncertainty).")] = 50,
    pair_check: Annotated[bool, typer.Option(
        "--pair-check/--no-pair-check",
        help="Run the pair check (off: the robust solve measured on its own).")] = True,
    systematic: Annotated[bool, typer.Option(
        "--systematic", help="The systematic conditions instead: robot kinematic error, board "
                             "scale, camera trajectories of unknown scale, camera noise, mixed "
                             "(95 % coverage, confident wrong answers, best classic solver).")] = False,
    only: Annotated[Optional[str], typer.Option(
        "--only", help="With --systematic: only these conditions, comma-separated (noise, "
                       "kinematic, board-scale, unknown-scale, mixed); --count sequences of them, "
                       "the same ones the full sweep solves.")] = None,
    seed: SeedOpt = 0,
    out: OutOpt = None,
    plain: PlainOpt = False,
    condition: Annotated[Optional[list[str]], typer.Option(
        "--condition", help="Instead, --count sequences of each named condition: vo-drift, "
                            "out-of-view, wrist-only, stamp-jitter (repeatable).")] = None,
):
    """Seeded simulated sequences (both setups, stations and continuous motion, noise, views from
    behind, 0-50 % gross outliers) through the solve pipeline: confident wrong answers, refusals,
    median errors against Kronecker and a RANSAC baseline."""
    from pipeline.bench.sweep import (condition_table, run_conditions, run_sweep, sweep_tables,
                                      write_sweep)
    from pipeline.sim.conditions import CONDITIONS

    if count < 1 or bootstrap < 0:
        raise InputError(f"expected --count >= 1 and --bootstrap >= 0, got {count}, {bootstrap}",
                         field="--count")
    unknown = [c for c in condition or () if c not in CONDITIONS]
    if unknown:
        raise InputError(f"expected conditions among {', '.join(CONDITIONS)}, got "
                         f"{', '.join(unknown)}", field="--condition")
    if only is not None and not systematic:
        raise InputError("expected --only with --systematic", field="--only")
    if systematic:
        from pipeline.bench.sweep import (SYSTEMATIC_CONDITIONS, run_systematic_sweep,
                                          systematic_tables)

        chosen = None if only is None else [c.strip() for c in only.split(",") if c.strip()]
        wrong = [c for c in chosen or () if c not in SYSTEMATIC_CONDITIONS]
        if chosen is not None and (wrong or not chosen):
            raise InputError(f"expected --only among {', '.join(SYSTEMATIC_CONDITIONS)}, got "
                             f"{only!r}", field="--only")
        res = run_systematic_sweep(count, seed=seed, bootstrap=bootstrap, only=chosen,
                                   progress=_progress("bench sweep: sequences"))
        path = write_sweep(res, out or Path("bench-out") / "sweep-systematic")
        _print_tables(systematic_tables(res), plain)
        typer.echo(f"wrote {path}")
        return
    if condition:
        res = run_conditions(condition, count, seed=seed, bootstrap=bootstrap,
                             progress=_progress("bench sweep: sequences"))
    else:
        res = run_sweep(count, seed=seed, bootstrap=bootstrap, pair_check=pair_check,
                        progress=_progress("bench sweep: sequences"))
    path = write_sweep(res, out or Path("bench-out") / "sweep")
    _print_tables((*sweep_tables(res), *((condition_table(res),) if condition else ())), plain)
    typer.echo(f"wrote {path}")


@bench_app.command("io")
def bench_io(
    size_mb: Annotated[Optional[float], typer.Option(
        "--size-mb", help="Size of the robot log read, MB (10^6 bytes) [100; quick 5].")] = None,
    repeats: Annotated[Optional[int], typer.Option(help="Timed reads per reader [3; quick 2].")] = None,
    row_repeats: Annotated[Optional[int], typer.Option(
        "--row-repeats", help="Timed reads by the row-by-row reader (0: leave it out) [1].")] = None,
    seed: SeedOpt = 0,
    out: OutOpt = None,
    quick: QuickOpt = False,
    plain: PlainOpt = False,
):
    """A long ur_rtde log read by `handeye poses`' reader beside a bare read and numpy.loadtxt
    (median CPU s, MB/s, PASS/FAIL against 100 MB/s), and the bad pose files' messages checked."""
    from pipeline.bench.io import IoConfig, io_tables, run_io, write_io

    base = IoConfig.quick() if quick else IoConfig()
    cfg = _config(IoConfig, size_mb=size_mb if size_mb is not None else base.size_mb,
                  repeats=repeats if repeats is not None else base.repeats,
                  row_repeats=row_repeats if row_repeats is not None else base.row_repeats,
                  seed=seed)
    res = run_io(cfg)
    w = write_io(res, out or Path("bench-out") / "io")
    _print_tables(io_tables(res), plain)
    _written(w)


@bench_app.command("batch")
def bench_batch(
    configs: Annotated[Optional[int], typer.Option(help="Configs in the batch [8; quick 4].")] = None,
    jobs: Annotated[int, typer.Option(help="The parallel side's --jobs [2].")] = 2,
    repeats: Annotated[Optional[int], typer.Option(help="Timed runs per side [2; quick 1].")] = None,
    seed: SeedOpt = 0,
    out: OutOpt = None,
    quick: QuickOpt = False,
    plain: PlainOpt = False,
):
    """`handeye calibrate FOLDER` with --jobs 1 and --jobs N side by side (median wall time, the
    ratio PASS/FAIL against 0.6x), and the two summaries compared."""
    from pipeline.bench.batch import (BatchBenchConfig, batch_bench_tables, run_batch_bench,
                                      write_batch_bench)

    base = BatchBenchConfig.quick() if quick else BatchBenchConfig()
    cfg = _config(BatchBenchConfig, configs=configs if configs is not None else base.configs,
                  jobs=jobs, repeats=repeats if repeats is not None else base.repeats,
                  poses=base.poses, bootstrap=base.bootstrap, seed=seed)
    res = run_batch_bench(cfg)
    w = write_batch_bench(res, out or Path("bench-out") / "batch")
    _print_tables(batch_bench_tables(res), plain)
    _written(w)

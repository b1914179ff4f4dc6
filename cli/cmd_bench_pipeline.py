"""`handeye bench pipeline`: the whole `handeye calibrate` against the bare OpenCV calls it needs.

Wiring and formatting only: the benchmarks are pipeline.bench.pipeline, pipeline.bench.fresh
and pipeline.bench.stages.  No numpy/cv2 at import time
(`handeye --help` stays instant).
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from .app import bench_app


@bench_app.command("pipeline")
def bench_pipeline_cmd(
    n: int = typer.Option(30, "--n", help="Images in the rendered eye-in-hand set."),
    size: str = typer.Option("1280x720", "--size", help="Image size WIDTHxHEIGHT."),
    repeats: int = typer.Option(3, "--repeats", help="Rounds; medians are reported."),
    seed: int = typer.Option(0, "--seed", help="Seed of the rendered set."),
    help_repeats: int = typer.Option(5, "--help-repeats", help="Runs of `handeye --help` timed."),
    out: Optional[Path] = typer.Option(None, "-o", "--out", help="Output folder (keeps the "
                                       "rendered set) [default: bench-out/pipeline]."),
    fresh_process: bool = typer.Option(False, "--fresh-process", help="Instead: whole fresh "
                                       "processes, `handeye calibrate` with its defaults against a "
                                       "bare-OpenCV script, interleaved pairs, CPU and wall ratios."),
    which: str = typer.Option("both", "--set", help="With --fresh-process: example (the committed "
                              "eye-in-hand set), rendered (--n views 1280x720) or both."),
    pairs: int = typer.Option(5, "--pairs", help="With --fresh-process: interleaved pairs."),
    stages: bool = typer.Option(False, "--stages", help="With --fresh-process: instead of the "
                                "pairs, CPU seconds by stage (and the imports by package) over "
                                "--pairs fresh `handeye calibrate` processes."),
):
    """End-to-end time of `handeye calibrate` vs bare OpenCV (detection, calibrateCamera, PnP),
    per stage, warm rerun, and `handeye --help` wall time."""
    from pipeline.core.errors import InputError

    try:
        w, h = (int(v) for v in size.lower().split("x"))
        if w < 64 or h < 64:
            raise ValueError
    except ValueError:
        raise InputError(f"expected WIDTHxHEIGHT of at least 64x64, got {size!r}", field="--size") from None
    if n < 5:
        raise InputError(f"expected at least 5 images, got {n}", field="--n")
    if repeats < 1:
        raise InputError(f"expected at least 1 repeat, got {repeats}", field="--repeats")
    out = out or Path("bench-out") / "pipeline"
    if fresh_process:
        if which not in ("example", "rendered", "both"):
            raise InputError(f"expected example, rendered or both, got {which!r}", field="--set")
        if pairs < 1:
            raise InputError(f"expected at least 1 pair, got {pairs}", field="--pairs")
        if stages:
            from pipeline.bench.stages import format_stages, run_stages_sets

            for name, summary in run_stages_sets(out, which=which, runs=pairs, n=n).items():
                typer.echo(f"[{name}] " + format_stages(summary))
            return
        from pipeline.bench.fresh import format_fresh, run_fresh

        res = run_fresh(out, which=which, pairs=pairs, n=n, echo=lambda m: typer.echo(m, err=True))
        for name, summary in res.items():
            typer.echo(f"[{name}] " + format_fresh(summary))
        typer.echo(f"\nwritten: {out / 'bench_fresh.json'}")
        return
    from pipeline.bench.pipeline import format_report, run_bench

    s = run_bench(out, n=n, size=(w, h), repeats=repeats, seed=seed, help_repeats=help_repeats,
                  echo=lambda m: typer.echo(m, err=True))
    typer.echo(format_report(s))
    typer.echo(f"\nwritten: {out / 'bench_pipeline.json'}, {out / 'bench_pipeline.csv'}")

"""The Typer application objects. Kept free of heavy imports so that `handeye --help` parses and
prints without numpy or OpenCV: command modules import those inside the command bodies only."""

import typer

app = typer.Typer(
    name="handeye",
    help="Hand-eye calibration: board photos + robot poses -> T_tcp_cam (eye-in-hand) or "
         "T_base_cam (eye-to-hand), with a result file and a report that says how far to trust it.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,  # plain click help: the rich formatter would load rich for every --help
)

bench_app = typer.Typer(help="Benchmarks: print tables, write CSV and PNG plots.", no_args_is_help=True,
                        rich_markup_mode=None)
app.add_typer(bench_app, name="bench")

"""The CLI error boundary: known errors become one line and their exit code; bugs keep a traceback."""

import subprocess
import sys

import pytest
import typer

from cli.main import main, run
from pipeline.core.errors import DetectionError, InputError, RobotLinkError, SolveError, SyncError

demo = typer.Typer()


@demo.command("fail")
def _fail(kind: str):
    errors = {
        "input": InputError("expected a number", path="poses.csv", line=7, field="x"),
        "solve": SolveError("rotation covariance is nearly isotropic", {"eigenvalue_gap": 1e-5, "n": 12}),
        "sync": SyncError("no overlap"),
        "detect": DetectionError("no board in 12 images"),
        "robot": RobotLinkError("cannot reach 10.0.0.2"),
    }
    if kind == "bug":
        raise ZeroDivisionError("a real bug")
    raise errors[kind]


@demo.command("ok")
def _ok():
    pass


@pytest.mark.parametrize("kind, code", [("input", 2), ("solve", 3), ("sync", 3), ("detect", 2), ("robot", 2)])
def test_known_errors_are_one_line_and_their_exit_code(kind, code, capsys):
    assert run(demo, ["fail", kind]) == code
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("handeye: error: ")


def test_input_error_names_file_line_and_field(capsys):
    run(demo, ["fail", "input"])
    assert "poses.csv, line 7, field 'x': expected a number" in capsys.readouterr().err


def test_solve_error_carries_its_figures(capsys):
    run(demo, ["fail", "solve"])
    assert "eigenvalue_gap=1e-05, n=12" in capsys.readouterr().err


def test_bugs_keep_their_traceback():
    with pytest.raises(ZeroDivisionError):
        run(demo, ["fail", "bug"])


def test_usage_errors_exit_2_and_success_exits_0():
    assert run(demo, ["nonsense"]) == 2
    assert run(demo, ["ok"]) == 0
    assert main(["--help"]) == 0


def test_help_does_not_import_heavy_modules():
    code = ("import sys; from cli.main import main; main(['--help']); "
            "heavy = [m for m in ('cv2', 'numpy', 'matplotlib', 'rtde_receive', 'scipy') if m in sys.modules]; "
            "print('HEAVY', heavy)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert "HEAVY []" in out


def _commands(command, path=()):
    yield path, command
    for name, sub in (getattr(command, "commands", None) or {}).items():
        yield from _commands(sub, path + (name,))


def _number_options():
    """(command path, option, its positional arguments as dummies) of every int/float option, as
    each command's help shows them (`--bootstrap <int>`)."""
    import contextlib
    import io
    import re

    from cli.main import app

    for path, cmd in _commands(typer.main.get_command(app)):
        if getattr(cmd, "commands", None):
            continue
        with contextlib.redirect_stdout(io.StringIO()) as out:
            assert main([*path, "--help"]) == 0
        args = ["x"] * sum(p.param_type_name == "argument" for p in cmd.params)
        for opt in re.findall(r"(--[\w-]+) <(?:int|float)>", out.getvalue()):
            yield pytest.param(path, opt, args, id=" ".join(path + (opt,)))


@pytest.mark.parametrize("path, opt, args", list(_number_options()))
def test_a_bad_number_is_one_usage_error_naming_the_option(path, opt, args, capsys):
    assert main([*path, *args, opt, "twelve"]) == 2
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.startswith("Error:")]
    assert len(lines) == 1 and f"'{opt}'" in lines[0] and "Traceback" not in err, err


def test_help_of_a_command_still_works(capsys):
    assert main(["calibrate", "--help"]) == 0
    out = capsys.readouterr().out
    assert "--bootstrap" in out and "--offset-s" in out

"""cli/light.py: the invoked command alone is built, and behaves as in the full application; the
plain options of every command convert to what typer's own (pydantic) path gives them, without
importing pydantic; a bad number is one usage error naming the option."""

import math
import subprocess
import sys
from pathlib import Path

import pytest
import typer
from hypothesis import given, settings
from hypothesis import strategies as st

from cli import light
from cli.main import app, main

ROOT = Path(__file__).resolve().parents[1]

needs_mechanism = pytest.mark.skipif(
    light._RuntimeParam is None, reason="this typer converts with click types (no pydantic)")

# Representative command-line spellings of each plain kind (strings as the parser hands them).
VALID = {
    "str": ["abc", "", "a b", "-x", "ÄÖ/ü"],
    "int": ["0", "42", "-3", "+7", "007", "123456789012345678901234567890"],
    "float": ["1.5", "-2e-3", "3", ".5", "5.", "1E3", "+0.25", "-0", "1e400"],
    "path": ["a/b.yaml", "-", "", "/", "examples/eye_in_hand/config.yaml", "dir with space/x"],
    "bool": [True, False],
}
# Valid spellings the light path leaves to typer (they must still mean what they meant).
ODD = {"int": [" 5", "1_000", "3.0"], "float": ["inf", "-Infinity", " 2.5", "1_0.5"],
       "path": [Path("already/a/path")]}


def _commands(command, path=()):
    yield path, command
    for name, sub in (getattr(command, "commands", None) or {}).items():
        yield from _commands(sub, path + (name,))


def _light_params():
    command = typer.main.get_command(app)
    light.lighten(command)
    return [(path, cmd, p) for path, cmd in _commands(command) for p in cmd.params]


def _typer_way(param, value, ctx):
    from typer._coercion import build_runtime_param

    return build_runtime_param(param.type_descriptor).coerce(value, param=param, ctx=ctx)


def _same(a, b):
    if isinstance(a, float) and math.isnan(a):
        return isinstance(b, float) and math.isnan(b)
    return type(a) is type(b) and a == b


def _ctx(cmd):
    return cmd.context_class(cmd, info_name="handeye")


@needs_mechanism
def test_every_parameter_of_every_command_gets_the_light_path():
    params = _light_params()
    assert len(params) > 100
    plain = [p for _, _, p in params if isinstance(p._runtime_param, light.LightParam)]
    left = [f"{' '.join(path)} {p.name}" for path, _, p in params if p not in plain]
    assert not left, f"parameters left on typer's pydantic path: {left}"


@needs_mechanism
def test_valid_values_coerce_as_typer_itself_does():
    checked = 0
    for path, cmd, p in _light_params():
        ctx = _ctx(cmd)
        kind = p._runtime_param.kind
        leaf = kind.rpartition(":")[2]
        values = VALID[leaf] + ODD.get(leaf, []) + [None, p.default]
        if kind.startswith("list:"):
            values = [tuple(VALID[leaf][:3]), (VALID[leaf][0],), None]
        for v in values:
            if isinstance(v, bool) and leaf != "bool":
                continue
            got, want = p._runtime_param.coerce(v, param=p, ctx=ctx), _typer_way(p, v, ctx)
            if isinstance(want, list):
                assert type(got) is list and all(_same(g, w) for g, w in zip(got, want)) \
                    and len(got) == len(want), (path, p.name, v, got, want)
            else:
                assert _same(got, want), (path, p.name, v, got, want)
            checked += 1
    assert checked > 500


def _outcome(fn):
    try:
        return "value", fn()
    except typer.BadParameter as exc:
        return "error", exc.format_message()


_CALIBRATE = {}


@needs_mechanism
@settings(max_examples=300, deadline=None)
@given(text=st.text(alphabet="0123456789+-.eE_ x", max_size=8))
def test_number_spellings_agree_with_typer_values_and_errors(text):
    if not _CALIBRATE:
        _CALIBRATE.update({p.name: (cmd, p) for path, cmd, p in _light_params()
                           if path == ("calibrate",)})
    for name in ("bootstrap", "offset_s"):
        cmd, p = _CALIBRATE[name]
        ctx = _ctx(cmd)
        got = _outcome(lambda: p._runtime_param.coerce(text, param=p, ctx=ctx))
        want = _outcome(lambda: _typer_way(p, text, ctx))
        assert got[0] == want[0], (name, text, got, want)
        if got[0] == "value":
            assert _same(got[1], want[1]), (name, text, got, want)
        else:
            assert got[1] == want[1]


def _number(p) -> bool:
    desc = getattr(p, "type_descriptor", None)   # typer 0.29+; before, a click type
    return desc.annotation in (int, float) if desc is not None else p.type.name in ("int", "integer", "float")


def _number_options():
    """(command path, option, its positional arguments as dummies) of every int/float option."""
    command = typer.main.get_command(app)
    for path, cmd in _commands(command):
        args = ["x"] * sum(isinstance(a, typer.core.TyperArgument) for a in cmd.params)
        for p in cmd.params:
            if isinstance(p, typer.core.TyperOption) and _number(p):
                yield pytest.param(path, p.opts[-1], args, id=" ".join(path + (p.opts[-1],)))


@pytest.mark.parametrize("path, opt, args", list(_number_options()))
def test_a_bad_number_is_one_usage_error_naming_the_option(path, opt, args, capsys):
    assert main([*path, *args, opt, "twelve"]) == 2
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.startswith("Error:")]
    assert len(lines) == 1 and f"'{opt}'" in lines[0] and "Traceback" not in err, err


def test_a_calibrate_parse_imports_no_pydantic(tmp_path):
    code = ("import sys\nfrom cli.main import main\n"
            f"rc = main(['calibrate', {str(tmp_path / 'missing.yaml')!r}, '-o', {str(tmp_path)!r}, "
            "'--bootstrap', '12', '--offset-s', '0.25', '--no-progress'])\n"
            "print(rc, 'pydantic' in sys.modules)\n")
    p = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert p.stdout.split() == ["2", "False"], p.stdout + p.stderr
    assert "missing.yaml" in p.stderr


def test_help_of_a_command_still_works(capsys):
    assert main(["calibrate", "--help"]) == 0
    out = capsys.readouterr().out
    assert "--bootstrap" in out and "--offset-s" in out


@pytest.mark.parametrize("args, built", [
    (["calibrate", "x.yaml"], {"calibrate"}), (["bench", "pipeline"], {"bench"}),
    (["--help"], None), ([], None), (["nonsense"], None), (["calibrat"], None)])
def test_only_the_named_command_is_built(args, built):
    names = set(light.light_command(app, args).commands)
    assert names == (built or set(typer.main.get_command(app).commands))
    assert len(names) > 5 or built


@pytest.mark.parametrize("args", [[], ["--help"]])
def test_the_help_listing_reads_as_the_whole_applications(args, capsys, monkeypatch):
    listing = light.light_command(app, args)
    assert all(not cmd.params for _, cmd in _commands(listing)), "stand-ins have no parameters"
    code = main(args)
    shown = capsys.readouterr()
    monkeypatch.setattr(light, "_stand_ins", lambda application: application)  # the whole build
    assert main(args) == code
    whole = capsys.readouterr()
    assert (shown.out, shown.err) == (whole.out, whole.err)
    assert "calibrate" in shown.out + shown.err and "Commands:" in shown.out + shown.err


@pytest.mark.parametrize("args", [["calibrate", "--help"], ["bench", "--help"],
                                  ["bench", "pipeline", "--help"], ["report", "--help"]])
def test_a_command_alone_helps_as_in_the_whole_application(args, capsys):
    assert main(args) == 0
    alone = capsys.readouterr().out
    typer.main.get_command(app)(args=args, standalone_mode=False, prog_name="handeye")
    assert alone == capsys.readouterr().out and "Usage: handeye " + args[0] in alone

"""The click command one `handeye` invocation runs, built light: only the command the arguments
name, its plain option values converted without pydantic.

Typer builds the click command of every registered command (their signatures and type hints)
before it parses anything: ~20 ms CPU for our twenty commands. When the first argument names one
command or group, `light_command` builds the group with that one alone; for `handeye` and
`handeye --help`, which only list the commands, it builds them with stand-in callbacks of the same
name and docstring and no parameters; for anything else (another option first, an unknown word)
it builds them all. Help and errors read as typer makes them for the whole application.

typer 0.29 converts every parameter through `_TyperParameter.get_runtime_param()`, which builds a
pydantic TypeAdapter per parameter (and caches it on the parameter as `_runtime_param`), even for
an option left at None: ~0.12 s CPU of imports in every `handeye` process, for options that are
plain str, int, float, bool and Path values. `light_command` gives each plain parameter a
`_runtime_param` of its own first. That converts the usual spellings itself (a str; digits for an
int; a decimal number for a float; a str path, then typer's own path checks) and hands every other
value to the runtime parameter typer would have built (built then), so odd but valid spellings
("1_000", " 3", "inf") mean what they meant and a bad value gets typer's own message:
`Invalid value for '--bootstrap': ...`, exit 2. Where the installed typer has no such mechanism
(older typer converts with click types, without pydantic), the parameters stay as they are; so
does a parameter that is not plain (a parser, min/max, choices, files, dates, a path_type).
"""

from __future__ import annotations

from pathlib import Path

try:
    from dataclasses import dataclass, fields

    from typer._coercion import RuntimeParam as _RuntimeParam
    from typer._coercion import build_runtime_param as _build_runtime_param
    from typer._param_types import coerce_cli_path as _coerce_cli_path
    from typer.core import _TyperParameter
except ImportError:  # typer before 0.29: nothing to do
    _RuntimeParam = None
else:  # the contract this module relies on, as typer 0.29 has it; anything else: typer's own way
    if [f.name for f in fields(_RuntimeParam)] != ["parameter_info", "annotation"] or \
            _RuntimeParam._coerce_value.__code__.co_varnames[:4] != ("self", "value", "param", "ctx") \
            or not hasattr(_TyperParameter, "get_runtime_param"):
        _RuntimeParam = None

_MISS = object()  # "not a value this module converts": typer's own runtime parameter decides


def light_command(application, args):
    """The click command that runs a Typer `application` on the command line `args`: only the
    command `args` names, plain parameters converted without pydantic where typer would use it."""
    from typer.main import get_command, get_group

    only = _invoked_only(application, args)
    if only is None and list(args) in ([], ["--help"]) and _plain_group(application):
        only = _stand_ins(application)       # the help listing alone: no command's parameters
    command = get_group(only) if only is not None else get_command(application)
    if _RuntimeParam is not None:
        lighten(command)
    return command


def _invoked_only(application, args):
    """A copy of `application` that holds only the command or group named by the first of `args`;
    None when typer would not make a plain group of `application` or no one command is named."""
    import copy

    from typer.main import get_command_name

    word = args[0] if args else None
    if not isinstance(word, str) or word.startswith("-") or not _plain_group(application):
        return None
    commands = [c for c in application.registered_commands if c.callback is not None and
                (c.name or get_command_name(c.callback.__name__)) == word]
    groups = [g for g in application.registered_groups if g.name == word]
    if len(commands) + len(groups) != 1 or any(g.name is None for g in application.registered_groups):
        return None
    only = copy.copy(application)
    only.registered_commands, only.registered_groups = commands, groups
    return only


def _plain_group(application) -> bool:
    """Whether typer makes a group of `application` without completion options (get_command)."""
    return bool(application.registered_callback or application.info.callback or
                application.registered_groups or len(application.registered_commands) > 1) and \
        not getattr(application, "_add_completion", True)


def _stand_ins(application):
    """A copy of `application` (and of its groups) whose commands have stand-in callbacks with the
    same name and docstring and no parameters: what `handeye --help` lists, ~20 ms cheaper."""
    import copy

    only = copy.copy(application)
    only.registered_commands = []
    for info in application.registered_commands:
        info = copy.copy(info)
        if info.callback is not None:
            info.callback = _stand_in(info.callback)
        only.registered_commands.append(info)
    only.registered_groups = []
    for group in application.registered_groups:
        group = copy.copy(group)
        if group.typer_instance is not None:
            group.typer_instance = _stand_ins(group.typer_instance)
        only.registered_groups.append(group)
    return only


def _stand_in(callback):
    def stand_in():  # pragma: no cover - never invoked: the listing only reads its name and doc
        raise RuntimeError("a help stand-in was invoked")

    for name in ("__name__", "__qualname__", "__module__", "__doc__"):
        setattr(stand_in, name, getattr(callback, name, None))
    return stand_in


def lighten(command) -> None:
    """Light conversion for the plain parameters of `command` and its subcommands, and for the
    --help option click makes on first use (typer 0.29+; the caller checks `_RuntimeParam`)."""
    for param in command.params:
        _lighten_param(param)
    original = getattr(command, "get_help_option", None)
    if original is not None:
        def get_help_option(ctx):
            option = original(ctx)
            if option is not None:
                _lighten_param(option)
            return option

        command.get_help_option = get_help_option
    for sub in (getattr(command, "commands", None) or {}).values():
        lighten(sub)


def _lighten_param(param) -> None:
    kind = plain_kind(param)
    if kind is not None:
        param._runtime_param = LightParam(parameter_info=param.type_descriptor.parameter_info,
                                          annotation=param.type_descriptor.annotation, kind=kind)


def plain_kind(param) -> str | None:
    """"str", "int", "float", "bool" or "path" (with "list:" before it for a list of them) when
    `param` is a typer parameter this module may convert; else None."""
    if not isinstance(param, _TyperParameter) or getattr(param, "_runtime_param", False) is not None:
        return None
    desc = getattr(param, "type_descriptor", None)
    info = getattr(desc, "parameter_info", None)
    if info is None or desc.file_annotation is not None or getattr(info, "parser", None) is not None:
        return None
    ann, prefix = desc.annotation, ""
    if getattr(ann, "__origin__", None) is list and len(getattr(ann, "__args__", ())) == 1:
        ann, prefix = ann.__args__[0], "list:"
    if ann is int or ann is float:
        plain = info.min is None and info.max is None and not info.clamp
        return prefix + ann.__name__ if plain else None
    if ann is str or ann is bool:
        return prefix + ann.__name__
    if ann is Path and info.path_type is None:
        return prefix + "path"
    return None


def _int(value, param, ctx):
    if type(value) is int:
        return value
    if type(value) is str:
        digits = value[1:] if value[:1] in ("+", "-") else value
        if digits.isascii() and digits.isdigit():
            return int(value)
    return _MISS


_FLOAT_CHARS = frozenset("0123456789+-.eE")


def _float(value, param, ctx):
    if type(value) is float:
        return value
    if type(value) is int:
        return float(value)
    if type(value) is str and value and any(c.isdigit() for c in value) and \
            value.isascii() and _FLOAT_CHARS.issuperset(value):
        try:
            return float(value)
        except ValueError:
            return _MISS
    return _MISS


def _path(value, param, ctx):
    if type(value) is str:
        value = Path(value)
    if not isinstance(value, Path):
        return _MISS
    return _coerce_cli_path(value, param.type_descriptor.parameter_info, path_type=Path,
                            param=param, ctx=ctx)


_LEAF = {"int": _int, "float": _float, "path": _path,
         "str": lambda value, param, ctx: value if type(value) is str else _MISS,
         "bool": lambda value, param, ctx: value if type(value) is bool else _MISS}

if _RuntimeParam is not None:
    @dataclass(frozen=True)
    class LightParam(_RuntimeParam):
        """typer's runtime-parameter contract (`coerce`: None, multi-value checks), with plain
        values converted here and any other value by the runtime parameter typer would build."""

        kind: str = "str"

        def _coerce_value(self, value, param, ctx):
            list_of, leaf = self.kind.startswith("list:"), _LEAF[self.kind.rpartition(":")[2]]
            if list_of:
                out = [leaf(v, param, ctx) for v in (value if isinstance(value, (list, tuple))
                                                     else [value])]
                if not any(v is _MISS for v in out):
                    return out
            else:
                out = leaf(value, param, ctx)
                if out is not _MISS:
                    return out
            return _build_runtime_param(param.type_descriptor)._coerce_value(value, param=param,
                                                                             ctx=ctx)

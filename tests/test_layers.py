"""The layer contract (pyproject.toml, `[tool.importlinter]`) holds: `cli` on top, `pipeline.core`
at the bottom, no import cycles between the modules of any package; and the code leans on the
libraries' public names only."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SOURCES = sorted(p for folder in ("pipeline", "cli") for p in (ROOT / folder).rglob("*.py"))


def test_the_layer_contract_holds(capsys):
    importlinter_cli = pytest.importorskip("importlinter.cli", reason="import-linter is not installed")
    code = importlinter_cli.lint_imports(config_filename=str(ROOT / "pyproject.toml"), no_cache=True)
    assert code == 0, capsys.readouterr().out


def _imported_names(path: Path):
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            yield from (a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            yield node.module
            yield from (f"{node.module}.{a.name}" for a in node.names)


def test_no_private_name_of_a_library_is_imported():
    private = re.compile(r"^(?!pipeline\b|cli\b)[A-Za-z0-9]+(\.[A-Za-z0-9]\w*)*\._")
    bad = [f"{p.relative_to(ROOT)}: {name}" for p in SOURCES for name in _imported_names(p)
           if private.match(name)]
    assert not bad, bad


def test_no_module_imports_another_modules_private_name():
    """What one module needs from another is that module's public, documented name (a leading
    underscore means "this module's own"; dunders such as __version__ are public)."""
    private = re.compile(r"^(pipeline|cli)(\.\w+)*\._(?!_)")
    bad = [f"{p.relative_to(ROOT)}: {name}" for p in SOURCES for name in _imported_names(p)
           if private.match(name)]
    assert not bad, bad


def test_blas_threads_go_through_threadpoolctl():
    bad = [str(p.relative_to(ROOT)) for p in SOURCES
           if "ctypes" in set(_imported_names(p)) and "num_threads" in p.read_text(encoding="utf-8")]
    assert not bad, f"BLAS threads set by hand (threadpoolctl does it): {bad}"

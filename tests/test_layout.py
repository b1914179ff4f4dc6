"""The layout keeps its promises: the library never reaches into the CLI, functions fit on a screen
(or say why not), and every reference a user meets resolves inside the repository."""

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCREEN_LINES = 60          # body lines of a function, its docstring not counted
LONG_MARK = "Long because"  # a longer function says why in its docstring, after these words


def _py(folder):
    return sorted((ROOT / folder).rglob("*.py"))


def _functions(path):
    tree = ast.parse(path.read_text(encoding="utf-8"))
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            yield node


def _body_lines(node) -> int:
    n = node.end_lineno - node.lineno + 1
    first = node.body[0] if node.body else None
    if isinstance(first, ast.Expr) and isinstance(getattr(first, "value", None), ast.Constant) \
            and isinstance(first.value.value, str):
        n -= first.end_lineno - first.lineno + 1
    return n


def test_no_pipeline_module_imports_the_cli():
    bad = []
    for f in _py("pipeline"):
        for node in ast.walk(ast.parse(f.read_text(encoding="utf-8"))):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module]
            bad += [f"{f.relative_to(ROOT)}: {n}" for n in names if n == "cli" or n.startswith("cli.")]
    assert not bad, bad


def test_every_function_fits_on_a_screen_or_says_why():
    long = []
    for f in _py("pipeline"):
        for node in _functions(f):
            n = _body_lines(node)
            if n > SCREEN_LINES and LONG_MARK not in (ast.get_docstring(node) or ""):
                long.append(f"{f.relative_to(ROOT)}:{node.lineno} {node.name} ({n} lines)")
    assert not long, "functions longer than a screen without a stated reason:\n" + "\n".join(long)


_OUTSIDE = re.compile(r"\.\./shared|shared/spec|shared/datasets/[^\s`'\"]*\.md")


@pytest.mark.parametrize("folder", ["pipeline", "cli", "docs", "examples", "fixtures"])
def test_no_reference_points_outside_the_repository(folder):
    """Users never have ../shared: docstrings, docs and examples point inside the repository. (Tests
    and benchmarks may read the shared data sets in place; that is data, not a reference.)"""
    bad = []
    for f in sorted((ROOT / folder).rglob("*")):
        if f.suffix not in (".py", ".md", ".yaml", ".yml") or not f.is_file() or \
                "bad" in f.relative_to(ROOT).parts:      # the deliberately broken inputs
            continue
        for no, line in enumerate(f.read_text(encoding="utf-8").splitlines(), 1):
            if "spec/" in line and _OUTSIDE.search(line):
                bad.append(f"{f.relative_to(ROOT)}:{no}: {line.strip()[:100]}")
    assert not bad, "\n".join(bad)


_DOC_REF = re.compile(r"\bdocs/[A-Za-z0-9_\-]+\.md")


def test_docs_references_resolve():
    """Every `docs/NAME.md` named in a docstring, the README or another doc exists."""
    missing = set()
    files = _py("pipeline") + _py("cli") + [ROOT / "README.md"] + sorted((ROOT / "docs").glob("*.md"))
    for f in files:
        for ref in _DOC_REF.findall(f.read_text(encoding="utf-8")):
            if not (ROOT / ref).is_file():
                missing.add(f"{f.relative_to(ROOT)} -> {ref}")
    assert not missing, sorted(missing)


_MD_LINK = re.compile(r"\]\(([^)#\s]+)(?:#[^)]*)?\)")


def test_markdown_links_resolve():
    missing = []
    for f in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), ROOT / "examples" / "README.md"]:
        for target in _MD_LINK.findall(f.read_text(encoding="utf-8")):
            if re.match(r"[a-z]+://", target):
                continue
            if not (f.parent / target).exists():
                missing.append(f"{f.relative_to(ROOT)} -> {target}")
    assert not missing, missing

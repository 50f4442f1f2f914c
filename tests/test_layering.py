"""The direction of the house: core/ <- server/ <- scooterdeck/ (the CLI), and no imports by string.

``core`` never imports the network side (``server``, fastapi, uvicorn, viser, starlette) nor
the command line; ``server`` never imports the command line; and nothing in the three
packages imports a module by a name held in a string (``importlib.import_module``,
``__import__``, ``importlib.util.find_spec``), which would hide an edge from this test, from
the type checker and from the reader.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
FORBIDDEN = {
    "core": ("server", "scooterdeck", "fastapi", "uvicorn", "viser", "starlette"),
    "server": ("scooterdeck",),
    "scooterdeck": (),
}
STRING_IMPORT_CALLS = ("import_module", "__import__", "find_spec")


def _imports(tree: ast.AST) -> list[str]:
    names: list[str] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.append(node.module)
    return names


def _string_imports(tree: ast.AST) -> list[int]:
    """Line numbers of calls that import a module by a name held in a string."""
    lines = []
    for node in ast.walk(tree):
        if not isinstance(node, ast.Call):
            continue
        f = node.func
        name = f.id if isinstance(f, ast.Name) else f.attr if isinstance(f, ast.Attribute) else ""
        if name in STRING_IMPORT_CALLS:  # __import__(...), importlib.import_module(...), an alias's .find_spec
            lines.append(node.lineno)
    return lines


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_each_package_imports_only_downwards(package: str) -> None:
    offenders = []
    for path in (REPO / package).rglob("*.py"):
        for name in _imports(ast.parse(path.read_text(), filename=str(path))):
            if name.split(".")[0] in FORBIDDEN[package]:
                offenders.append(f"{path.relative_to(REPO)}: {name}")
    assert offenders == []


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_no_module_is_imported_by_string(package: str) -> None:
    offenders = []
    for path in (REPO / package).rglob("*.py"):
        for line in _string_imports(ast.parse(path.read_text(), filename=str(path))):
            offenders.append(f"{path.relative_to(REPO)}:{line}")
    assert offenders == []


def test_the_checks_catch_what_they_forbid() -> None:
    bad = ast.parse("import importlib\nfrom server.app import serve\nm = importlib.import_module('server.cli')\n")
    assert "server.app" in _imports(bad)
    assert _string_imports(bad) == [3]
    assert _string_imports(ast.parse("x = __import__('os')")) == [1]
    assert _string_imports(ast.parse("import importlib.util as u\nu.find_spec('x')")) == [2]
    assert _string_imports(ast.parse("import importlib.util\nimportlib.util.find_spec('x')")) == [2]

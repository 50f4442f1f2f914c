"""core/ never imports server/, fastapi, uvicorn or viser (the direction of the house)."""

from __future__ import annotations

import ast
from pathlib import Path

FORBIDDEN = ("server", "fastapi", "uvicorn", "viser", "starlette")
CORE = Path(__file__).resolve().parent.parent / "core"


def test_core_does_not_import_the_network_side() -> None:
    offenders = []
    for path in CORE.rglob("*.py"):
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            names: list[str] = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names = [node.module]
            for name in names:
                if name.split(".")[0] in FORBIDDEN:
                    offenders.append(f"{path.relative_to(CORE.parent)}: {name}")
    assert offenders == []

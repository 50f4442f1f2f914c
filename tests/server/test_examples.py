"""The example scripts: each has a docstring and a working ``--help`` (they run for real in test_e2e)."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest
from server_testkit import REPO

EXAMPLES = sorted((REPO / "examples").glob("*.py"))


def test_the_three_jobs_have_scripts() -> None:
    assert {p.name for p in EXAMPLES} >= {"gain_sweep.py", "download_logs.py", "estop_client.py"}


@pytest.mark.parametrize("path", EXAMPLES, ids=lambda p: p.name)
def test_docstring_and_help(path: Path) -> None:
    text = path.read_text()
    doc = ast.get_docstring(ast.parse(text))
    assert doc and len(doc.splitlines()) >= 3
    out = subprocess.run([sys.executable, str(path), "--help"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "--url" in out.stdout and doc.splitlines()[0] in " ".join(out.stdout.split())


@pytest.mark.parametrize("path", EXAMPLES, ids=lambda p: p.name)
def test_no_token_is_a_usage_error(path: Path) -> None:
    env = {"PATH": "/usr/bin:/bin"}
    out = subprocess.run([sys.executable, str(path)], capture_output=True, text=True, timeout=60, env=env)
    assert out.returncode == 2 and "no token" in out.stderr

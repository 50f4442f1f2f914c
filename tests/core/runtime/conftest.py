"""Fixtures for the runtime tests: the fakes of ``runtime_testkit`` on the import path."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

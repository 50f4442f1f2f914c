"""Fixtures for the server tests (the fake runtime and helpers are in ``server_testkit``)."""

from __future__ import annotations

import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from server_testkit import REPO, Served, make_served

from core.config import ScooterdeckConfig, load_config


@pytest.fixture
def escooter() -> ScooterdeckConfig:
    return load_config(REPO / "configs" / "escooter.yaml")


@pytest.fixture
def served(tmp_path: Path, escooter: ScooterdeckConfig) -> Iterator[Served]:
    client, runtime, store, settings = make_served(tmp_path, escooter)
    with client:
        yield Served(client, runtime, store, settings)

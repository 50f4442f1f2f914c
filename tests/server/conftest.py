"""Fixtures for the server tests (the fake runtime and helpers are in ``server_testkit``)."""

from __future__ import annotations

import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from server_testkit import REPO, Served, make_served

from core.config import ScooterdeckConfig, load_config


def with_heartbeat_timeout(config: ScooterdeckConfig, timeout_s: float) -> ScooterdeckConfig:
    return config.model_copy(update={"safety": config.safety.model_copy(update={"heartbeat_timeout_s": timeout_s})})


@pytest.fixture
def escooter() -> ScooterdeckConfig:
    """The shipped e-scooter config with a 5 s heartbeat timeout, so that a test process starved
    on a busy machine does not trip the watchdog where the test is about something else."""
    return with_heartbeat_timeout(load_config(REPO / "configs" / "escooter.yaml"), 5.0)


@pytest.fixture
def escooter_watchdog() -> ScooterdeckConfig:
    """The shipped e-scooter config as it is (heartbeat timeout 0.5 s): for the watchdog's tests."""
    config = load_config(REPO / "configs" / "escooter.yaml")
    assert config.safety.heartbeat_timeout_s == 0.5
    return config


@pytest.fixture
def served(tmp_path: Path, escooter: ScooterdeckConfig) -> Iterator[Served]:
    client, runtime, store, settings = make_served(tmp_path, escooter)
    with client:
        yield Served(client, runtime, store, settings)


@pytest.fixture
def served_watchdog(tmp_path: Path, escooter_watchdog: ScooterdeckConfig) -> Iterator[Served]:
    """``served`` with the shipped 0.5 s heartbeat timeout."""
    client, runtime, store, settings = make_served(tmp_path, escooter_watchdog)
    with client:
        yield Served(client, runtime, store, settings)

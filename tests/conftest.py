"""Shared test fixtures: paths to the repository, its configs, and ../shared when present."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
CONFIGS = REPO / "configs"
SHARED = REPO.parent / "shared"


@pytest.fixture(scope="session")
def repo() -> Path:
    return REPO


@pytest.fixture(scope="session")
def configs_dir() -> Path:
    return CONFIGS


@pytest.fixture(scope="session")
def shared_reference() -> Path:
    """../shared/reference, or skip (with the reason printed) where it is absent."""
    ref = SHARED / "reference"
    if not ref.is_dir():
        pytest.skip(f"reference data not found at {ref} (../shared is absent)")
    return ref


# --------------------------------------------------------------------------- make test: two workers

#: Under pytest-xdist (``make test`` runs ``-n 2 --dist loadgroup``) one group runs on one
#: worker, in collection order. The browser tests form one group: one chromium, console and
#: 3D view at a time, as the serial suite has them (a busy browser made the panel's timings
#: flaky); every other module is a group of its own, so that its module-scoped fixtures
#: (a real runtime, a served console) start once and its tests keep their order.
BROWSER_GROUP = "browser"


def _xdist_group(item: pytest.Item) -> str:
    path = Path(str(item.path)).resolve()
    if path.is_relative_to(REPO / "tests" / "web"):
        return BROWSER_GROUP
    return path.relative_to(REPO).as_posix()


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Under xdist: mark each test's group, and queue the browser group first.

    The browser group is the longest (minutes): started first, it runs beside the others
    instead of after them (with ``--no-loadscope-reorder`` the queue keeps this order).
    Without xdist nothing changes.
    """
    # the workers (which collect) see ``loadgroup``; the controller sees ``dist``
    if not (getattr(config.option, "loadgroup", False) or getattr(config.option, "dist", "no") == "loadgroup"):
        return
    for item in items:
        item.add_marker(pytest.mark.xdist_group(_xdist_group(item)))
    items.sort(key=lambda item: _xdist_group(item) != BROWSER_GROUP)  # stable: the rest keeps its order

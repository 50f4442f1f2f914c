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
#: worker, in collection order. Everything that runs in real time (the browser and its
#: console, the served runtime, the loop's deadlines, e-stop latency, heartbeats, the
#: recorder, devices on pseudo-terminals) is one group: those tests run one after another
#: as in the serial suite, never two at once. Every other module (the simulations, models,
#: estimators, configs: virtual time only) is a group of its own, run on the other worker,
#: so that module-scoped fixtures start once and a module's tests keep their order.
REALTIME_GROUP = "realtime"
REALTIME_DIRS = tuple(REPO / "tests" / d for d in ("web", "server", "core/runtime", "core/drivers"))
#: Modules there that need no wall clock: the fake runtime's REST checks (no watchdog, no
#: sleeps), and the loop's parts, the supervisor, the topics and offline runs, all on a
#: SteppedClock or given times. CPU-bound, about a minute and a half together: on the other
#: worker they balance the two.
#: A test id (``module::test``) names one test of a module that otherwise runs in real time:
#: the API fuzz on the fake runtime (its sibling on the real runtime stays).
NOT_REALTIME = (
    "server/test_bad_input.py", "server/test_auth.py", "server/test_autobike_api.py",
    "server/test_panel_routes.py", "core/runtime/test_config_property.py",
    "core/runtime/test_offline.py", "core/runtime/test_supervisor.py", "core/runtime/test_loop_parts.py",
    "core/runtime/test_fast_publish.py", "core/runtime/test_topics.py", "core/runtime/test_drive_limits.py",
    "server/test_fuzz.py::test_fuzz_the_api_on_the_fake_runtime",
)


def _xdist_group(item: pytest.Item) -> str:
    path = Path(str(item.path)).resolve()
    module = path.relative_to(REPO / "tests").as_posix() if path.is_relative_to(REPO / "tests") else ""
    test = f"{module}::{item.name.split('[')[0]}"
    if module not in NOT_REALTIME and test not in NOT_REALTIME and any(path.is_relative_to(d) for d in REALTIME_DIRS):
        return REALTIME_GROUP
    return path.relative_to(REPO).as_posix()


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Under xdist: mark each test's group, and queue the real-time group first.

    The real-time group is the longest (minutes): started first, it runs beside the other
    modules instead of after them (with ``--no-loadscope-reorder`` the queue keeps this
    order). Without xdist nothing changes.
    """
    # the workers (which collect) see ``loadgroup``; the controller sees ``dist``
    if not (getattr(config.option, "loadgroup", False) or getattr(config.option, "dist", "no") == "loadgroup"):
        return
    for item in items:
        item.add_marker(pytest.mark.xdist_group(_xdist_group(item)))
    items.sort(key=lambda item: _xdist_group(item) != REALTIME_GROUP)  # stable: the rest keeps its order

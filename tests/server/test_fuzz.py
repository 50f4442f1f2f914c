"""Property-based fuzz of the whole OpenAPI document (schemathesis): never a 5xx.

Every operation gets schema-valid and schema-violating requests (a bounded number per
operation and a time budget), with the operator token, then with none and the viewer's.
Besides "no 5xx", each answer must use a documented status code and content type and
match its documented schema, so the OpenAPI document really describes every route, and
come within ``REQUEST_TIMEOUT_S`` (a time-out is a failure; pytest-timeout ends a hang). Once
against the fake runtime (more examples, fast), once against the real runtime with
simulated drivers (fewer: its config changes rebuild drivers and pipeline).
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from hypothesis.errors import Unsatisfiable
from schemathesis.checks import not_a_server_error
from schemathesis.generation import GenerationMode
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    response_schema_conformance,
    status_code_conformance,
)
from server_testkit import OPERATOR, REPO, VIEWER, make_served

from core.config import ScooterdeckConfig, load_config
from core.config_store import ConfigStore
from core.messages import SupervisorState
from core.runtime.runtime import Runtime
from server.app import create_app
from server.settings import ServerSettings

#: An answer slower than this counts as a failure (the outside attack found 10-30 s hangs).
REQUEST_TIMEOUT_S = 10.0
CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance, response_schema_conformance]
AUTH = {
    "operator": {"Authorization": f"Bearer {OPERATOR}"},
    "viewer": {"Authorization": f"Bearer {VIEWER}"},
    "none": {},
}


def fuzz(app: Any, examples: int, roles: tuple[str, ...], budget_s: float) -> tuple[int, set[str], list[str]]:
    """Every operation in both generation modes, role by role: the first role always to the end,
    the others until ``budget_s`` (from the start) is used.

    Returns the requests made, the operations exercised with the first role, and failures.
    (The first role is not cut by the budget: what it covers must not depend on how fast the
    machine is; a loaded run covered 43 of 50 operations in 40 s.)
    """
    schema = schemathesis.openapi.from_asgi("/openapi.json", app)
    failures: list[str] = []
    covered: set[str] = set()
    calls = 0
    t_end = time.monotonic() + budget_s

    def runner(op: Any, mode: GenerationMode, headers: dict[str, str]) -> Callable[[], None]:
        @settings(max_examples=examples, deadline=None, database=None, suppress_health_check=list(HealthCheck))
        @given(case=op.as_strategy(generation_mode=mode))
        def run(case: Any) -> None:
            nonlocal calls
            calls += 1
            t0 = time.monotonic()
            try:
                case.call_and_validate(headers=headers, checks=CHECKS)
            except BaseException as exc:  # collect them all, report at the end
                failures.append(f"{op.label} [{mode.value}]: {str(exc)[:400]}")
            took = time.monotonic() - t0
            if took > REQUEST_TIMEOUT_S:  # a time-out is a failure, as a 5xx is
                failures.append(f"{op.label} [{mode.value}]: time-out, the answer took {took:.1f} s "
                                f"(limit {REQUEST_TIMEOUT_S:g} s)")

        return run

    operations = [r.ok() for r in schema.get_all_operations()]
    assert len(operations) >= 28
    for role in roles:
        for op in operations:
            for mode in (GenerationMode.POSITIVE, GenerationMode.NEGATIVE):
                if role != roles[0] and time.monotonic() > t_end:
                    return calls, covered, failures
                # Unsatisfiable: no schema-violating request exists (an operation without inputs)
                with contextlib.suppress(Unsatisfiable):
                    runner(op, mode, AUTH[role])()
            if role == roles[0]:
                covered.add(op.label)
    return calls, covered, failures


def operation_count(app: Any) -> int:
    return sum(1 for _ in schemathesis.openapi.from_asgi("/openapi.json", app).get_all_operations())


@pytest.mark.slow
def test_fuzz_the_api_on_the_fake_runtime(tmp_path: Path, escooter: ScooterdeckConfig) -> None:
    client, _, _, _ = make_served(tmp_path, escooter)
    with client:
        # (logs) the budget grew with the operations: 29 -> 43 (Autobike routes), 25 s -> 40 s; it
        # bounds the roles after the first (50 operations now)
        calls, covered, failures = fuzz(client.app, examples=8, roles=("operator", "none", "viewer"), budget_s=40)
        assert failures == []
        assert len(covered) == operation_count(client.app)  # every operation, as operator at least
    assert calls > 300


@pytest.mark.slow
def test_fuzz_the_api_on_the_real_runtime(tmp_path: Path) -> None:
    settings_ = ServerSettings(data_dir=tmp_path / "data", operator_token=OPERATOR, viewer_token=VIEWER,
                               start_scene=False)
    store = ConfigStore(settings_.config_dir)
    info = store.save(load_config(REPO / "configs" / "escooter.yaml"), author="test", source="fuzz")
    runtime = Runtime(store.get(info.version), data_dir=settings_.runs_dir, config_version=info.version,
                      isolation="thread", require_operator=True)
    runtime.start()
    try:
        runtime.wait_for_state([SupervisorState.IDLE, SupervisorState.READY], timeout_s=30)
        app = create_app(runtime, store, settings_)
        calls, covered, failures = fuzz(app, examples=3, roles=("operator",), budget_s=90)  # (logs) 43 operations
        assert failures == []
        assert len(covered) == operation_count(app)
    finally:
        runtime.stop()
    assert calls > 80

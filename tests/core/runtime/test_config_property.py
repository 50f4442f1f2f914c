"""Property: a document from the schema is either refused or runs a simulated second without an exception.

Documents are drawn from the schema around the shipped vehicles: one to four numeric
fields of a shipped config set to values anywhere in their schema ranges (the ends
included, where degenerate models live). Each is validated; an accepted one is taken
into use by a running console (the simulated drivers and the real pipeline on a
``SteppedClock``), a run is started and the loop runs for a simulated second. Allowed:
``ConfigError`` at validation, ``Refused`` when applied or started, and the supervisor's
own stops. Not allowed: a runtime error in a task, a pipeline that raises, a build that
raises instead of refusing.
"""

from __future__ import annotations

import contextlib
import copy
import math
import os
import time
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from core.config import (
    ConfigError,
    ScooterdeckConfig,
    config_to_data,
    field_bounds,
    flatten,
    load_config,
    parse_config,
)
from core.control.pipelines import make_pipeline
from core.runtime.api import Refused
from core.runtime.loop import SteppedClock
from core.runtime.runtime import Runtime
from core.sim.drivers import build_sim_drivers

CONFIGS = Path(__file__).resolve().parents[3] / "configs"
VEHICLES = ("escooter.yaml", "segway.yaml", "bicycle-red.yaml")
CALIBRATED = {"obtained_at": "2026-01-01T00:00:00Z", "method": "gyro-calibration"}


def _document(name: str) -> dict[str, Any]:
    data = config_to_data(load_config(CONFIGS / name))  # every field, the defaults too
    data["calibration"]["gyro"].update(CALIBRATED)
    return data


def _numeric_leaves(doc: dict[str, Any]) -> list[tuple[tuple[str | int, ...], float | None, float | None]]:
    out = []
    for dotted, value in flatten(doc).items():
        if isinstance(value, bool) or not isinstance(value, int | float):
            continue
        loc = tuple(dotted.replace("[", ".").replace("]", "").split("."))
        loc = tuple(int(k) if k.isdigit() else k for k in loc)
        bounds = field_bounds(loc)
        if bounds is not None:
            out.append((loc, *bounds))
    return out


LEAVES = {name: _numeric_leaves(_document(name)) for name in VEHICLES}


def _set(doc: dict[str, Any], loc: tuple[str | int, ...], value: float) -> None:
    node: Any = doc
    for k in loc[:-1]:
        node = node[k]
    node[loc[-1]] = value


@st.composite
def documents(draw: st.DrawFn) -> dict[str, Any]:
    name = draw(st.sampled_from(VEHICLES))
    doc = copy.deepcopy(_document(name))
    leaves = LEAVES[name]
    for i in draw(st.lists(st.integers(0, len(leaves) - 1), min_size=1, max_size=4, unique=True)):
        loc, lo, hi = leaves[i]
        lo = -1e6 if lo is None else lo
        hi = 1e6 if hi is None else hi
        edge = st.sampled_from([lo, hi, lo + (hi - lo) * 1e-9, math.nextafter(lo, math.inf)])
        value = draw(st.one_of(edge, st.floats(lo, hi, allow_nan=False, allow_infinity=False)))
        original = flatten(doc)
        if isinstance(original.get(".".join(str(k) for k in loc)), int) and float(value).is_integer():
            value = int(value)
        _set(doc, loc, value)
    return doc


@pytest.fixture(scope="module")
def console(tmp_path_factory: pytest.TempPathFactory) -> Any:
    base = parse_config(_document("escooter.yaml"))
    rt = Runtime(base, data_dir=tmp_path_factory.mktemp("prop"), drivers=build_sim_drivers, pipeline=make_pipeline,
                 isolation="thread", clock=SteppedClock(), record=False)
    rt.start()
    yield rt
    rt.stop()


def _unexpected(rt: Runtime, since: int) -> list[str]:
    events = list(rt.events(1000))[since:]
    return [e.reason for e in events
            if e.reason.startswith("runtime error") or "pipeline failed" in e.reason]


@pytest.mark.slow
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                  HealthCheck.too_slow])
@given(doc=documents())
def test_a_schema_document_is_refused_or_runs_a_simulated_second(console: Runtime, doc: dict[str, Any]) -> None:
    rt = console
    try:
        config: ScooterdeckConfig = parse_config(doc)
    except ConfigError:
        _tally("invalid")
        return  # refused, naming the field
    _settle(rt)
    since = len(list(rt.events(1000)))
    try:
        rt.apply_config(config, None)
    except Refused as exc:
        assert "did not answer" not in exc.reason, exc.reason  # refused promptly, not hung
        _tally("refused: " + exc.reason[:60])
        return
    try:
        rt.start_run()
    except Refused as exc:
        assert "did not answer" not in exc.reason, exc.reason
    t0 = rt.now()
    while rt.now() < t0 + 1.0:
        time.sleep(0.001)
    _tally("ran: " + rt.status().state.value)
    assert _unexpected(rt, since) == [], doc
    assert rt.loop is not None and not any("Traceback" in w for w in rt.loop.warnings[-5:]), rt.loop.warnings[-1:]


def _tally(outcome: str) -> None:
    path = os.environ.get("CONFIG_PROPERTY_TALLY")  # where to list the outcomes, to look at them
    if path:
        with open(path, "a", encoding="utf-8") as f:
            f.write(outcome + "\n")


def _settle(rt: Runtime) -> None:
    """Back to a standing, reset console between examples (a stop, a reset, the world stood up)."""
    from core.messages import SupervisorState as S

    state = rt.status().state
    if state in (S.RUNNING,):
        rt.stop_run()
    try:
        rt.wait_for_state([S.READY, S.IDLE, S.ESTOP, S.FAULT], timeout_s=30)
    except TimeoutError:
        rt.estop("property test: next example", "test")
        rt.wait_for_state([S.ESTOP, S.FAULT], timeout_s=30)
    t0 = rt.now()
    while rt.now() < t0 + 0.05:
        time.sleep(0.001)
    if rt.status().state in (S.ESTOP, S.FAULT):
        for _ in range(200):
            try:
                rt.reset_estop("test")
                break
            except Refused:
                t1 = rt.now()
                while rt.now() < t1 + 0.5:
                    time.sleep(0.001)
    with contextlib.suppress(Refused):
        rt.stand_up("test")

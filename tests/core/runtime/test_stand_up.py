"""Simulation only: a fallen vehicle can be stood back up from the console, never while moving."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from core.config import load_config
from core.messages import SupervisorState
from core.runtime.api import Refused
from core.runtime.runtime import Runtime
from core.sim.drivers import build_sim_drivers, world_of
from core.sim.scenarios import Scenario

CONFIGS = Path(__file__).resolve().parents[3] / "configs"


def _refusal(rt: Runtime) -> str:
    try:
        rt.start_run(speed_m_s=0.0)
    except Refused as exc:
        return exc.reason
    return ""


def test_a_fallen_segway_is_stood_up_and_can_start_again(tmp_path: Path) -> None:
    base = load_config(CONFIGS / "segway.yaml")
    gyro = base.calibration.gyro.model_copy(update={"obtained_at": "2026-01-01T00:00:00Z", "method": "manual"})
    config = base.model_copy(update={"calibration": base.calibration.model_copy(update={"gyro": gyro})})
    # Unsupported and tilted: it falls over before anyone starts it.
    drivers = build_sim_drivers(config, scenario=Scenario(initial_pitch_deg=15.0))
    world = world_of(drivers)
    with Runtime(config, data_dir=tmp_path, drivers=drivers, isolation="thread", record=False) as rt:
        rt.wait_for_state([SupervisorState.READY], timeout_s=20.0)
        deadline = time.monotonic() + 10.0
        while not world.truth().fallen and time.monotonic() < deadline:
            time.sleep(0.05)
        assert world.truth().fallen
        assert "pitch" in _refusal(rt)
        rt.stand_up("test")
        truth = world.truth()
        assert not truth.fallen and truth.pitch_rad == 0.0
        deadline = time.monotonic() + 5.0
        while _refusal(rt) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert rt.status().state == SupervisorState.RUNNING
        with pytest.raises(Refused, match="not moving"):
            rt.stand_up("test")
        assert any("stood up" in e.reason for e in rt.events())

"""core.closedloop: the offline run's metrics, determinism, overrides (sweeps: tests/core/test_sweep.py)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from core.closedloop import (
    run_closed_loop,
    settling_and_overshoot,
    with_overrides,
)
from core.config import ConfigError, load_config

CONFIGS = Path(__file__).parents[2] / "configs"


def test_settling_and_overshoot_of_known_signals() -> None:
    t = np.linspace(0.0, 10.0, 1001)
    e = np.radians(10.0) * np.exp(-t) * np.cos(2 * t)
    settle, over = settling_and_overshoot(t, e)
    # the 5 % band of 10 deg is 0.5 deg; the envelope 10 e^-t gets there at t = ln 20
    assert 1.5 < settle <= math.log(20.0)
    # the first undershoot of e^-t cos 2t is at t = pi/2 (minus a little): about -10 e^-1.46 deg
    assert over == pytest.approx(10.0 * np.max(-np.exp(-t) * np.cos(2 * t)), rel=1e-9)
    assert settling_and_overshoot(t, np.zeros_like(t)) == (0.0, 0.0)


def test_run_is_deterministic_and_reports_the_lean_steer_fields() -> None:
    cfg = load_config(CONFIGS / "escooter.yaml")
    a = run_closed_loop(cfg, duration_s=2.0, initial_roll_deg=3.0, seed=7)
    b = run_closed_loop(cfg, duration_s=2.0, initial_roll_deg=3.0, seed=7)
    assert a.metrics == b.metrics
    data = a.metrics.as_json()
    assert set(data) == {
        "fell",
        "max_abs_roll_deg",
        "rms_lateral_error_m",
        "settling_time_s",
        "overshoot_deg",
        "duration_s",
        "stop_state",
        "stop_reason",
    }
    assert data["max_abs_roll_deg"] >= 3.0 - 1e-6
    assert data["duration_s"] == pytest.approx(2.0)
    c = run_closed_loop(cfg, duration_s=2.0, initial_roll_deg=3.0, seed=8)
    assert c.metrics != a.metrics  # the seed reaches the sensors


def test_segway_fields_and_a_fall() -> None:
    cfg = load_config(CONFIGS / "segway.yaml")
    r = run_closed_loop(cfg, duration_s=1.0, initial_pitch_deg=5.0)
    assert set(r.metrics.as_json()) == {
        "fell", "max_abs_pitch_deg", "settling_time_s", "overshoot_deg", "duration_s", "stop_state", "stop_reason"
    }
    # too slow for the scooter to balance: it falls and the run ends there
    slow = run_closed_loop(load_config(CONFIGS / "escooter.yaml"), duration_s=10.0, speed_m_s=0.5, initial_roll_deg=5.0)
    assert slow.metrics.fell and slow.metrics.duration_s < 10.0
    assert slow.metrics.max_abs_roll_deg >= 30.0 - 1e-6


def test_with_overrides_validates() -> None:
    cfg = load_config(CONFIGS / "escooter.yaml")
    c = with_overrides(
        cfg, controller="cascade", trajectory="ascending_sine", speed_m_s=3.0, updates={"control.balance.kd": 2.0}
    )
    assert c.control.active == "cascade" and c.trajectory.shape.kind == "ascending_sine"
    assert c.trajectory.reference_speed_m_s == 3.0 and c.control.balance is not None and c.control.balance.kd == 2.0
    with pytest.raises(ConfigError):
        with_overrides(cfg, controller="backstepping")  # not a lean-steer controller
    with pytest.raises(ValueError):
        with_overrides(cfg, trajectory="spiral")


def test_the_consoles_held_start_runs_through_the_same_cycle() -> None:
    """Scenario.for_runtime: the e-scooter held upright from rest until 2 m/s, then balanced."""
    from core.sim import Scenario

    cfg = load_config(CONFIGS / "escooter.yaml")
    r = run_closed_loop(cfg, duration_s=6.0, scenario=Scenario.for_runtime(cfg), seed=3)
    v, roll = r.trace.array("speed_m_s"), r.trace.array("roll_rad")
    assert v[0] == 0.0 and not r.metrics.fell and r.metrics.stop_state is None
    released = int(np.argmax(v >= 2.0))
    assert released > 0 and np.all(roll[:released] == 0.0)  # held by hand: no roll at all
    assert np.max(np.abs(roll[released:])) > 0.0 and abs(v[-1] - 2.5) < 0.3  # let go, balancing at 2.5 m/s
    assert [e.state for e in r.events][:3] == ["READY", "READY", "RUNNING"]  # boot, the note, the start


def test_mode_at_is_a_request_not_a_forced_mode() -> None:
    cfg = load_config(CONFIGS / "segway.yaml")
    with pytest.raises(ValueError, match="not a request"):
        run_closed_loop(cfg, duration_s=1.0, mode_at=lambda t: "run" if t < 0.5 else "hold")
    with pytest.raises(ValueError, match="only goes on to 'estop'"):
        run_closed_loop(cfg, duration_s=1.0, mode_at=lambda t: "stop" if 0.2 < t < 0.5 else "run")
    r = run_closed_loop(cfg, duration_s=3.0, speed_m_s=0.5, mode_at=lambda t: "run" if t < 1.0 else "estop")
    assert r.metrics.stop_state == "ESTOP" and r.metrics.stop_reason == "mode_at: e-stop"
    (estop,) = [e for e in r.events if e.state == "ESTOP"]
    assert estop.t_s == pytest.approx(1.0) and estop.source == "estop:script" and estop.stop_category == 1

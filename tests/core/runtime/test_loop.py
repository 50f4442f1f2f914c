"""The control loop inside a thread-isolated Runtime, with fake drivers and pipeline.

Most tests run on a ``SteppedClock`` (virtual time that jumps to each deadline, so a
simulated minute takes a fraction of a second); one runs the real paced loop briefly.
What they check is order and state, never wall-clock timing.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from runtime_testkit import (
    FakePipeline,
    FakeWorld,
    escooter_config,
    fake_drivers,
    read_messages,
    recorded_events,
    uncalibrated,
    wait_until,
)

from core.config import ScooterdeckConfig
from core.messages import SupervisorState
from core.runtime.api import Refused
from core.runtime.loop import MonotonicClock, SteppedClock
from core.runtime.runtime import Runtime

S = SupervisorState


class Rig:
    def __init__(self, tmp: Path, config: ScooterdeckConfig | None = None, *, clock: Any = None,
                 require_operator: bool = False) -> None:
        self.config = config or escooter_config()
        self.world = FakeWorld()
        self.clock = clock or SteppedClock()
        self.world.clock = self.clock
        self.pipeline = FakePipeline(self.config, self.world)
        self.rt = Runtime(
            self.config, data_dir=tmp, drivers=fake_drivers(self.world), pipeline=self.pipeline,
            isolation="thread", clock=self.clock, require_operator=require_operator, fsync=False,
        )

    def start(self) -> Rig:
        self.rt.start()
        wait_until(lambda: self.rt.bus.latest("/estimate") is not None, what="a first estimate")
        return self

    def run_at(self, speed: float) -> None:
        self.rt.start_run(speed)
        wait_until(lambda: self.world.speed_m_s >= speed - 1e-6, what="speed")

    def advance(self, sim_s: float) -> None:
        t0 = self.rt.now()
        wait_until(lambda: self.rt.now() >= t0 + sim_s, what=f"{sim_s} s of loop time")

    def finish(self) -> list[Path]:
        """Stop, and return every file of the session (a run has its own), oldest first."""
        self.rt.stop()
        assert self.rt.recording_paths
        return self.rt.recording_paths


@pytest.fixture
def rig(tmp_path: Path) -> Iterator[Rig]:
    r = Rig(tmp_path).start()
    yield r
    r.rt.stop()


class JitterClock(SteppedClock):
    """Virtual time whose sleeps overshoot by up to 3 ms, like a busy machine's wake-ups."""

    def __init__(self) -> None:
        super().__init__()
        self._n = 0

    def sleep_until(self, t_s: float) -> None:
        self._n += 1
        super().sleep_until(t_s + 0.003 * ((self._n * 7919) % 11) / 10)


def test_control_cycles_sit_on_absolute_deadlines(tmp_path: Path) -> None:
    rig = Rig(tmp_path, clock=JitterClock()).start()
    rig.run_at(2.0)
    rig.world.compute_s = 0.025  # 2.5 periods of (virtual) compute: overruns and missed deadlines
    rig.advance(0.2)
    rig.world.compute_s = 0.0
    rig.advance(0.5)
    path = rig.finish()
    period = rig.config.tasks.control_period_s
    cycles = [m for _, m in read_messages(path, ["/loop/cycle"])]
    assert len(cycles) > 50
    assert sum(1 for c in cycles if c["lateness_s"] > 1e-4) > len(cycles) / 2
    assert any(c["overrun"] for c in cycles)
    for c in cycles:
        due = c["t_s"] - c["lateness_s"]
        k = due / period
        assert abs(k - round(k)) < 1e-6, c  # every deadline is t0 + k * period: no drift
    # relative sleeps would have drifted by the sum of the lateness; these did not
    span = cycles[-1]["t_s"] - cycles[0]["t_s"]
    assert len(cycles) + rig.rt.summary.missed_deadlines == pytest.approx(span / period + 1, abs=2)  # type: ignore[union-attr]
    assert rig.rt.summary is not None and rig.rt.summary.missed_deadlines > 0


def test_overruns_beyond_the_limit_stop_the_vehicle(rig: Rig) -> None:
    rig.run_at(2.0)
    rig.world.compute_s = 0.015  # every cycle ends after the next deadline
    rig.rt.wait_for_state(S.ESTOP)
    rig.world.compute_s = 0.0
    path = rig.finish()
    ev = [e for e in recorded_events(path) if e["state"] == "ESTOP"]
    assert ev and "loop overran 10 consecutive deadlines" in ev[0]["reason"]
    assert ev[0]["stop_category"] == 1 and ev[0]["source"] == "monitor:loop"


def test_estop_from_another_thread_wins_and_the_next_drive_command_brakes(rig: Rig) -> None:
    rig.run_at(3.0)
    n_before = len(rig.world.writes)
    threading.Thread(target=rig.rt.estop, args=("operator pressed e-stop", "estop:test")).start()
    rig.rt.wait_for_state(S.ESTOP)
    wait_until(lambda: rig.world.speed_m_s < 0.01, what="standstill")
    rig.advance(0.2)
    path = rig.finish()
    after = [cmd for _, role, cmd in rig.world.writes[n_before:] if role == "drive"]
    modes = [c.mode for c in after]
    first_brake = modes.index("brake")
    assert all(m == "current" for m in modes[:first_brake])
    assert set(modes[first_brake:]) <= {"brake", "release"}
    assert modes[-1] == "release"  # at standstill drive power is cut
    msgs = read_messages(path, ["/supervisor/events", "/cmd/drive"])
    i_estop = next(i for i, (t, m) in enumerate(msgs) if t == "/supervisor/events" and m["state"] == "ESTOP")
    assert msgs[i_estop][1]["reason"] == "operator pressed e-stop"
    assert msgs[i_estop][1]["source"] == "estop:test"
    later = [m["mode"] for t, m in msgs[i_estop:] if t == "/cmd/drive"]
    assert later[0] == "brake" and "current" not in later


def test_reset_after_estop_returns_ready_and_stays_still(rig: Rig) -> None:
    rig.run_at(3.0)
    rig.rt.estop("test", "estop:test")
    rig.rt.wait_for_state(S.ESTOP)
    with pytest.raises(Refused):
        rig.rt.start_run(1.0)
    wait_until(lambda: rig.world.speed_m_s < 0.01 and not rig.rt.loop._active, what="standstill")  # type: ignore[union-attr]
    rig.rt.reset_estop("operator:alice")
    assert rig.rt.status().state == S.READY
    writes = len(rig.world.writes)
    modes_from = len(rig.pipeline.modes)
    rig.advance(2.0)
    assert rig.rt.status().state == S.READY
    assert len(rig.world.writes) == writes  # not a single actuator command after the reset
    assert set(rig.pipeline.modes[modes_from:]) == {"hold"}
    assert rig.world.speed_m_s < 0.01
    assert all(d.lifecycle.value == "inactive" for d in rig.rt.loop.drivers.all())  # type: ignore[union-attr]


def test_start_checks_refuse_with_reasons_and_change_nothing(rig: Rig) -> None:
    rig.world.steer_rad = math.radians(25)
    rig.world.roll_rad = math.radians(21)
    rig.advance(0.1)
    with pytest.raises(Refused) as exc:
        rig.rt.start_run(2.0)
    assert "|steer| 25.0 deg exceeds the start limit 20 deg" in exc.value.reason
    assert "|roll| 21.0 deg exceeds the start limit 20 deg" in exc.value.reason
    with pytest.raises(Refused, match="unknown trajectory"):
        rig.rt.start_run(2.0, trajectory="figure-eight")
    with pytest.raises(Refused, match=r"speed 7 m/s outside"):
        rig.world.steer_rad = rig.world.roll_rad = 0.0
        rig.advance(0.05)
        rig.rt.start_run(7.0)
    assert rig.rt.status().state == S.READY
    assert rig.world.writes == []
    rig.rt.start_run(2.0, trajectory="circle")
    assert rig.rt.status().state == S.RUNNING


def test_start_refused_without_calibration_and_calibration_job(tmp_path: Path) -> None:
    r = Rig(tmp_path, uncalibrated(escooter_config())).start()
    try:
        assert r.rt.status().state == S.IDLE
        with pytest.raises(Refused, match="gyro calibration"):
            r.rt.start_run(2.0)
        r.world.gyro_bias_rad_s = 0.012
        r.world.gyro_noise_rad_s = 0.002
        r.rt.start_gyro_calibration(2.0)
        assert r.rt.status().state == S.CALIBRATING
        wait_until(lambda: r.rt.gyro_calibration().state == "done", what="calibration")
        result = r.rt.gyro_calibration().result
        assert result is not None and result.samples >= 150
        assert result.bias_rad_s[0] == pytest.approx(0.012, abs=2e-3)
        assert 0 < result.noise_rad_s[0] < 0.003
        assert r.rt.status().state == S.IDLE  # a result is not a config: the server saves it
        # the accepted result, as a new config, makes the vehicle READY
        cfg = r.config
        gyro = cfg.calibration.gyro.model_copy(update={
            "bias_x_rad_s": result.bias_rad_s[0], "obtained_at": "2025-01-01T00:00:00Z", "method": "gyro-calibration"})
        new = cfg.model_copy(update={"calibration": cfg.calibration.model_copy(update={"gyro": gyro})})
        r.rt.apply_config(new, 2)
        assert r.rt.status().state == S.READY and r.rt.status().config_version == 2
        # moving during a calibration rejects it with the reason
        r.world.gyro_noise_rad_s = 0.4
        r.rt.start_gyro_calibration(1.0)
        wait_until(lambda: r.rt.gyro_calibration().state == "rejected", what="rejection")
        assert "moved" in (r.rt.gyro_calibration().reason or "")
        assert r.rt.status().state == S.READY
        r.world.gyro_noise_rad_s = 0.0
        r.rt.start_run(2.0)
        with pytest.raises(Refused, match="IDLE or READY"):
            r.rt.start_gyro_calibration(1.0)
    finally:
        r.rt.stop()


def test_config_changes_live_while_running_and_only_live(rig: Rig) -> None:
    rig.run_at(2.0)
    cfg = rig.config
    live = cfg.model_copy(update={"control": cfg.control.model_copy(update={
        "balance": cfg.control.balance.model_copy(update={"kp": 1.7})})})  # type: ignore[union-attr]
    rig.rt.apply_config(live, 5)
    assert rig.pipeline.config.control.balance.kp == 1.7  # type: ignore[union-attr]
    not_live = cfg.model_copy(update={"safety": cfg.safety.model_copy(update={"max_roll_deg": 45.0})})
    with pytest.raises(Refused, match=r"safety\.max_roll_deg"):
        rig.rt.apply_config(not_live, 6)
    assert rig.rt.config_version == 5 and rig.rt.config.safety.max_roll_deg == 30.0
    assert rig.rt.status().state == S.RUNNING


def test_heartbeat_lost_latches_estop_when_served(tmp_path: Path) -> None:
    r = Rig(tmp_path, require_operator=True).start()
    try:
        with pytest.raises(Refused, match="no operator holds control"):
            r.rt.start_run(2.0)
        r.rt.set_operator("alice")
        r.rt.heartbeat()
        wait_until(lambda: r.rt.loop.supervisor.operator == "alice", what="operator")  # type: ignore[union-attr]
        r.rt.heartbeat()
        r.rt.start_run(2.0)
        r.rt.wait_for_state(S.ESTOP)  # nobody sends heartbeats any more
        assert "operator link lost" in r.rt.status().reason
    finally:
        r.rt.stop()


def test_driver_error_cuts_every_command_at_once(rig: Rig) -> None:
    rig.run_at(2.0)
    rig.world.faults["drive_write"] = "error"
    rig.rt.wait_for_state(S.FAULT)
    status = rig.rt.status()
    assert "drive driver error" in status.reason
    steering_writes = [c for _, role, c in rig.world.writes if role == "steering"]
    assert steering_writes[-1].enabled is False  # released in the same cycle
    assert rig.rt.loop is not None and not rig.rt.loop._active
    rig.world.faults.clear()
    rig.rt.reset_estop("op")
    assert rig.rt.status().state == S.READY


def test_real_paced_loop_briefly(tmp_path: Path) -> None:
    r = Rig(tmp_path, clock=MonotonicClock()).start()
    time.sleep(0.5)
    summary = r.rt.stop()
    assert summary is not None and summary.cycles > 0
    assert summary.lateness_p50_s >= 0.0 and summary.lateness_max_s >= summary.lateness_p99_s
    path = r.rt.recording_path
    assert path is not None
    cycles = [m for _, m in read_messages(path, ["/loop/cycle"])]
    period = r.config.tasks.control_period_s
    due0 = cycles[0]["t_s"] - cycles[0]["lateness_s"]
    for c in cycles:
        k = (c["t_s"] - c["lateness_s"] - due0) / period
        assert abs(k - round(k)) < 1e-6
    assert cycles[-1]["cycle"] == len(cycles)

"""Nothing accepted that cannot run, and every stop ends (issue 12, the loop's side).

Each test reproduces a failure of the attack on a running console with the runtime's
fakes on a ``SteppedClock`` (virtual time; the deadlines below are virtual seconds, not
wall-clock timings): a config whose drivers or controller cannot be built, a stop that
never reaches standstill, a first cause hidden by its consequence, a loop starved of CPU.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from runtime_testkit import (
    FakePipeline,
    FakeWorld,
    escooter_config,
    fake_drivers,
    wait_until,
)

from core.config import ScooterdeckConfig, load_config
from core.control.pipeline import PipelineMode, PipelineOutput, SensorFrame
from core.drivers.base import DriverError, DriverSet
from core.messages import OperatorCommand, SupervisorState, SupervisorStatus
from core.runtime.api import Refused
from core.runtime.loop import SteppedClock
from core.runtime.runtime import Runtime

S = SupervisorState
REPO = Path(__file__).resolve().parents[3]


class JumpClock(SteppedClock):
    """Virtual time; ``jump_s`` set, the next sleep wakes that much late (a starved loop)."""

    def __init__(self) -> None:
        super().__init__()
        self.jump_s = 0.0

    def sleep_until(self, t_s: float) -> None:
        jump, self.jump_s = self.jump_s, 0.0
        super().sleep_until(t_s + jump)


class NeverStill(FakePipeline):
    """Brakes the fake world's speed only when told (``braking``); never reports standstill."""

    braking = False

    def step(self, frame: SensorFrame, command: OperatorCommand, mode: PipelineMode, dt_s: float) -> PipelineOutput:
        speed = self.world.speed_m_s
        out = super().step(frame, command, mode, dt_s)
        if mode in ("stop", "estop") and not self.braking:
            self.world.speed_m_s = speed  # the controller does not brake
        return dataclasses.replace(out, standstill=False)


class Console:
    """A thread-isolated runtime on the fakes whose factories can be made to fail."""

    def __init__(self, tmp: Path, *, pipeline: type[FakePipeline] = FakePipeline, require_operator: bool = False,
                 clock: SteppedClock | None = None) -> None:
        self.world = FakeWorld()
        self.clock = clock or SteppedClock()
        self.world.clock = self.clock
        self.fail_build: str | None = None  # "drivers" | "open" | "pipeline"
        self.built = 0
        self.pipeline_cls = pipeline
        self.rt = Runtime(escooter_config(), data_dir=tmp, drivers=self.drivers, pipeline=self.pipeline,
                          isolation="thread", clock=self.clock, require_operator=require_operator, fsync=False)

    def drivers(self, config: ScooterdeckConfig) -> DriverSet:
        if self.fail_build == "drivers":
            raise OSError("no such device: /dev/ttyACM9")
        self.built += 1
        drivers = fake_drivers(self.world)
        if self.fail_build == "open":
            def broken_open() -> None:
                raise DriverError("drive", "fake", "port busy")
            drivers.drive.open = broken_open  # type: ignore[union-attr, method-assign]
        return drivers

    def pipeline(self, config: ScooterdeckConfig) -> FakePipeline:
        if self.fail_build == "pipeline":
            raise ValueError("Reordering of (A, B) failed: the problem is very ill-conditioned")
        return self.pipeline_cls(config, self.world)

    def start(self) -> Console:
        self.rt.start()
        wait_until(lambda: self.rt.bus.latest("/estimate") is not None, what="a first estimate")
        return self

    def run_at(self, speed: float) -> None:
        self.rt.start_run(speed)
        wait_until(lambda: self.world.speed_m_s >= speed - 1e-6, what="speed")

    def sup_status(self) -> SupervisorStatus:
        msg = self.rt.bus.latest_message("/supervisor/state")
        assert isinstance(msg, SupervisorStatus)
        return msg


@pytest.fixture
def console(tmp_path: Path) -> Iterator[Console]:
    c = Console(tmp_path).start()
    yield c
    c.rt.stop()


def _hardware_change(config: ScooterdeckConfig) -> ScooterdeckConfig:
    vehicle = config.vehicle.model_copy(update={"h_m": 0.3})
    return config.model_copy(update={"vehicle": vehicle})


@pytest.mark.parametrize(("failure", "reason"), [
    ("drivers", "the drivers cannot be built from this config: OSError: no such device"),
    ("open", "the drivers failed to open with the new config: drive: port busy; the previous config keeps running"),
    ("pipeline", "the controller cannot be built from this config: ValueError: Reordering"),
])
def test_a_config_that_cannot_be_built_is_refused_and_the_old_one_keeps_running(
    console: Console, failure: str, reason: str
) -> None:
    old = console.rt.config
    console.fail_build = failure
    with pytest.raises(Refused) as info:
        console.rt.apply_config(_hardware_change(old), 2)
    assert reason in info.value.reason
    assert console.rt.config == old and console.rt.status().state == S.READY
    # the old drivers and pipeline still run: a start works at once
    console.fail_build = None
    console.run_at(1.0)
    assert console.rt.status().state == S.RUNNING
    # and a good config afterwards is taken (nothing stuck)
    console.rt.stop_run()
    console.rt.wait_for_state(S.READY)
    console.rt.apply_config(_hardware_change(old), 3)
    assert console.rt.config.vehicle.h_m == 0.3  # type: ignore[union-attr]


def test_the_analysis_only_benchmark_bicycle_is_refused(console: Console) -> None:
    bench = load_config(REPO / "configs" / "benchmark-bicycle.yaml")
    with pytest.raises(Refused, match="analysis only"):
        console.rt.apply_config(bench, 2)
    assert console.rt.status().state == S.READY


def test_a_stop_that_does_not_reach_standstill_is_cut_at_its_deadline(tmp_path: Path) -> None:
    c = Console(tmp_path, pipeline=NeverStill).start()
    try:
        c.run_at(3.0)
        c.rt.estop("operator pressed e-stop", "estop:test")
        c.rt.wait_for_state(S.ESTOP)
        # while it "brakes", reset says when it will end at the latest
        with pytest.raises(Refused, match=r"drive power is cut within \d+\.\d s at the latest"):
            c.rt.reset_estop("op")
        wait_until(lambda: c.sup_status().stop_category == 0, what="the cut at the deadline")
        status = c.sup_status()
        assert "stop did not reach standstill in time" in status.reason
        # the deadline: the speed over the e-stop deceleration plus the slack (virtual time)
        events = [e for e in c.rt.events() if e.state == S.ESTOP]
        latched, cut = events[0], events[-1]
        assert (latched.stop_category, cut.stop_category) == (1, 0)
        deadline = 3.0 / c.rt.config.safety.estop_decel_m_s2 + 3.0
        assert cut.t_s - latched.t_s == pytest.approx(deadline, abs=0.05)
        wait_until(lambda: c.rt.loop is not None and not c.rt.loop._active, what="drive power cut")
        c.rt.reset_estop("op")
        assert c.rt.status().state == S.READY
    finally:
        c.rt.stop()


def test_the_first_cause_of_a_stop_is_kept_with_the_chain_after_it(tmp_path: Path) -> None:
    """Issue 14: 'Last stop' showed the consequence (roll -39 deg), not the cause (link lost)."""
    c = Console(tmp_path, pipeline=NeverStill, require_operator=True).start()
    try:
        c.rt.set_operator("alice")
        wait_until(lambda: c.rt.loop is not None and c.rt.loop.supervisor.operator == "alice", what="operator")
        c.rt.heartbeat()
        c.rt.start_run(2.0)
        c.rt.wait_for_state(S.ESTOP)  # no more heartbeats: operator link lost
        c.world.roll_rad = math.radians(-39.0)  # and the vehicle falls while it "brakes"
        wait_until(lambda: c.sup_status().stop_category == 0, what="the roll limit")
        status = c.sup_status()
        assert status.reason.startswith("roll -39.0 deg")
        assert status.first_cause is not None and status.first_cause.startswith("operator link lost")
        assert status.first_cause_source == "monitor:heartbeat"
        assert any(r.startswith("roll -39.0 deg") for r in status.chain)
        # kept after the reset, until the next stop begins
        c.world.roll_rad = 0.0
        c.rt.reset_estop("op")
        assert c.sup_status().first_cause == status.first_cause
    finally:
        c.rt.stop()


def test_a_starved_loop_that_misses_deadlines_stops(tmp_path: Path) -> None:
    clock = JumpClock()
    c = Console(tmp_path, clock=clock).start()
    try:
        c.run_at(2.0)
        limit = c.rt.config.safety.max_missed_deadlines
        clock.jump_s = (limit + 3) * c.rt.config.tasks.control_period_s  # one wake-up that late
        c.rt.wait_for_state(S.ESTOP)
        reason = c.rt.status().reason
        assert "missed" in reason and "in a row" in reason and f"limit {limit})" in reason
    finally:
        c.rt.stop()


def test_a_short_hiccup_does_not_stop(tmp_path: Path) -> None:
    clock = JumpClock()
    c = Console(tmp_path, clock=clock).start()
    try:
        c.run_at(2.0)
        clock.jump_s = 0.5 * c.rt.config.safety.max_missed_deadlines * c.rt.config.tasks.control_period_s
        t0 = c.rt.now()
        wait_until(lambda: c.rt.now() > t0 + 1.0, what="a second of loop time")
        assert c.rt.status().state == S.RUNNING
    finally:
        c.rt.stop()


def _calibrated(config: ScooterdeckConfig, bias: float) -> ScooterdeckConfig:
    gyro = config.calibration.gyro.model_copy(update={
        "obtained_at": "2026-01-01T00:00:00Z", "method": "gyro-calibration", "bias_x_rad_s": bias})
    return config.model_copy(update={"calibration": config.calibration.model_copy(update={"gyro": gyro})})


def test_start_right_after_accepting_a_calibration_is_not_refused_imu_stale(tmp_path: Path) -> None:
    """Accepting rebuilds the simulated drivers; their new world used to start at t = 0 and
    step the physics through every second the loop had run on its first read, blocking the
    loop, so the IMU looked stale at the next Start. Now it starts at the loop's time."""
    from core.control.pipelines import make_pipeline
    from core.runtime.loop import ScaledClock
    from core.sim.drivers import build_sim_drivers

    cfg = _calibrated(escooter_config(), 0.0)
    # real time, on a loop clock that has run for five minutes already (a console that has
    # been up a while when the operator accepts the calibration)
    clock = ScaledClock(1.0, t0_mono=time.monotonic() - 300.0)
    rt = Runtime(cfg, data_dir=tmp_path, drivers=build_sim_drivers, pipeline=make_pipeline, isolation="thread",
                 clock=clock, record=False)
    rt.start()
    try:
        wait_until(lambda: rt.bus.latest("/estimate") is not None, timeout_s=30, what="a first estimate")
        rt.apply_config(_calibrated(cfg, 0.001), 2)
        rt.start_run(1.0)  # refused "imu stale" before
        assert rt.status().state == S.RUNNING
    finally:
        rt.stop()



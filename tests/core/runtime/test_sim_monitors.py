"""Every monitor, triggered by the simulator's fault injection, ends in the right stop in the recording.

Each case runs the e-scooter with the simulated devices (``core.sim``) and the real
estimator + controller pipeline (``core.control.pipelines``) on a thread-isolated runtime
with a ``SteppedClock`` (faster than real time), starts a run at 2.5 m/s, injects one
fault at t = 3 s of simulation time, and then reads the MCAP back with mcap's reader: the
first stop event must carry the expected state, stop category, reason and source, and the
actuator commands after it must be those of that stop. Loop overruns cannot come from
the simulator (it has no notion of CPU time), so that case slows the pipeline instead;
the operator heartbeat is the runtime's own input.
"""

from __future__ import annotations

import functools
import math
from pathlib import Path
from typing import Any

import pytest
from runtime_testkit import escooter_config, read_messages, wait_until

from core.config import ScooterdeckConfig
from core.control.pipeline import PipelineMode, PipelineOutput, PipelineOverrides, SensorFrame
from core.control.pipelines import make_pipeline
from core.messages import OperatorCommand, SupervisorState
from core.runtime.loop import SteppedClock
from core.runtime.runtime import Runtime
from core.sim.drivers import build_sim_drivers
from core.sim.scenarios import ActuatorFault, EstopPress, Scenario, SensorFault

S = SupervisorState
FAULT_AT_S = 3.0


class SlowAfter:
    """The real pipeline, but each step costs 1.5 control periods of virtual time after ``t_s``."""

    def __init__(self, config: ScooterdeckConfig, clock: SteppedClock, t_s: float) -> None:
        self.inner = make_pipeline(config)
        self.clock = clock
        self.t_s = t_s
        self.extra = 1.5 * config.tasks.control_period_s

    def reset(self) -> None:
        self.inner.reset()

    def apply_config(self, config: ScooterdeckConfig) -> None:
        self.inner.apply_config(config)

    def set_overrides(self, overrides: PipelineOverrides) -> None:
        self.inner.set_overrides(overrides)

    def step(self, frame: SensorFrame, command: OperatorCommand, mode: PipelineMode, dt_s: float) -> PipelineOutput:
        out = self.inner.step(frame, command, mode, dt_s)
        if frame.t_s >= self.t_s:
            self.clock._t += self.extra
        return out


def run_case(tmp: Path, faults: tuple[Any, ...] = (), presses: tuple[EstopPress, ...] = (), *,
             slow: bool = False, served: bool = False) -> tuple[Path, list[tuple[str, dict[str, Any]]]]:
    cfg = escooter_config()
    scenario = Scenario.for_runtime(cfg).model_copy(update={"faults": faults, "estop_presses": presses})
    clock = SteppedClock()
    pipeline: Any = SlowAfter(cfg, clock, FAULT_AT_S) if slow else make_pipeline
    rt = Runtime(cfg, data_dir=tmp, drivers=functools.partial(build_sim_drivers, scenario=scenario),
                 pipeline=pipeline, isolation="thread", clock=clock, fsync=False, require_operator=served)
    rt.start()
    try:
        wait_until(lambda: rt.bus.latest("/estimate") is not None)
        if served:
            rt.set_operator("alice")
            for _ in range(100):  # heartbeats until the loop has seen the operator, then silence
                rt.heartbeat()
                if rt.loop is not None and rt.loop.supervisor.operator == "alice":
                    break
        rt.start_run(2.5)
        rt.wait_for_state([S.ESTOP, S.FAULT, S.STOPPING], timeout_s=60)
        # let a category 1 stop reach standstill and the drive power be cut
        wait_until(lambda: rt.loop is not None and not rt.loop._active, timeout_s=60, what="actuators released")
        t = rt.now()
        wait_until(lambda: rt.now() > t + 0.3)
    finally:
        rt.stop()
    assert rt.recording_paths
    return rt.recording_path, read_messages(rt.recording_paths)


CASES = [
    pytest.param((ActuatorFault(role="steering", kind="stuck", start_s=FAULT_AT_S),), (), S.ESTOP, 0,
                 "beyond the limit 30 deg", "monitor:roll", id="roll-beyond-limit"),
    pytest.param((SensorFault(role="steering", kind="spike", magnitude=math.radians(40), start_s=FAULT_AT_S),), (),
                 S.ESTOP, 1, "reached the stop limit 35 deg", "monitor:steering_limit", id="steering-stop-limit"),
    pytest.param((SensorFault(role="imu", kind="dropout", start_s=FAULT_AT_S),), (), S.FAULT, 0,
                 "imu stale", "monitor:stale:imu", id="stale-imu"),
    pytest.param((SensorFault(role="imu", kind="nan", start_s=FAULT_AT_S),), (), S.FAULT, 0,
                 "imu reading not finite", "monitor:imu", id="nan-imu"),
    pytest.param((SensorFault(role="drive", kind="spike", magnitude=1000.0, start_s=FAULT_AT_S),), (), S.FAULT, 0,
                 "drive wheel speed", "monitor:drive", id="out-of-range-drive"),
    pytest.param((SensorFault(role="steering", kind="error", start_s=FAULT_AT_S),), (), S.FAULT, 0,
                 "steering driver error", "driver:steering", id="sensor-driver-error"),
    pytest.param((ActuatorFault(role="drive", kind="error", start_s=FAULT_AT_S),), (), S.FAULT, 0,
                 "drive driver error", "driver:drive", id="actuator-driver-error"),
    pytest.param((), (EstopPress(start_s=FAULT_AT_S),), S.ESTOP, 1,
                 "hardware e-stop pressed", "estop:hardware", id="hardware-estop"),
]


def _check_stop(msgs: list[tuple[str, dict[str, Any]]], state: SupervisorState, category: int, reason: str,
                source: str) -> dict[str, Any]:
    events = [(i, m) for i, (t, m) in enumerate(msgs) if t == "/supervisor/events"]
    running = [m for _, m in events if m["state"] == "RUNNING"]
    assert running, "the run never started"
    i_stop, stop = next((i, m) for i, m in events if m["state"] in ("ESTOP", "FAULT", "STOPPING"))
    assert (stop["previous"], stop["state"], stop["stop_category"]) == ("RUNNING", str(state), category), stop
    assert reason in stop["reason"], stop
    assert stop["source"] == source, stop
    assert stop["t_s"] >= FAULT_AT_S - 0.05 or source.startswith("monitor:heartbeat")
    after = msgs[i_stop:]
    steer_cmds = [m for t, m in after if t == "/cmd/steering"]
    drive_cmds = [m for t, m in after if t == "/cmd/drive"]
    failed = source.removeprefix("driver:") if source.startswith("driver:") else None
    if category == 0:
        # everything cut in the same cycle: the first commands after the event release; a driver
        # that failed takes no command at all (its device's own timeout and enable line release it)
        if failed == "steering":
            assert steer_cmds == []
        else:
            assert steer_cmds and steer_cmds[0]["enabled"] is False
            assert all(not c["enabled"] for c in steer_cmds)
        if failed == "drive":
            assert drive_cmds == []
        else:
            assert drive_cmds and drive_cmds[0]["mode"] == "release"
            assert all(c["mode"] == "release" for c in drive_cmds)
    else:
        # category 1: balancing goes on while braking, then every actuator is released
        assert steer_cmds[0]["enabled"] is True and steer_cmds[-1]["enabled"] is False
        assert drive_cmds[-1]["mode"] == "release"
        refs = [m["speed_ref_m_s"] for t, m in after if t == "/controller"]
        # ramped down to zero; once released ("hold") the reference follows the estimate,
        # which may be a few cm/s either side of zero
        assert refs[0] > refs[-1] and min(refs) <= 1e-9
    return stop


@pytest.mark.parametrize(("faults", "presses", "state", "category", "reason", "source"), CASES)
def test_fault_injection_ends_in_the_right_stop(tmp_path: Path, faults: tuple[Any, ...],
                                                presses: tuple[EstopPress, ...], state: SupervisorState,
                                                category: int, reason: str, source: str) -> None:
    _, msgs = run_case(tmp_path, faults, presses)
    _check_stop(msgs, state, category, reason, source)


def test_loop_overruns_beyond_the_limit(tmp_path: Path) -> None:
    _, msgs = run_case(tmp_path, slow=True)
    stop = _check_stop(msgs, S.ESTOP, 1, "loop overran 10 consecutive deadlines", "monitor:loop")
    overruns = [m for t, m in msgs if t == "/loop/cycle" and m["overrun"]]
    assert len(overruns) >= 10 and overruns[0]["t_s"] <= stop["t_s"]


def test_operator_heartbeat_lost(tmp_path: Path) -> None:
    _, msgs = run_case(tmp_path, served=True)
    _check_stop(msgs, S.ESTOP, 1, "operator link lost", "monitor:heartbeat")


def test_no_fault_runs_without_a_stop(tmp_path: Path) -> None:
    """The control case: the same run with nothing injected stays RUNNING and upright."""
    cfg = escooter_config()
    clock = SteppedClock()
    rt = Runtime(cfg, data_dir=tmp_path, drivers=build_sim_drivers, pipeline=make_pipeline, isolation="thread",
                 clock=clock, fsync=False)
    rt.start()
    try:
        wait_until(lambda: rt.bus.latest("/estimate") is not None)
        rt.start_run(2.5)
        wait_until(lambda: rt.now() > 5.0, timeout_s=60)
        assert rt.status().state == S.RUNNING
        truth = rt.bus.latest_message("/sim/truth")
        assert truth is not None and not truth.fallen and abs(truth.roll_rad) < math.radians(10)
    finally:
        rt.stop()

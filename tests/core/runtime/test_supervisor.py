"""The supervisor's state machine on its own: transitions, start checks, monitors, stop categories."""

from __future__ import annotations

import math
import threading

import pytest
from runtime_testkit import escooter_config, uncalibrated

from core.control.pipeline import PipelineOutput
from core.messages import (
    ControllerInternals,
    DriveCommand,
    EstopReading,
    GnssFix,
    ImuSample,
    LeanSteerEstimate,
    SteeringCommand,
    SteeringReading,
    SupervisorEvent,
    SupervisorState,
)
from core.runtime.api import Refused
from core.runtime.supervisor import LocalEstopLatch, Supervisor

S = SupervisorState
ROLES = ("imu", "steering", "drive", "estop")


def make(**kw: object) -> tuple[Supervisor, list[SupervisorEvent]]:
    events: list[SupervisorEvent] = []
    sup = Supervisor(escooter_config(), roles=ROLES, emit=events.append, **kw)  # type: ignore[arg-type]
    sup.boot(0.0)
    return sup, events


def fresh(sup: Supervisor, t: float, *, steer: float = 0.0, roll: float = 0.0, speed: float = 0.0,
          standstill: bool = False, gyro: float = 0.0) -> None:
    """One cycle of plausible readings and an estimate."""
    sup.check_readings(
        t,
        {
            "imu": ImuSample(t_s=t, gyro_rad_s=(gyro, 0.0, 0.0), accel_m_s2=(0.0, 0.0, 9.81)),
            "steering": SteeringReading(t_s=t, counts=0, angle_rad=steer),
            "drive": None,
            "estop": EstopReading(t_s=t, pressed=False),
        },
        {},
    )
    sup.readings.seen_t_s["drive"] = t
    sup.check_cycle(t, 0)
    sup.check_output(t, output(t, roll=roll, speed=speed, standstill=standstill))


def output(t: float, *, roll: float = 0.0, speed: float = 0.0, standstill: bool = False,
           steer_rate: float = 0.0) -> PipelineOutput:
    est = LeanSteerEstimate(t_s=t, x_m=0.0, y_m=0.0, yaw_rad=0.0, roll_rad=roll, roll_rate_rad_s=0.0,
                            steer_rad=0.0, speed_m_s=speed, covariance_diag=(0.1,) * 7)
    return PipelineOutput(
        SteeringCommand(t_s=t, steer_rate_rad_s=steer_rate, enabled=True),
        DriveCommand(t_s=t, mode="current", value=1.0),
        None, est, ControllerInternals(t_s=t, controller="test"), standstill,
    )


def running(**kw: object) -> tuple[Supervisor, list[SupervisorEvent]]:
    sup, events = make(**kw)
    fresh(sup, 0.01)
    if sup.require_operator:
        sup.set_operator(0.01, "alice")
    sup.start(0.01, 2.0)
    assert sup.state == S.RUNNING and sup.mode == "run"
    return sup, events


def test_boot_is_ready_with_calibration_and_idle_without() -> None:
    sup, _events = make()
    assert sup.state == S.READY
    idle = Supervisor(uncalibrated(escooter_config()), roles=ROLES)
    idle.boot(0.0)
    assert idle.state == S.IDLE and idle.mode == "hold"
    with pytest.raises(Refused, match="gyro calibration"):
        idle.start(0.0, 1.0)


def test_start_refuses_with_every_reason() -> None:
    sup, _ = make(require_operator=True)
    t = 0.01
    sup.check_readings(t, {"estop": EstopReading(t_s=t, pressed=True)}, {})
    # pressing the hardware e-stop latched ESTOP at once
    assert sup.state == S.ESTOP
    sup2, _ = make(require_operator=True)
    t = 0.3
    sup2.check_readings(
        t, {"steering": SteeringReading(t_s=t, counts=0, angle_rad=math.radians(25))}, {}
    )
    sup2.check_output(t, output(t, roll=math.radians(22)))
    with pytest.raises(Refused) as exc:
        sup2.start(t, 9.0)
    reason = exc.value.reason
    for part in ("imu stale", "drive stale", "|roll| 22.0 deg", "|steer| 25.0 deg", "no operator holds control",
                 "speed 9 m/s"):
        assert part in reason, (part, reason)
    assert sup2.state == S.READY  # a refusal changes nothing


def test_start_needs_fresh_sensors_and_an_operator_when_served() -> None:
    sup, _ = make(require_operator=True)
    fresh(sup, 0.01)
    sup.set_operator(0.01, "alice")
    sup.heartbeat(0.01)
    sup.start(0.02, 2.0)
    assert sup.state == S.RUNNING


def test_controlled_stop_reaches_ready_through_stopping() -> None:
    sup, events = running()
    sup.stop(0.1)
    assert (sup.state, sup.stop_category, sup.mode) == (S.STOPPING, 2, "stop")
    fresh(sup, 0.2, speed=1.0)
    assert sup.state == S.STOPPING
    fresh(sup, 0.3, standstill=True)
    assert sup.state == S.READY and sup.mode == "hold"
    assert [e.state for e in events][-3:] == [S.RUNNING, S.STOPPING, S.READY]
    assert all(e.reason for e in events)


def test_estop_is_category_1_latched_and_reset_never_restarts() -> None:
    sup, events = running()
    sup.estop("panel", "estop:panel")
    assert sup.state == S.RUNNING  # acted on at the loop's next cycle
    assert sup.service_estop(0.1)
    assert (sup.state, sup.stop_category, sup.mode) == (S.ESTOP, 1, "estop")
    with pytest.raises(Refused, match="still in progress"):
        sup.reset(0.15, "op")
    fresh(sup, 0.2, standstill=True)
    assert sup.state == S.ESTOP and sup.mode == "hold"  # latched, power cut
    with pytest.raises(Refused):
        sup.start(0.2, 1.0)
    sup.reset(0.3, "op")
    assert sup.state == S.READY and sup.mode == "hold"
    assert events[-1].source == "op" and "reset" in events[-1].reason


def test_estop_from_many_threads_latches_once() -> None:
    sup, events = running()
    threads = [threading.Thread(target=sup.estop, args=(f"t{i}", "estop:thread")) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    sup.service_estop(0.1)
    assert sup.state == S.ESTOP
    assert sum(1 for e in events if e.state == S.ESTOP) == 1
    assert not sup.latch.pending()


def test_latch_race_a_request_after_drain_is_seen_next_time() -> None:
    latch = LocalEstopLatch()
    latch.request("a", "x")
    assert latch.drain() == [("a", "x")]
    latch.request("b", "y")
    assert latch.pending() and latch.drain() == [("b", "y")]
    assert not latch.pending()


@pytest.mark.parametrize(
    ("case", "state", "category", "words"),
    [
        ("roll", S.ESTOP, 0, "roll 35.0 deg beyond the limit 30 deg"),
        ("steer_limit", S.ESTOP, 1, "reached the stop limit 35 deg"),
        ("imu_stale", S.FAULT, 0, "imu stale"),
        ("imu_nan", S.FAULT, 0, "imu reading not finite"),
        ("imu_range", S.FAULT, 0, "imu gyro beyond"),
        ("steer_nan", S.FAULT, 0, "steering angle not finite"),
        ("overruns", S.ESTOP, 1, "loop overran 10 consecutive deadlines"),
        ("driver_error", S.FAULT, 0, "drive driver error"),
        ("estop_driver_error", S.ESTOP, 1, "e-stop input driver error"),
        ("heartbeat", S.ESTOP, 1, "operator link lost"),
        ("hw_estop", S.ESTOP, 1, "hardware e-stop pressed"),
        ("estimate_nan", S.FAULT, 0, "state estimate not finite"),
        ("command_nan", S.FAULT, 0, "steering command not finite"),
        ("pipeline_raises", S.FAULT, 0, "pipeline failed: ValueError"),
    ],
)
def test_each_monitor_ends_in_its_stop(case: str, state: SupervisorState, category: int, words: str) -> None:
    sup, events = running(require_operator=True) if case == "heartbeat" else running()
    t = 0.05
    if case == "heartbeat":
        fresh(sup, 0.01 + sup.config.safety.heartbeat_timeout_s + 0.01)
    elif case == "roll":
        fresh(sup, t, roll=math.radians(35))
    elif case == "steer_limit":
        fresh(sup, t, steer=math.radians(35.5))
    elif case == "imu_stale":
        sup.readings.seen_t_s["steering"] = 1.0
        sup.readings.seen_t_s["drive"] = 1.0
        sup.check_cycle(1.0, 0)
    elif case == "imu_nan":
        sup.check_readings(t, {"imu": ImuSample(t_s=t, gyro_rad_s=(math.nan, 0, 0), accel_m_s2=(0, 0, 9.8))}, {})
    elif case == "imu_range":
        sup.check_readings(t, {"imu": ImuSample(t_s=t, gyro_rad_s=(80.0, 0, 0), accel_m_s2=(0, 0, 9.8))}, {})
    elif case == "steer_nan":
        sup.check_readings(t, {"steering": SteeringReading(t_s=t, counts=0, angle_rad=math.inf)}, {})
    elif case == "overruns":
        sup.check_cycle(t, 9)
        assert sup.state == S.RUNNING
        sup.check_cycle(t, 10)
    elif case == "driver_error":
        sup.check_readings(t, {}, {"drive": "timeout: no answer"})
    elif case == "estop_driver_error":
        sup.check_readings(t, {}, {"estop": "gpio gone"})
    elif case == "hw_estop":
        sup.check_readings(t, {"estop": EstopReading(t_s=t, pressed=True)}, {})
    elif case == "estimate_nan":
        sup.check_output(t, output(t, roll=math.nan))
    elif case == "command_nan":
        sup.check_output(t, output(t, steer_rate=math.nan))
    elif case == "pipeline_raises":
        sup.check_output(t, None, "ValueError: refused")
    assert sup.state == state, (case, sup.reason)
    assert sup.stop_category == category
    assert words in sup.reason
    assert events[-1].state == state and events[-1].reason == sup.reason and events[-1].source
    expected_mode = "estop" if category == 1 else "hold"
    assert sup.mode == expected_mode


def test_more_severe_trip_escalates_a_stop_in_progress() -> None:
    sup, _ = running()
    sup.stop(0.1)
    sup.estop("panel", "estop:panel")
    sup.service_estop(0.11)
    assert (sup.state, sup.stop_category) == (S.ESTOP, 1)
    sup.check_readings(0.12, {}, {"steering": "gone"})
    assert (sup.state, sup.stop_category) == (S.FAULT, 0)
    # nothing leaves FAULT but a reset
    sup.estop("again", "estop:panel")
    sup.service_estop(0.13)
    assert sup.state == S.FAULT


def test_stop_that_never_reaches_standstill_is_cut() -> None:
    sup, _ = running()
    sup.estop("panel", "estop:panel")
    sup.service_estop(0.1)
    fresh(sup, 0.2, speed=1.0)
    assert sup.mode == "estop"
    fresh(sup, 100.0, speed=1.0)
    assert (sup.state, sup.stop_category) == (S.ESTOP, 0)
    assert "did not reach standstill" in sup.reason


def test_reset_refused_while_the_hardware_button_is_pressed() -> None:
    sup, _ = make()
    sup.check_readings(0.1, {"estop": EstopReading(t_s=0.1, pressed=True)}, {})
    assert sup.state == S.ESTOP
    with pytest.raises(Refused, match="still pressed"):
        sup.reset(0.2, "op")
    sup.check_readings(0.3, {"estop": EstopReading(t_s=0.3, pressed=False)}, {})
    sup.reset(0.4, "op")
    assert sup.state == S.READY


def test_calibration_only_from_idle_or_ready_and_returns() -> None:
    sup, _ = make()
    sup.begin_calibration(0.1)
    assert sup.state == S.CALIBRATING
    with pytest.raises(Refused, match="calibration in progress"):
        sup.start(0.1, 1.0)
    sup.end_calibration(0.2, "done")
    assert sup.state == S.READY
    fresh(sup, 0.3)
    sup.start(0.3, 1.0)
    with pytest.raises(Refused, match="IDLE or READY"):
        sup.begin_calibration(0.4)


def test_operator_releasing_control_while_running_stops_the_run() -> None:
    sup, _ = make(require_operator=True)
    fresh(sup, 0.01)
    sup.set_operator(0.01, "alice")
    sup.start(0.02, 2.0)
    sup.set_operator(0.03, None)
    assert (sup.state, sup.stop_category) == (S.STOPPING, 2)
    assert "released control" in sup.reason


def test_gnss_loss_warns_once_for_balance_and_stops_a_path_run() -> None:
    warnings: list[str] = []
    sup = Supervisor(escooter_config(), roles=(*ROLES, "gnss"), warn=warnings.append)
    sup.boot(0.0)
    sup.readings.seen_t_s["gnss"] = 0.01
    fresh(sup, 0.01)
    sup.start(0.01, 2.0)
    for i in range(200):  # 2 s without a fix, checked every cycle
        fresh(sup, 0.02 + i * 0.01)
    assert sup.state == S.RUNNING
    assert len(warnings) == 1 and "gnss stale" in warnings[0]
    cfg = escooter_config()
    path_cfg = cfg.model_copy(update={"control": cfg.control.model_copy(update={"active": "path"})})
    path = Supervisor(path_cfg, roles=(*ROLES, "gnss"))
    path.boot(0.0)
    path.readings.seen_t_s["gnss"] = 0.0
    path.readings.gnss = GnssFix(
        t_s=0.0, fix_type=3, carr_soln=2, num_sv=12, lat_deg=57.0, lon_deg=11.0, h_acc_m=0.02, speed_m_s=0.0,
        heading_deg=0.0)
    fresh(path, 0.01)
    path.start(0.01, 2.0)
    fresh(path, 1.5)
    assert (path.state, path.stop_category) == (S.STOPPING, 2) and "gnss stale" in path.reason

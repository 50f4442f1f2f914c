"""The supervisor's state machine on its own: transitions, start checks, monitors, stop categories."""

from __future__ import annotations

import math
import threading

import numpy as np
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


# ------------------------------------------------------------- plausibility checks, verdict by verdict


def _reference_invalid(sup: Supervisor, reading: object) -> str | None:
    """The plausibility checks as written before the per-type dispatch: the oracle for it."""
    from core.drivers.vesc_codec import fault_name
    from core.messages import DriveReading, WheelsReading
    from core.runtime import supervisor as m

    def fin(*values: float) -> bool:
        return all(math.isfinite(v) for v in values)

    if isinstance(reading, ImuSample):
        if not fin(*reading.gyro_rad_s, *reading.accel_m_s2):
            return "imu reading not finite"
        if max(abs(v) for v in reading.gyro_rad_s) > m.MAX_GYRO_RAD_S:
            return f"imu gyro beyond {m.MAX_GYRO_RAD_S:g} rad/s"
        if max(abs(v) for v in reading.accel_m_s2) > m.MAX_ACCEL_M_S2:
            return f"imu accelerometer beyond {m.MAX_ACCEL_M_S2:.0f} m/s^2"
    elif isinstance(reading, SteeringReading):
        if not fin(reading.angle_rad):
            return "steering angle not finite"
        if abs(reading.angle_rad) > m.MAX_STEER_READING_RAD:
            return f"steering angle {reading.angle_rad:.2f} rad out of range"
    elif isinstance(reading, DriveReading):
        if not fin(reading.erpm, reading.wheel_speed_rad_s, reading.motor_current_a, reading.input_voltage_v):
            return "drive reading not finite"
        drive = sup.config.motors.drive
        vmax = (drive.max_wheel_speed_rad_s if drive else 100.0) * m.MAX_WHEEL_SPEED_FACTOR
        if abs(reading.wheel_speed_rad_s) > vmax:
            return f"drive wheel speed {reading.wheel_speed_rad_s:.1f} rad/s out of range"
        if not (0.0 <= reading.input_voltage_v <= m.MAX_INPUT_VOLTAGE_V):
            return f"drive input voltage {reading.input_voltage_v:.1f} V out of range"
        if reading.fault_code != 0:
            return f"drive controller fault code {reading.fault_code} ({fault_name(reading.fault_code)})"
    elif isinstance(reading, WheelsReading):
        if not fin(reading.left_speed_rad_s, reading.right_speed_rad_s, reading.left_angle_rad,
                   reading.right_angle_rad):
            return "wheel reading not finite"
        if max(abs(reading.left_speed_rad_s), abs(reading.right_speed_rad_s)) > m.MAX_SEGWAY_WHEEL_SPEED_RAD_S:
            return "wheel speed out of range"
    elif isinstance(reading, GnssFix):
        if not fin(reading.lat_deg, reading.lon_deg, reading.h_acc_m, reading.speed_m_s, reading.heading_deg):
            return "gnss fix not finite"
        if abs(reading.lat_deg) > 90 or abs(reading.lon_deg) > 180 or reading.h_acc_m < 0:
            return "gnss fix out of range"
    return None


def _odd_values(rng: np.random.Generator, typical: float, limit: float) -> float:
    """A value that is typical, at or just past a limit, huge, NaN or +-inf."""
    pick = int(rng.integers(0, 8))
    return [typical * float(rng.standard_normal()), limit, limit * 1.0001, -limit * 1.0001, 1e308,
            math.nan, math.inf, -math.inf][pick]


def _odd_readings(n: int, seed: int) -> list[object]:
    from core.messages import DriveReading, WheelsReading

    rng = np.random.default_rng(seed)
    out: list[object] = []
    for k in range(n):
        t = 0.01 * k

        def v(typical: float, limit: float) -> float:
            return _odd_values(rng, typical, limit) if rng.random() < 0.3 else typical * float(rng.standard_normal())

        out.append(ImuSample(t_s=t, gyro_rad_s=(v(1.0, 40.0), v(1.0, 40.0), v(1.0, 40.0)),
                             accel_m_s2=(v(3.0, 164.8), v(3.0, 164.8), 9.81 + v(1.0, 160.0))))
        out.append(SteeringReading(t_s=t, counts=k, angle_rad=v(0.2, math.pi)))
        out.append(DriveReading(t_s=t, erpm=v(100.0, 1e4), wheel_speed_rad_s=v(10.0, 200.0),
                                motor_current_a=v(2.0, 50.0), input_voltage_v=abs(v(40.0, 150.0)),
                                fault_code=int(rng.integers(0, 3)) if rng.random() < 0.1 else 0))
        out.append(WheelsReading(t_s=t, left_speed_rad_s=v(5.0, 500.0), right_speed_rad_s=v(5.0, 500.0),
                                 left_angle_rad=v(1.0, 1e3), right_angle_rad=v(1.0, 1e3)))
        out.append(GnssFix(t_s=t, fix_type=3, carr_soln=2, num_sv=18, lat_deg=v(50.0, 90.0),
                           lon_deg=v(100.0, 180.0), h_acc_m=v(0.02, 0.0), speed_m_s=v(2.0, 10.0),
                           heading_deg=v(90.0, 360.0)))
        out.append(EstopReading(t_s=t, pressed=bool(rng.random() < 0.5)))
    return out


def test_plausibility_verdicts_equal_the_isinstance_chain_they_replace() -> None:
    sup, _ = make()
    readings = _odd_readings(400, seed=11)
    verdicts = [(sup._invalid("x", r), _reference_invalid(sup, r)) for r in readings]
    differ = [(v, r) for v, r in zip(verdicts, readings, strict=True) if v[0] != v[1]]
    assert not differ, differ[:3]
    # the sample covers every verdict: each kind of problem and plausible readings of each type
    seen = {old for _, old in verdicts}
    for words in ("imu reading not finite", "imu gyro beyond", "imu accelerometer beyond", "steering angle not finite",
                  "rad out of range", "drive reading not finite", "drive wheel speed", "drive input voltage",
                  "drive controller fault code", "wheel reading not finite", "wheel speed out of range",
                  "gnss fix not finite", "gnss fix out of range"):
        assert any(s is not None and words in s for s in seen), words
    assert None in seen


def test_a_reading_of_a_subclass_is_checked_as_its_base() -> None:
    class Imu2(ImuSample):
        pass

    sup, _ = make()
    bad = Imu2(t_s=0.0, gyro_rad_s=(math.nan, 0.0, 0.0), accel_m_s2=(0.0, 0.0, 9.8))
    assert sup._invalid("imu", bad) == "imu reading not finite"
    assert sup._invalid("imu", Imu2(t_s=0.0, gyro_rad_s=(0.0, 0.0, 0.0), accel_m_s2=(0.0, 0.0, 9.8))) is None


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("field", ["x_m", "y_m", "yaw_rad", "roll_rad", "roll_rate_rad_s", "steer_rad", "speed_m_s",
                                   "t_s", "covariance"])
@pytest.mark.parametrize("built", ["validated", "trusted"])
def test_every_field_of_an_estimate_not_finite_stops(field: str, bad: float, built: str) -> None:
    from core.messages import trusted

    sup, _ = running()
    t = 0.05
    values: dict[str, object] = {"t_s": t, "x_m": 0.0, "y_m": 0.0, "yaw_rad": 0.0, "roll_rad": 0.0,
                                 "roll_rate_rad_s": 0.0, "steer_rad": 0.0, "speed_m_s": 1.0,
                                 "covariance_diag": (0.1,) * 7}
    if field == "covariance":
        values["covariance_diag"] = (0.1, 0.1, bad, 0.1, 0.1, 0.1, 0.1)
    else:
        values[field] = bad
    est = LeanSteerEstimate(**values) if built == "validated" else trusted(LeanSteerEstimate, **values)  # type: ignore[arg-type]
    good = output(t)
    sup.check_output(t, PipelineOutput(good.steering, good.drive, None, est, good.internals, False))
    assert sup.state == S.FAULT and "state estimate not finite" in sup.reason


@pytest.mark.parametrize("field", ["pitch_rad", "pitch_rate_rad_s", "gyro_bias_rad_s", "position_m", "speed_m_s",
                                   "yaw_rad", "x_m", "y_m", "covariance"])
def test_a_segway_estimate_not_finite_stops(field: str) -> None:
    from core.messages import SegwayEstimate

    sup, _ = running()
    t = 0.05
    values: dict[str, object] = {"t_s": t, "pitch_rad": 0.0, "pitch_rate_rad_s": 0.0, "gyro_bias_rad_s": 0.0,
                                 "position_m": 0.0, "speed_m_s": 0.0, "yaw_rad": 0.0, "x_m": 0.0, "y_m": 0.0,
                                 "covariance_diag": (0.1, 0.1, 0.1)}
    if field == "covariance":
        values["covariance_diag"] = (0.1, math.nan, 0.1)
    else:
        values[field] = math.nan
    good = output(t)
    sup.check_output(t, PipelineOutput(good.steering, good.drive, None, SegwayEstimate(**values),  # type: ignore[arg-type]
                                       good.internals, False))
    assert sup.state == S.FAULT and "state estimate not finite" in sup.reason


def test_a_finite_estimate_passes_and_is_kept() -> None:
    sup, _ = running()
    out = output(0.05, roll=0.1, speed=1e300)
    sup.check_output(0.05, out)
    assert sup.state == S.RUNNING and sup.last_estimate is out.estimate


@pytest.mark.parametrize("values", [
    (1e308, 1e308, -1e308, 1.0),  # finite values whose sum overflows: still finite
    (math.inf, -math.inf, 0.0, 0.0),  # not finite terms whose sum is NaN
    (math.nan, 0.0, 0.0, 0.0),
    (1e308, 1e308, math.inf, 0.0),
    (0.1, -2.0, 3.0, 1e-300),
])
@pytest.mark.parametrize("where", ["fields", "covariance"])
def test_estimate_finite_is_each_value_finite(values: tuple[float, ...], where: str) -> None:
    """The check sums first (one C call); its verdict is each value's ``math.isfinite``, overflow or not."""
    from core.messages import trusted
    from core.runtime.supervisor import _estimate_finite

    fields = dict(zip(("x_m", "y_m", "roll_rad", "speed_m_s"), values, strict=True)) if where == "fields" else {}
    cov = (0.1,) * 3 + values if where == "covariance" else (0.1,) * 7
    base: dict[str, object] = {"t_s": 0.05, "x_m": 0.0, "y_m": 0.0, "yaw_rad": 0.0, "roll_rad": 0.0,
                               "roll_rate_rad_s": 0.0, "steer_rad": 0.0, "speed_m_s": 1.0, "covariance_diag": cov}
    est = trusted(LeanSteerEstimate, **{**base, **fields})  # type: ignore[arg-type]
    assert _estimate_finite(est) == all(math.isfinite(v) for v in values)


def test_staleness_follows_a_new_config_and_new_roles() -> None:
    sup, _ = running()
    cfg = sup.config
    longer = cfg.model_copy(update={"safety": cfg.safety.model_copy(
        update={"staleness": cfg.safety.staleness.model_copy(update={"imu_s": 1.0})})})
    sup.config_changed(0.02, longer)
    sup.readings.seen_t_s.update({"imu": 0.01, "steering": 0.3, "drive": 0.3})
    sup.check_cycle(0.3, 0)  # the imu 0.29 s old: within the new 1 s, past the old 0.05 s
    assert sup.state == S.RUNNING, sup.reason
    sup.roles = ("steering", "drive", "estop")  # the imu no longer watched (drivers changed)
    sup.check_cycle(1.5, 0)
    assert sup.state != S.RUNNING and "steering stale" in sup.reason and "imu" not in sup.reason


@pytest.mark.parametrize("battery_start_v, fet_start_c", [(34.0, 85.0), (None, None)])
def test_drive_limits_quiet_band_changes_nothing_the_full_checks_would_do(
    battery_start_v: float | None, fet_start_c: float | None
) -> None:
    """``check_drive_limits``' quiet band (a healthy reading returns at once) against the same checks
    with the band switched off, on random readings in and around every limit, NaN and inf included:
    the same warnings, stops, states and pending low battery, reading by reading (with and without
    the warning levels, whose warnings otherwise keep a low battery out of the band)."""
    from core.messages import DriveReading

    cfg = escooter_config()
    assert cfg.motors.drive is not None
    drive = cfg.motors.drive.model_copy(update={
        "battery_cut_start_v": battery_start_v, "battery_cut_end_v": 30.0,
        "fet_temp_start_c": fet_start_c, "fet_temp_end_c": 100.0, "motor_temp_start_c": None,
        "motor_temp_end_c": 120.0,
    })
    cfg = cfg.model_copy(update={"motors": cfg.motors.model_copy(update={"drive": drive})})
    rng = np.random.default_rng(11)
    quiet_returns = 0
    for run in range(40):
        sups: list[tuple[Supervisor, list[SupervisorEvent], list[str]]] = []
        for _ in range(2):
            events: list[SupervisorEvent] = []
            warnings: list[str] = []
            sup = Supervisor(cfg, roles=("drive",), emit=events.append, warn=warnings.append)
            sup.boot(0.0)
            sup.state = S.RUNNING
            sups.append((sup, events, warnings))
        full = sups[1][0]
        limits = full._drive_limits()
        assert limits is not None
        full._drive_limits_cache = (*limits[:3], math.inf, limits[4])  # never quiet: every check runs
        special = [math.nan, math.inf, -math.inf, None]
        for i in range(150):
            t = 0.01 * i
            healthy = rng.random() < 0.7  # mostly well inside the limits, as a run is
            volts = float(rng.uniform(34.5, 40.0) if healthy else rng.choice(
                [rng.uniform(28.0, 37.0), 34.5, 34.0, 30.0, 29.99, math.nan, math.inf]))
            fet = special[int(rng.integers(4))] if rng.random() < 0.05 else float(
                rng.uniform(20.0, 83.0) if healthy else rng.choice([rng.uniform(70.0, 105.0), 83.0, 85.0, 100.0]))
            motor = special[int(rng.integers(4))] if rng.random() < 0.05 else float(
                rng.uniform(20.0, 119.0) if healthy else rng.uniform(100.0, 125.0))
            r = DriveReading(t_s=t, erpm=0.0, wheel_speed_rad_s=0.0, motor_current_a=1.0, input_voltage_v=volts,
                             fet_temp_c=fet, motor_temp_c=motor)
            before = len(sups[0][1]) + len(sups[0][2])
            for sup, _, _ in sups:
                sup.check_drive_limits(t, r)
            (a, ea, wa), (b, eb, wb) = sups
            assert [(e.state, e.reason) for e in ea] == [(e.state, e.reason) for e in eb], (run, i)
            assert wa == wb and a.state == b.state and a._battery_low_since == b._battery_low_since, (run, i)
            assert a._drive_warned == b._drive_warned
            quiet_returns += len(ea) + len(wa) == before and a._battery_low_since is None and not a._drive_warned
    assert quiet_returns > 1000  # the band was taken often enough to matter

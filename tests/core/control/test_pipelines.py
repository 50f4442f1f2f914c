"""make_pipeline: the Pipeline protocol, modes, the steering limit, refusals, live gains."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from core.closedloop import run_closed_loop, with_overrides
from core.config import load_config
from core.control.pipeline import Pipeline, PipelineOverrides, SensorFrame
from core.control.pipelines import STANDSTILL_SPEED_M_S, LeanSteerPipeline, SegwayPipeline, make_pipeline
from core.messages import (
    DriveReading,
    ImuSample,
    LeanSteerEstimate,
    OperatorCommand,
    SegwayEstimate,
    SteeringReading,
    WheelsReading,
)

CONFIGS = Path(__file__).parents[3] / "configs"
SCOOTER = load_config(CONFIGS / "escooter.yaml")
SEGWAY = load_config(CONFIGS / "segway.yaml")


def lean_frame(t: float, roll_rate: float = 0.0, steer: float = 0.0, wheel: float = 23.0) -> SensorFrame:
    return SensorFrame(
        t_s=t,
        imu=ImuSample(t_s=t, gyro_rad_s=(roll_rate, 0.0, 0.0), accel_m_s2=(0.0, 0.0, 9.81)),
        steering=SteeringReading(t_s=t, counts=0, angle_rad=steer),
        drive=DriveReading(t_s=t, erpm=0.0, wheel_speed_rad_s=wheel, motor_current_a=0.0, input_voltage_v=40.0),
    )


def test_make_pipeline_per_vehicle() -> None:
    assert isinstance(make_pipeline(SCOOTER), LeanSteerPipeline)
    assert isinstance(make_pipeline(SEGWAY), SegwayPipeline)
    pipe: Pipeline = make_pipeline(SCOOTER)  # the protocol, statically (mypy)
    assert callable(pipe.step) and callable(pipe.reset)
    with pytest.raises(ValueError):
        make_pipeline(load_config(CONFIGS / "benchmark-bicycle.yaml"))


def test_hold_releases_everything() -> None:
    p = make_pipeline(SCOOTER)
    out = p.step(lean_frame(0.0), OperatorCommand(t_s=0.0, speed_m_s=2.5), "hold", 0.01)
    assert out.steering is not None and not out.steering.enabled and out.steering.steer_rate_rad_s == 0.0
    assert out.drive is not None and out.drive.mode == "release"
    assert isinstance(out.estimate, LeanSteerEstimate)
    s = make_pipeline(SEGWAY)
    out = s.step(SensorFrame(t_s=0.0), OperatorCommand(t_s=0.0), "hold", 0.005)
    assert out.wheels is not None and out.wheels.released
    assert isinstance(out.estimate, SegwayEstimate)


def test_steering_limit_stops_and_is_reported() -> None:
    p = make_pipeline(SCOOTER)
    limit = math.radians(SCOOTER.motors.steering.max_steer_angle_deg)  # type: ignore[union-attr]
    # steered fully left, rolling toward the left: the law asks for more left steer
    out = None
    for k in range(20):
        out = p.step(
            lean_frame(k * 0.01, roll_rate=-0.5, steer=limit), OperatorCommand(t_s=k * 0.01, speed_m_s=2.5), "run", 0.01
        )
    assert out is not None and out.steering is not None
    assert out.internals.steer_limit_hit
    assert out.steering.steer_rate_rad_s == 0.0
    # rolling the other way it steers back in, and the flag clears
    for k in range(20, 60):
        out = p.step(
            lean_frame(k * 0.01, roll_rate=0.8, steer=limit), OperatorCommand(t_s=k * 0.01, speed_m_s=2.5), "run", 0.01
        )
    assert out.steering is not None and out.steering.steer_rate_rad_s < 0.0
    assert not out.internals.steer_limit_hit


def test_a_nan_measurement_is_left_out() -> None:
    p = make_pipeline(SCOOTER)
    p.step(lean_frame(0.0), OperatorCommand(t_s=0.0, speed_m_s=2.5), "run", 0.01)
    bad = SensorFrame(
        t_s=0.01,
        imu=ImuSample(t_s=0.01, gyro_rad_s=(math.nan, 0.0, 0.0), accel_m_s2=(0.0, 0.0, 9.81)),
        steering=SteeringReading(t_s=0.01, counts=0, angle_rad=math.nan),
    )
    out = p.step(bad, OperatorCommand(t_s=0.01, speed_m_s=2.5), "run", 0.01)
    assert p.rejected == {"imu": 1, "steering": 1}  # type: ignore[attr-defined]
    assert all(math.isfinite(v) for v in out.estimate.covariance_diag)
    assert math.isfinite(out.estimate.roll_rad)  # type: ignore[union-attr]
    s = make_pipeline(SEGWAY)
    out = s.step(
        SensorFrame(
            t_s=0.0,
            wheels=WheelsReading(
                t_s=0.0, left_speed_rad_s=math.nan, right_speed_rad_s=0.0, left_angle_rad=0.0, right_angle_rad=0.0
            ),
        ),
        OperatorCommand(t_s=0.0),
        "run",
        0.005,
    )
    assert s.rejected == {"wheels": 1}  # type: ignore[attr-defined]


def test_apply_config_takes_new_gains_and_keeps_the_estimate() -> None:
    p = make_pipeline(SCOOTER)
    assert isinstance(p, LeanSteerPipeline)
    for k in range(10):
        p.step(lean_frame(k * 0.01, roll_rate=0.1), OperatorCommand(t_s=k * 0.01, speed_m_s=2.5), "run", 0.01)
    x = p.state.kf.x.copy()
    p.apply_config(with_overrides(SCOOTER, updates={"control.balance.kp": 2.0}))
    assert p.pd is not None and p.pd.kp_1_s == 2.0
    np.testing.assert_array_equal(p.state.kf.x, x)


def test_stop_brakes_to_standstill_while_balancing_segway() -> None:
    cfg = with_overrides(SEGWAY, controller="pole-placement")
    res = run_closed_loop(cfg, duration_s=12.0, speed_m_s=1.5, seed=2, mode_at=lambda t: "run" if t < 4.0 else "stop")
    tr = res.trace
    t = np.asarray(tr.t_s)
    v = tr.array("speed_m_s")
    assert not res.metrics.fell
    assert v[np.argmin(np.abs(t - 4.0))] > 1.0  # it was driving at the commanded speed
    # and stopped, balanced: the stop ended at standstill and the wheels were released. The
    # standstill rule reads the estimated speed (below STANDSTILL_SPEED_M_S); this is the true
    # one, which the odometry knows to about 0.002 m/s, coasting on once released
    assert any(e.reason == "controlled stop reached standstill" for e in res.events), res.events
    assert abs(v[-1]) < STANDSTILL_SPEED_M_S + 0.01
    # the braking never exceeds the stop's deceleration by much (0.8 m/s^2 + the loop's lag)
    decel = -np.diff(v[t >= 4.0]) / np.diff(t[t >= 4.0])
    assert np.percentile(decel, 95) < 2.0 * SEGWAY.safety.stop_decel_m_s2


def test_estop_ramps_the_scooter_speed_reference_and_reports_standstill() -> None:
    p = make_pipeline(SCOOTER)
    outs = []
    v = 2.5
    for k in range(400):
        t = k * 0.01
        outs.append(p.step(lean_frame(t, wheel=v / 0.1079), OperatorCommand(t_s=t, speed_m_s=2.5), "estop", 0.01))
        v = max(0.0, v - SCOOTER.safety.estop_decel_m_s2 * 0.01)
    refs = [o.internals.speed_ref_m_s for o in outs]
    assert refs[1] - refs[2] == pytest.approx(SCOOTER.safety.estop_decel_m_s2 * 0.01, rel=1e-6)
    assert outs[50].drive is not None and outs[50].drive.mode == "current"
    assert not outs[50].standstill and outs[-1].standstill
    assert all(o.steering is not None and o.steering.enabled for o in outs)  # balancing throughout


def test_protocol_apply_config_refuses_a_wrong_config_and_changes_nothing() -> None:
    for pipe, other in ((make_pipeline(SCOOTER), SEGWAY), (make_pipeline(SEGWAY), SCOOTER)):
        before = pipe.config  # type: ignore[attr-defined]
        with pytest.raises(ValueError, match="not a"):
            pipe.apply_config(other)
        assert pipe.config is before  # type: ignore[attr-defined]
    p = make_pipeline(SCOOTER)
    no_roll_tracking = with_overrides(SCOOTER, controller="cascade").model_copy(
        update={"control": with_overrides(SCOOTER, controller="cascade").control.model_copy(
            update={"roll_tracking": None})})
    with pytest.raises(ValueError, match="roll_tracking"):
        p.apply_config(no_roll_tracking)
    assert p.controller == "pd"  # type: ignore[attr-defined]


def test_protocol_overrides_the_segway_pitch_reference() -> None:
    cfg = with_overrides(SEGWAY, controller="backstepping")
    frame = SensorFrame(
        t_s=0.0, imu=ImuSample(t_s=0.0, gyro_rad_s=(0.0, 0.0, 0.0), accel_m_s2=(0.0, 0.0, 9.81)),
        wheels=WheelsReading(t_s=0.0, left_speed_rad_s=0.0, right_speed_rad_s=0.0, left_angle_rad=0.0,
                             right_angle_rad=0.0),
    )
    p: Pipeline = make_pipeline(cfg)
    p.set_overrides(PipelineOverrides(pitch_ref_rad=0.2))
    outs = [p.step(frame, OperatorCommand(t_s=0.0), "run", 0.005) for _ in range(3)]
    assert outs[-1].internals.pitch_ref_rad == 0.2
    assert p.step(frame, OperatorCommand(t_s=0.0), "stop", 0.005).internals.pitch_ref_rad != 0.2  # run only
    p.set_overrides(PipelineOverrides())
    assert p.step(frame, OperatorCommand(t_s=0.0), "run", 0.005).internals.pitch_ref_rad != 0.2
    with pytest.raises(TypeError):
        p.set_overrides({"pitch_ref_rad": 0.2})  # type: ignore[arg-type]


def test_stop_ramps_the_scooter_to_the_catch_speed_and_holds_it() -> None:
    """Under stop the reference ramps at stop_decel to safety.catch_speed_m_s and stays there."""
    p = make_pipeline(SCOOTER)
    catch = SCOOTER.safety.catch_speed_m_s
    outs = []
    v = 2.5
    for k in range(400):
        t = k * 0.01
        mode = "run" if k < 20 else "stop"
        outs.append(p.step(lean_frame(t, wheel=v / 0.1079), OperatorCommand(t_s=t, speed_m_s=2.5), mode, 0.01))
        v = max(catch, v - SCOOTER.safety.stop_decel_m_s2 * 0.01) if mode == "stop" else v
    refs = [o.internals.speed_ref_m_s for o in outs]
    assert refs[21] - refs[22] == pytest.approx(SCOOTER.safety.stop_decel_m_s2 * 0.01, rel=1e-6)
    assert refs[-1] == pytest.approx(catch) and min(refs) == pytest.approx(catch)  # never below
    assert not any(o.standstill for o in outs)
    assert not outs[25].at_catch_speed and outs[-1].at_catch_speed
    assert all(o.steering is not None and o.steering.enabled for o in outs)  # balancing throughout
    assert outs[-1].drive is not None and outs[-1].drive.mode == "current"
    # a scooter already slower than the catch speed is not sped up; one at rest stops to standstill
    q = make_pipeline(SCOOTER)
    slow = [q.step(lean_frame(k * 0.01, wheel=0.0), OperatorCommand(t_s=0.0), "stop", 0.01) for k in range(50)]
    assert slow[-1].internals.speed_ref_m_s == 0.0 and slow[-1].standstill and not slow[-1].at_catch_speed


def test_catch_cuts_the_drive_and_centres_the_steering() -> None:
    p = make_pipeline(SCOOTER)
    left = p.step(lean_frame(0.0, steer=0.2), OperatorCommand(t_s=0.0), "catch", 0.01)
    assert left.drive is not None and left.drive.mode == "release"
    assert left.steering is not None and left.steering.enabled and left.steering.steer_rate_rad_s < 0.0
    assert not left.standstill
    right = p.step(lean_frame(0.01, steer=-0.1), OperatorCommand(t_s=0.0), "catch", 0.01)
    assert right.steering is not None and right.steering.steer_rate_rad_s > 0.0
    centred = p.step(lean_frame(0.02, steer=0.005), OperatorCommand(t_s=0.0), "catch", 0.01)
    assert centred.standstill  # within CENTRED_RAD: the supervisor ends the stop


def test_the_speed_pis_float_path_is_its_array_path_bit_for_bit() -> None:
    """``speed_pi_step`` on one vehicle's floats (``where``/``clip`` in Python floats) gives
    Python floats, the very floats its array path gives element by element: saturated both ways, inside, at the
    limits, zero error, NaN."""
    from core.control.speed import SpeedPiGains, speed_pi_step

    rng = np.random.default_rng(11)
    gains = SpeedPiGains(kp_a_s_m=8.0, ki_a_m=2.0, integral_limit_a=15.0, max_current_a=30.0)
    n = 4000
    integral = rng.uniform(-20.0, 20.0, n)
    ref = rng.uniform(-6.0, 6.0, n)
    speed = np.where(rng.random(n) < 0.1, ref, rng.uniform(-6.0, 6.0, n))  # some with zero error
    integral[:4] = (15.0, -15.0, 30.0, math.nan)
    new_i, current = speed_pi_step(integral, ref, speed, 0.01, gains)
    for k in range(n):
        one = speed_pi_step(float(integral[k]), float(ref[k]), float(speed[k]), 0.01, gains)
        assert type(one[0]) is float and type(one[1]) is float
        assert np.array_equal(np.array(one), np.array([new_i[k], current[k]]), equal_nan=True), k


def test_the_wheel_split_float_path_is_its_array_path_bit_for_bit() -> None:
    """``wheel_torques`` on one segway's floats gives Python floats, the very floats of its array path: turns
    beyond +-1, a torque that leaves no room for the difference, the wheel limit. (A NaN torque
    is not compared: there np.clip's NaN bounds and Python's comparisons differ, in the float
    path before as now; the supervisor stops on it.)"""
    from core.control.segway import TurnParams, wheel_torques

    rng = np.random.default_rng(12)
    tp = TurnParams(k_yaw_nm_s=3.0, max_yaw_rate_rad_s=1.5, max_wheel_torque_nm=20.0)
    n = 4000
    torque = rng.uniform(-50.0, 50.0, n)
    turn = rng.uniform(-1.5, 1.5, n)
    yaw_rate = rng.uniform(-3.0, 3.0, n)
    torque[:2] = (40.0, -40.0)
    left, right, diff = wheel_torques(torque, turn, yaw_rate, tp)
    for k in range(n):
        one = wheel_torques(float(torque[k]), float(turn[k]), float(yaw_rate[k]), tp)
        assert all(type(v) is float for v in one)
        assert np.array_equal(np.array(one), np.array([left[k], right[k], diff[k]]), equal_nan=True), k

"""Scenario fault injection: sensor dropout, stuck, NaN, spike, no fix, errors; actuator stuck and saturated."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
from pydantic import ValidationError

from core.config import ScooterdeckConfig, load_config
from core.drivers.base import DriverError, DriverSet, Lifecycle
from core.messages import DriveCommand, SteeringCommand, WheelsCommand
from core.sim import ActuatorFault, Scenario, SensorFault, build_sim_drivers

CONFIGS = Path(__file__).resolve().parents[3] / "configs"


@pytest.fixture(scope="module")
def escooter() -> ScooterdeckConfig:
    return load_config(CONFIGS / "escooter.yaml")


@pytest.fixture(scope="module")
def segway() -> ScooterdeckConfig:
    return load_config(CONFIGS / "segway.yaml")


def _run(config: ScooterdeckConfig, scenario: Scenario) -> DriverSet:
    drivers = build_sim_drivers(config, seed=5, scenario=scenario)
    for d in drivers.all():
        d.open()
        d.activate()
    return drivers


def _read(drivers: DriverSet, role: str, t: float) -> object:
    driver = getattr(drivers, role)
    return driver.read(t)


def test_a_scenario_is_easy_to_build_and_validated() -> None:
    s = Scenario(initial_roll_deg=5, faults=[SensorFault(role="imu", kind="nan", start_s=1.0)])
    assert s.faults[0].active(1.0) and not s.faults[0].active(0.99)
    assert s.sensor_faults("imu") == s.faults and s.sensor_faults("gnss") == ()
    with pytest.raises(ValidationError):
        SensorFault(role="lidar", kind="nan")  # type: ignore[arg-type]
    with pytest.raises(ValidationError):
        SensorFault(role="imu", kind="no_fix")
    with pytest.raises(ValidationError):
        SensorFault(role="imu", kind="nan", start_s=2.0, end_s=1.0)


@pytest.mark.parametrize("role", ["imu", "gnss", "steering", "drive", "estop"])
def test_dropout_silences_the_device_for_the_window(escooter: ScooterdeckConfig, role: str) -> None:
    fault = SensorFault(role=role, kind="dropout", start_s=0.5, end_s=1.0)  # type: ignore[arg-type]
    drivers = _run(escooter, Scenario(held=True, faults=[fault]))
    seen = {round(k * 0.01, 2): _read(drivers, role, k * 0.01) for k in range(1, 151)}
    assert all(seen[round(0.5 + k * 0.01, 2)] is None for k in range(50))
    assert any(v is not None for t, v in seen.items() if t < 0.5)
    assert any(v is not None for t, v in seen.items() if t >= 1.0)


def test_imu_nan_from_a_time(escooter: ScooterdeckConfig) -> None:
    scenario = Scenario(initial_roll_deg=5, held=True, faults=[SensorFault(role="imu", kind="nan", start_s=1.0)])
    drivers = _run(escooter, scenario)
    good = drivers.imu.read(0.99)
    bad = drivers.imu.read(1.01)
    assert good is not None and all(math.isfinite(v) for v in good.gyro_rad_s + good.accel_m_s2)
    assert bad is not None and all(math.isnan(v) for v in bad.gyro_rad_s + bad.accel_m_s2)


def test_imu_stuck_repeats_the_last_values_with_new_times(escooter: ScooterdeckConfig) -> None:
    drivers = _run(escooter, Scenario(held=True, faults=[SensorFault(role="imu", kind="stuck", start_s=0.5)]))
    last = drivers.imu.read(0.49)
    later = [drivers.imu.read(0.5 + k * 0.01) for k in range(1, 5)]
    assert last is not None
    for sample in later:
        assert sample is not None and sample.t_s > last.t_s
        assert sample.gyro_rad_s == last.gyro_rad_s and sample.accel_m_s2 == last.accel_m_s2


def test_spike_once_adds_the_magnitude_to_one_reading(escooter: ScooterdeckConfig) -> None:
    cfg = ScooterdeckConfig.model_validate({**escooter.model_dump(), "simulation": {"noise_scale": 0.0}})
    drivers = _run(cfg, Scenario(held=True, faults=[SensorFault(role="imu", kind="spike", start_s=0.5, magnitude=4.0)]))
    before = drivers.imu.read(0.49)
    spiked = drivers.imu.read(0.51)
    after = drivers.imu.read(0.53)
    assert before is not None and spiked is not None and after is not None
    assert spiked.gyro_rad_s[0] == pytest.approx(before.gyro_rad_s[0] + 4.0)
    assert after.gyro_rad_s == before.gyro_rad_s


def test_steering_spike_and_nan(escooter: ScooterdeckConfig) -> None:
    drivers = _run(
        escooter,
        Scenario(
            held=True,
            faults=[
                SensorFault(role="steering", kind="spike", start_s=0.2, magnitude=0.1),
                SensorFault(role="steering", kind="nan", start_s=0.5, end_s=0.6),
            ],
        ),
    )
    assert drivers.steering is not None
    spike = drivers.steering.read(0.2)
    assert spike is not None and spike.angle_rad == pytest.approx(0.1, abs=2 * math.pi / 1400)
    nan = drivers.steering.read(0.55)
    assert nan is not None and math.isnan(nan.angle_rad) and isinstance(nan.counts, int)
    ok = drivers.steering.read(0.65)
    assert ok is not None and ok.angle_rad == 0.0


def test_gnss_loses_its_fix(escooter: ScooterdeckConfig) -> None:
    drivers = _run(escooter, Scenario(held=True, faults=[SensorFault(role="gnss", kind="no_fix", start_s=0.3)]))
    assert drivers.gnss is not None
    fixes = [drivers.gnss.read(k * 0.01) for k in range(1, 61)]
    early = [f for f in fixes if f is not None and f.t_s < 0.3]
    late = [f for f in fixes if f is not None and f.t_s >= 0.3]
    assert early and all(f.has_fix for f in early)
    assert late and not any(f.has_fix for f in late) and all(f.carr_soln == 0 for f in late)


def test_error_fault_raises_driver_error_and_faults_the_driver(escooter: ScooterdeckConfig) -> None:
    drivers = _run(escooter, Scenario(held=True, faults=[SensorFault(role="drive", kind="error", start_s=0.5)]))
    assert drivers.drive is not None
    assert drivers.drive.read(0.4) is not None
    with pytest.raises(DriverError) as info:
        drivers.drive.read(0.6)
    assert info.value.role == "drive"
    assert drivers.drive.lifecycle == Lifecycle.FAULT


def test_steering_stuck_ignores_commands(escooter: ScooterdeckConfig) -> None:
    drivers = _run(escooter, Scenario(held=True, faults=[ActuatorFault(role="steering", kind="stuck", start_s=0.2)]))
    assert drivers.steering is not None and drivers.truth is not None
    drivers.steering.write(SteeringCommand(t_s=0.0, steer_rate_rad_s=1.0, enabled=True))
    jammed = drivers.truth.truth(0.2).steer_rad
    assert jammed > 0.1
    assert drivers.truth.truth(1.0).steer_rad == jammed


def test_steering_saturated_runs_to_the_end_stop(escooter: ScooterdeckConfig) -> None:
    drivers = _run(
        escooter, Scenario(held=True, faults=[ActuatorFault(role="steering", kind="saturated", start_s=0.1, value=-1)])
    )
    assert drivers.steering is not None and drivers.truth is not None
    drivers.steering.write(SteeringCommand(t_s=0.0, steer_rate_rad_s=0.0, enabled=True))
    assert drivers.truth.truth(1.0).steer_rad == pytest.approx(-math.radians(45.0))  # right, at the stop


def test_drive_saturated_and_stuck(escooter: ScooterdeckConfig) -> None:
    drivers = _run(
        escooter,
        Scenario(
            held=True,
            faults=[
                ActuatorFault(role="drive", kind="saturated", start_s=0.5, end_s=0.6),
                ActuatorFault(role="drive", kind="stuck", start_s=1.0),
            ],
        ),
    )
    assert drivers.drive is not None and escooter.motors.drive is not None
    drivers.drive.write(DriveCommand(t_s=0.0, mode="current", value=2.0))
    r = drivers.drive.read(0.55)
    assert r is not None and r.motor_current_a == escooter.motors.drive.max_current_a
    drivers.drive.write(DriveCommand(t_s=0.6, mode="current", value=3.0))
    r = drivers.drive.read(0.9)
    assert r is not None and r.motor_current_a == 3.0
    drivers.drive.read(1.1)  # a command applies from the world's present time on
    drivers.drive.write(DriveCommand(t_s=1.1, mode="current", value=-5.0))
    r = drivers.drive.read(1.5)
    assert r is not None and r.motor_current_a == 3.0  # stuck at what it had


def test_actuator_error_raises_on_write(segway: ScooterdeckConfig) -> None:
    drivers = _run(segway, Scenario(held=True, faults=[ActuatorFault(role="wheels", kind="error", start_s=0.5)]))
    assert drivers.wheels is not None and drivers.truth is not None
    drivers.wheels.write(WheelsCommand(t_s=0.0, left_torque_nm=1.0, right_torque_nm=1.0))
    drivers.truth.truth(0.6)
    with pytest.raises(DriverError):
        drivers.wheels.write(WheelsCommand(t_s=0.6, left_torque_nm=1.0, right_torque_nm=1.0))


def test_wheels_saturated_drive_both_wheels_at_full_torque(segway: ScooterdeckConfig) -> None:
    drivers = _run(segway, Scenario(held=True, faults=[ActuatorFault(role="wheels", kind="saturated", start_s=0.0)]))
    assert drivers.wheels is not None
    drivers.wheels.write(WheelsCommand(t_s=0.0, left_torque_nm=0.0, right_torque_nm=0.0, released=True))
    world = drivers.extra["world"]
    world.advance_to(0.5)
    assert world.plant.torques == (150.0, 150.0)


@pytest.mark.parametrize("vehicle", ["escooter", "segway"])
def test_a_device_without_faults_reads_as_one_whose_faults_never_begin(
    vehicle: str, escooter: ScooterdeckConfig, segway: ScooterdeckConfig
) -> None:
    """A sensor or actuator with no fault in its scenario skips the fault handling (decided once, from
    the frozen scenario); the same devices with a fault of every kind that begins after the run
    read, write and step the physics exactly alike, cycle by cycle, in a closed loop."""
    config = escooter if vehicle == "escooter" else segway
    roles = ["imu", "gnss", "steering", "drive", "estop"] if vehicle == "escooter" else ["imu", "wheels", "estop"]
    actuators = ["steering", "drive"] if vehicle == "escooter" else ["wheels"]
    late = 1e6
    faults: list[SensorFault | ActuatorFault] = [
        SensorFault(role=role, kind=kind, start_s=late)  # type: ignore[arg-type]
        for role in roles for kind in ("dropout", "stuck", "nan", "spike", "error")
    ]
    faults += [ActuatorFault(role=role, kind=kind, start_s=late)  # type: ignore[arg-type]
               for role in actuators for kind in ("stuck", "saturated", "error")]
    base = dict(initial_roll_deg=1.0, initial_speed_m_s=3.0) if vehicle == "escooter" else dict(initial_pitch_deg=2.0)
    runs = []
    for scenario in (Scenario(**base), Scenario(**base, faults=tuple(faults))):  # type: ignore[arg-type]
        drivers = _run(config, scenario)
        out: list[str] = []
        period = config.tasks.control_period_s
        angle = 0.0
        for k in range(1, 301):
            t = k * period
            for role in roles:
                reading = _read(drivers, role, t)
                out.append(role + ":" + ("None" if reading is None else reading.model_dump_json()))  # type: ignore[attr-defined]
                if role == "imu" and reading is not None:
                    angle += period * reading.gyro_rad_s[0 if vehicle == "escooter" else 1]  # type: ignore[attr-defined]
            assert drivers.truth is not None
            out.append(drivers.truth.truth(t).model_dump_json())
            if vehicle == "escooter":
                assert drivers.steering is not None and drivers.drive is not None
                drivers.steering.write(SteeringCommand(t_s=t, steer_rate_rad_s=-3.0 * angle, enabled=True))
                drivers.drive.write(DriveCommand(t_s=t, mode="current", value=1.0))
            else:
                assert drivers.wheels is not None
                torque = 20.0 * angle
                drivers.wheels.write(
                    WheelsCommand(t_s=t, left_torque_nm=torque, right_torque_nm=torque, released=False)
                )
        runs.append(out)
    clean, faulty = runs
    assert clean == faulty
    assert len(set(clean)) > len(clean) // 2  # the readings moved

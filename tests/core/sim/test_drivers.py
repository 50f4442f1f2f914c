"""Simulated drivers: role Protocols and lifecycle, what each device emits, its rate and quantization."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pymap3d
import pytest

from core.config import CalibrationConfig, GyroCalibration, ScooterdeckConfig, load_config
from core.drivers.base import (
    BaseDriver,
    DriveMotor,
    DriverError,
    DriverSet,
    EstopInput,
    Gnss,
    Imu,
    Lifecycle,
    SteeringActuator,
    TruthSource,
    WheelMotors,
)
from core.messages import DriveCommand, SteeringCommand, WheelsCommand
from core.sim import EstopPress, Scenario, SimWorld, build_sim_drivers, drivers_for_world, world_of
from core.sim.drivers import ACCEL_LSB_M_S2, SimImu

CONFIGS = Path(__file__).resolve().parents[3] / "configs"


@pytest.fixture(scope="module")
def escooter() -> ScooterdeckConfig:
    return load_config(CONFIGS / "escooter.yaml")


@pytest.fixture(scope="module")
def segway() -> ScooterdeckConfig:
    return load_config(CONFIGS / "segway.yaml")


def _with(config: ScooterdeckConfig, **simulation: float) -> ScooterdeckConfig:
    data = config.model_dump()
    data["simulation"].update(simulation)
    return ScooterdeckConfig.model_validate(data)


def _started(drivers: DriverSet) -> DriverSet:
    for d in drivers.all():
        d.open()
        d.activate()
    return drivers


def test_lean_steer_roles_satisfy_their_protocols(escooter: ScooterdeckConfig) -> None:
    drivers = build_sim_drivers(escooter, seed=1, scenario=Scenario())
    assert isinstance(drivers.imu, Imu) and isinstance(drivers.gnss, Gnss)
    assert isinstance(drivers.steering, SteeringActuator) and isinstance(drivers.drive, DriveMotor)
    assert isinstance(drivers.estop, EstopInput) and isinstance(drivers.truth, TruthSource)
    assert drivers.wheels is None
    for d in drivers.all():
        assert isinstance(d, BaseDriver) and d.kind == "sim"
        check = d.check()
        assert check.ok and check.role == d.role
    assert len({id(d.world) for d in drivers.all()}) == 1  # type: ignore[attr-defined]


def test_segway_roles_satisfy_their_protocols(segway: ScooterdeckConfig) -> None:
    drivers = build_sim_drivers(segway, scenario=Scenario())
    assert isinstance(drivers.imu, Imu) and isinstance(drivers.wheels, WheelMotors)
    assert isinstance(drivers.estop, EstopInput) and isinstance(drivers.truth, TruthSource)
    assert drivers.gnss is None and drivers.steering is None and drivers.drive is None


def test_lifecycle_refuses_reads_before_open_and_commands_before_activate(escooter: ScooterdeckConfig) -> None:
    drivers = build_sim_drivers(escooter, scenario=Scenario())
    assert drivers.steering is not None
    with pytest.raises(DriverError):
        drivers.imu.read(0.01)
    drivers.steering.open()
    assert drivers.steering.read(0.01) is not None
    with pytest.raises(DriverError, match="refused"):
        drivers.steering.write(SteeringCommand(t_s=0.0, steer_rate_rad_s=1.0, enabled=True))
    drivers.steering.activate()
    drivers.steering.write(SteeringCommand(t_s=0.0, steer_rate_rad_s=1.0, enabled=True))
    drivers.steering.deactivate()  # releases the motor: the set-point goes to zero
    world = drivers.extra["world"]
    world.advance_to(0.5)
    moved = world.truth().steer_rad
    world.advance_to(1.0)
    assert world.truth().steer_rad == pytest.approx(moved, abs=1e-3)


def test_imu_at_rest_reads_gravity_quantized_like_an_lsm9ds1(escooter: ScooterdeckConfig) -> None:
    """noise_scale 0: ideal sensors but for quantization (17.5 mdps, 0.122 mg per LSB)."""
    drivers = _started(build_sim_drivers(_with(escooter, noise_scale=0.0), scenario=Scenario(held=True)))
    sample = drivers.imu.read(0.5)
    assert sample is not None
    assert sample.gyro_rad_s == (0.0, 0.0, 0.0)
    assert sample.accel_m_s2[2] == pytest.approx(9.81, abs=ACCEL_LSB_M_S2)
    for value in sample.accel_m_s2:
        assert value / ACCEL_LSB_M_S2 == pytest.approx(round(value / ACCEL_LSB_M_S2), abs=1e-9)


def test_imu_runs_at_952_hz_and_returns_only_new_samples(escooter: ScooterdeckConfig) -> None:
    drivers = _started(build_sim_drivers(escooter, scenario=Scenario(held=True)))
    assert drivers.imu.read(0.01) is not None
    assert drivers.imu.read(0.01) is None  # nothing new at the same time
    count, times = 0, []
    for k in range(1, 20001):  # 2 s read at 10 kHz
        sample = drivers.imu.read(0.01 + k * 1e-4)
        if sample is not None:
            count += 1
            times.append(sample.t_s)
    assert abs(count - 2 * 952) <= 1
    assert np.diff(times) == pytest.approx(1 / 952, abs=1e-9)


def test_imu_at_a_lean_reads_gravity_in_body_axes(escooter: ScooterdeckConfig) -> None:
    """Held at 10° to the right: the accelerometer sees g sin φ on y and g cos φ on z (noise 0)."""
    drivers = _started(
        build_sim_drivers(_with(escooter, noise_scale=0.0), scenario=Scenario(initial_roll_deg=10.0, held=True))
    )
    sample = drivers.imu.read(0.2)
    assert sample is not None
    phi = math.radians(10.0)
    assert sample.accel_m_s2[1] == pytest.approx(9.81 * math.sin(phi), abs=ACCEL_LSB_M_S2)
    assert sample.accel_m_s2[2] == pytest.approx(9.81 * math.cos(phi), abs=ACCEL_LSB_M_S2)


def test_a_gyro_calibration_measured_on_the_sim_converges(escooter: ScooterdeckConfig) -> None:
    """Average 2 s at standstill, configure that bias, and the calibrated output averages to zero.

    Before: the mean is the simulated bias (σ 0.01 rad/s per axis). After: below 1e-3 rad/s
    (white noise σ 0.01 rad/s over 1900 samples gives 2.3e-4; the bias walk adds less).
    """
    scenario = Scenario(held=True)

    def mean_gyro(config: ScooterdeckConfig) -> np.ndarray:
        drivers = _started(build_sim_drivers(config, seed=11, scenario=scenario))
        samples = [drivers.imu.read(k * 5e-4) for k in range(1, 4001)]
        return np.mean([s.gyro_rad_s for s in samples if s is not None], axis=0)

    raw = mean_gyro(escooter)
    imu = build_sim_drivers(escooter, seed=11, scenario=scenario).imu
    assert isinstance(imu, SimImu)
    np.testing.assert_allclose(raw, imu.true_gyro_bias_rad_s, atol=1e-3)
    assert np.max(np.abs(raw)) > 2e-3  # there is a bias to remove
    calibrated = escooter.model_copy(
        update={
            "calibration": CalibrationConfig(
                gyro=GyroCalibration(
                    bias_x_rad_s=float(raw[0]), bias_y_rad_s=float(raw[1]), bias_z_rad_s=float(raw[2]),
                    method="gyro-calibration", obtained_at="2024-01-01T00:00:00Z",
                )
            )
        }
    )
    assert np.max(np.abs(mean_gyro(calibrated))) < 1e-3


def test_gnss_fixes_at_10_hz_around_the_origin(escooter: ScooterdeckConfig) -> None:
    """Rolling east from 3 m/s: 10 fixes a second, positions within 5 σ (0.1 m), headMot 90° (east)."""
    drivers = _started(build_sim_drivers(escooter, scenario=Scenario(initial_speed_m_s=3.0, held=True)))
    assert drivers.gnss is not None and drivers.truth is not None
    fixes = []
    for k in range(1, 201):
        fix = drivers.gnss.read(k * 0.01)
        if fix is not None:
            fixes.append((fix, drivers.truth.truth(k * 0.01)))
    assert 20 <= len(fixes) <= 21
    sim = escooter.simulation
    for fix, truth in fixes[1:]:
        assert fix.has_fix and fix.carr_soln == 2
        assert fix.t_s == pytest.approx(truth.t_s, abs=1e-9)  # read at the tick
        e, n, _ = pymap3d.geodetic2enu(fix.lat_deg, fix.lon_deg, 0.0, sim.origin_lat_deg, sim.origin_lon_deg, 0.0)
        assert e == pytest.approx(truth.x_m, abs=0.1)
        assert n == pytest.approx(0.0, abs=0.1)
        assert fix.heading_deg == pytest.approx(90.0, abs=1e-6)
        assert fix.speed_m_s == pytest.approx(truth.speed_m_s, abs=0.1)


def test_steering_encoder_counts_and_speed_mode_motor(escooter: ScooterdeckConfig) -> None:
    """14 counts/rev x 100:1 x 1: 1400 counts per steering turn; rate limit 3 rad/s; lag 20 ms."""
    drivers = _started(build_sim_drivers(escooter, scenario=Scenario(held=True)))
    steering = drivers.steering
    assert steering is not None and drivers.truth is not None
    rpc = 2 * math.pi / 1400
    steering.write(SteeringCommand(t_s=0.0, steer_rate_rad_s=0.5, enabled=True))
    drivers.truth.truth(0.2)
    # First-order lag: δ(t) = ω (t − τ (1 − e^(−t/τ))).
    expected = 0.5 * (0.2 - 0.02 * (1 - math.exp(-0.2 / 0.02)))
    assert drivers.truth.truth(0.2).steer_rad == pytest.approx(expected, rel=1e-3)
    reading = steering.read(0.2)
    assert reading is not None
    sign = escooter.sensors.steering_encoder_sign  # (logs) the scooter's encoder counts to the right
    assert reading.counts == sign * round(expected / rpc)
    assert reading.angle_rad == pytest.approx(sign * reading.counts * rpc, rel=1e-12)
    # Asked for 10 rad/s, it turns at most 3 rad/s, and stops at the end stop (1.5 x 30°).
    steering.write(SteeringCommand(t_s=0.2, steer_rate_rad_s=10.0, enabled=True))
    before = drivers.truth.truth(0.2).steer_rad
    assert (drivers.truth.truth(0.3).steer_rad - before) / 0.1 <= 3.0 + 1e-9
    assert drivers.truth.truth(2.0).steer_rad == pytest.approx(math.radians(45.0), abs=1e-12)
    # Zeroing takes the present count as zero.
    zero = steering.zero_encoder()
    reading = steering.read(2.01)
    assert reading is not None and reading.counts == zero and reading.angle_rad == 0.0


def test_steering_encoder_mounting_offset_and_configured_zero(escooter: ScooterdeckConfig) -> None:
    data = escooter.model_dump()
    data["calibration"]["steering_encoder"]["zero_counts"] = 250
    cfg = ScooterdeckConfig.model_validate(data)
    drivers = _started(build_sim_drivers(cfg, scenario=Scenario(steering_encoder_offset_counts=250, held=True)))
    assert drivers.steering is not None
    reading = drivers.steering.read(0.1)
    assert reading is not None and reading.counts == 250 and reading.angle_rad == 0.0


def test_drive_readback_is_vesc_erpm(escooter: ScooterdeckConfig) -> None:
    """rpm mode reaches its set-point; erpm = wheel rad/s x gear x poles/2 x 60/2π, an integer."""
    drivers = _started(build_sim_drivers(escooter, scenario=Scenario(held=True)))
    drive = drivers.drive
    assert drive is not None and drivers.truth is not None and escooter.motors.drive is not None
    per = escooter.motors.drive.gear_ratio * escooter.motors.drive.motor_poles / 2 * 60 / (2 * math.pi)
    target_wheel = 2.5 / escooter.vehicle.r_wheel_m  # type: ignore[union-attr]
    drive.write(DriveCommand(t_s=0.0, mode="rpm", value=target_wheel * per))
    reading = None
    for k in range(1, 301):
        reading = drive.read(k * 0.01)
    assert reading is not None
    assert reading.erpm == round(reading.erpm)
    assert reading.wheel_speed_rad_s == pytest.approx(reading.erpm / per, rel=1e-12)
    assert reading.wheel_speed_rad_s == pytest.approx(target_wheel, rel=0.03)
    assert drivers.truth.truth(3.0).speed_m_s == pytest.approx(2.5, rel=0.03)
    assert 0 < reading.motor_current_a <= escooter.motors.drive.max_current_a
    assert 35 < reading.input_voltage_v < 45
    drive.write(DriveCommand(t_s=3.0, mode="brake", value=20.0))
    assert drivers.truth.truth(6.0).speed_m_s < 0.5


def test_segway_wheels_read_hall_angles_relative_to_the_body(segway: ScooterdeckConfig) -> None:
    """The stator is on the body: held at 5° forward, the wheels at rest read −5° (in 4° Hall steps)."""
    drivers = _started(build_sim_drivers(segway, scenario=Scenario(initial_pitch_deg=5.0, held=True)))
    assert drivers.wheels is not None
    reading = drivers.wheels.read(0.1)
    assert reading is not None
    q = 2 * math.pi / 90
    assert reading.left_angle_rad == pytest.approx(math.floor(math.radians(-5.0) / q) * q, abs=1e-12)
    assert reading.left_speed_rad_s == 0.0
    drivers.wheels.write(WheelsCommand(t_s=0.1, left_torque_nm=20.0, right_torque_nm=20.0))
    reading = drivers.wheels.read(0.6)
    world = drivers.extra["world"]
    assert reading is not None and reading.left_speed_rad_s > 0.5
    assert reading.left_speed_rad_s == pytest.approx(world.plant.x[3] / 0.2, abs=0.01)  # held: θ̇ = 0


def test_estop_is_pressed_only_when_the_scenario_says(escooter: ScooterdeckConfig) -> None:
    scenario = Scenario(estop_presses=[EstopPress(start_s=1.0, end_s=2.0)])
    drivers = _started(build_sim_drivers(escooter, scenario=scenario))
    assert drivers.estop is not None
    states = {t: drivers.estop.read(t) for t in (0.5, 1.5, 2.5)}
    assert [r.pressed for r in states.values() if r is not None] == [False, True, False]
    world = drivers.extra["world"]
    world.estop_override = True
    reading = drivers.estop.read(3.0)
    assert reading is not None and reading.pressed


def test_drivers_for_a_world_built_separately(escooter: ScooterdeckConfig) -> None:
    world = SimWorld(escooter, seed=3, scenario=Scenario(initial_speed_m_s=2.0, held=True))
    drivers = drivers_for_world(world)
    assert world_of(drivers) is world
    with pytest.raises(TypeError):
        world_of(DriverSet(imu=drivers.imu))
    assert drivers.truth is not None and drivers.truth.truth(0.5).speed_m_s > 0
    assert world.steps == 500


def test_read_closed_drivers_refuse(escooter: ScooterdeckConfig) -> None:
    drivers = _started(build_sim_drivers(escooter, scenario=Scenario()))
    drivers.imu.close()
    assert drivers.imu.lifecycle == Lifecycle.CLOSED
    with pytest.raises(DriverError):
        drivers.imu.read(0.1)


def test_gnss_geodetic_conversion_matches_pymap3d() -> None:
    """The simulator's own ENU to WGS84 conversion agrees with pymap3d to 1e-12° within 5 km."""
    from core.sim.drivers import LocalTangentPlane

    plane = LocalTangentPlane(57.6896, 11.9745)
    for east, north in np.random.default_rng(0).uniform(-5000, 5000, (50, 2)):
        lat, lon = plane.to_geodetic(float(east), float(north))
        ref_lat, ref_lon, _ = pymap3d.enu2geodetic(east, north, 0.0, 57.6896, 11.9745, 0.0)
        assert lat == pytest.approx(float(ref_lat), abs=1e-12)
        assert lon == pytest.approx(float(ref_lon), abs=1e-12)


@pytest.mark.parametrize("scale", [0.5, 2.0])
def test_sensor_noise_follows_noise_scale(escooter: ScooterdeckConfig, scale: float) -> None:
    """At rest the gyro's spread is σ = 0.01 rad/s x noise_scale (to 10 %, 1900 samples)."""
    drivers = _started(build_sim_drivers(_with(escooter, noise_scale=scale), seed=4, scenario=Scenario(held=True)))
    samples = [drivers.imu.read(k * 5e-4) for k in range(1, 4001)]
    gyro_x = np.array([s.gyro_rad_s[0] for s in samples if s is not None])
    assert np.std(gyro_x) == pytest.approx(0.01 * scale, rel=0.1)


def _same_types(a: object, b: object) -> bool:
    """Leaf by leaf, the same Python types (a float field holds a float, not an int or numpy scalar)."""
    if isinstance(a, tuple) and isinstance(b, tuple):
        return len(a) == len(b) and all(_same_types(x, y) for x, y in zip(a, b, strict=True))
    return type(a) is type(b)


@pytest.mark.parametrize("name", ["escooter", "segway"])
def test_readings_built_without_validation_equal_validated_ones(name: str) -> None:
    config = load_config(CONFIGS / f"{name}.yaml")
    drivers = build_sim_drivers(config, seed=5, scenario=Scenario(initial_roll_deg=2.0, initial_pitch_deg=2.0,
                                                                  initial_speed_m_s=2.0))
    for d in drivers.all():
        d.open()
        d.activate()
    seen: set[str] = set()
    for k in range(1, 301):
        t = k * 0.01
        if drivers.steering is not None:
            drivers.steering.write(SteeringCommand(t_s=t, steer_rate_rad_s=0.3 * math.sin(t), enabled=True))
        if drivers.drive is not None:
            drivers.drive.write(DriveCommand(t_s=t, mode="current", value=2.0))
        if drivers.wheels is not None:
            drivers.wheels.write(WheelsCommand(t_s=t, left_torque_nm=0.5, right_torque_nm=-0.2))
        for driver in (drivers.imu, drivers.gnss, drivers.steering, drivers.drive, drivers.wheels, drivers.estop):
            reading = None if driver is None else driver.read(t)
            if reading is None:
                continue
            seen.add(type(reading).__name__)
            validated = type(reading).model_validate(reading.model_dump())
            assert reading == validated
            assert reading.model_dump_json() == validated.model_dump_json()
            for field in type(reading).model_fields:
                assert _same_types(getattr(reading, field), getattr(validated, field)), (type(reading), field)
    expected = {"ImuSample", "EstopReading"} | (
        {"GnssFix", "SteeringReading", "DriveReading"} if name == "escooter" else {"WheelsReading"})
    assert expected <= seen

"""config.sensors in the simulated drivers: the encoder counts in the vehicle's sense, the drive reports scaled."""

from __future__ import annotations

from pathlib import Path

import pytest

from core.config import ConfigError, ScooterdeckConfig, config_to_data, load_config, parse_config
from core.messages import DriveReading, SteeringReading
from core.sim.drivers import build_sim_drivers
from core.sim.scenarios import Scenario


def _with(config: ScooterdeckConfig, **sensors: object) -> ScooterdeckConfig:
    data = config_to_data(config)
    data["sensors"].update(sensors)
    return parse_config(data)


def _readings(config: ScooterdeckConfig) -> tuple[SteeringReading, DriveReading]:
    scenario = Scenario(initial_speed_m_s=3.0, initial_steer_deg=5.0, held=True)
    drivers = build_sim_drivers(config, seed=3, scenario=scenario)
    for d in drivers.all():
        d.open()
    assert drivers.steering is not None and drivers.drive is not None
    steer = drive = None
    for k in range(1, 200):
        t = k * 0.01
        steer = drivers.steering.read(t) or steer
        drive = drivers.drive.read(t) or drive
    assert isinstance(steer, SteeringReading) and isinstance(drive, DriveReading)
    return steer, drive


def test_the_encoder_counts_in_the_configured_sense(configs_dir: Path) -> None:
    base = load_config(configs_dir / "bicycle-red.yaml")
    plus, _ = _readings(_with(base, steering_encoder_sign=1))
    minus, _ = _readings(_with(base, steering_encoder_sign=-1))
    assert plus.counts != 0
    assert minus.counts == -plus.counts  # what the device counts flips
    assert minus.angle_rad == pytest.approx(plus.angle_rad)  # what the driver reports does not


def test_the_drive_reports_through_the_wheel_speed_scale(configs_dir: Path) -> None:
    base = load_config(configs_dir / "bicycle-red.yaml")
    _, one = _readings(_with(base, wheel_speed_scale=1.0))
    _, scaled = _readings(_with(base, wheel_speed_scale=1.125))
    assert scaled.wheel_speed_rad_s == pytest.approx(one.wheel_speed_rad_s, rel=2e-3)
    assert scaled.erpm == pytest.approx(one.erpm / 1.125, rel=2e-3)


def test_imu_axes_must_be_a_signed_permutation(configs_dir: Path) -> None:
    base = load_config(configs_dir / "escooter.yaml")
    assert _with(base, imu_axes=["-y", "+x", "+z"]).sensors.imu_axis_map() == ((1, -1.0), (0, 1.0), (2, 1.0))
    with pytest.raises(ConfigError, match="each of x, y, z once"):
        _with(base, imu_axes=["+x", "+x", "+z"])
    with pytest.raises(ConfigError):
        _with(base, steering_encoder_sign=0)

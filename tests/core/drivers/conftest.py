"""Fixtures for the driver tests: motor configs, emulated devices on ptys, a fake sysfs tree."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from core.config import DriveMotorConfig, EncoderCalibration, SteeringMotorConfig, WheelMotorsConfig
from core.emulators import FakeSysfs, UbxEmulator, VescEmulator


@pytest.fixture
def drive_motor() -> DriveMotorConfig:
    # the e-scooter's values (configs/escooter.yaml)
    return DriveMotorConfig(
        gear_ratio=2.769,
        motor_poles=14,
        max_wheel_speed_rad_s=56.0,
        max_current_a=60.0,
        max_brake_current_a=30.0,
    )


@pytest.fixture
def wheel_motors() -> WheelMotorsConfig:
    # the segway's values (configs/segway.yaml)
    return WheelMotorsConfig(
        torque_constant_nm_a=1.0, max_current_a=150.0, gear_ratio=1.0, motor_poles=30, hall_counts_per_rev=90
    )


@pytest.fixture
def steering_motor() -> SteeringMotorConfig:
    return SteeringMotorConfig(
        gearbox_ratio=100.0,
        encoder_counts_per_rev=14,
        pulley_ratio=1.0,
        max_steer_angle_deg=30.0,
        max_steer_rate_rad_s=3.0,
    )


@pytest.fixture
def encoder_zero() -> EncoderCalibration:
    return EncoderCalibration(zero_counts=0)


@pytest.fixture
def vesc_emu() -> Iterator[VescEmulator]:
    emu = VescEmulator(controller_id=1, can_ids=(7,))
    emu.start()
    yield emu
    emu.close()
    assert emu.error is None, f"emulator thread failed: {emu.error!r}"


@pytest.fixture
def ubx_emu() -> Iterator[UbxEmulator]:
    emu = UbxEmulator()
    emu.start()
    yield emu
    emu.close()
    assert emu.error is None, f"emulator thread failed: {emu.error!r}"


@pytest.fixture
def sysfs(tmp_path: Path) -> FakeSysfs:
    fake = FakeSysfs(tmp_path)
    fake.add_pwm(chip=0, channels=2, exported=(0,))
    fake.add_gpio(17, direction="in", value=0)  # ESCON enable
    fake.add_gpio(27, direction="in", value=1)  # e-stop, released (active-low, pulled up)
    fake.add_counter(0, count=0)
    return fake

"""ESCON steering driver against a fake sysfs tree: PWM, enable GPIO and the encoder counter as files."""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from core.config import EncoderCalibration, EsconDriver, SteeringMotorConfig
from core.drivers.base import DriverError, Lifecycle
from core.drivers.escon import EsconSteering
from core.emulators import FakeSysfs
from core.messages import SteeringCommand

pytestmark = pytest.mark.timeout(20)

PERIOD_NS = 1_000_000


def settings_for(sysfs: FakeSysfs, **over: object) -> EsconDriver:
    p = sysfs.paths()
    data: dict[str, object] = {
        "kind": "escon",
        "pwm_chip": p.pwm_chip,
        "pwm_channel": 0,
        "pwm_period_ns": PERIOD_NS,
        "pwm_min_duty": 0.1,
        "pwm_max_duty": 0.9,
        "max_motor_speed_rpm": 4000.0,
        "enable_gpio_line": 17,
        "gpio_sysfs_root": p.gpio_sysfs_root,
        "counter_path": p.counter_path,
    }
    data.update(over)
    return EsconDriver.model_validate(data)


def make(sysfs: FakeSysfs, motor: SteeringMotorConfig, zero: int = 0, **over: object) -> EsconSteering:
    return EsconSteering(
        settings_for(sysfs, **over), motor, EncoderCalibration(zero_counts=zero), export_timeout_s=0.05
    )


def cmd(rate: float, enabled: bool = True) -> SteeringCommand:
    return SteeringCommand(t_s=0.0, steer_rate_rad_s=rate, enabled=enabled)


def test_lifecycle_drives_the_outputs_safely(sysfs: FakeSysfs, steering_motor: SteeringMotorConfig) -> None:
    sysfs.set_gpio(17, 1)  # left high by whoever ran before
    esc = make(sysfs, steering_motor)
    esc.open()
    assert sysfs.gpio_value(17) == 0 and sysfs.gpio_direction(17) == "low"
    assert sysfs.pwm_attr("period") == str(PERIOD_NS)
    assert sysfs.pwm_duty_ns() == PERIOD_NS // 2  # zero speed
    assert not sysfs.pwm_enabled()
    with pytest.raises(DriverError, match="refused"):
        esc.write(cmd(1.0))
    esc.activate()
    assert sysfs.pwm_enabled() and sysfs.gpio_value(17) == 0  # enable waits for a command
    esc.write(cmd(0.0))
    assert sysfs.gpio_value(17) == 1 and sysfs.pwm_duty_ns() == PERIOD_NS // 2
    esc.write(cmd(1.0))
    assert sysfs.pwm_duty_ns() > PERIOD_NS // 2
    esc.write(cmd(1.0, enabled=False))
    assert sysfs.gpio_value(17) == 0 and sysfs.pwm_duty_ns() == PERIOD_NS // 2
    esc.write(cmd(-1.0))
    esc.deactivate()
    assert sysfs.gpio_value(17) == 0 and sysfs.pwm_duty_ns() == PERIOD_NS // 2
    esc.close()
    assert not sysfs.pwm_enabled() and esc.lifecycle == Lifecycle.CLOSED


def test_steer_rate_to_duty(sysfs: FakeSysfs, steering_motor: SteeringMotorConfig) -> None:
    esc = make(sysfs, steering_motor)
    esc.open()
    esc.activate()
    # 1 rad/s at the steering axis = 100 x 60 / 2 pi rpm at the motor
    rpm = 100 * 60 / (2 * math.pi)
    assert esc.motor_rpm_for(1.0) == pytest.approx(rpm)
    esc.write(cmd(1.0))
    assert sysfs.pwm_duty_ns() == round((0.5 + rpm / 4000 * 0.4) * PERIOD_NS)
    esc.write(cmd(-1.0))
    assert sysfs.pwm_duty_ns() == round((0.5 - rpm / 4000 * 0.4) * PERIOD_NS)
    esc.write(cmd(50.0))  # clamped to max_steer_rate_rad_s = 3
    assert sysfs.pwm_duty_ns() == round((0.5 + 3 * rpm / 4000 * 0.4) * PERIOD_NS)
    esc.close()


@given(rate=st.floats(-1e6, 1e6, allow_nan=False))
def test_duty_stays_in_its_range(rate: float) -> None:
    motor = SteeringMotorConfig(
        gearbox_ratio=100,
        encoder_counts_per_rev=14,
        pulley_ratio=1,
        max_steer_angle_deg=30,
        max_steer_rate_rad_s=20,
    )
    esc = EsconSteering(
        EsconDriver(kind="escon", pwm_min_duty=0.2, pwm_max_duty=0.7, max_motor_speed_rpm=1000),
        motor,
        EncoderCalibration(),
    )
    duty = esc.duty_for(rate)
    assert 0.2 <= duty <= 0.7
    assert esc.mid_duty == pytest.approx(0.45)
    if rate > 0:
        assert duty >= esc.mid_duty
    elif rate < 0:
        assert duty <= esc.mid_duty


def test_angle_from_counts_and_zero(sysfs: FakeSysfs, steering_motor: SteeringMotorConfig) -> None:
    esc = make(sysfs, steering_motor, zero=100)
    esc.open()
    sysfs.set_count(450)  # 350 counts of 1400 per steering turn: a quarter turn left
    r = esc.read(2.0)
    assert r is not None and r.t_s == 2.0 and r.counts == 450
    assert r.angle_rad == pytest.approx(math.pi / 2)
    sysfs.set_count(-250)  # below zero the counter wraps to its ceiling
    r = esc.read(2.1)
    assert r is not None and r.counts == -250 and r.angle_rad == pytest.approx(-350 * 2 * math.pi / 1400)
    assert esc.zero_encoder() == -250
    r = esc.read(2.2)
    assert r is not None and r.angle_rad == 0.0
    esc.close()


def test_no_steering_further_out_beyond_the_limit(
    sysfs: FakeSysfs, steering_motor: SteeringMotorConfig
) -> None:
    esc = make(sysfs, steering_motor)
    esc.open()
    esc.activate()
    sysfs.set_count(round(math.radians(31) / steering_motor.rad_per_count))  # 31 deg left, limit 30
    esc.read(0.0)
    esc.write(cmd(1.0))
    assert sysfs.pwm_duty_ns() == PERIOD_NS // 2  # further left refused
    esc.write(cmd(-1.0))
    assert sysfs.pwm_duty_ns() < PERIOD_NS // 2  # back towards the centre allowed
    esc.close()


def test_missing_counter_and_vanishing_counter(sysfs: FakeSysfs, steering_motor: SteeringMotorConfig) -> None:
    bad = make(sysfs, steering_motor, counter_path=str(sysfs.root / "nope/count0"))
    with pytest.raises(DriverError, match="cannot read"):
        bad.open()
    esc = make(sysfs, steering_motor)
    esc.open()
    esc.activate()
    esc.write(cmd(0.5))
    assert sysfs.gpio_value(17) == 1
    shutil.rmtree(sysfs.paths().counter_path)
    with pytest.raises(DriverError, match="encoder counter unreadable"):
        esc.read(0.0)
    assert sysfs.gpio_value(17) == 0  # the motor was disabled on the way into FAULT
    assert esc.lifecycle == Lifecycle.FAULT
    esc.close()


def test_garbage_in_the_counter_file(sysfs: FakeSysfs, steering_motor: SteeringMotorConfig) -> None:
    esc = make(sysfs, steering_motor)
    esc.open()
    with open(sysfs.paths().counter_path + "/count", "w") as f:
        f.write("not a number\n")
    with pytest.raises(DriverError, match="not an integer"):
        esc.read(0.0)


def test_unexported_pwm_is_exported_or_fails_in_bounded_time(
    tmp_path: Path, steering_motor: SteeringMotorConfig
) -> None:
    fake = FakeSysfs(tmp_path / "bare")
    fake.add_pwm(chip=0, exported=())
    fake.add_gpio(17)
    fake.add_counter(0)
    esc = make(fake, steering_motor)
    with pytest.raises(DriverError, match="did not appear"):
        esc.open()
    assert (fake.pwm_class / "pwmchip0" / "export").read_text() == "0"  # the driver asked the kernel


def test_non_finite_rate_disables(sysfs: FakeSysfs, steering_motor: SteeringMotorConfig) -> None:
    esc = make(sysfs, steering_motor)
    esc.open()
    esc.activate()
    esc.write(cmd(0.3))
    with pytest.raises(DriverError, match="non-finite"):
        esc.write(cmd(float("inf")))
    assert sysfs.gpio_value(17) == 0


def test_check_reads_counts_and_writes_pwm_without_enabling(
    sysfs: FakeSysfs, steering_motor: SteeringMotorConfig
) -> None:
    sysfs.set_count(14)
    result = make(sysfs, steering_motor).check()
    assert result.ok, result.detail
    assert "encoder 14 counts" in result.detail and "writable" in result.detail
    assert sysfs.gpio_value(17) == 0 and not sysfs.pwm_enabled()
    missing = make(sysfs, steering_motor, pwm_chip=str(sysfs.root / "no-pwm")).check()
    assert not missing.ok and "does not exist" in missing.detail

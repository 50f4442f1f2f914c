"""LSM9DS1 driver against the emulated register file, through the SPI and I2C bus framing."""

from __future__ import annotations

import errno
import math
import time

import pytest

from core.config import AccelCalibration, CalibrationConfig, GyroCalibration, Lsm9ds1Driver
from core.drivers.base import DriverError, Lifecycle
from core.drivers.lsm9ds1 import (
    CTRL_REG1_G,
    CTRL_REG6_XL,
    CTRL_REG8,
    STANDARD_GRAVITY,
    I2cRegisterBus,
    Lsm9ds1Imu,
    RegisterBus,
    SpiRegisterBus,
    parse_spidev_path,
)
from core.emulators import FakeSMBus, FakeSpiDev, Lsm9ds1RegisterFile

pytestmark = pytest.mark.timeout(20)

SPI = Lsm9ds1Driver(kind="lsm9ds1", bus="spi", device="/dev/spidev1.0")
I2C = Lsm9ds1Driver(kind="lsm9ds1", bus="i2c", device="/dev/i2c-1", i2c_address=0x6B)
DEG = math.pi / 180


def spi_imu(
    chip: Lsm9ds1RegisterFile, settings: Lsm9ds1Driver = SPI, **kw: object
) -> tuple[Lsm9ds1Imu, FakeSpiDev]:
    spi = FakeSpiDev(chip)
    calibration = kw.pop("calibration", CalibrationConfig())
    imu = Lsm9ds1Imu(
        settings,
        calibration,  # type: ignore[arg-type]
        bus_factory=lambda: SpiRegisterBus(settings.device, settings.spi_speed_hz, spi_factory=lambda: spi),
        **kw,  # type: ignore[arg-type]
    )
    return imu, spi


def test_register_file_is_a_register_bus() -> None:
    assert isinstance(Lsm9ds1RegisterFile(), RegisterBus)
    assert parse_spidev_path("/dev/spidev1.0") == (1, 0)
    with pytest.raises(ValueError, match="spidev"):
        parse_spidev_path("/dev/ttyUSB0")


def test_open_configures_rate_and_full_scale_over_spi() -> None:
    chip = Lsm9ds1RegisterFile()
    imu, spi = spi_imu(chip)
    imu.open()
    try:
        assert spi.opened == (1, 0) and spi.mode == 3 and spi.max_speed_hz == 1_000_000
        assert chip.resets == 1  # soft reset first
        # 952 Hz = 0b110 in bits 7:5; 500 dps = 0b01 and 4 g = 0b10 in bits 4:3
        assert chip.register(CTRL_REG1_G) == 0b110_01_000
        assert chip.register(CTRL_REG6_XL) == 0b110_10_000
        assert chip.register(CTRL_REG8) == 0x44  # block data update + auto-increment
        assert chip.gyro_full_scale_dps == 500 and chip.accel_full_scale_g == 4
    finally:
        imu.close()


@pytest.mark.parametrize(
    ("gyro_fs", "accel_fs", "gyro_lsb_dps", "accel_lsb_g"),
    [
        (245, 2, 8.75e-3, 0.061e-3),
        (500, 4, 17.5e-3, 0.122e-3),
        (2000, 8, 70e-3, 0.244e-3),
        (2000, 16, 70e-3, 0.732e-3),
    ],
)
def test_scaled_readings_at_every_full_scale(
    gyro_fs: int, accel_fs: int, gyro_lsb_dps: float, accel_lsb_g: float
) -> None:
    settings = SPI.model_copy(update={"gyro_full_scale_dps": gyro_fs, "accel_full_scale_g": accel_fs})
    chip = Lsm9ds1RegisterFile()
    imu, _ = spi_imu(chip, settings)
    imu.open()
    try:
        assert chip.gyro_full_scale_dps == gyro_fs and chip.accel_full_scale_g == accel_fs
        chip.set_motion((10.0, -20.0, 100.0), (0.01, -0.02, 1.0))
        s = imu.read(3.5)
        assert s is not None and s.t_s == 3.5
        for got, want in zip(s.gyro_rad_s, (10.0, -20.0, 100.0), strict=True):
            assert got == pytest.approx(want * DEG, abs=gyro_lsb_dps * DEG)
        for got, want in zip(s.accel_m_s2, (0.01, -0.02, 1.0), strict=True):
            assert got == pytest.approx(want * STANDARD_GRAVITY, abs=accel_lsb_g * STANDARD_GRAVITY)
    finally:
        imu.close()


def test_calibration_is_applied() -> None:
    calibration = CalibrationConfig(
        gyro=GyroCalibration(
            bias_x_rad_s=0.01, bias_y_rad_s=-0.02, bias_z_rad_s=0.03, method="gyro-calibration"
        ),
        accel=AccelCalibration(offset_x_m_s2=0.1, offset_y_m_s2=-0.2, offset_z_m_s2=0.3, method="manual"),
    )
    chip = Lsm9ds1RegisterFile()
    imu, _ = spi_imu(chip, calibration=calibration)
    imu.open()
    try:
        chip.set_motion((5.0, 6.0, 7.0), (0.1, 0.2, 0.9))
        s = imu.read(0.0)
        assert s is not None
        expected_gyro = (5 * DEG - 0.01, 6 * DEG + 0.02, 7 * DEG - 0.03)
        expected_accel = (
            0.1 * STANDARD_GRAVITY - 0.1,
            0.2 * STANDARD_GRAVITY + 0.2,
            0.9 * STANDARD_GRAVITY - 0.3,
        )
        assert s.gyro_rad_s == pytest.approx(expected_gyro, abs=2e-4)
        assert s.accel_m_s2 == pytest.approx(expected_accel, abs=2e-3)
    finally:
        imu.close()


def test_axis_mapping_to_the_body_frame() -> None:
    # board mounted turned 90 deg left: body x = sensor y, body y = -sensor x
    chip = Lsm9ds1RegisterFile()
    imu, _ = spi_imu(chip, axes=((1, 1.0), (0, -1.0), (2, 1.0)))
    imu.open()
    try:
        chip.set_motion((1.0, 2.0, 3.0), (0.25, 0.5, 1.0))
        s = imu.read(0.0)
        assert s is not None
        assert s.gyro_rad_s == pytest.approx((2 * DEG, -1 * DEG, 3 * DEG), abs=1e-3)
        assert s.accel_m_s2 == pytest.approx(
            (0.5 * STANDARD_GRAVITY, -0.25 * STANDARD_GRAVITY, STANDARD_GRAVITY), abs=2e-3
        )
    finally:
        imu.close()
    with pytest.raises(ValueError, match="permutation"):
        spi_imu(chip, axes=((0, 1.0), (0, 1.0), (2, 1.0)))


def test_over_i2c_and_a_wrong_address() -> None:
    chip = Lsm9ds1RegisterFile()
    imu = Lsm9ds1Imu(
        I2C,
        CalibrationConfig(),
        bus_factory=lambda: I2cRegisterBus(I2C.device, 0x6B, smbus_factory=lambda _: FakeSMBus(chip)),
    )
    imu.open()
    chip.set_motion((0.0, 0.0, 0.0), (0.0, 0.0, 1.0))
    s = imu.read(0.0)
    assert s is not None and s.accel_m_s2[2] == pytest.approx(STANDARD_GRAVITY, abs=2e-3)
    imu.close()
    wrong = Lsm9ds1Imu(
        I2C,
        CalibrationConfig(),
        bus_factory=lambda: I2cRegisterBus(I2C.device, 0x6A, smbus_factory=lambda _: FakeSMBus(chip)),
    )
    with pytest.raises(DriverError, match="No such device or address"):
        wrong.open()
    assert wrong.lifecycle == Lifecycle.FAULT


def test_who_am_i_mismatch_is_a_clear_error() -> None:
    imu, _ = spi_imu(Lsm9ds1RegisterFile(who_am_i=0x69))
    with pytest.raises(DriverError) as err:
        imu.open()
    assert "WHO_AM_I reads 0x69, expected 0x68" in err.value.message
    assert imu.lifecycle == Lifecycle.FAULT
    check = spi_imu(Lsm9ds1RegisterFile(who_am_i=0x00))[0].check()
    assert not check.ok and "0x00" in check.detail


def test_device_that_stops_answering() -> None:
    chip = Lsm9ds1RegisterFile()
    imu, _ = spi_imu(chip)
    imu.open()
    chip.set_motion((0.0, 0.0, 0.0), (0.0, 0.0, 1.0))
    assert imu.read(0.0) is not None
    chip.dead = True  # MISO floating: everything reads 0xff
    with pytest.raises(DriverError, match="stopped answering"):
        imu.read(0.01)
    assert imu.lifecycle == Lifecycle.FAULT


def test_bus_error_and_missing_samples() -> None:
    chip = Lsm9ds1RegisterFile()
    imu, _ = spi_imu(chip, max_silence_s=0.05)
    imu.open()
    chip.set_motion((0.0, 0.0, 0.0), (0.0, 0.0, 1.0))
    assert imu.read(0.0) is not None
    assert imu.read(0.001) is None  # no new sample: nothing new to return
    chip.new_sample()
    assert imu.read(0.002) is not None
    chip.fail_with = OSError(errno.EREMOTEIO, "Remote I/O error")
    with pytest.raises(DriverError, match="Remote I/O error"):
        imu.read(0.003)
    imu.close()
    # a chip that answers WHO_AM_I but never samples
    quiet = Lsm9ds1RegisterFile()
    imu2, _ = spi_imu(quiet, max_silence_s=0.02)
    imu2.open()
    with pytest.raises(DriverError, match="no new gyro or accel data"):
        for _ in range(100):
            imu2.read(0.0)
            time.sleep(0.002)


def test_auto_increment_matters() -> None:
    # without IF_ADD_INC a burst read repeats one register: the driver must set it
    chip = Lsm9ds1RegisterFile()
    imu, _ = spi_imu(chip)
    imu.open()
    chip.set_motion((10.0, 20.0, 30.0), (0.0, 0.0, 1.0))
    chip.write_register(CTRL_REG8, 0x40)  # someone clears IF_ADD_INC behind the driver
    s = imu.read(0.0)
    assert s is not None and s.gyro_rad_s[1] != pytest.approx(20 * DEG, abs=1e-3)
    imu.close()


def test_spi_without_spidev_or_device_is_a_driver_error() -> None:
    imu = Lsm9ds1Imu(SPI.model_copy(update={"device": "/dev/spidev9.9"}), CalibrationConfig())
    with pytest.raises(DriverError, match="spi"):
        imu.open()


def test_free_running_chip_samples_at_its_odr() -> None:
    chip = Lsm9ds1RegisterFile(free_running=True)
    settings = SPI.model_copy(update={"gyro_odr_hz": 59.5, "accel_odr_hz": 50})
    imu, _ = spi_imu(chip, settings)
    imu.open()
    chip.set_motion((0.0, 0.0, 0.0), (0.0, 0.0, 1.0))
    got = 0
    t0 = time.monotonic()
    while time.monotonic() - t0 < 0.5:
        got += imu.read(0.0) is not None
        time.sleep(0.002)
    imu.close()
    assert 20 <= got <= 35  # about 59.5 samples/s for 0.5 s


def test_check_reports_identity_and_a_sample() -> None:
    chip = Lsm9ds1RegisterFile(free_running=True)
    chip.set_motion((0.0, 0.0, 0.0), (0.0, 0.0, 1.0))
    imu, _ = spi_imu(chip)
    result = imu.check()
    assert result.ok, result.detail
    assert "WHO_AM_I 0x68" in result.detail and "|a| = 9.81" in result.detail
    assert imu.lifecycle == Lifecycle.CLOSED

"""LSM9DS1 accelerometer/gyro (Pmod NAV) behind a small register-bus interface, over SPI or I2C.

Register facts (ST datasheet, ``../shared/REFERENCE.md`` section 4): WHO_AM_I 0x0F reads
0x68; CTRL_REG1_G 0x10 (ODR bits 7:5, FS bits 4:3), CTRL_REG6_XL 0x20 (same layout);
CTRL_REG8 0x22 (BDU 0x40, IF_ADD_INC 0x04, SW_RESET 0x01); STATUS_REG 0x17 (GDA bit 1,
XLDA bit 0, bit 7 always 0); gyro out 0x18..0x1D and accel out 0x28..0x2D, int16
little-endian. SPI sets bit 0x80 of the address byte to read; burst reads rely on
IF_ADD_INC. Sensitivities: gyro 8.75/17.5/70 mdps/LSB at 245/500/2000 dps; accel
0.061/0.122/0.244/0.732 mg/LSB at 2/4/8/16 g.

Readings are mapped from sensor axes to the body frame (x forward, y left, z up) and the
calibration is applied: gyro bias (rad/s) and accel offsets (m/s^2) subtracted.
"""

from __future__ import annotations

import contextlib
import math
import re
import struct
import time
from collections.abc import Callable
from typing import Any, Protocol, runtime_checkable

from core.config import CalibrationConfig, Lsm9ds1Driver
from core.drivers.base import BaseDriver, DeviceCheck, Role
from core.drivers.common import run_check
from core.messages import ImuSample, Vec3

WHO_AM_I = 0x0F
WHO_AM_I_VALUE = 0x68
CTRL_REG1_G = 0x10
CTRL_REG4 = 0x1E
CTRL_REG5_XL = 0x1F
CTRL_REG6_XL = 0x20
CTRL_REG8 = 0x22
STATUS_REG = 0x17
OUT_X_L_G = 0x18
OUT_X_L_XL = 0x28

CTRL8_BDU = 0x40
CTRL8_IF_ADD_INC = 0x04
CTRL8_SW_RESET = 0x01
STATUS_GDA = 0x02
STATUS_XLDA = 0x01
STATUS_ALWAYS_ZERO = 0x80
AXES_ENABLED = 0x38  # CTRL_REG4 / CTRL_REG5_XL: X, Y and Z outputs on

STANDARD_GRAVITY = 9.80665  # m/s^2

GYRO_ODR_BITS: dict[float, int] = {14.9: 0b001, 59.5: 0b010, 119: 0b011, 238: 0b100, 476: 0b101, 952: 0b110}
GYRO_FS_BITS: dict[int, int] = {245: 0b00, 500: 0b01, 2000: 0b11}
GYRO_MDPS_PER_LSB: dict[int, float] = {245: 8.75, 500: 17.5, 2000: 70.0}
ACCEL_ODR_BITS: dict[float, int] = {10: 0b001, 50: 0b010, 119: 0b011, 238: 0b100, 476: 0b101, 952: 0b110}
ACCEL_FS_BITS: dict[int, int] = {2: 0b00, 16: 0b01, 4: 0b10, 8: 0b11}
ACCEL_MG_PER_LSB: dict[int, float] = {2: 0.061, 4: 0.122, 8: 0.244, 16: 0.732}


@runtime_checkable
class RegisterBus(Protocol):
    """Byte registers of one device: burst reads from an address, single-byte writes."""

    def read_registers(self, address: int, count: int) -> bytes: ...
    def write_register(self, address: int, value: int) -> None: ...
    def close(self) -> None: ...


def parse_spidev_path(device: str) -> tuple[int, int]:
    """``/dev/spidev1.0`` -> (bus 1, chip select 0)."""
    m = re.fullmatch(r".*spidev(\d+)\.(\d+)", device)
    if m is None:
        raise ValueError(f"{device!r} is not a spidev device path like /dev/spidev1.0")
    return int(m.group(1)), int(m.group(2))


class SpiRegisterBus:
    """The register bus over spidev: SPI mode 3, address byte with bit 0x80 set to read."""

    def __init__(self, device: str, speed_hz: int, *, spi_factory: Callable[[], Any] | None = None) -> None:
        self.device = device
        bus, cs = parse_spidev_path(device)
        if spi_factory is None:
            try:
                import spidev  # the optional "spi" extra
            except ImportError as exc:
                raise OSError(f"spidev is not installed (pip install scooterdeck[spi]): {exc}") from exc
            spi_factory = spidev.SpiDev
        self._spi: Any = spi_factory()
        self._spi.open(bus, cs)
        self._spi.mode = 3  # LSM9DS1: CPOL = 1, CPHA = 1
        self._spi.max_speed_hz = speed_hz

    def read_registers(self, address: int, count: int) -> bytes:
        reply = self._spi.xfer2([0x80 | (address & 0x7F)] + [0] * count)
        if len(reply) != count + 1:
            raise OSError(f"SPI transfer on {self.device} returned {len(reply)} of {count + 1} bytes")
        return bytes(reply[1:])

    def write_register(self, address: int, value: int) -> None:
        self._spi.xfer2([address & 0x7F, value & 0xFF])

    def close(self) -> None:
        self._spi.close()


class I2cRegisterBus:
    """The register bus over I2C (smbus2): block reads with the device's auto-increment."""

    def __init__(
        self, device: str, address: int, *, smbus_factory: Callable[[str], Any] | None = None
    ) -> None:
        self.device = device
        self.address = address
        if smbus_factory is None:
            from smbus2 import SMBus

            smbus_factory = SMBus
        self._bus: Any = smbus_factory(device)

    def read_registers(self, address: int, count: int) -> bytes:
        return bytes(self._bus.read_i2c_block_data(self.address, address, count))

    def write_register(self, address: int, value: int) -> None:
        self._bus.write_byte_data(self.address, address, value & 0xFF)

    def close(self) -> None:
        self._bus.close()


AxisMap = tuple[tuple[int, float], tuple[int, float], tuple[int, float]]
"""For body x, y, z: (sensor axis index, sign). Identity: the chip's x forward, y left, z up."""

IDENTITY_AXES: AxisMap = ((0, 1.0), (1, 1.0), (2, 1.0))


def validate_axis_map(axes: AxisMap) -> AxisMap:
    if sorted(i for i, _ in axes) != [0, 1, 2] or any(s not in (1.0, -1.0) for _, s in axes):
        raise ValueError(f"axis map {axes} is not a signed permutation of the sensor axes")
    return axes


def make_bus(settings: Lsm9ds1Driver) -> RegisterBus:
    """The real bus for the configured device."""
    if settings.bus == "spi":
        return SpiRegisterBus(settings.device, settings.spi_speed_hz)
    return I2cRegisterBus(settings.device, settings.i2c_address)


class Lsm9ds1Imu(BaseDriver):
    """IMU role: gyro (rad/s) and accel (m/s^2) in the body frame, calibration applied."""

    def __init__(
        self,
        settings: Lsm9ds1Driver,
        calibration: CalibrationConfig,
        *,
        role: Role = "imu",
        bus_factory: Callable[[], RegisterBus] | None = None,
        axes: AxisMap = IDENTITY_AXES,
        who_am_i_every: int = 100,
        max_silence_s: float | None = None,
    ) -> None:
        super().__init__(role, settings.kind)
        self.settings = settings
        self.calibration = calibration
        self._bus_factory = bus_factory or (lambda: make_bus(settings))
        self.axes = validate_axis_map(axes)
        self.who_am_i_every = who_am_i_every
        # five output periods of the slower sensor, and never less than 50 ms
        slowest_hz = min(float(settings.gyro_odr_hz), float(settings.accel_odr_hz))
        self.max_silence_s = max_silence_s or max(0.05, 5.0 / slowest_hz)
        self._bus: RegisterBus | None = None
        self._reads = 0
        self._last_data_s = 0.0
        self.gyro_rad_s_per_lsb = GYRO_MDPS_PER_LSB[settings.gyro_full_scale_dps] * 1e-3 * math.pi / 180
        self.accel_m_s2_per_lsb = ACCEL_MG_PER_LSB[settings.accel_full_scale_g] * 1e-3 * STANDARD_GRAVITY
        g, a = calibration.gyro, calibration.accel
        self._gyro_bias = (g.bias_x_rad_s, g.bias_y_rad_s, g.bias_z_rad_s)
        self._accel_offset = (a.offset_x_m_s2, a.offset_y_m_s2, a.offset_z_m_s2)

    # -- register values -------------------------------------------------------------
    def ctrl_reg1_g(self) -> int:
        s = self.settings
        return (GYRO_ODR_BITS[s.gyro_odr_hz] << 5) | (GYRO_FS_BITS[s.gyro_full_scale_dps] << 3)

    def ctrl_reg6_xl(self) -> int:
        s = self.settings
        return (ACCEL_ODR_BITS[s.accel_odr_hz] << 5) | (ACCEL_FS_BITS[s.accel_full_scale_g] << 3)

    # -- lifecycle -------------------------------------------------------------------
    def _bus_or_fail(self) -> RegisterBus:
        if self._bus is None:
            self._fail("bus is not open")
        assert self._bus is not None
        return self._bus

    def _open(self) -> None:
        try:
            self._bus = self._bus_factory()
        except (OSError, ValueError) as exc:
            self._fail(f"cannot open {self.settings.bus} bus {self.settings.device}: {exc}")
        bus = self._bus_or_fail()
        try:
            who = bus.read_registers(WHO_AM_I, 1)[0]
            if who != WHO_AM_I_VALUE:
                self._close()
                self._fail(
                    f"WHO_AM_I reads 0x{who:02x}, expected 0x{WHO_AM_I_VALUE:02x}: not an LSM9DS1 "
                    f"accel/gyro, or wrong {self.settings.bus} device/address/wiring"
                )
            bus.write_register(CTRL_REG8, CTRL8_SW_RESET | CTRL8_IF_ADD_INC)
            deadline = time.monotonic() + 0.05
            while bus.read_registers(CTRL_REG8, 1)[0] & CTRL8_SW_RESET:
                if time.monotonic() > deadline:
                    self._close()
                    self._fail("soft reset did not complete within 50 ms")
                time.sleep(0.001)
            setup = (
                (CTRL_REG8, CTRL8_BDU | CTRL8_IF_ADD_INC),
                (CTRL_REG4, AXES_ENABLED),
                (CTRL_REG5_XL, AXES_ENABLED),
                (CTRL_REG1_G, self.ctrl_reg1_g()),
                (CTRL_REG6_XL, self.ctrl_reg6_xl()),
            )
            for reg, value in setup:
                bus.write_register(reg, value)
            for reg, value in setup:
                got = bus.read_registers(reg, 1)[0]
                if got != value:
                    self._close()
                    self._fail(f"register 0x{reg:02x} reads back 0x{got:02x} after writing 0x{value:02x}")
        except OSError as exc:
            self._close()
            self._fail(f"{self.settings.bus} bus error on {self.settings.device}: {exc}")
        self._reads = 0
        self._last_data_s = time.monotonic()

    def _close(self) -> None:
        bus, self._bus = self._bus, None
        if bus is not None:
            with contextlib.suppress(OSError):  # a bus that failed: nothing more to release
                bus.close()

    # -- loop ------------------------------------------------------------------------
    def _verify_identity(self, bus: RegisterBus, why: str) -> None:
        who = bus.read_registers(WHO_AM_I, 1)[0]
        if who != WHO_AM_I_VALUE:
            self._fail(f"device stopped answering ({why}): WHO_AM_I reads 0x{who:02x}, expected 0x68")

    def read(self, t_s: float) -> ImuSample | None:
        self._require_readable()
        bus = self._bus_or_fail()
        try:
            self._reads += 1
            if self._reads % self.who_am_i_every == 0:
                self._verify_identity(bus, "periodic check")
            status = bus.read_registers(STATUS_REG, 1)[0]
            if status & STATUS_ALWAYS_ZERO:
                self._verify_identity(bus, f"STATUS_REG 0x{status:02x} has its reserved bit set")
                self._fail(f"STATUS_REG reads 0x{status:02x}; its bit 7 is always 0 on an LSM9DS1")
            now = time.monotonic()
            if not status & (STATUS_GDA | STATUS_XLDA):
                silent = now - self._last_data_s
                if silent > self.max_silence_s:
                    self._verify_identity(bus, f"no new data for {silent:.3f} s")
                    self._fail(f"no new gyro or accel data for {silent:.3f} s (sensor powered down?)")
                return None
            self._last_data_s = now
            gyro_raw = bus.read_registers(OUT_X_L_G, 6)
            accel_raw = bus.read_registers(OUT_X_L_XL, 6)
        except OSError as exc:
            self._fail(f"{self.settings.bus} bus error on {self.settings.device}: {exc}")
            return None
        if len(gyro_raw) != 6 or len(accel_raw) != 6:
            self._fail(f"short burst read: {len(gyro_raw)} and {len(accel_raw)} of 6 bytes")
        gyro = self._to_body(struct.unpack("<hhh", gyro_raw), self.gyro_rad_s_per_lsb, self._gyro_bias)
        accel = self._to_body(struct.unpack("<hhh", accel_raw), self.accel_m_s2_per_lsb, self._accel_offset)
        return ImuSample(t_s=t_s, gyro_rad_s=gyro, accel_m_s2=accel)

    def _to_body(self, raw: tuple[int, ...], scale: float, offset: Vec3) -> Vec3:
        (ix, sx), (iy, sy), (iz, sz) = self.axes
        return (
            sx * raw[ix] * scale - offset[0],
            sy * raw[iy] * scale - offset[1],
            sz * raw[iz] * scale - offset[2],
        )

    def check(self) -> DeviceCheck:
        return run_check(self, self._probe)

    def _probe(self) -> str:
        sample = None
        deadline = time.monotonic() + 0.2
        while sample is None and time.monotonic() < deadline:
            sample = self.read(0.0)
            if sample is None:
                time.sleep(0.002)
        if sample is None:
            self._fail("WHO_AM_I 0x68 but no sample within 0.2 s")
            return ""
        g = math.sqrt(sum(a * a for a in sample.accel_m_s2))
        s = self.settings
        return (
            f"WHO_AM_I 0x68 on {s.bus} {s.device}; gyro {s.gyro_odr_hz} Hz {s.gyro_full_scale_dps} dps, "
            f"accel {s.accel_odr_hz} Hz {s.accel_full_scale_g} g; |a| = {g:.2f} m/s^2, "
            f"gyro ({sample.gyro_rad_s[0]:+.3f}, {sample.gyro_rad_s[1]:+.3f}, {sample.gyro_rad_s[2]:+.3f}) rad/s"
        )

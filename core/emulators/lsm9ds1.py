"""An emulated LSM9DS1 accel/gyro register file, and SPI and I2C devices that expose it.

``Lsm9ds1RegisterFile`` implements ``RegisterBus`` directly and behaves like the chip
where a driver can tell: WHO_AM_I 0x68 (settable for mismatch tests), read-only output
and status registers, CTRL_REG8 soft reset (restores defaults), auto-increment only when
IF_ADD_INC is set, STATUS GDA/XLDA set by a new sample and cleared when its output is read,
and outputs scaled by the full scale written to CTRL_REG1_G / CTRL_REG6_XL.
``FakeSpiDev`` (spidev's ``xfer2`` framing: address byte, bit 0x80 = read) and
``FakeSMBus`` (smbus2's block read / byte write, NACK as OSError) put it behind a real bus
implementation. ``dead = True`` makes it read 0xFF like a floating MISO line.
``free_running = True`` samples on its own at the configured gyro ODR (a new sample is
latched when STATUS_REG is read at least one output period after the previous one).
"""

from __future__ import annotations

import errno
import struct
import threading
import time

from core.drivers.lsm9ds1 import (
    ACCEL_FS_BITS,
    ACCEL_MG_PER_LSB,
    CTRL8_IF_ADD_INC,
    CTRL8_SW_RESET,
    CTRL_REG1_G,
    CTRL_REG6_XL,
    CTRL_REG8,
    GYRO_FS_BITS,
    GYRO_MDPS_PER_LSB,
    GYRO_ODR_BITS,
    OUT_X_L_G,
    OUT_X_L_XL,
    STATUS_GDA,
    STATUS_REG,
    STATUS_XLDA,
    WHO_AM_I,
    WHO_AM_I_VALUE,
)

DEFAULTS: dict[int, int] = {
    WHO_AM_I: WHO_AM_I_VALUE,
    0x1E: 0x38,  # CTRL_REG4: gyro axes on
    0x1F: 0x38,  # CTRL_REG5_XL: accel axes on
    CTRL_REG8: CTRL8_IF_ADD_INC,
}
READ_ONLY = {WHO_AM_I, STATUS_REG, *range(0x15, 0x17), *range(0x18, 0x1E), *range(0x28, 0x2E)}
_FS_G_FROM_BITS = {bits: dps for dps, bits in GYRO_FS_BITS.items()}
_FS_XL_FROM_BITS = {bits: g for g, bits in ACCEL_FS_BITS.items()}
_GYRO_ODR_FROM_BITS = {bits: float(hz) for hz, bits in GYRO_ODR_BITS.items()}
_GYRO_ODR_FROM_BITS[0b111] = 952.0  # reserved code; the chip treats it as the top rate


class Lsm9ds1RegisterFile:
    """The accel/gyro part's registers (0x00..0x7F); thread-safe."""

    def __init__(self, who_am_i: int = WHO_AM_I_VALUE, *, free_running: bool = False) -> None:
        self._lock = threading.Lock()
        self.who_am_i = who_am_i
        self.free_running = free_running
        self._last_sample_s = 0.0
        self.dead = False
        self.fail_with: OSError | None = None  # raised by every access when set
        self.writes: list[tuple[int, int]] = []
        self.resets = 0
        self._regs = bytearray(0x80)
        self._reset()
        self._gyro_dps = (0.0, 0.0, 0.0)
        self._accel_g = (0.0, 0.0, 1.0)

    def _reset(self) -> None:
        self._regs[:] = bytes(0x80)
        for reg, value in DEFAULTS.items():
            self._regs[reg] = value
        self._regs[WHO_AM_I] = self.who_am_i

    # -- configuration as the chip holds it ------------------------------------------------
    @property
    def gyro_full_scale_dps(self) -> int:
        return _FS_G_FROM_BITS.get((self._regs[CTRL_REG1_G] >> 3) & 0b11, 245)

    @property
    def accel_full_scale_g(self) -> int:
        return _FS_XL_FROM_BITS[(self._regs[CTRL_REG6_XL] >> 3) & 0b11]

    def register(self, address: int) -> int:
        """A register's value, without side effects (for test assertions)."""
        return self._regs[address]

    # -- the physical world ------------------------------------------------------------
    def set_motion(
        self,
        gyro_dps: tuple[float, float, float],
        accel_g: tuple[float, float, float],
    ) -> None:
        """A new sample in the sensor frame (deg/s and g), quantised at the present full scale."""
        with self._lock:
            self._gyro_dps, self._accel_g = gyro_dps, accel_g
            self._latch()

    def new_sample(self) -> None:
        """The same motion sampled again (sets the data-ready bits)."""
        with self._lock:
            self._latch()

    def _latch(self) -> None:
        self._last_sample_s = time.monotonic()
        g_lsb = GYRO_MDPS_PER_LSB[self.gyro_full_scale_dps] * 1e-3
        a_lsb = ACCEL_MG_PER_LSB[self.accel_full_scale_g] * 1e-3
        gyro = [_int16(v / g_lsb) for v in self._gyro_dps]
        accel = [_int16(v / a_lsb) for v in self._accel_g]
        self._regs[OUT_X_L_G : OUT_X_L_G + 6] = struct.pack("<hhh", *gyro)
        self._regs[OUT_X_L_XL : OUT_X_L_XL + 6] = struct.pack("<hhh", *accel)
        status = 0
        if self._regs[CTRL_REG1_G] >> 5:
            status |= STATUS_GDA
        if self._regs[CTRL_REG6_XL] >> 5 or self._regs[CTRL_REG1_G] >> 5:
            status |= STATUS_XLDA
        self._regs[STATUS_REG] = status

    # -- RegisterBus -------------------------------------------------------------------
    def read_registers(self, address: int, count: int) -> bytes:
        with self._lock:
            if self.fail_with is not None:
                raise self.fail_with
            if self.dead:
                return b"\xff" * count
            odr_bits = self._regs[CTRL_REG1_G] >> 5
            if self.free_running and address == STATUS_REG and odr_bits:
                period = 1.0 / _GYRO_ODR_FROM_BITS[odr_bits]
                if time.monotonic() - self._last_sample_s >= period:
                    self._latch()
            auto = bool(self._regs[CTRL_REG8] & CTRL8_IF_ADD_INC)
            out = bytearray()
            for i in range(count):
                reg = (address + i) & 0x7F if auto else address & 0x7F
                out.append(self._regs[reg])
                if OUT_X_L_G <= reg < OUT_X_L_G + 6:
                    self._regs[STATUS_REG] &= ~STATUS_GDA & 0xFF
                elif OUT_X_L_XL <= reg < OUT_X_L_XL + 6:
                    self._regs[STATUS_REG] &= ~STATUS_XLDA & 0xFF
            return bytes(out)

    def write_register(self, address: int, value: int) -> None:
        with self._lock:
            if self.fail_with is not None:
                raise self.fail_with
            if self.dead:
                return
            address &= 0x7F
            self.writes.append((address, value))
            if address in READ_ONLY:
                return
            if address == CTRL_REG8 and value & CTRL8_SW_RESET:
                self.resets += 1
                self._reset()  # the reset bit clears itself
                return
            self._regs[address] = value & 0xFF

    def close(self) -> None:
        """Nothing to release."""


def _int16(value: float) -> int:
    return max(-32768, min(32767, round(value)))


class FakeSpiDev:
    """spidev.SpiDev's surface over a register file: ``open``, ``mode``, ``xfer2``, ``close``."""

    def __init__(self, chip: Lsm9ds1RegisterFile) -> None:
        self.chip = chip
        self.mode = 0
        self.max_speed_hz = 0
        self.opened: tuple[int, int] | None = None
        self.transfers = 0

    def open(self, bus: int, device: int) -> None:
        self.opened = (bus, device)

    def xfer2(self, data: list[int]) -> list[int]:
        if self.opened is None:
            raise OSError(errno.EBADF, "SPI device not open")
        if self.mode != 3:
            # the LSM9DS1 samples on the rising edge with the clock idling high (mode 3)
            return [0xFF] * len(data)
        self.transfers += 1
        address = data[0]
        if address & 0x80:
            return [0xFF, *self.chip.read_registers(address & 0x7F, len(data) - 1)]
        for i, value in enumerate(data[1:]):
            self.chip.write_register((address + i) & 0x7F, value)
        return [0xFF] * len(data)

    def close(self) -> None:
        self.opened = None


class FakeSMBus:
    """smbus2.SMBus's surface over a register file at one I2C address."""

    def __init__(self, chip: Lsm9ds1RegisterFile, address: int = 0x6B) -> None:
        self.chip = chip
        self.address = address
        self.closed = False

    def _select(self, i2c_addr: int) -> None:
        if self.closed:
            raise OSError(errno.EBADF, "I2C bus closed")
        if i2c_addr != self.address:
            raise OSError(errno.ENXIO, f"No such device or address 0x{i2c_addr:02x}")

    def read_i2c_block_data(self, i2c_addr: int, register: int, length: int) -> list[int]:
        self._select(i2c_addr)
        return list(self.chip.read_registers(register, length))

    def read_byte_data(self, i2c_addr: int, register: int) -> int:
        self._select(i2c_addr)
        return self.chip.read_registers(register, 1)[0]

    def write_byte_data(self, i2c_addr: int, register: int, value: int) -> None:
        self._select(i2c_addr)
        self.chip.write_register(register, value)

    def close(self) -> None:
        self.closed = True

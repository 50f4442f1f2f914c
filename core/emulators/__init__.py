"""Emulated devices for tests and demos: VESC and ZED-F9P on ptys, an LSM9DS1 register file, a fake sysfs."""

from core.emulators.lsm9ds1 import FakeSMBus, FakeSpiDev, Lsm9ds1RegisterFile
from core.emulators.pty import PtyDevice
from core.emulators.sysfs import FakeSysfs, SysfsPaths
from core.emulators.ubx import FixState, UbxEmulator
from core.emulators.vesc import VescEmulator, VescUnit

__all__ = [
    "FakeSMBus",
    "FakeSpiDev",
    "FakeSysfs",
    "FixState",
    "Lsm9ds1RegisterFile",
    "PtyDevice",
    "SysfsPaths",
    "UbxEmulator",
    "VescEmulator",
    "VescUnit",
]

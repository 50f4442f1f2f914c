"""GPIO e-stop against a fake sysfs tree: active-low, debounced release, failures as errors."""

from __future__ import annotations

import pytest

from core.config import GpioEstopDriver
from core.drivers.base import DriverError, Lifecycle
from core.drivers.gpio_estop import GpioEstop
from core.emulators import FakeSysfs

pytestmark = pytest.mark.timeout(20)


def make(sysfs: FakeSysfs, **over: object) -> GpioEstop:
    data: dict[str, object] = {"kind": "gpio", "gpio_sysfs_root": sysfs.paths().gpio_sysfs_root, "line": 27}
    data.update(over)
    return GpioEstop(GpioEstopDriver.model_validate(data), export_timeout_s=0.05)


def pressed(estop: GpioEstop, t_s: float) -> bool:
    r = estop.read(t_s)
    assert r is not None and r.t_s == t_s
    return r.pressed


def test_active_low_press_is_immediate_release_is_debounced(sysfs: FakeSysfs) -> None:
    estop = make(sysfs, debounce_s=0.01)
    estop.open()
    assert sysfs.gpio_direction(27) == "in"
    assert not pressed(estop, 1.000)  # line high: released
    sysfs.set_gpio(27, 0)
    assert pressed(estop, 1.001)  # low: pressed at the first sample
    sysfs.set_gpio(27, 1)
    assert pressed(estop, 1.002)  # released, but not for 10 ms yet
    sysfs.set_gpio(27, 0)
    assert pressed(estop, 1.006)  # bounce
    sysfs.set_gpio(27, 1)
    assert pressed(estop, 1.007)
    assert pressed(estop, 1.016)  # 9 ms since the last bounce
    assert not pressed(estop, 1.0171)
    estop.close()


def test_active_high_and_no_debounce(sysfs: FakeSysfs) -> None:
    estop = make(sysfs, active_low=False, debounce_s=0.0)
    estop.open()
    sysfs.set_gpio(27, 1)
    assert pressed(estop, 0.0)
    sysfs.set_gpio(27, 0)
    assert not pressed(estop, 0.001)


def test_pressed_at_start_is_reported(sysfs: FakeSysfs) -> None:
    sysfs.set_gpio(27, 0)
    estop = make(sysfs)
    estop.open()
    assert pressed(estop, 0.0)
    assert "PRESSED" in make(sysfs).check().detail


def test_unreadable_line_is_a_driver_error(sysfs: FakeSysfs) -> None:
    estop = make(sysfs)
    estop.open()
    (sysfs.gpio_root / "gpio27" / "value").write_text("x\n")
    with pytest.raises(DriverError, match="not 0 or 1"):
        estop.read(0.0)
    assert estop.lifecycle == Lifecycle.FAULT
    (sysfs.gpio_root / "gpio27" / "value").unlink()
    missing = make(sysfs).check()
    assert not missing.ok and "gpio27" in missing.detail


def test_unexported_line_is_exported_or_fails_in_bounded_time(sysfs: FakeSysfs) -> None:
    estop = make(sysfs, line=99)
    with pytest.raises(DriverError, match="did not appear"):
        estop.open()
    assert (sysfs.gpio_root / "export").read_text() == "99"


def test_check(sysfs: FakeSysfs) -> None:
    result = make(sysfs).check()
    assert result.ok and "active-low" in result.detail and "released" in result.detail

"""Linux sysfs PWM, GPIO and counter attributes as small typed objects (used by ESCON and e-stop).

Paths come from the config, so a test points them into a fake tree (``core.emulators.sysfs``).
The kernel interfaces: ``Documentation/ABI/testing/sysfs-class-pwm`` (export, period,
duty_cycle, enable; times in ns), ``sysfs-gpio`` (export, direction, value) and
``sysfs-bus-counter`` (``countN/count``, ``countN/ceiling``).
"""

from __future__ import annotations

import errno
import os
import time
from pathlib import Path


class SysfsError(OSError):
    """A sysfs attribute that is missing, unreadable, unwritable or holds nonsense."""


def read_attr(path: Path) -> str:
    try:
        with open(path, encoding="ascii") as f:
            return f.read().strip()
    except (OSError, UnicodeDecodeError) as exc:
        raise SysfsError(f"cannot read {path}: {exc}") from exc


def write_attr(path: Path, value: str) -> None:
    """One write(2) of the whole value, as sysfs expects."""
    data = value.encode("ascii")
    try:
        # O_TRUNC as the shell's ``>`` uses: sysfs ignores it, a fake tree of plain files needs it
        fd = os.open(path, os.O_WRONLY | os.O_TRUNC)
    except OSError as exc:
        raise SysfsError(f"cannot open {path} for writing: {exc.strerror}") from exc
    try:
        n = os.write(fd, data)
        if n != len(data):
            raise SysfsError(f"short write to {path}: {n} of {len(data)} bytes")
    except OSError as exc:
        if isinstance(exc, SysfsError):
            raise
        raise SysfsError(f"cannot write {value!r} to {path}: {exc.strerror}") from exc
    finally:
        os.close(fd)


def read_int(path: Path) -> int:
    text = read_attr(path)
    try:
        return int(text)
    except ValueError as exc:
        raise SysfsError(f"{path} holds {text!r}, not an integer") from exc


def _wait_for(path: Path, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while True:
        if path.exists() and os.access(path, os.W_OK):
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.005)


class SysfsGpio:
    """One GPIO line through ``/sys/class/gpio`` (global line number)."""

    def __init__(self, root: Path, line: int) -> None:
        self.root = Path(root)
        self.line = line
        self.dir = self.root / f"gpio{line}"

    def ensure_exported(self, timeout_s: float = 0.5) -> None:
        if (self.dir / "value").exists():
            return
        try:
            write_attr(self.root / "export", str(self.line))
        except SysfsError as exc:
            # EBUSY: exported meanwhile by someone else; the wait below settles it
            if not isinstance(exc.__cause__, OSError) or exc.__cause__.errno != errno.EBUSY:
                raise
        # udev may need a moment to create the directory and fix its permissions
        if not _wait_for(self.dir / "value", timeout_s):
            raise SysfsError(f"GPIO {self.line} did not appear at {self.dir} within {timeout_s} s of export")

    def set_direction(self, direction: str) -> None:
        write_attr(self.dir / "direction", direction)

    def direction(self) -> str:
        return read_attr(self.dir / "direction")

    def write(self, high: bool) -> None:
        write_attr(self.dir / "value", "1" if high else "0")

    def read(self) -> bool:
        text = read_attr(self.dir / "value")
        if text not in ("0", "1"):
            raise SysfsError(f"{self.dir / 'value'} holds {text!r}, not 0 or 1")
        return text == "1"


class SysfsPwm:
    """One PWM channel through ``/sys/class/pwm/pwmchipN`` (times in nanoseconds)."""

    def __init__(self, chip: Path, channel: int) -> None:
        self.chip = Path(chip)
        self.channel = channel
        self.dir = self.chip / f"pwm{channel}"

    def ensure_exported(self, timeout_s: float = 0.5) -> None:
        if (self.dir / "duty_cycle").exists():
            return
        if not self.chip.is_dir():
            raise SysfsError(f"PWM chip {self.chip} does not exist")
        try:
            write_attr(self.chip / "export", str(self.channel))
        except SysfsError as exc:
            if not isinstance(exc.__cause__, OSError) or exc.__cause__.errno != errno.EBUSY:
                raise
        if not _wait_for(self.dir / "duty_cycle", timeout_s):
            raise SysfsError(
                f"PWM channel {self.channel} did not appear at {self.dir} within {timeout_s} s of export"
            )

    def configure(self, period_ns: int, duty_ns: int) -> None:
        """Set period and duty; the duty goes to 0 first, since duty > period is refused."""
        write_attr(self.dir / "duty_cycle", "0")
        write_attr(self.dir / "period", str(period_ns))
        write_attr(self.dir / "duty_cycle", str(duty_ns))

    def set_duty_ns(self, duty_ns: int) -> None:
        write_attr(self.dir / "duty_cycle", str(duty_ns))

    def duty_ns(self) -> int:
        return read_int(self.dir / "duty_cycle")

    def period_ns(self) -> int:
        return read_int(self.dir / "period")

    def set_enabled(self, on: bool) -> None:
        write_attr(self.dir / "enable", "1" if on else "0")

    def enabled(self) -> bool:
        return read_attr(self.dir / "enable") == "1"


class CounterCount:
    """A Linux counter count (``.../counterN/countM``): its ``count``, signed by its ``ceiling``.

    Quadrature counters count up from 0 and wrap below 0 to the ceiling; a steering encoder
    turns both ways from its zero, so values above half the range are read as negative.
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)

    def read_raw(self) -> int:
        return read_int(self.path / "count")

    def read(self) -> int:
        raw = self.read_raw()
        ceiling_file = self.path / "ceiling"
        if raw >= 0 and ceiling_file.exists():
            modulus = read_int(ceiling_file) + 1
            if modulus > 1 and raw > modulus // 2:
                return raw - modulus
        return raw

"""A fake sysfs tree (PWM chip, GPIO lines, a counter) under a temporary directory.

Laid out as the kernel does (``sys/class/pwm/pwmchipN/pwmM/{period,duty_cycle,enable}``,
``sys/class/gpio/gpioN/{direction,value}``, ``sys/bus/counter/devices/counterN/countM/
{count,ceiling}``), so drivers configured with these paths cannot tell it from the real
one except for timing. Exports are pre-made by default; ``exported=False`` leaves only
the ``export`` file, for testing the driver's export path.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class SysfsPaths:
    """The config values that point a driver into this tree."""

    pwm_chip: str
    gpio_sysfs_root: str
    counter_path: str


class FakeSysfs:
    """Builder and inspector of the fake tree rooted at ``root``."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self.pwm_class = self.root / "sys/class/pwm"
        self.gpio_root = self.root / "sys/class/gpio"
        self.counter_devices = self.root / "sys/bus/counter/devices"
        self.gpio_root.mkdir(parents=True, exist_ok=True)
        for name in ("export", "unexport"):
            (self.gpio_root / name).touch()

    # -- building ------------------------------------------------------------------------
    def add_pwm(self, chip: int = 0, channels: int = 2, exported: tuple[int, ...] = (0,)) -> Path:
        d = self.pwm_class / f"pwmchip{chip}"
        d.mkdir(parents=True, exist_ok=True)
        (d / "npwm").write_text(f"{channels}\n")
        for name in ("export", "unexport"):
            (d / name).touch()
        for ch in exported:
            p = d / f"pwm{ch}"
            p.mkdir(exist_ok=True)
            (p / "period").write_text("0\n")
            (p / "duty_cycle").write_text("0\n")
            (p / "enable").write_text("0\n")
            (p / "polarity").write_text("normal\n")
        return d

    def add_gpio(self, line: int, *, direction: str = "in", value: int = 1, exported: bool = True) -> Path:
        d = self.gpio_root / f"gpio{line}"
        if exported:
            d.mkdir(exist_ok=True)
            (d / "direction").write_text(direction + "\n")
            (d / "value").write_text(f"{value}\n")
            (d / "active_low").write_text("0\n")
        return d

    def add_counter(self, device: int = 0, count: int = 0, *, ceiling: int = 2**32 - 1) -> Path:
        d = self.counter_devices / f"counter{device}" / "count0"
        d.mkdir(parents=True, exist_ok=True)
        (d / "ceiling").write_text(f"{ceiling}\n")
        (d / "function").write_text("quadrature x4\n")
        self._ceiling = ceiling
        self.set_count(count, device)
        return d

    def paths(self, chip: int = 0, counter: int = 0) -> SysfsPaths:
        return SysfsPaths(
            pwm_chip=str(self.pwm_class / f"pwmchip{chip}"),
            gpio_sysfs_root=str(self.gpio_root),
            counter_path=str(self.counter_devices / f"counter{counter}" / "count0"),
        )

    # -- the hardware side ---------------------------------------------------------------
    def set_count(self, counts: int, device: int = 0) -> None:
        """The encoder position; negative values wrap below zero as a quadrature counter does."""
        d = self.counter_devices / f"counter{device}" / "count0"
        modulus = int((d / "ceiling").read_text()) + 1
        (d / "count").write_text(f"{counts % modulus}\n")

    def set_gpio(self, line: int, value: int) -> None:
        (self.gpio_root / f"gpio{line}" / "value").write_text(f"{value}\n")

    def gpio_value(self, line: int) -> int:
        return int((self.gpio_root / f"gpio{line}" / "value").read_text())

    def gpio_direction(self, line: int) -> str:
        return (self.gpio_root / f"gpio{line}" / "direction").read_text().strip()

    def pwm_attr(self, name: str, chip: int = 0, channel: int = 0) -> str:
        return (self.pwm_class / f"pwmchip{chip}" / f"pwm{channel}" / name).read_text().strip()

    def pwm_duty_ns(self, chip: int = 0, channel: int = 0) -> int:
        return int(self.pwm_attr("duty_cycle", chip, channel))

    def pwm_enabled(self, chip: int = 0, channel: int = 0) -> bool:
        return self.pwm_attr("enable", chip, channel) == "1"

"""The hardware e-stop button as a debounced sysfs GPIO input (active-low by default).

A press is reported at the first sample that shows it: a bouncing contact that closes is
a real press, and an e-stop must never wait. A release is reported only once the line
has read released for ``debounce_s`` (measured on the loop clock ``t_s``), so contact
bounce never flickers the state back to released. An unreadable line is a DriverError,
which the supervisor treats as a stop.
"""

from __future__ import annotations

from pathlib import Path

from core.config import GpioEstopDriver
from core.drivers.base import BaseDriver, DeviceCheck, Role
from core.drivers.common import run_check
from core.drivers.sysfs import SysfsError, SysfsGpio
from core.messages import EstopReading


class GpioEstop(BaseDriver):
    """EstopInput role on ``/sys/class/gpio/gpio<line>/value``."""

    def __init__(
        self, settings: GpioEstopDriver, *, role: Role = "estop", export_timeout_s: float = 0.5
    ) -> None:
        super().__init__(role, settings.kind)
        self.settings = settings
        self.export_timeout_s = export_timeout_s
        self.line = SysfsGpio(Path(settings.gpio_sysfs_root), settings.line)
        self._pressed: bool | None = None
        self._released_since_s: float | None = None

    def _raw_pressed(self) -> bool:
        high = self.line.read()
        return not high if self.settings.active_low else high

    def _open(self) -> None:
        try:
            self.line.ensure_exported(self.export_timeout_s)
            if self.line.direction() != "in":
                self.line.set_direction("in")
            self._raw_pressed()
        except SysfsError as exc:
            self._fail(str(exc))
        self._pressed = None
        self._released_since_s = None

    def read(self, t_s: float) -> EstopReading | None:
        self._require_readable()
        try:
            raw = self._raw_pressed()
        except SysfsError as exc:
            self._fail(f"e-stop line unreadable: {exc}")
            return None
        if raw or self._pressed is None:
            self._pressed = raw
            self._released_since_s = None if raw else t_s
        elif self._pressed:
            if self._released_since_s is None:
                self._released_since_s = t_s
            if t_s - self._released_since_s >= self.settings.debounce_s:
                self._pressed = False
        return EstopReading(t_s=t_s, pressed=self._pressed)

    def check(self) -> DeviceCheck:
        return run_check(self, self._probe)

    def _probe(self) -> str:
        pressed = self._raw_pressed()
        polarity = "active-low" if self.settings.active_low else "active-high"
        state = "PRESSED" if pressed else "released"
        return f"gpio{self.settings.line} ({polarity}) reads {state}"

"""Maxon ESCON 50/5 in speed mode driving the steering motor, with its encoder on a Linux counter.

The ESCON (configured in ESCON Studio for speed mode with a PWM set-point) maps the PWM
duty linearly from ``pwm_min_duty`` (full speed one way, -max_motor_speed_rpm) to
``pwm_max_duty`` (full speed the other way); the middle is zero speed. Its enable input
is a GPIO line: low = motor disabled. Paths, channel, line and period all come from the
config (``drivers.steering``), so tests point them into a fake sysfs tree. The enable line
goes through sysfs GPIO (``gpio_sysfs_root`` + ``enable_gpio_line``, the global number);
``enable_gpio_chip`` is kept for a libgpiod back end, which this driver does not have.

steer rate (rad/s, clamped to +-max_steer_rate_rad_s)
  -> motor rpm = rate x gearbox_ratio x pulley_ratio x 60 / (2 pi)
  -> duty = mid + rpm / max_motor_speed_rpm x (max_duty - min_duty) / 2, clamped.
Angle (rad, positive left) = sign x (counts - zero) x rad_per_count, with the zero from
``calibration.steering_encoder.zero_counts`` or the latest ``zero_encoder()`` and the sign
from ``sensors.steering_encoder_sign`` (-1 where the counts grow steering right).
Beyond +-max_steer_angle_deg the driver refuses to steer further out (rate 0 that way).
"""

from __future__ import annotations

import contextlib
import math
from pathlib import Path

from core.config import EncoderCalibration, EsconDriver, SteeringMotorConfig
from core.drivers.base import BaseDriver, DeviceCheck, Role
from core.drivers.common import clamp, require_finite, run_check
from core.drivers.sysfs import CounterCount, SysfsError, SysfsGpio, SysfsPwm
from core.messages import SteeringCommand, SteeringReading


class EsconSteering(BaseDriver):
    """SteeringActuator role: ESCON speed set-point by sysfs PWM, enable by sysfs GPIO."""

    def __init__(
        self,
        settings: EsconDriver,
        motor: SteeringMotorConfig,
        encoder: EncoderCalibration,
        *,
        role: Role = "steering",
        export_timeout_s: float = 0.5,
        encoder_sign: int = 1,
    ) -> None:
        super().__init__(role, settings.kind)
        self.settings = settings
        self.motor = motor
        self.export_timeout_s = export_timeout_s
        self.pwm = SysfsPwm(Path(settings.pwm_chip), settings.pwm_channel)
        self.enable_line = SysfsGpio(Path(settings.gpio_sysfs_root), settings.enable_gpio_line)
        self.counter = CounterCount(Path(settings.counter_path))
        self.zero_counts = encoder.zero_counts
        self.rad_per_count = motor.rad_per_count
        if encoder_sign not in (1, -1):
            raise ValueError("encoder_sign must be 1 or -1")
        self.encoder_sign = encoder_sign
        self.max_angle_rad = math.radians(motor.max_steer_angle_deg)
        self._last_angle_rad: float | None = None
        self.last_duty: float | None = None

    # -- conversions -------------------------------------------------------------------
    @property
    def mid_duty(self) -> float:
        return (self.settings.pwm_min_duty + self.settings.pwm_max_duty) / 2

    def motor_rpm_for(self, steer_rate_rad_s: float) -> float:
        """Motor speed (rpm) for a steer rate (rad/s at the steering axis), rate clamped."""
        m = self.motor
        rate = clamp(steer_rate_rad_s, -m.max_steer_rate_rad_s, m.max_steer_rate_rad_s)
        return rate * m.gearbox_ratio * m.pulley_ratio * 60 / (2 * math.pi)

    def duty_for(self, steer_rate_rad_s: float) -> float:
        """PWM duty (0..1) for a steer rate (rad/s), within [pwm_min_duty, pwm_max_duty]."""
        s = self.settings
        half_span = (s.pwm_max_duty - s.pwm_min_duty) / 2
        duty = self.mid_duty + self.motor_rpm_for(steer_rate_rad_s) / s.max_motor_speed_rpm * half_span
        return clamp(duty, s.pwm_min_duty, s.pwm_max_duty)

    def duty_ns(self, duty: float) -> int:
        return round(duty * self.settings.pwm_period_ns)

    def angle_for(self, counts: int) -> float:
        return self.encoder_sign * (counts - self.zero_counts) * self.rad_per_count

    # -- lifecycle ---------------------------------------------------------------------
    def _open(self) -> None:
        try:
            self.counter.read()
            self.pwm.ensure_exported(self.export_timeout_s)
            self.enable_line.ensure_exported(self.export_timeout_s)
            # the enable line goes low before anything else, so the motor stays off
            self.enable_line.set_direction("low")
            self.enable_line.write(False)
            self.pwm.configure(self.settings.pwm_period_ns, self.duty_ns(self.mid_duty))
            self.last_duty = self.mid_duty
        except SysfsError as exc:
            self._fail(str(exc))

    def _activate(self) -> None:
        # PWM running at zero speed; the enable line waits for a command with enabled=True
        try:
            self.pwm.set_duty_ns(self.duty_ns(self.mid_duty))
            self.pwm.set_enabled(True)
        except SysfsError as exc:
            self._fail(str(exc))

    def _deactivate(self) -> None:
        self._safe_outputs()

    def _close(self) -> None:
        try:
            self._safe_outputs()
            self.pwm.set_enabled(False)
        except SysfsError:
            pass  # the outputs are already gone

    def _safe_outputs(self) -> None:
        self.enable_line.write(False)
        self.pwm.set_duty_ns(self.duty_ns(self.mid_duty))
        self.last_duty = self.mid_duty

    def _fail(self, message: str) -> None:
        with contextlib.suppress(OSError):  # best effort; the failure below is what matters
            self._safe_outputs()
        super()._fail(message)

    # -- loop --------------------------------------------------------------------------
    def read(self, t_s: float) -> SteeringReading | None:
        self._require_readable()
        try:
            counts = self.counter.read()
        except SysfsError as exc:
            self._fail(f"encoder counter unreadable: {exc}")
            return None
        angle = self.angle_for(counts)
        self._last_angle_rad = angle
        return SteeringReading(t_s=t_s, counts=counts, angle_rad=angle)

    def write(self, command: SteeringCommand) -> None:
        self._require_active()
        rate = require_finite(self, "steer rate", command.steer_rate_rad_s)
        angle = self._last_angle_rad
        if angle is not None and (
            (angle >= self.max_angle_rad and rate > 0) or (angle <= -self.max_angle_rad and rate < 0)
        ):
            rate = 0.0
        try:
            if not command.enabled:
                self._safe_outputs()
                return
            duty = self.duty_for(rate)
            self.pwm.set_duty_ns(self.duty_ns(duty))
            self.enable_line.write(True)
            self.last_duty = duty
        except SysfsError as exc:
            self._fail(str(exc))

    def zero_encoder(self) -> int:
        """Take the present position as straight ahead; returns the raw count used as zero."""
        self._require_readable()
        try:
            counts = self.counter.read()
        except SysfsError as exc:
            self._fail(f"encoder counter unreadable: {exc}")
            return self.zero_counts
        self.zero_counts = counts
        return counts

    def check(self) -> DeviceCheck:
        return run_check(self, self._probe)

    def _probe(self) -> str:
        counts = self.counter.read()
        mid_ns = self.duty_ns(self.mid_duty)
        self.pwm.set_duty_ns(mid_ns)
        got = self.pwm.duty_ns()
        if got != mid_ns:
            self._fail(f"PWM duty_cycle reads {got} ns after writing {mid_ns} ns")
        if self.enable_line.read():
            self._fail("enable line reads high while it should be low")
        return (
            f"encoder {counts} counts ({math.degrees(self.angle_for(counts)):+.1f} deg); "
            f"PWM {self.pwm.dir} writable (period {self.pwm.period_ns()} ns, zero-speed duty "
            f"{mid_ns} ns); enable line gpio{self.settings.enable_gpio_line} low"
        )

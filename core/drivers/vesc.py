"""VESC motor controllers over a serial port: the e-scooter's drive motor and the segway's wheels.

Set-points go out only from ``write()``, which only the control loop calls: there is no
keep-alive thread and no ALIVE, so the firmware's own 1 s command timeout still releases
the motor when the loop dies. The only other command is the release (zero current) sent
by ``deactivate()`` and on the way into FAULT. ``read()`` sends a GET_VALUES request and waits at most
``timeout_s`` for the reply (GET_VALUES does not reset the firmware's timeout). A missed
reply returns None; ``max_missed_replies`` in a row, a lost port, or a refused command
raise DriverError. Opening reads FW_VERSION, so a wrong or silent device fails at ``open()``.

Conversions (S1 and bldc firmware): erpm = mechanical rpm x poles / 2; mechanical rpm =
wheel rpm x gear_ratio; the tachometer counts 6 steps per electrical revolution
(3 x poles per motor revolution, ``motors.wheels.hall_counts_per_rev``).
"""

from __future__ import annotations

import math
import time

from core.config import DriveMotorConfig, VescDriver, VescPairDriver, WheelMotorsConfig
from core.drivers.base import BaseDriver, DeviceCheck, Role
from core.drivers.common import clamp, require_finite, run_check
from core.drivers.serial_link import LinkLost, SerialFactory, SerialLink
from core.drivers.vesc_codec import (
    Command,
    CommId,
    FwVersion,
    GetFwVersion,
    GetValues,
    PayloadError,
    SetCurrent,
    SetCurrentBrake,
    SetRpm,
    StreamParser,
    Values,
    decode_fw_version,
    decode_values,
    encode_command,
    fault_name,
    forward,
)
from core.messages import DriveCommand, DriveReading, WheelsCommand, WheelsReading

RAD_S_PER_RPM = 2 * math.pi / 60


def erpm_per_wheel_rad_s(motor_poles: int, gear_ratio: float) -> float:
    """Electrical rpm of the motor per rad/s of the wheel."""
    return (motor_poles / 2) * gear_ratio / RAD_S_PER_RPM


def erpm_to_wheel_speed(erpm: float, motor_poles: int, gear_ratio: float) -> float:
    """Wheel speed (rad/s) from the motor's electrical rpm."""
    return erpm / erpm_per_wheel_rad_s(motor_poles, gear_ratio)


def wheel_speed_to_erpm(speed_rad_s: float, motor_poles: int, gear_ratio: float) -> float:
    """Motor electrical rpm for a wheel speed (rad/s)."""
    return speed_rad_s * erpm_per_wheel_rad_s(motor_poles, gear_ratio)


class VescLink:
    """The VESC protocol on one serial port: send commands, ask and await one reply."""

    def __init__(self, link: SerialLink) -> None:
        self.serial = link
        self.parser = StreamParser()

    def open(self) -> None:
        self.parser.reset()
        self.serial.open()

    def close(self) -> None:
        self.serial.close()

    def send(self, command: Command) -> None:
        self.serial.write(encode_command(command))

    def request(self, command: Command, reply_id: int, timeout_s: float) -> bytes | None:
        """Send ``command`` and return the first reply payload starting with ``reply_id``.

        Replies that arrived late for an earlier request are dropped first. Returns None
        when no such reply arrives within ``timeout_s``; ``why_no_reply()`` then says what
        did arrive. Raises LinkLost when the port fails.
        """
        self.parser.feed(self.serial.read_available())
        self.parser.take_errors()
        self.parser.reset()
        self.send(command)
        deadline = time.monotonic() + timeout_s
        while True:
            for payload in self.parser.feed(self.serial.read_some()):
                if payload[0] == reply_id:
                    return payload
            if time.monotonic() >= deadline:
                # noise that looked like the start of a long frame may hold a complete
                # reply behind it: at the deadline, give up on that candidate
                for payload in self.parser.flush():
                    if payload[0] == reply_id:
                        return payload
                return None

    def why_no_reply(self) -> str:
        reasons = [f"{e.reason}: {e}" for e in self.parser.take_errors()]
        pending = self.parser.pending_error()
        if pending is not None:
            reasons.append(f"{pending.reason}: {pending}")
        return "; ".join(reasons[-3:]) if reasons else "nothing valid arrived"


class _VescEndpoint:
    """One VESC reached through a link, directly (``can_id`` None) or over CAN."""

    def __init__(self, link: VescLink, can_id: int | None, name: str) -> None:
        self.link = link
        self.can_id = can_id
        self.name = name

    def send(self, command: Command) -> None:
        self.link.send(forward(command, self.can_id))

    def fw_version(self, timeout_s: float) -> FwVersion | str:
        payload = self.link.request(forward(GetFwVersion(), self.can_id), CommId.FW_VERSION, timeout_s)
        if payload is None:
            return f"{self.name}: no FW_VERSION reply within {timeout_s} s ({self.link.why_no_reply()})"
        try:
            return decode_fw_version(payload)
        except PayloadError as exc:
            return f"{self.name}: bad FW_VERSION reply: {exc}"

    def values(self, timeout_s: float) -> Values | str:
        payload = self.link.request(forward(GetValues(), self.can_id), CommId.GET_VALUES, timeout_s)
        if payload is None:
            return f"{self.name}: no GET_VALUES reply within {timeout_s} s ({self.link.why_no_reply()})"
        try:
            values = decode_values(payload)
        except PayloadError as exc:
            return f"{self.name}: bad GET_VALUES reply: {exc}"
        if self.can_id is not None and values.controller_id not in (None, self.can_id):
            return (
                f"{self.name}: GET_VALUES reply from controller id {values.controller_id}, not {self.can_id}"
            )
        return values


class _VescBase(BaseDriver):
    """Shared lifecycle of the VESC drivers: links, missed-reply counting, safe release."""

    def __init__(
        self,
        role: Role,
        kind: str,
        timeout_s: float,
        *,
        open_timeout_s: float,
        max_missed_replies: int,
    ) -> None:
        super().__init__(role, kind)
        self.timeout_s = timeout_s
        self.open_timeout_s = open_timeout_s
        self.max_missed_replies = max(1, max_missed_replies)
        self._links: list[VescLink] = []
        self._endpoints: list[_VescEndpoint] = []
        self._missed = 0
        self._link_lost = False
        self.firmware: dict[str, FwVersion] = {}

    # -- lifecycle hooks -----------------------------------------------------------
    def _open(self) -> None:
        self._link_lost = False
        self._missed = 0
        try:
            for link in self._links:
                link.open()
            for ep in self._endpoints:
                fw = ep.fw_version(self.open_timeout_s)
                if isinstance(fw, str):
                    self._close()
                    self._fail(f"{fw}: not a VESC, or not powered")
                    return
                self.firmware[ep.name] = fw
        except LinkLost as exc:
            self._close()
            self._fail(str(exc))

    def _deactivate(self) -> None:
        self._release_all()

    def _close(self) -> None:
        for link in self._links:
            link.close()

    def _fail(self, message: str) -> None:
        # Best effort: release the motors before reporting; the firmware's 1 s timeout is
        # the fallback when the link itself is what failed.
        if not self._link_lost and any(link.serial.is_open for link in self._links):
            try:
                for ep in self._endpoints:
                    ep.send(SetCurrent(0.0))
            except LinkLost:
                self._link_lost = True
        super()._fail(message)

    def _release_all(self) -> None:
        try:
            for ep in self._endpoints:
                ep.send(SetCurrent(0.0))
        except LinkLost as exc:
            self._lost(exc)

    def _lost(self, exc: LinkLost) -> None:
        self._link_lost = True
        self._fail(f"serial link lost (unplugged?): {exc}")

    # -- helpers -------------------------------------------------------------------
    def _send(self, endpoint: _VescEndpoint, command: Command) -> None:
        try:
            endpoint.send(command)
        except LinkLost as exc:
            self._lost(exc)
        except PayloadError as exc:
            self._fail(f"cannot encode {command}: {exc}")

    def _poll(self) -> list[Values] | None:
        """GET_VALUES from every endpoint; None on a tolerated miss."""
        out: list[Values] = []
        try:
            for ep in self._endpoints:
                v = ep.values(self.timeout_s)
                if isinstance(v, str):
                    self._missed += 1
                    if self._missed >= self.max_missed_replies:
                        self._fail(
                            f"device stopped answering: {self._missed} requests in a row without a "
                            f"valid reply; last: {v}"
                        )
                    return None
                out.append(v)
        except LinkLost as exc:
            self._lost(exc)
        self._missed = 0
        return out

    def _probe(self) -> str:
        parts: list[str] = []
        faults: list[str] = []
        try:
            for ep in self._endpoints:
                fw = self.firmware.get(ep.name) or ep.fw_version(self.open_timeout_s)
                if isinstance(fw, str):
                    self._fail(fw)
                    return ""
                v = ep.values(self.open_timeout_s)
                if isinstance(v, str):
                    self._fail(v)
                    return ""
                parts.append(
                    f"{ep.name}: {fw.text()}; {v.input_voltage_v:.1f} V in, fault {fault_name(v.fault_code)}"
                )
                if v.fault_code:
                    faults.append(f"{ep.name} reports fault {fault_name(v.fault_code)}")
        except LinkLost as exc:
            self._lost(exc)
        if faults:
            self._fail("; ".join(faults + parts))
        return "; ".join(parts)


def _make_link(port: str, baudrate: int, serial_factory: SerialFactory | None) -> VescLink:
    return VescLink(SerialLink(port, baudrate, serial_factory=serial_factory))


class VescDriveMotor(_VescBase):
    """The lean-steer vehicle's drive (hub) motor behind one VESC (S1: VESC 6, front wheel).

    ``DriveCommand`` modes: ``current`` (A, clamped to +-max_current_a), ``rpm`` (electrical
    rpm, clamped to the erpm of max_wheel_speed_rad_s and to the VESC's own ``max_erpm`` /
    ``max_reverse_erpm`` where configured), ``brake`` (A, clamped to
    0..max_brake_current_a) and ``release`` (zero current: the motor coasts).
    """

    def __init__(
        self,
        settings: VescDriver,
        motor: DriveMotorConfig,
        *,
        role: Role = "drive",
        serial_factory: SerialFactory | None = None,
        open_timeout_s: float = 0.5,
        max_missed_replies: int = 3,
        wheel_speed_scale: float = 1.0,
    ) -> None:
        super().__init__(
            role,
            settings.kind,
            settings.timeout_s,
            open_timeout_s=open_timeout_s,
            max_missed_replies=max_missed_replies,
        )
        self.settings = settings
        self.motor = motor
        link = _make_link(settings.port, settings.baudrate, serial_factory)
        self._links = [link]
        name = settings.port if settings.can_id is None else f"{settings.port} CAN {settings.can_id}"
        self._endpoint = _VescEndpoint(link, settings.can_id, name)
        self._endpoints = [self._endpoint]
        self._erpm_per_rad_s = erpm_per_wheel_rad_s(motor.motor_poles, motor.gear_ratio)
        wheel_limit = motor.max_wheel_speed_rad_s * self._erpm_per_rad_s
        # the VESC's own erpm limits, where the config has them (`config import-vesc`)
        self.max_erpm = min(wheel_limit, motor.max_erpm if motor.max_erpm is not None else math.inf)
        self.max_reverse_erpm = min(
            wheel_limit, motor.max_reverse_erpm if motor.max_reverse_erpm is not None else math.inf
        )
        self.wheel_speed_scale = wheel_speed_scale  # (logs) sensors.wheel_speed_scale
        self.last_sent: Command | None = None

    def read(self, t_s: float) -> DriveReading | None:
        self._require_readable()
        got = self._poll()
        if got is None:
            return None
        v = got[0]
        return DriveReading(
            t_s=t_s,
            erpm=v.erpm,
            wheel_speed_rad_s=v.erpm / self._erpm_per_rad_s * self.wheel_speed_scale,
            motor_current_a=v.motor_current_a,
            input_voltage_v=v.input_voltage_v,
            fault_code=v.fault_code,
            input_current_a=v.input_current_a,
            fet_temp_c=v.temp_fet_c,
            motor_temp_c=v.temp_motor_c,
        )

    def command_for(self, command: DriveCommand) -> Command:
        """The VESC command a DriveCommand becomes, limits applied."""
        value = command.value
        m = self.motor
        if command.mode == "current":
            return SetCurrent(clamp(value, -m.max_current_a, m.max_current_a))
        if command.mode == "rpm":
            return SetRpm(clamp(value, -self.max_reverse_erpm, self.max_erpm))
        if command.mode == "brake":
            return SetCurrentBrake(clamp(value, 0.0, m.max_brake_current_a))
        return SetCurrent(0.0)

    def write(self, command: DriveCommand) -> None:
        self._require_active()
        require_finite(self, f"{command.mode} set-point", command.value)
        cmd = self.command_for(command)
        self._send(self._endpoint, cmd)
        self.last_sent = cmd

    def check(self) -> DeviceCheck:
        return run_check(self, self._probe)


class VescPairWheelMotors(_VescBase):
    """The segway's two wheel motors: a VESC on ``port`` (left) and one on ``right_port`` or CAN.

    Wheel torque (N m) -> motor current = torque / (torque_constant x gear_ratio), clamped to
    +-max_current_a; ``released`` sends zero current to both. Both motors count positive
    forward (set "invert motor direction" on the mirrored one in the VESC configuration).
    Wheel angles count from the tachometers at ``open()``.
    """

    def __init__(
        self,
        settings: VescPairDriver,
        motors: WheelMotorsConfig,
        *,
        role: Role = "wheels",
        serial_factory: SerialFactory | None = None,
        open_timeout_s: float = 0.5,
        max_missed_replies: int = 3,
    ) -> None:
        super().__init__(
            role,
            settings.kind,
            settings.timeout_s,
            open_timeout_s=open_timeout_s,
            max_missed_replies=max_missed_replies,
        )
        self.settings = settings
        self.motors = motors
        left_link = _make_link(settings.port, settings.baudrate, serial_factory)
        self._links = [left_link]
        self._left = _VescEndpoint(left_link, None, f"left {settings.port}")
        if settings.right_port is not None:
            right_link = _make_link(settings.right_port, settings.baudrate, serial_factory)
            self._links.append(right_link)
            self._right = _VescEndpoint(right_link, None, f"right {settings.right_port}")
        else:
            self._right = _VescEndpoint(
                left_link, settings.right_can_id, f"right CAN {settings.right_can_id}"
            )
        self._endpoints = [self._left, self._right]
        self._erpm_per_rad_s = erpm_per_wheel_rad_s(motors.motor_poles, motors.gear_ratio)
        self._rad_per_tach = 2 * math.pi / (motors.hall_counts_per_rev * motors.gear_ratio)
        self._tach0: tuple[int, int] | None = None
        self.last_sent: tuple[Command, Command] | None = None

    def _open(self) -> None:
        self._tach0 = None
        super()._open()

    def read(self, t_s: float) -> WheelsReading | None:
        self._require_readable()
        got = self._poll()
        if got is None:
            return None
        left, right = got
        if self._tach0 is None:
            self._tach0 = (left.tachometer, right.tachometer)
        return WheelsReading(
            t_s=t_s,
            left_speed_rad_s=left.erpm / self._erpm_per_rad_s,
            right_speed_rad_s=right.erpm / self._erpm_per_rad_s,
            left_angle_rad=(left.tachometer - self._tach0[0]) * self._rad_per_tach,
            right_angle_rad=(right.tachometer - self._tach0[1]) * self._rad_per_tach,
        )

    def current_for(self, torque_nm: float) -> float:
        """Motor current (A) for a wheel torque (N m), clamped to the configured limit."""
        m = self.motors
        return clamp(torque_nm / (m.torque_constant_nm_a * m.gear_ratio), -m.max_current_a, m.max_current_a)

    def write(self, command: WheelsCommand) -> None:
        self._require_active()
        require_finite(self, "left torque", command.left_torque_nm)
        require_finite(self, "right torque", command.right_torque_nm)
        if command.released:
            left, right = SetCurrent(0.0), SetCurrent(0.0)
        else:
            left = SetCurrent(self.current_for(command.left_torque_nm))
            right = SetCurrent(self.current_for(command.right_torque_nm))
        self._send(self._left, left)
        self._send(self._right, right)
        self.last_sent = (left, right)

    def check(self) -> DeviceCheck:
        return run_check(self, self._probe)

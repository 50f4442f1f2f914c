"""An emulated VESC on a pseudo-terminal, speaking the bldc firmware's serial protocol.

It answers FW_VERSION and GET_VALUES (current firmware layout), obeys SET_CURRENT,
SET_CURRENT_BRAKE, SET_RPM and SET_DUTY, treats ALIVE as the firmware does (timeout
reset only), forwards FORWARD_CAN to emulated VESCs on its CAN bus, and releases the
motor after ``release_after_s`` (1 s, as the firmware) without a command. Faults for
tests: ``answering = False`` (silent), ``corrupt_replies`` (bad CRC), ``truncate_replies``,
``oversize_replies`` (a 600-byte frame instead), ``reply_prefix`` (garbage before each
reply), ``inject()`` raw bytes, and ``unplug()``. ``set_health()`` makes a unit report a
low battery, hot FETs or motor, or a fault code in its GET_VALUES replies.

The motor model is deliberately simple (first-order speed response), enough for a driver
to see its commands take effect in the telemetry.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field

from core.drivers.vesc_codec import (
    Alive,
    Command,
    FwVersion,
    GetFwVersion,
    GetValues,
    PayloadError,
    SetCurrent,
    SetCurrentBrake,
    SetDuty,
    SetRpm,
    StreamParser,
    Values,
    decode_command,
    encode_frame,
    encode_fw_version,
    encode_values,
)
from core.drivers.vesc_codec import ForwardCan as ForwardCanCommand
from core.emulators.pty import PtyDevice

ERPM_PER_AMP_S = 400.0  # erpm/s of acceleration per A of motor current (unloaded model)
SPEED_TIME_CONSTANT_S = 0.1  # SET_RPM speed loop
COAST_TIME_CONSTANT_S = 2.0
BRAKE_ERPM_PER_AMP_S = 800.0
MAX_ERPM = 100_000.0


@dataclass
class VescUnit:
    """The state of one emulated controller (the one on the port, or one on CAN)."""

    controller_id: int = 0
    fw: FwVersion = field(
        default_factory=lambda: FwVersion(
            6, 5, "60", bytes.fromhex("0123456789abcdef01234567"), "emu",
            pairing_done=0, test_version=0, hw_type=0, custom_configs=0, phase_filters=0,
            qml_hw=0, qml_app=0, nrf_flags=0, hw_crc=0x5C0DDECC,
        )
    )
    input_voltage_v: float = 36.0
    temp_fet_c: float = 30.0
    temp_motor_c: float = 25.0
    fault_code: int = 0
    mode: str = "release"  # release | current | brake | rpm | duty
    setpoint: float = 0.0
    erpm: float = 0.0
    motor_current_a: float = 0.0
    tachometer: float = 0.0
    tachometer_abs: float = 0.0
    last_command_s: float = 0.0
    timeouts: int = 0
    commands: list[Command] = field(default_factory=list)

    def obey(self, command: Command, now_s: float) -> None:
        self.commands.append(command)
        if isinstance(command, SetCurrent):
            self.mode, self.setpoint = (
                ("current", command.current_a) if command.current_a else ("release", 0.0)
            )
        elif isinstance(command, SetCurrentBrake):
            self.mode, self.setpoint = "brake", abs(command.current_a)
        elif isinstance(command, SetRpm):
            self.mode, self.setpoint = "rpm", command.erpm
        elif isinstance(command, SetDuty):
            self.mode, self.setpoint = "duty", command.duty
        elif not isinstance(command, Alive):
            return  # requests do not reset the command timeout
        self.last_command_s = now_s

    def step(self, dt: float, now_s: float, release_after_s: float) -> None:
        if self.mode != "release" and now_s - self.last_command_s > release_after_s:
            self.mode, self.setpoint = "release", 0.0
            self.timeouts += 1
        if self.mode == "current":
            self.motor_current_a = self.setpoint
            self.erpm += ERPM_PER_AMP_S * self.setpoint * dt
        elif self.mode == "rpm":
            self.erpm += (self.setpoint - self.erpm) * min(1.0, dt / SPEED_TIME_CONSTANT_S)
            self.motor_current_a = max(-60.0, min(60.0, (self.setpoint - self.erpm) * 0.01))
        elif self.mode == "brake":
            dv = min(abs(self.erpm), BRAKE_ERPM_PER_AMP_S * self.setpoint * dt)
            self.erpm -= math.copysign(dv, self.erpm)
            self.motor_current_a = -math.copysign(self.setpoint, self.erpm) if self.erpm else 0.0
        elif self.mode == "duty":
            target = self.setpoint * self.input_voltage_v * 1000.0
            self.erpm += (target - self.erpm) * min(1.0, dt / SPEED_TIME_CONSTANT_S)
            self.motor_current_a = 0.0
        else:
            self.erpm *= math.exp(-dt / COAST_TIME_CONSTANT_S)
            self.motor_current_a = 0.0
        self.erpm = max(-MAX_ERPM, min(MAX_ERPM, self.erpm))
        steps = self.erpm / 60.0 * 6.0 * dt  # 6 tachometer steps per electrical revolution
        self.tachometer += steps
        self.tachometer_abs += abs(steps)

    @property
    def released(self) -> bool:
        return self.mode == "release"

    def values(self) -> Values:
        return Values(
            temp_fet_c=self.temp_fet_c,
            temp_motor_c=self.temp_motor_c,
            motor_current_a=self.motor_current_a,
            input_current_a=self.motor_current_a * 0.5,
            iq_a=self.motor_current_a,
            duty=max(-1.0, min(1.0, self.erpm / (self.input_voltage_v * 1000.0))),
            erpm=self.erpm,
            input_voltage_v=self.input_voltage_v,
            tachometer=int(self.tachometer),
            tachometer_abs=int(self.tachometer_abs),
            fault_code=self.fault_code,
            pid_pos_deg=0.0,
            controller_id=self.controller_id,
            temp_mos_c=(self.temp_fet_c, self.temp_fet_c, self.temp_fet_c),
            vd_v=0.0,
            vq_v=0.0,
            status=0 if self.timeouts == 0 or not self.released else 1,
        )


class VescEmulator(PtyDevice):
    """A VESC on a pty, with optional further VESCs behind it on CAN (``can_ids``)."""

    def __init__(
        self,
        controller_id: int = 0,
        can_ids: tuple[int, ...] = (),
        *,
        release_after_s: float = 1.0,
        name: str = "vesc",
    ) -> None:
        super().__init__(name)
        now = time.monotonic()
        self.unit = VescUnit(controller_id=controller_id, last_command_s=now)
        self.can_units = {cid: VescUnit(controller_id=cid, last_command_s=now) for cid in can_ids}
        self.release_after_s = release_after_s
        self.parser = StreamParser()
        self.answering = True
        self.corrupt_replies = False
        self.truncate_replies = False
        self.oversize_replies = False
        self.reply_prefix = b""  # garbage written before every reply
        self.requests = 0
        self.bad_payloads = 0
        self._state_lock = threading.Lock()
        self._last_step_s = now

    def node(self, can_id: int | None = None) -> VescUnit:
        return self.unit if can_id is None else self.can_units[can_id]

    def snapshot(self, can_id: int | None = None) -> VescUnit:
        """A consistent copy of one unit's state."""
        with self._state_lock:
            u = self.node(can_id)
            return VescUnit(
                **{k: getattr(u, k) for k in u.__dataclass_fields__ if k != "commands"},
                commands=list(u.commands),
            )

    def set_health(
        self,
        can_id: int | None = None,
        *,
        input_voltage_v: float | None = None,
        temp_fet_c: float | None = None,
        temp_motor_c: float | None = None,
        fault_code: int | None = None,
    ) -> None:
        """Set what a unit reports from now on: a low battery, hot FETs or motor, a fault code."""
        with self._state_lock:
            u = self.node(can_id)
            if input_voltage_v is not None:
                u.input_voltage_v = input_voltage_v
            if temp_fet_c is not None:
                u.temp_fet_c = temp_fet_c
            if temp_motor_c is not None:
                u.temp_motor_c = temp_motor_c
            if fault_code is not None:
                u.fault_code = fault_code

    def inject(self, data: bytes) -> None:
        """Raw bytes onto the line (garbage, crafted frames)."""
        self.write(data)

    def oversize_reply(self, length: int = 600) -> None:
        """A long frame header announcing ``length`` payload bytes, then the bytes."""
        self.write(bytes((0x03, length >> 8, length & 0xFF)) + bytes(length) + b"\x00\x00\x03")

    # -- protocol ----------------------------------------------------------------------
    def on_bytes(self, data: bytes) -> None:
        now = time.monotonic()
        for payload in self.parser.feed(data):
            try:
                command = decode_command(payload)
            except PayloadError:
                self.bad_payloads += 1
                continue
            with self._state_lock:
                self._step(now)
                reply = self._handle(command, self.unit, now)
            if reply is not None:
                self._reply(reply)

    def _handle(self, command: Command, unit: VescUnit, now: float) -> bytes | None:
        if isinstance(command, ForwardCanCommand):
            target = self.can_units.get(command.can_id)
            if target is None:
                return None  # nobody with that id on the bus
            return self._handle(command.inner, target, now)
        if isinstance(command, GetValues):
            self.requests += 1
            return encode_values(unit.values())
        if isinstance(command, GetFwVersion):
            self.requests += 1
            return encode_fw_version(unit.fw)
        unit.obey(command, now)
        return None

    def _reply(self, payload: bytes) -> None:
        if not self.answering:
            return
        if self.oversize_replies:
            self.oversize_reply()
            return
        frame = bytearray(encode_frame(payload))
        if self.corrupt_replies:
            frame[-2] ^= 0xFF  # low CRC byte
        if self.truncate_replies:
            frame = frame[: len(frame) // 2]
        self.write(self.reply_prefix + bytes(frame))

    def _step(self, now: float) -> None:
        dt = now - self._last_step_s
        if dt <= 0:
            return
        self._last_step_s = now
        for unit in (self.unit, *self.can_units.values()):
            unit.step(dt, now, self.release_after_s)

    def on_tick(self, now_s: float) -> None:
        with self._state_lock:
            self._step(now_s)

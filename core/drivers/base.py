"""One Protocol per hardware role, the driver lifecycle, and the errors a driver raises.

In the spirit of ros2_control's hardware interfaces: every driver goes
configured -> inactive (``open()``: reads allowed) -> active (``activate()``: commands
allowed) -> back to inactive (``deactivate()``: actuators released) -> closed; any
failure puts it in ``fault``. A command to a driver that is not active is refused with
a DriverError, and every DriverError reaching the loop sends the supervisor to its safe stop.

Only the runtime loop calls ``read()`` and ``write()``. ``read(t_s)`` returns the newest
reading since the previous call, or None when the device has produced nothing new (an
IMU at 952 Hz read at 100 Hz returns its newest sample; a 10 Hz GNSS returns None on nine
of ten control cycles). ``check()`` is the bring-up test: it talks to the device and
reports, and never moves a motor.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum
from typing import Literal, Protocol, runtime_checkable

from pydantic import BaseModel, ConfigDict

from core.messages import (
    DriveCommand,
    DriveReading,
    EstopReading,
    GnssFix,
    ImuSample,
    SimTruth,
    SteeringCommand,
    SteeringReading,
    WheelsCommand,
    WheelsReading,
)

Role = Literal["imu", "gnss", "steering", "drive", "wheels", "estop"]
ROLES: tuple[Role, ...] = ("imu", "gnss", "steering", "drive", "wheels", "estop")


class Lifecycle(StrEnum):
    CONFIGURED = "configured"
    INACTIVE = "inactive"
    ACTIVE = "active"
    FAULT = "fault"
    CLOSED = "closed"


class DriverError(Exception):
    """A device failed: it did not answer, answered wrongly, or its link went away."""

    def __init__(self, role: str, kind: str, message: str) -> None:
        self.role = role
        self.kind = kind
        self.message = message
        super().__init__(f"{role} ({kind}): {message}")


class DeviceCheck(BaseModel):
    """Result of one device's bring-up check (``scooterdeck devices check``)."""

    model_config = ConfigDict(frozen=True)

    role: str
    kind: str
    ok: bool
    detail: str


_READABLE = (Lifecycle.ACTIVE, Lifecycle.INACTIVE)
"""The states a driver reads in (active first: a loop's drivers are active, and ``in`` tries identity first)."""


class BaseDriver:
    """Lifecycle bookkeeping shared by every driver; subclasses do the device work.

    Subclasses override ``_open``, ``_activate``, ``_deactivate``, ``_close`` and call
    ``self._require_readable()`` / ``self._require_active()`` at the top of read/write,
    and ``self._fail(msg)`` to enter FAULT and raise.
    """

    role: Role
    kind: str

    def __init__(self, role: Role, kind: str) -> None:
        self.role = role
        self.kind = kind
        self.lifecycle = Lifecycle.CONFIGURED

    # -- lifecycle -----------------------------------------------------------------
    def open(self) -> None:
        if self.lifecycle not in (Lifecycle.CONFIGURED, Lifecycle.CLOSED):
            raise DriverError(self.role, self.kind, f"open() in state {self.lifecycle}")
        self._guarded(self._open)
        self.lifecycle = Lifecycle.INACTIVE

    def activate(self) -> None:
        if self.lifecycle != Lifecycle.INACTIVE:
            raise DriverError(self.role, self.kind, f"activate() in state {self.lifecycle}")
        self._guarded(self._activate)
        self.lifecycle = Lifecycle.ACTIVE

    def deactivate(self) -> None:
        if self.lifecycle == Lifecycle.ACTIVE:
            self._guarded(self._deactivate)
            self.lifecycle = Lifecycle.INACTIVE

    def close(self) -> None:
        if self.lifecycle in (Lifecycle.CLOSED, Lifecycle.CONFIGURED):
            self.lifecycle = Lifecycle.CLOSED
            return
        try:
            if self.lifecycle == Lifecycle.ACTIVE:
                self._deactivate()
        finally:
            try:
                self._close()
            finally:
                self.lifecycle = Lifecycle.CLOSED

    # -- hooks ---------------------------------------------------------------------
    def _open(self) -> None:
        """Open the device (inactive: reads allowed)."""

    def _activate(self) -> None:
        """Allow commands (e.g. raise an enable line)."""

    def _deactivate(self) -> None:
        """Release actuators (e.g. lower an enable line, release the motor)."""

    def _close(self) -> None:
        """Release the device."""

    # -- helpers -------------------------------------------------------------------
    def _guarded(self, fn: object) -> None:
        assert callable(fn)
        try:
            fn()
        except DriverError:
            self.lifecycle = Lifecycle.FAULT
            raise
        except OSError as exc:
            self._fail(f"{type(exc).__name__}: {exc}")

    def _fail(self, message: str) -> None:
        self.lifecycle = Lifecycle.FAULT
        raise DriverError(self.role, self.kind, message)

    def _require_readable(self) -> None:
        if self.lifecycle not in _READABLE:
            raise DriverError(self.role, self.kind, f"read in state {self.lifecycle}")

    def _require_active(self) -> None:
        if self.lifecycle != Lifecycle.ACTIVE:
            raise DriverError(self.role, self.kind, f"command refused in state {self.lifecycle}")


@runtime_checkable
class Driver(Protocol):
    role: Role
    kind: str
    lifecycle: Lifecycle

    def open(self) -> None: ...
    def activate(self) -> None: ...
    def deactivate(self) -> None: ...
    def close(self) -> None: ...
    def check(self) -> DeviceCheck: ...


@runtime_checkable
class Imu(Driver, Protocol):
    def read(self, t_s: float) -> ImuSample | None: ...


@runtime_checkable
class Gnss(Driver, Protocol):
    def read(self, t_s: float) -> GnssFix | None: ...


@runtime_checkable
class SteeringActuator(Driver, Protocol):
    """Steering motor in speed mode plus its encoder."""

    def read(self, t_s: float) -> SteeringReading | None: ...
    def write(self, command: SteeringCommand) -> None: ...
    def zero_encoder(self) -> int:
        """Make the present position the zero; returns the raw count taken as zero."""
        ...


@runtime_checkable
class DriveMotor(Driver, Protocol):
    def read(self, t_s: float) -> DriveReading | None: ...
    def write(self, command: DriveCommand) -> None: ...


@runtime_checkable
class WheelMotors(Driver, Protocol):
    def read(self, t_s: float) -> WheelsReading | None: ...
    def write(self, command: WheelsCommand) -> None: ...


@runtime_checkable
class EstopInput(Driver, Protocol):
    def read(self, t_s: float) -> EstopReading | None: ...


@runtime_checkable
class TruthSource(Protocol):
    """Only the simulator has one: ground truth for /sim/truth, never for the estimator."""

    def truth(self, t_s: float) -> SimTruth: ...


@dataclass
class DriverSet:
    """The drivers of one vehicle, one per role it has."""

    imu: Imu
    gnss: Gnss | None = None
    steering: SteeringActuator | None = None
    drive: DriveMotor | None = None
    wheels: WheelMotors | None = None
    estop: EstopInput | None = None
    truth: TruthSource | None = None
    extra: dict[str, object] = field(default_factory=dict)

    def all(self) -> list[Driver]:
        return [d for d in (self.imu, self.gnss, self.steering, self.drive, self.wheels, self.estop) if d is not None]

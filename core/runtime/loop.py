"""The control loop: paced by absolute deadlines, it reads the drivers, runs the pipeline, writes.

One thread runs every task of Main.VI at its own period from ``config.tasks``: the IMU,
the GNSS, the control cycle (other sensors, supervisor, estimator + controller,
actuators), and telemetry (loop statistics, supervisor state, driver states). Each task
has an absolute deadline ``t0 + k * period``. ``ControlLoop.step(now)`` runs every task
due at ``now``, in that order: it is the only implementation of the cycle. ``run()``
sleeps until the earliest deadline and calls it (real time); ``core.runtime.offline``
calls it on a ``SteppedClock`` as fast as the CPU allows (``sim``, reproductions,
replays). Sleeping to an absolute deadline (never a
fixed relative ``sleep(period)``) keeps the rate exact however long a cycle computed;
a cycle that comes so late that a whole period passed skips the missed deadlines instead
of bursting to catch up, and counts them.

Each control cycle records its *lateness* (wake-up time minus deadline) and *compute
time* (from wake-up to the last actuator write and publish), published per cycle on
``/loop/cycle`` and as percentiles over each telemetry period on ``/loop``. A cycle whose
end passes the next deadline is an *overrun*; ``safety.max_loop_overruns`` consecutive
overruns stop the vehicle.

The recorder's flush (``tasks.recorder_flush_period_s``) does not run here: it runs on
the recorder's own thread at that period, so a chunk's compression never lands inside a
control cycle. Only this loop calls driver ``read()``/``write()``. Every request from
other threads (start, stop, reset, drive, config, calibration) reaches it through a
``Link`` and is handled at the start of a control cycle; an e-stop reaches it through the
lock-free latch, checked first in every control cycle, before commands are computed. The
wait between cycles wakes on an e-stop request (``cycle_waiter``): a control cycle then
runs at once instead of at the next deadline.

Time: the loop's clock (``Clock``) gives seconds since the runtime started. The real
clock is ``time.monotonic``; tests use ``SteppedClock`` (virtual time, runs as fast as
the CPU allows) or ``ScaledClock`` (virtual time at a multiple of real time).
"""

from __future__ import annotations

import contextlib
import math
import select
import statistics
import time
import traceback
from array import array
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Protocol, runtime_checkable

from pydantic import BaseModel

from core.config import ScooterdeckConfig, console_problems, non_live_changes
from core.control.pipeline import Pipeline, PipelineOutput, SensorFrame
from core.drivers.base import DriverError, DriverSet, Lifecycle
from core.messages import (
    DriveCommand,
    DriveReading,
    ImuSample,
    LoopStats,
    OperatorCommand,
    SteeringCommand,
    SupervisorEvent,
    SupervisorState,
    WheelsCommand,
    trusted,
)
from core.runtime.api import CalibrationResult, Refused
from core.runtime.supervisor import EstopLatch, Supervisor, Trip
from core.runtime.topics import CalibrationStatus, DriverStates, LoopCycle, drive_health

S = SupervisorState
DUE_EPS_S = 50e-6  # tasks due within this of the wake-up run in the same wake-up

# --------------------------------------------------------------------------- clocks


class Clock(Protocol):
    """Seconds on the loop's clock, and a sleep until an absolute time on it."""

    def now(self) -> float: ...
    def sleep_until(self, t_s: float) -> None: ...


@runtime_checkable
class WakeableClock(Protocol):
    """A real-time clock whose wait can be cut short by a file descriptor turning readable."""

    def sleep_until_or_wake(self, t_s: float, wake_fd: int) -> bool:
        """Sleep until ``t_s``; True if ``wake_fd`` turned readable first (returns at once)."""
        ...


def _wait_readable(fd: int, timeout_s: float) -> bool:
    """True if ``fd`` is readable within ``timeout_s`` (EINTR is retried by Python).

    ``select`` for its microsecond timeout (a 1 kHz loop cannot wait in whole
    milliseconds); ``poll`` for a descriptor number beyond ``select``'s limit.
    """
    timeout_s = max(0.0, timeout_s)
    try:
        ready, _, _ = select.select([fd], [], [], timeout_s)
        return bool(ready)
    except ValueError:  # fd >= FD_SETSIZE
        poller = select.poll()
        poller.register(fd, select.POLLIN)
        events = poller.poll(math.ceil(timeout_s * 1000.0))
        if not any(mask & select.POLLNVAL for _, mask in events):
            return bool(events)
    except OSError:
        pass
    time.sleep(timeout_s)  # a closed descriptor: no wake-ups from it
    return False


class MonotonicClock:
    """Real time: ``time.monotonic()`` minus the start (shared by processes on one host)."""

    def __init__(self, t0_mono: float | None = None) -> None:
        self.t0_mono = time.monotonic() if t0_mono is None else t0_mono

    def now(self) -> float:
        return time.monotonic() - self.t0_mono

    def sleep_until(self, t_s: float) -> None:
        while True:
            remaining = t_s - (time.monotonic() - self.t0_mono)
            if remaining <= 0:
                return
            time.sleep(remaining)

    def sleep_until_or_wake(self, t_s: float, wake_fd: int) -> bool:
        while True:
            remaining = t_s - (time.monotonic() - self.t0_mono)
            if remaining <= 0:
                return False
            if _wait_readable(wake_fd, remaining):
                return True


class ScaledClock:
    """Virtual time running ``rate`` times faster than real time (for quick paced tests)."""

    def __init__(self, rate: float, t0_mono: float | None = None) -> None:
        if not rate > 0:
            raise ValueError("rate must be positive")
        self.rate = rate
        self.t0_mono = time.monotonic() if t0_mono is None else t0_mono

    def now(self) -> float:
        return (time.monotonic() - self.t0_mono) * self.rate

    def sleep_until(self, t_s: float) -> None:
        while True:
            remaining = (t_s - self.now()) / self.rate
            if remaining <= 0:
                return
            time.sleep(remaining)

    def sleep_until_or_wake(self, t_s: float, wake_fd: int) -> bool:
        while True:
            remaining = (t_s - self.now()) / self.rate
            if remaining <= 0:
                return False
            if _wait_readable(wake_fd, remaining):
                return True


class SteppedClock:
    """Virtual time that jumps to each deadline: the loop runs as fast as it can compute.

    Compute time is not measured on this clock (it does not advance while computing);
    lateness is always 0. Other threads read the same virtual time (for heartbeats).
    """

    def __init__(self, t_s: float = 0.0) -> None:
        self._t = t_s

    def now(self) -> float:
        return self._t

    def sleep_until(self, t_s: float) -> None:
        if t_s > self._t:
            self._t = t_s


# --------------------------------------------------------------------------- links


@dataclass
class Request:
    """One request from another thread or process, answered through ``reply``."""

    kind: str
    args: dict[str, Any] = field(default_factory=dict)
    reply: Callable[[bool, Any], None] | None = None

    def ok(self, value: Any = None) -> None:
        if self.reply is not None:
            self.reply(True, value)

    def refuse(self, reason: str) -> None:
        if self.reply is not None:
            self.reply(False, reason)


class Link(Protocol):
    """How the loop hears from the rest of the runtime."""

    @property
    def latch(self) -> EstopLatch: ...
    def requests(self) -> Sequence[Request]: ...
    def heartbeat_t_s(self) -> float | None: ...
    def host_alive(self) -> bool: ...


@runtime_checkable
class WakingLink(Protocol):
    """A link with a descriptor that turns readable on an e-stop request (None: none now)."""

    @property
    def wake_fd(self) -> int | None: ...


def cycle_waiter(clock: Clock, link: Link) -> Callable[[float], bool]:
    """The loop's wait for its next deadline: ``wait(t_s)`` is True if an e-stop cut it short.

    On a real-time clock with a waking link it waits on the e-stop descriptor with a
    timeout to the deadline, so a stop goes out as soon as its request reaches the loop's
    process; other clocks (stepped, virtual) just sleep to the deadline.
    """
    if not (isinstance(link, WakingLink) and isinstance(clock, WakeableClock)):
        def sleep(t_s: float) -> bool:
            clock.sleep_until(t_s)
            return False

        return sleep
    waking, wakeable = link, clock

    def wait(t_s: float) -> bool:
        fd = waking.wake_fd
        if fd is None:
            clock.sleep_until(t_s)
            return False
        return wakeable.sleep_until_or_wake(t_s, fd)

    return wait


class Outbox(Protocol):
    """Where the loop's messages go: the bus directly, or a pipe to the host process."""

    def emit(self, topic: str, message: BaseModel) -> None: ...
    def end_cycle(self) -> None: ...


# --------------------------------------------------------------------------- calibration


@dataclass(frozen=True)
class StillnessLimits:
    """How still 'still' is for the gyro calibration (defaults well above sensor noise)."""

    gyro_std_rad_s: float = 0.05
    gyro_excursion_rad_s: float = 0.2
    accel_std_m_s2: float = 0.5
    steer_change_rad: float = math.radians(1.0)
    wheel_speed_rad_s: float = 0.3


class GyroCalibration:
    """Collects gyro samples while the vehicle stands still; rejects if it moved.

    The IMU driver already subtracts the configured bias, so the new bias is the
    configured bias plus the mean of the samples; the noise is their standard deviation.
    """

    def __init__(self, config: ScooterdeckConfig, duration_s: float, t_s: float,
                 limits: StillnessLimits | None = None) -> None:
        self.duration_s = duration_s
        self.t_start = t_s
        self.limits = limits or StillnessLimits()
        g = config.calibration.gyro
        self.configured_bias = (g.bias_x_rad_s, g.bias_y_rad_s, g.bias_z_rad_s)
        self.gyro: tuple[list[float], list[float], list[float]] = ([], [], [])
        self.accel: tuple[list[float], list[float], list[float]] = ([], [], [])
        self.steer0: float | None = None
        self.problem: str | None = None

    def add_imu(self, sample: ImuSample) -> None:
        for i in range(3):
            self.gyro[i].append(sample.gyro_rad_s[i])
            self.accel[i].append(sample.accel_m_s2[i])

    def add_motion(self, steer_rad: float | None, wheel_speed_rad_s: float | None) -> None:
        if self.problem is not None:
            return
        if steer_rad is not None:
            if self.steer0 is None:
                self.steer0 = steer_rad
            elif abs(steer_rad - self.steer0) > self.limits.steer_change_rad:
                self.problem = "the steering moved"
        if wheel_speed_rad_s is not None and abs(wheel_speed_rad_s) > self.limits.wheel_speed_rad_s:
            self.problem = "the wheels turned"

    def progress(self, t_s: float) -> float:
        return min(1.0, max(0.0, (t_s - self.t_start) / self.duration_s))

    def done(self, t_s: float) -> bool:
        return t_s - self.t_start >= self.duration_s

    def finish(self) -> CalibrationResult | str:
        """The result, or the reason it was rejected."""
        if self.problem is not None:
            return f"vehicle moved: {self.problem}"
        n = len(self.gyro[0])
        if n < 10:
            return f"too few IMU samples ({n})"
        lim = self.limits
        means = [statistics.fmean(axis) for axis in self.gyro]
        stds = [statistics.pstdev(axis) for axis in self.gyro]
        if not all(math.isfinite(v) for v in (*means, *stds)):
            return "IMU samples not finite"
        for name, axis, mean, std in zip("xyz", self.gyro, means, stds, strict=True):
            if std > lim.gyro_std_rad_s or max(abs(v - mean) for v in axis) > lim.gyro_excursion_rad_s:
                return f"vehicle moved: gyro {name} varied by {std:.3f} rad/s (std)"
        for name, axis in zip("xyz", self.accel, strict=True):
            std = statistics.pstdev(axis)
            if std > lim.accel_std_m_s2:
                return f"vehicle moved: accelerometer {name} varied by {std:.2f} m/s^2 (std)"
        bias = tuple(b + m for b, m in zip(self.configured_bias, means, strict=True))
        if any(abs(b) > 1.0 for b in bias):
            return "gyro bias beyond 1 rad/s: is the IMU working?"
        return CalibrationResult(
            bias_rad_s=(bias[0], bias[1], bias[2]),
            noise_rad_s=(stds[0], stds[1], stds[2]),
            samples=n,
            duration_s=self.duration_s,
        )


# --------------------------------------------------------------------------- the loop


@dataclass
class LoopSummary:
    """Timing of a whole run of the loop (seconds)."""

    cycles: int
    duration_s: float
    period_s: float
    lateness_p50_s: float
    lateness_p99_s: float
    lateness_max_s: float
    compute_p50_s: float
    compute_p99_s: float
    compute_max_s: float
    overruns: int
    missed_deadlines: int
    final_state: str
    final_reason: str
    dropped_frames: int = 0  # telemetry frames the host did not take in time (process isolation)

    def as_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def percentile(sorted_values: Sequence[float], q: float) -> float:
    """Nearest-rank percentile (0 <= q <= 100) of already sorted values; 0 when empty."""
    if not sorted_values:
        return 0.0
    k = max(0, min(len(sorted_values) - 1, math.ceil(q / 100 * len(sorted_values)) - 1))
    return float(sorted_values[k])


def _cut_commands(t_s: float) -> tuple[SteeringCommand, DriveCommand, WheelsCommand]:
    return (
        SteeringCommand(t_s=t_s, steer_rate_rad_s=0.0, enabled=False),
        DriveCommand(t_s=t_s, mode="release", value=0.0),
        WheelsCommand(t_s=t_s, left_torque_nm=0.0, right_torque_nm=0.0, released=True),
    )


_HARDWARE_SECTIONS = ("vehicle", "motors", "calibration", "drivers", "simulation")
_ROLES = ("imu", "gnss", "steering", "drive", "wheels", "estop")
_STATE_TEXTS: dict[tuple[Any, Any], str] = {}
"""``"sim (active)"`` by (driver kind, lifecycle): the few texts ``/runtime/drivers`` carries, made once."""
_CONTROL_READS = (("steering", "/steering"), ("drive", "/drive"), ("wheels", "/wheels"), ("estop", "/estop_input"))
"""The sensors the control cycle reads, in order, and the topic of each one's readings."""
_COMMAND_TOPICS = {"steering": "/cmd/steering", "drive": "/cmd/drive", "wheels": "/cmd/wheels"}
"""The actuators, in the order a cycle writes them, and the topic of each one's commands."""
_FAULT = Lifecycle.FAULT
_tuple_new = tuple.__new__
_NO_ERRORS: Mapping[str, str] = MappingProxyType({})
"""No driver failed this cycle (``check_readings``' errors, never written to)."""
_NO_READINGS: Mapping[str, object | None] = MappingProxyType({})


def _read_error(exc: Exception) -> str:
    """What a driver's failed ``read`` is recorded as (``check_readings``' errors)."""
    if isinstance(exc, DriverError):
        return f"{exc.kind}: {exc.message}"
    return f"{type(exc).__name__}: {exc}"


class ControlLoop:
    """Runs the tasks, talks to the drivers, and keeps the supervisor informed.

    ``driver_factory`` and ``pipeline_factory`` (optional) rebuild the drivers and the
    pipeline when a new config changes them while the vehicle is not moving.
    """

    def __init__(
        self,
        config: ScooterdeckConfig,
        drivers: DriverSet,
        pipeline: Pipeline,
        *,
        link: Link,
        outbox: Outbox,
        clock: Clock | None = None,
        require_operator: bool = False,
        driver_factory: Callable[[ScooterdeckConfig], DriverSet] | None = None,
        pipeline_factory: Callable[[ScooterdeckConfig], Pipeline] | None = None,
        on_actuator_write: Callable[[str, BaseModel], None] | None = None,
    ) -> None:
        self.config = config
        self.drivers = drivers
        self.pipeline = pipeline
        self.link = link
        self.outbox = outbox
        self.clock: Clock = clock or MonotonicClock()
        self.driver_factory = driver_factory
        self.pipeline_factory = pipeline_factory
        self.on_actuator_write = on_actuator_write
        self.supervisor = Supervisor(
            config,
            require_operator=require_operator,
            latch=link.latch,
            emit=self._on_event,
            warn=self._warn,
            roles=self._roles(drivers),
        )
        self.command = OperatorCommand(t_s=0.0)
        self.calibration: GyroCalibration | None = None
        self.calibration_status = CalibrationStatus(t_s=0.0, state="idle", progress=0.0)
        self.cycle = 0
        self.overruns = 0
        self.consecutive_overruns = 0
        self.missed = 0
        self._missed_before = 0
        self._dropped_noted = 0
        self._dropped_noted_t = -math.inf
        self.lateness = array("d")
        self.compute = array("d")
        self._win_lateness: list[float] = []
        self._win_compute: list[float] = []
        self._win_overruns = 0
        self._active = False
        self._imu_new: ImuSample | None = None
        self._gnss_new: Any = None
        self._last_control_t: float | None = None
        self._last_drivers: dict[str, str] = {}
        self._last_drivers_t = -math.inf
        self._stop_requested = False
        self._exit_deadline = math.inf
        self._host_lost = False
        self._heartbeat_seen: float | None = None
        self._pending_events: list[SupervisorEvent] = []
        self.warnings: list[str] = []
        self._drive_health_src: DriveReading | None = None  # newest drive reading, faulted or not
        self._drive_health_t = -math.inf
        self._due: dict[str, float] = {}
        self._plan_config: object = None  # the config whose tasks ``_plan`` was made of
        self._plan: tuple[tuple[str, float], ...] = ()  # (task, period s) in the order a step runs them
        self._io_plan_of: object = None  # the DriverSet that ``_io_plan_cache`` was made of
        self._io_plan_cache: tuple[tuple[tuple[str, str, Any], ...], tuple[tuple[str, str, Any], ...]] = ((), ())
        self.schedule(0.0)

    @staticmethod
    def _roles(drivers: DriverSet) -> list[str]:
        return [r for r in _ROLES if getattr(drivers, r) is not None]

    # ---------------------------------------------------------------- publishing helpers
    def _on_event(self, event: SupervisorEvent) -> None:
        self.outbox.emit("/supervisor/events", event)
        self.outbox.emit("/supervisor/state", self.supervisor.status(event.t_s))

    def _warn(self, text: str) -> None:
        self.warnings.append(text)
        self.supervisor.note(self.clock.now(), text, "monitor")

    # ---------------------------------------------------------------- driver helpers
    def _driver_states(self) -> dict[str, str]:
        out = {}
        drivers = self.drivers
        for role in _ROLES:
            d = getattr(drivers, role)
            if d is not None:
                key = (getattr(d, "kind", "?"), getattr(d, "lifecycle", "?"))
                try:
                    text = _STATE_TEXTS.get(key)
                except TypeError:  # a driver's odd, unhashable kind or lifecycle: just formatted
                    text = f"{key[0]} ({key[1]})"
                if text is None:  # formatting the lifecycle enum goes through Python's enum module
                    text = _STATE_TEXTS[key] = f"{key[0]} ({key[1]})"
                out[role] = text
        return out

    def _faulted(self) -> list[str]:
        return [
            r for r in self._roles(self.drivers)
            if getattr(getattr(self.drivers, r), "lifecycle", None) == Lifecycle.FAULT
        ]

    def _actuators(self) -> list[tuple[str, Any]]:
        roles = ("steering", "drive", "wheels")
        return [(r, getattr(self.drivers, r)) for r in roles if getattr(self.drivers, r) is not None]

    def open_drivers(self) -> None:
        """Open every driver (inactive: reads allowed). Raises DriverError on failure."""
        self._open_set(self.drivers)

    def _open_set(self, drivers: DriverSet) -> None:
        """Open one driver set; on a failure close what was opened and raise."""
        _start_world_now(drivers, self.clock.now())
        opened = []
        try:
            for d in drivers.all():
                d.open()
                opened.append(d)
        except Exception:
            for d in opened:
                with contextlib.suppress(Exception):
                    d.close()
            raise

    def close_drivers(self) -> None:
        for d in self.drivers.all():
            try:
                d.close()
            except Exception as exc:  # closing is best effort
                self.warnings.append(f"{d.role} close failed: {exc}")

    def _activate(self) -> None:
        for role, d in self._actuators():
            if d.lifecycle != Lifecycle.ACTIVE:
                try:
                    d.activate()
                except DriverError:
                    raise
                except Exception as exc:
                    raise DriverError(role, getattr(d, "kind", "?"), f"activate failed: {exc}") from exc
        self._active = True

    def _cut(self, t_s: float) -> None:
        """Release every actuator now, then deactivate it (category 0, or the end of a stop)."""
        steer, drive, wheels = _cut_commands(t_s)
        for role, d, cmd in (
            ("steering", self.drivers.steering, steer),
            ("drive", self.drivers.drive, drive),
            ("wheels", self.drivers.wheels, wheels),
        ):
            if d is None:
                continue
            try:
                if d.lifecycle == Lifecycle.ACTIVE:
                    d.write(cmd)  # type: ignore[arg-type]
                    self._wrote(role, cmd)
            except Exception as exc:
                self.warnings.append(f"{role} release failed: {exc}")
            try:
                d.deactivate()
            except Exception as exc:
                self.warnings.append(f"{role} deactivate failed: {exc}")
        self._active = False

    def _wrote(self, role: str, cmd: BaseModel) -> None:
        self.outbox.emit(_COMMAND_TOPICS[role], cmd)
        if self.on_actuator_write is not None:
            self.on_actuator_write(role, cmd)

    def _read(self, role: str, t_s: float, errors: dict[str, str], d: Any) -> Any:
        """The new reading of driver ``d`` in ``role`` (None: none, or an error kept in ``errors``)."""
        if d is None or getattr(d, "lifecycle", None) == _FAULT:
            return None
        try:
            return d.read(t_s)
        except Exception as exc:  # a driver bug is a driver failure
            errors[role] = _read_error(exc)
        return None

    def _io_plan(self) -> tuple[tuple[tuple[str, str, Any], ...], tuple[tuple[str, str, Any], ...]]:
        """(the control cycle's sensors, the actuators) as (role, topic, driver) of each role the
        drivers have, in ``_CONTROL_READS`` / ``_COMMAND_TOPICS`` order; made once per driver set
        (``_apply_config`` swaps the whole set), not looked up by name every cycle."""
        drivers = self.drivers
        if drivers is not self._io_plan_of:
            reads = tuple(
                (role, topic, d) for role, topic in _CONTROL_READS if (d := getattr(drivers, role)) is not None
            )
            writes = tuple(
                (role, topic, d) for role, topic in _COMMAND_TOPICS.items() if (d := getattr(drivers, role)) is not None
            )
            self._io_plan_cache = (reads, writes)
            self._io_plan_of = drivers
        return self._io_plan_cache

    # ---------------------------------------------------------------- requests
    def _handle(self, t_s: float, req: Request) -> None:
        sup = self.supervisor
        try:
            if req.kind == "start":
                self._start(t_s, req.args.get("speed_m_s"), req.args.get("trajectory"))
            elif req.kind == "stop":
                sup.stop(t_s, req.args.get("reason", "operator stop"), req.args.get("source", "operator"))
            elif req.kind == "reset":
                self._recover_drivers()
                sup.reset(t_s, req.args.get("source", "operator"), self._faulted())
                self.command = OperatorCommand(t_s=t_s)
            elif req.kind == "drive":
                cmd = req.args["command"]
                assert isinstance(cmd, OperatorCommand)
                if sup.state == S.RUNNING:
                    self.command = cmd.model_copy(update={"t_s": t_s})
                    self.outbox.emit("/operator", self.command)
            elif req.kind == "operator":
                sup.set_operator(t_s, req.args.get("holder"))
                self._heartbeat_seen = None
            elif req.kind == "config":
                self._apply_config(t_s, req.args["config"])
            elif req.kind == "calibrate":
                self._start_calibration(t_s, float(req.args["duration_s"]))
            elif req.kind == "stand_up":
                self._stand_up(t_s, req.args.get("source", "operator"))
            elif req.kind == "catch":
                self._catch(t_s, req.args.get("source", "operator"))
            elif req.kind == "shutdown":
                self.request_stop()
            elif req.kind == "status":
                pass
            elif req.kind == "start_problems":
                # The pre-start checklist (GET /api/run/checks): what start would refuse now.
                v = self.config.trajectory.reference_speed_m_s
                req.ok(sup.start_problems(t_s, v, self._faulted()))
                return
            else:
                raise Refused(f"unknown request {req.kind!r}")
        except Refused as exc:
            req.refuse(exc.reason)
            return
        req.ok(sup.status(t_s))

    def _stand_up(self, t_s: float, source: str) -> None:
        """Simulation only: put the vehicle back upright at rest, as a person would pick it up."""
        world = self.drivers.extra.get("world")
        stand_up = getattr(world, "stand_up", None)
        if not callable(stand_up):
            raise Refused("only a simulated vehicle can be stood up from the console")
        state = self.supervisor.state
        if state in (S.RUNNING, S.STOPPING, S.CALIBRATING):
            raise Refused(f"the vehicle is {state.value}: stand it up only when it is not moving")
        stand_up()
        self.supervisor.note(t_s, "simulated vehicle stood up at rest", source)

    def _catch(self, t_s: float, source: str) -> None:
        """The operator caught the vehicle in a stop (``Supervisor.catch``); a simulated one is held upright."""
        self.supervisor.catch(t_s, source)
        catch = getattr(self.drivers.extra.get("world"), "catch", None)
        if callable(catch):
            catch()

    def _start(self, t_s: float, speed: float | None, trajectory: str | None) -> None:
        cfg = self.config
        if trajectory is not None and trajectory not in ("config", cfg.trajectory.shape.kind):
            raise Refused(f"unknown trajectory {trajectory!r}: the config has {cfg.trajectory.shape.kind!r}")
        v = cfg.trajectory.reference_speed_m_s if speed is None else float(speed)
        problems = self.supervisor.start_problems(t_s, v, self._faulted())
        if problems:
            raise Refused("; ".join(problems))
        try:
            self._activate()
        except DriverError as exc:
            self._cut(t_s)
            self.supervisor.trip(t_s, _fault(f"{exc.role} activate failed: {exc.message}", f"driver:{exc.role}"))
            raise Refused(f"{exc.role} could not be activated: {exc.message}") from None
        self.pipeline.reset()
        self.command = OperatorCommand(t_s=t_s, speed_m_s=v, follow_trajectory=trajectory is not None)
        self.outbox.emit("/operator", self.command)
        self.supervisor.start(t_s, v)

    def _recover_drivers(self) -> None:
        for role in self._faulted():
            d = getattr(self.drivers, role)
            try:
                d.close()
                d.open()
            except Exception as exc:
                self.warnings.append(f"{role} reopen failed: {exc}")

    def _moving(self) -> bool:
        return self.supervisor.actuators_wanted or self._active

    def _apply_config(self, t_s: float, config: ScooterdeckConfig) -> None:
        """Take a new config into use, or refuse it (``Refused`` naming why) with nothing changed.

        Everything the new config needs (the pipeline, and the drivers when a hardware
        section changed) is built before anything is swapped; only then are the old drivers
        closed and the new ones opened. If the new ones fail to open, the old ones are opened
        again and the old config keeps running.
        """
        problems = console_problems(config)
        if problems:
            raise Refused("; ".join(problems))
        if self._moving():
            changed = non_live_changes(self.config, config)
            if changed:
                raise Refused("only live-tunable fields may change while moving: " + ", ".join(changed[:10]))
            try:
                self.pipeline.apply_config(config)
            except ValueError as exc:
                raise Refused(f"the pipeline cannot take this config while moving: {exc}") from None
            self.config = config
            self.supervisor.config = config
            return
        if self.supervisor.state == S.CALIBRATING:
            raise Refused("calibration in progress")
        old = self.config
        hardware_changed = any(getattr(old, s) != getattr(config, s) for s in _HARDWARE_SECTIONS)
        # 1. build (no I/O yet): a failure here changes nothing
        new_pipeline: Pipeline | None = None
        if self.pipeline_factory is not None:
            try:
                new_pipeline = self.pipeline_factory(config)
            except Exception as exc:
                raise Refused(f"the controller cannot be built from this config: {_describe(exc)}") from None
        new_drivers: DriverSet | None = None
        if hardware_changed and self.driver_factory is not None:
            try:
                new_drivers = self.driver_factory(config)
            except Exception as exc:
                raise Refused(f"the drivers cannot be built from this config: {_describe(exc)}") from None
        if new_pipeline is None:
            try:
                self.pipeline.apply_config(config)
            except ValueError as exc:
                raise Refused(f"the controller cannot take these values: {exc}") from None
        # 2. swap the drivers: the old ones free their devices, the new ones open
        if new_drivers is not None:
            old_drivers = self.drivers
            self.close_drivers()
            try:
                self._open_set(new_drivers)
            except Exception as exc:
                reason = f"the drivers failed to open with the new config: {_describe(exc)}"
                try:
                    self._open_set(old_drivers)
                except Exception as again:
                    self.supervisor.trip(t_s, _fault(
                        f"{reason}; and the previous drivers failed to reopen: {_describe(again)}", "config"))
                    raise Refused(f"{reason}; the previous drivers failed to reopen (FAULT)") from None
                raise Refused(f"{reason}; the previous config keeps running") from None
            self.drivers = new_drivers
        if new_pipeline is not None:
            self.pipeline = new_pipeline
        self.config = config
        self.supervisor.roles = tuple(self._roles(self.drivers))
        self.supervisor.config_changed(t_s, config)

    def _start_calibration(self, t_s: float, duration_s: float) -> None:
        if not (0.5 <= duration_s <= 600.0):
            raise Refused(f"duration_s {duration_s:g} outside 0.5..600 s")
        if self.drivers.imu is None:
            raise Refused("no IMU")
        self.supervisor.begin_calibration(t_s)
        self.calibration = GyroCalibration(self.config, duration_s, t_s)
        self._set_calibration(CalibrationStatus(t_s=t_s, state="running", progress=0.0))

    def _set_calibration(self, status: CalibrationStatus) -> None:
        self.calibration_status = status
        self.outbox.emit("/calibration", status)

    def _calibration_cycle(self, t_s: float) -> None:
        job = self.calibration
        if job is None:
            return
        sup = self.supervisor
        if sup.state != S.CALIBRATING:
            self.calibration = None
            self._set_calibration(CalibrationStatus(
                t_s=t_s, state="rejected", progress=job.progress(t_s), reason=f"interrupted: {sup.reason}"))
            return
        steer = sup.readings.steering
        drive = sup.readings.drive
        wheels = sup.readings.wheels
        speed = drive.wheel_speed_rad_s if drive is not None else None
        if wheels is not None:
            speed = max(abs(wheels.left_speed_rad_s), abs(wheels.right_speed_rad_s))
        job.add_motion(steer.angle_rad if steer is not None else None, speed)
        if job.done(t_s) or job.problem is not None:
            result = job.finish()
            self.calibration = None
            if isinstance(result, str):
                self._set_calibration(CalibrationStatus(t_s=t_s, state="rejected", progress=job.progress(t_s),
                                                        reason=result))
                sup.end_calibration(t_s, f"rejected: {result}")
            else:
                self._set_calibration(CalibrationStatus(t_s=t_s, state="done", progress=1.0, result=result))
                sup.end_calibration(t_s, "done")
        elif self.cycle % 10 == 0:
            self._set_calibration(CalibrationStatus(t_s=t_s, state="running", progress=job.progress(t_s)))

    # ---------------------------------------------------------------- tasks
    def _imu_task(self, t_s: float) -> None:
        d = self.drivers.imu
        if d is None or getattr(d, "lifecycle", None) == _FAULT:
            return  # nothing read: nothing to check (``check_readings`` of no reading changes nothing)
        try:
            sample = d.read(t_s)
        except Exception as exc:  # a driver bug is a driver failure
            self.supervisor.check_readings(t_s, _NO_READINGS, {"imu": _read_error(exc)})
            return
        if sample is None:
            return
        valid = self.supervisor.check_readings(t_s, {"imu": sample}, _NO_ERRORS)
        self.outbox.emit("/imu", sample)
        good = valid.get("imu")
        if isinstance(good, ImuSample):
            self._imu_new = good
            if self.calibration is not None:
                self.calibration.add_imu(good)

    def _gnss_task(self, t_s: float) -> None:
        if self.drivers.gnss is None:
            return
        errors: dict[str, str] = {}
        fix = self._read("gnss", t_s, errors, self.drivers.gnss)
        valid = self.supervisor.check_readings(t_s, {"gnss": fix}, errors)
        if fix is not None:
            self.outbox.emit("/gnss", fix)
        if valid.get("gnss") is not None:
            self._gnss_new = valid["gnss"]

    def _control_task(self, t_s: float, due_s: float, period_s: float) -> None:
        sup = self.supervisor
        lateness = t_s - due_s
        # 1. an e-stop from any thread wins before anything is computed
        sup.service_estop(t_s)
        # 2. the other sensors: each new reading published as it comes, then all checked
        reads, writes = self._io_plan()
        raw: dict[str, Any] = {}  # role -> new reading (roles with none are left out)
        errors: dict[str, str] | None = None  # made only when a driver fails
        emit = self.outbox.emit
        for role, topic, d in reads:
            if getattr(d, "lifecycle", None) == _FAULT:
                continue
            try:
                reading = d.read(t_s)
            except Exception as exc:  # a driver bug is a driver failure
                if errors is None:
                    errors = {}
                errors[role] = _read_error(exc)
                continue
            if reading is not None:
                raw[role] = reading
                emit(topic, reading)
        valid = sup.check_readings(t_s, raw, _NO_ERRORS if errors is None else errors)
        drive_raw = raw.get("drive")
        if isinstance(drive_raw, DriveReading):  # battery and temperature limits (seam 3)
            self._drive_health_src = drive_raw
            sup.check_drive_limits(t_s, drive_raw)
        # 3. requests (start checks see this cycle's readings) and the operator link
        link = self.link
        hb = link.heartbeat_t_s()
        if hb is not None and hb != self._heartbeat_seen:
            self._heartbeat_seen = hb
            sup.heartbeat(hb)
        for req in link.requests():
            self._handle(t_s, req)
        if not (self._host_lost or link.host_alive()):
            self._check_host(t_s)
        sup.check_cycle(t_s, self.consecutive_overruns)
        missed_before = self._missed_before
        if missed_before:  # (none skipped: nothing for the monitor to judge)
            sup.check_deadlines(t_s, missed_before)
        # 4. estimator + controller
        # (t_s, imu, gnss, steering, drive, wheels): a named tuple made every cycle, by ``tuple.__new__``
        # as its own ``__new__`` does, without that Python-level call
        get = valid.get
        frame: SensorFrame = _tuple_new(
            SensorFrame, (t_s, self._imu_new, self._gnss_new, get("steering"), get("drive"), get("wheels"))
        )
        self._imu_new = None
        self._gnss_new = None
        last = self._last_control_t
        dt = period_s if last is None else max(1e-6, t_s - last)
        self._last_control_t = t_s
        mode = sup.mode
        command = self.command if mode == "run" else trusted(OperatorCommand, t_s=float(t_s))  # nothing commanded
        output: PipelineOutput | None = None
        try:
            output = self.pipeline.step(frame, command, mode, dt)
        except Exception as exc:
            sup.check_output(t_s, None, f"{type(exc).__name__}: {exc}")
        else:
            sup.check_output(t_s, output)
        # 5. actuators: commands only while the supervisor wants them, else cut once
        # (``wanted`` asked again after whatever may have tripped: a failed activation, a write)
        wanted = sup.actuators_wanted
        if output is not None and wanted:
            if not self._active:
                try:
                    self._activate()
                except DriverError as exc:
                    sup.trip(t_s, _fault(f"{exc.role} activate failed: {exc.message}", f"driver:{exc.role}"))
                    wanted = sup.actuators_wanted
            if self._active and wanted:
                self._write(t_s, output, writes)
                wanted = sup.actuators_wanted
        if self._active and not wanted:
            self._cut(t_s)
        # 6. publish what was computed (``emit`` read again, as each publish read it: a view taken since)
        emit = self.outbox.emit
        if output is not None:
            emit("/estimate", output.estimate)
            emit("/controller", output.internals)
        truth = self.drivers.truth
        if truth is not None:
            try:
                emit("/sim/truth", truth.truth(t_s))
            except Exception as exc:
                self.warnings.append(f"truth failed: {exc}")
        if self.calibration is not None:
            self._calibration_cycle(t_s)
        # 7. timing of this cycle
        compute = self.clock.now() - t_s
        overrun = lateness + compute > period_s
        if overrun:
            self.overruns += 1
            self._win_overruns += 1
            self.consecutive_overruns += 1
        else:
            self.consecutive_overruns = 0
        self.cycle += 1
        self.lateness.append(lateness)
        self.compute.append(compute)
        self._win_lateness.append(lateness)
        self._win_compute.append(compute)
        emit(
            "/loop/cycle",
            # the loop's own numbers: built without validation (core.messages.trusted)
            trusted(LoopCycle, t_s=float(t_s), cycle=self.cycle, lateness_s=float(lateness),
                    compute_s=float(compute), overrun=bool(overrun), missed=missed_before),
        )
        self._missed_before = 0
        self.outbox.end_cycle()

    def _write(self, t_s: float, output: PipelineOutput, writes: tuple[tuple[str, str, Any], ...]) -> None:
        """Each actuator's command of ``output`` (``writes``: ``_io_plan``'s), published once written;
        the first driver error trips the supervisor and writes nothing more."""
        emit = self.outbox.emit
        on_write = self.on_actuator_write
        for role, topic, d in writes:
            cmd = getattr(output, role)
            if cmd is None:
                continue
            try:
                d.write(cmd)
            except Exception as exc:
                text = exc.message if isinstance(exc, DriverError) else f"{type(exc).__name__}: {exc}"
                self.supervisor.trip(t_s, _fault(f"{role} driver error: {text}", f"driver:{role}"))
                return
            emit(topic, cmd)  # as ``_wrote``
            if on_write is not None:
                on_write(role, cmd)

    def _telemetry_task(self, t_s: float) -> None:
        lat = sorted(self._win_lateness)
        comp = sorted(self._win_compute)
        self.outbox.emit(
            "/loop",
            # the loop's own numbers: built without validation (core.messages.trusted)
            trusted(
                LoopStats,
                t_s=float(t_s),
                cycles=len(lat),
                period_s=float(self.config.tasks.control_period_s),
                lateness_p50_s=percentile(lat, 50),
                lateness_p99_s=percentile(lat, 99),
                lateness_max_s=float(lat[-1]) if lat else 0.0,
                compute_p99_s=percentile(comp, 99),
                overruns=int(self._win_overruns),
                consecutive_overruns=int(self.consecutive_overruns),
            ),
        )
        self._win_lateness.clear()
        self._win_compute.clear()
        self._win_overruns = 0
        self.outbox.emit("/supervisor/state", self.supervisor.status(t_s))
        drive = self._drive_health_src
        if drive is not None and drive.t_s != self._drive_health_t:
            self._drive_health_t = drive.t_s
            health = drive_health(drive)
            if health is not None:
                self.outbox.emit("/drive/health", health)
        states = self._driver_states()
        if states != self._last_drivers or t_s - self._last_drivers_t >= 1.0:
            self._last_drivers = states
            self._last_drivers_t = t_s
            self.outbox.emit("/runtime/drivers", DriverStates(t_s=t_s, drivers=states))
        dropped = int(getattr(self.outbox, "dropped_frames", 0))
        if dropped > self._dropped_noted and t_s - self._dropped_noted_t >= 1.0:
            self.supervisor.note(
                t_s, f"the host fell behind: {dropped} telemetry frames dropped so far (the recording has gaps)",
                "runtime",
            )
            self._dropped_noted, self._dropped_noted_t = dropped, t_s
        self._check_host(t_s)
        self.outbox.end_cycle()

    # ---------------------------------------------------------------- running
    @property
    def stop_requested(self) -> bool:
        """True once ``request_stop()`` (or a ``shutdown`` request) asked the loop to end."""
        return self._stop_requested

    def _check_host(self, t_s: float) -> None:
        """The host went away (pipe EOF, re-parented, parent-death signal): cut now and leave.

        No controlled stop here: nobody is left to watch it, reset it or stop it if it does
        not end, so the drive power is cut in this cycle and the loop exits.
        """
        if self._host_lost or self.link.host_alive():
            return
        self._host_lost = True
        self.supervisor.trip(t_s, Trip(S.ESTOP, 0, "runtime host process lost: drive power cut", "runtime"))
        if self._active:
            self._cut(t_s)
        self._stop_requested = True
        self._exit_deadline = t_s

    def request_stop(self) -> None:
        """Leave the loop: after a category 1 stop to standstill if the vehicle is moving."""
        if not self._stop_requested:
            self._stop_requested = True
            self._exit_deadline = self.clock.now() + self.supervisor._stop_timeout(
                self.config.safety.estop_decel_m_s2
            )

    def boot(self) -> None:
        """Announce the drivers and the initial state (drivers must be open)."""
        t = self.clock.now()
        self.supervisor.boot(t)
        self.outbox.emit("/runtime/drivers", DriverStates(t_s=t, drivers=self._driver_states()))
        self.outbox.end_cycle()

    # ---------------------------------------------------------------- the step and its pacing
    def schedule(self, t0_s: float) -> None:
        """Set every task's first deadline: IMU, GNSS and control at ``t0_s``, telemetry a period later."""
        tasks = self.config.tasks
        self._due = {"imu": t0_s, "gnss": t0_s, "control": t0_s, "telemetry": t0_s + tasks.telemetry_period_s}

    def next_due_s(self) -> float:
        """The earliest deadline of any task (loop-clock seconds)."""
        return min(self._due.values())

    def step(self, now: float) -> None:
        """One wake-up of the loop at ``now``: the one implementation of the cycle.

        Every task due at ``now`` runs, in this order: the IMU (read, check, publish), the
        GNSS (read, check, publish), the control cycle (e-stop latch, other sensors and
        their checks, requests, monitors, estimator + controller, output checks, actuator
        writes, publish) and telemetry. A task that raises leaves the actuators released
        and the supervisor in FAULT. Each task's deadline then advances by its period;
        deadlines that passed while computing are skipped and counted (``missed``).
        ``run()`` paces this in real time; ``core.runtime.offline`` calls it on a
        ``SteppedClock`` as fast as the CPU allows. Call ``schedule()`` first.
        """
        config = self.config
        if config is not self._plan_config:  # (a config applied in the control task takes effect next step)
            self._plan_config = config
            tasks = config.tasks
            self._plan = (
                ("imu", tasks.imu_period_s),
                ("gnss", tasks.gnss_period_s),
                ("control", tasks.control_period_s),
                ("telemetry", tasks.telemetry_period_s),
            )
        due = self._due
        clock = self.clock
        due_by = now + DUE_EPS_S
        for name, period in self._plan:
            due_s = due[name]
            if due_s > due_by:
                continue
            try:
                if name == "control":
                    self._control_task(now, due_s, period)
                elif name == "imu":
                    self._imu_task(now)
                elif name == "gnss":
                    self._gnss_task(now)
                else:
                    self._telemetry_task(now)
            except Exception as exc:  # never let a bug leave the actuators as they were
                tb = traceback.format_exc(limit=3)
                self.supervisor.trip(now, _fault(f"runtime error in {name} task: {exc}", "runtime"))
                self.warnings.append(tb)
                if self._active:
                    self._cut(now)
            next_due = due_s + period
            after = clock.now()
            if next_due <= after:
                skipped = math.floor((after - next_due) / period) + 1
                if name == "control":
                    self.missed += skipped
                    self._missed_before += skipped
                next_due += skipped * period
            due[name] = next_due

    def finish(self, t_s: float) -> None:
        """The end of a run of the loop: release any active actuator, publish the final state."""
        if self._active:
            self._cut(t_s)
        self.outbox.emit("/supervisor/state", self.supervisor.status(t_s))
        self.outbox.end_cycle()

    def run(self, should_stop: Callable[[], bool] | None = None, duration_s: float | None = None) -> LoopSummary:
        """Pace ``step()`` in real time until ``request_stop()``, ``should_stop()`` or ``duration_s``.

        Sleeps to the earliest absolute deadline, then runs ``step()``. On the way out a
        moving vehicle is brought to standstill (category 1 stop) before the actuators are
        released; the drivers stay open (``close_drivers()`` closes them).
        """
        clock = self.clock
        self._stop_requested = False
        self._exit_deadline = math.inf
        start = clock.now()
        end = math.inf if duration_s is None else start + duration_s
        self.schedule(start)
        wait = cycle_waiter(clock, self.link)
        while True:
            if not self._stop_requested and ((should_stop is not None and should_stop()) or clock.now() >= end):
                self.request_stop()
            if self._stop_requested:
                sup = self.supervisor
                if sup.actuators_wanted and sup.state not in (S.ESTOP, S.FAULT):
                    sup.estop("runtime shutting down", "runtime")
                if not sup.actuators_wanted and not self._active:
                    break
                if clock.now() > self._exit_deadline:
                    self._cut(clock.now())
                    break
            woken = wait(self.next_due_s())
            now = clock.now()
            if woken and self.link.latch.pending():
                self._due["control"] = min(self._due["control"], now)  # act on the e-stop now, not next period
            self.step(now)
        self.finish(clock.now())
        return self.summary(clock.now() - start)

    def summary(self, duration_s: float) -> LoopSummary:
        lat = sorted(self.lateness)
        comp = sorted(self.compute)
        return LoopSummary(
            cycles=self.cycle,
            duration_s=duration_s,
            period_s=self.config.tasks.control_period_s,
            lateness_p50_s=percentile(lat, 50),
            lateness_p99_s=percentile(lat, 99),
            lateness_max_s=lat[-1] if lat else 0.0,
            compute_p50_s=percentile(comp, 50),
            compute_p99_s=percentile(comp, 99),
            compute_max_s=comp[-1] if comp else 0.0,
            overruns=self.overruns,
            missed_deadlines=self.missed,
            final_state=str(self.supervisor.state),
            final_reason=self.supervisor.reason,
            dropped_frames=int(getattr(self.outbox, "dropped_frames", 0)),
        )


def _describe(exc: BaseException) -> str:
    if isinstance(exc, DriverError):
        return f"{exc.role}: {exc.message}"
    return f"{type(exc).__name__}: {exc}"


def _start_world_now(drivers: DriverSet, t_s: float) -> None:
    """A simulated world built while the loop runs starts at the loop's time (``SimWorld.start_at``).

    Otherwise its first read steps the physics from 0 to now in one go: seconds of blocked
    loop after a config change (the spurious "imu stale" after accepting a calibration).
    """
    world = drivers.extra.get("world")
    start_at = getattr(world, "start_at", None)
    if callable(start_at) and getattr(world, "steps", None) == 0 and t_s > 0:
        start_at(t_s)


def _fault(reason: str, source: str) -> Trip:
    return Trip(S.FAULT, 0, reason, source)

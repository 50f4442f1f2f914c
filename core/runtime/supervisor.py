"""The safety supervisor: the one state machine that owns motion, its start checks and monitors.

States (``core.messages.SupervisorState``)::

    IDLE -> CALIBRATING -> IDLE/READY        gyro calibration (from IDLE or READY only)
    IDLE -> READY                            a config with a gyro calibration is in use
    READY -> RUNNING                         start_run, after every start check passed
    RUNNING -> STOPPING -> READY             controlled stop (category 2) to standstill
    any -> ESTOP (latched)                   e-stop (category 1) or a motion monitor
    any -> FAULT (latched)                   a failure that leaves no trustworthy estimate
                                             or actuator (category 0)
    ESTOP/FAULT -> READY (or IDLE)           reset: never restarts motion

Stop categories (IEC 60204-1), and what they mean for a balancing vehicle:

- **2, controlled stop** (``stop_run``, operator released control, GNSS lost while
  following a path): the pipeline runs in ``stop`` mode, balancing while it brakes at
  ``safety.stop_decel_m_s2``; drives stay powered until standstill, then READY.
- **1, e-stop** (``estop()``, hardware e-stop input, operator heartbeat lost, steering
  stop limit, loop overruns): latched. The pipeline runs in ``estop`` mode, balancing
  while it brakes at ``safety.estop_decel_m_s2``; at standstill every actuator is
  released and the drivers deactivated (drive power cut).
- **0, cut now** (stale or implausible IMU/steering/drive/wheel readings, NaN or inf in
  the estimate or a command, a driver error of a sensor or actuator, the estimator or
  controller raising, roll or pitch beyond its limit, a category 1 stop that does not
  reach standstill in time): every actuator is released in the same cycle.

"Controlled" for the e-scooter: it balances by steering, which only works above its
minimum stable speed v_min = sqrt(b g / k2) (thesis eq. (12): about 1.7 m/s for the
scooter at k2 = 3). A category 1 or 2 stop keeps the balancing controller steering while
it brakes, so the scooter stays upright down to about v_min; below v_min no steering
law can hold it up, and the stop is controlled only in the sense that steering stays
commanded and the drive brakes at the configured rate until standstill, when every
actuator is released. Below v_min the vehicle must be caught by its stand, support
wheels or the operator: the software does not claim to keep it upright there. The
segway balances at any speed, so for it "controlled" means balanced to standstill.

Stop with catch (lean-steer, category 2 only): the pipeline brakes only to
``safety.catch_speed_m_s`` (just above v_min) and holds it, still balancing; once it
reports ``at_catch_speed`` the supervisor raises ``awaiting_catch`` ("catch the scooter",
in ``SupervisorStatus``) and the stop waits, without the stop timeout, for the operator.
``catch()`` (the operator has caught it: ``POST /api/run/catch``) switches the pipeline to
``catch``: drive released, bar steered back to centre; centred, the stop is complete
(READY) and every actuator released. An e-stop or any monitor still wins at every point.

Threads: ``estop()`` may be called from any thread at any time. It never takes a lock:
it appends to a ``deque`` and sets a flag (``EstopLatch``), and the loop acts on it at the
start of its next cycle, before it computes commands. Every other method runs in the
loop's thread only, so the state machine needs no locks.
"""

from __future__ import annotations

import math
import operator
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

from core.config import ScooterdeckConfig
from core.control.pipeline import PipelineMode, PipelineOutput
from core.drivers.vesc_codec import fault_name
from core.messages import (
    DriveCommand,
    DriveReading,
    EstopReading,
    GnssFix,
    ImuSample,
    LeanSteerEstimate,
    SegwayEstimate,
    SteeringCommand,
    SteeringReading,
    StopCategory,
    SupervisorEvent,
    SupervisorState,
    SupervisorStatus,
    WheelsCommand,
    WheelsReading,
    trusted,
)
from core.runtime.api import Refused

S = SupervisorState
# The states as module constants, read by the checks of every cycle: ``S.RUNNING`` goes through
# the enum class's ``__getattr__`` on Python 3.11 (about 0.15 us), a module constant is a global.
_IDLE, _CALIBRATING, _READY, _RUNNING = S.IDLE, S.CALIBRATING, S.READY, S.RUNNING
_STOPPING, _ESTOP, _FAULT = S.STOPPING, S.ESTOP, S.FAULT
_MOVING_STATES = (_RUNNING, _STOPPING)
_BRAKING_STATES = (_STOPPING, _ESTOP)  # a stop in one of these may still be braking

# Plausibility limits of the readings (beyond any device's full scale: a value outside is
# a broken device or link, not motion). LSM9DS1 full scales: 2000 dps = 34.9 rad/s, 16 g.
MAX_GYRO_RAD_S = 40.0
MAX_ACCEL_M_S2 = 16 * 9.81 * 1.05
MAX_STEER_READING_RAD = math.pi
MAX_WHEEL_SPEED_FACTOR = 2.0  # times motors.drive.max_wheel_speed_rad_s
MAX_SEGWAY_WHEEL_SPEED_RAD_S = 500.0
MAX_INPUT_VOLTAGE_V = 150.0
# Slack for a category 1/2 stop to reach standstill beyond v_max / deceleration (s).
STOP_TIMEOUT_SLACK_S = 3.0
# Drive health (battery and temperature limits from motors.drive): how long the input
# voltage must stay below the cut-off end before it stops a run (a current surge sags the
# battery for a moment; the VESC filters its voltage too), and how far a figure must come
# back before its warning may be given again.
BATTERY_STOP_PERSIST_S = 0.5
BATTERY_HYSTERESIS_V = 0.5
TEMP_HYSTERESIS_C = 2.0

_STOPPED_STATES = (_STOPPING, _ESTOP, _FAULT)

SENSOR_ROLES = ("imu", "gnss", "steering", "drive", "wheels")
ACTUATOR_ROLES = ("steering", "drive", "wheels")


class EstopLatch(Protocol):
    """Where ``estop()`` leaves its request: lock-free, any thread, any process."""

    def request(self, reason: str, source: str) -> None: ...
    def pending(self) -> bool: ...
    def drain(self) -> list[tuple[str, str]]: ...


class LocalEstopLatch:
    """The in-process latch: a deque append and a flag write, each atomic in CPython."""

    def __init__(self) -> None:
        self._requests: deque[tuple[str, str]] = deque(maxlen=64)
        self._flag = False
        self.last_request_mono: float = 0.0

    def request(self, reason: str, source: str) -> None:
        self.last_request_mono = time.perf_counter()
        self._requests.append((reason, source))
        self._flag = True  # after the append: a drain that sees the flag finds the request

    def pending(self) -> bool:
        return self._flag

    def drain(self) -> list[tuple[str, str]]:
        self._flag = False  # before the pops: a request racing in sets it again
        out: list[tuple[str, str]] = []
        while self._requests:
            try:
                out.append(self._requests.popleft())
            except IndexError:
                break
        return out


@dataclass(frozen=True)
class Trip:
    """A monitor's verdict: go to ``state`` with ``category`` because of ``reason``."""

    state: SupervisorState
    category: StopCategory
    reason: str
    source: str


@dataclass
class Readings:
    """The newest valid reading of each sensor role and when it came (loop time, s)."""

    imu: ImuSample | None = None
    gnss: GnssFix | None = None
    steering: SteeringReading | None = None
    drive: DriveReading | None = None
    wheels: WheelsReading | None = None
    estop: EstopReading | None = None
    seen_t_s: dict[str, float] = field(default_factory=dict)


def _finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


_isfinite = math.isfinite


_DriveLimits = tuple[
    float | None, float | None, tuple[tuple[str, str, str, float | None, float | None], ...], float,
    tuple[tuple[str, float], ...],
]
"""``Supervisor._drive_limits``: battery cut-off start and end (V), the temperatures' limits, the quiet band."""


_FLOAT_FIELDS: dict[type, Callable[[dict[str, Any]], tuple[float, ...]]] = {}
"""Per estimate type: the values of its float fields from its ``__dict__``, as one tuple."""


def _float_fields(cls: type[LeanSteerEstimate | SegwayEstimate]) -> Callable[[dict[str, Any]], tuple[float, ...]]:
    names = tuple(n for n, f in cls.model_fields.items() if f.annotation is float)
    getter: Callable[[dict[str, Any]], tuple[float, ...]] = (
        operator.itemgetter(*names) if len(names) > 1 else lambda d: tuple(d[n] for n in names)
    )
    _FLOAT_FIELDS[cls] = getter
    return getter


def _estimate_finite(est: LeanSteerEstimate | SegwayEstimate) -> bool:
    """Every float field and every covariance entry of an estimate finite.

    Reads the fields where the model keeps them (its ``__dict__``) instead of
    ``model_dump()``, the float fields' names found once per estimate type: the same
    values, without building a dict or testing each value's type every cycle.
    """
    getter = _FLOAT_FIELDS.get(type(est)) or _float_fields(type(est))
    values, cov = getter(est.__dict__), est.covariance_diag
    # A finite sum has only finite terms (NaN and inf carry into a sum); only a sum that is
    # not finite, which finite values may also give by overflowing, needs each value tested.
    if _isfinite(sum(values)) and _isfinite(sum(cov)):
        return True
    return all(map(_isfinite, values)) and all(map(_isfinite, cov))


class Supervisor:
    """Owns the state, decides the pipeline mode, runs start checks and monitors.

    The loop calls, each control cycle and in this order: ``service_estop``, the request
    handlers (``start``, ``stop``, ``reset``, calibration), ``check_readings`` with what
    the drivers returned (also from the IMU and GNSS tasks), ``check_cycle`` (staleness,
    steering stop limit, loop overruns, operator link), then ``check_output`` with what
    the pipeline computed.
    """

    def __init__(
        self,
        config: ScooterdeckConfig,
        *,
        require_operator: bool = False,
        latch: EstopLatch | None = None,
        emit: Callable[[SupervisorEvent], None] | None = None,
        warn: Callable[[str], None] | None = None,
        roles: Sequence[str] | None = None,
        t0_s: float = 0.0,
    ) -> None:
        self.config = config
        self.require_operator = require_operator
        self.latch: EstopLatch = latch if latch is not None else LocalEstopLatch()
        self._emit = emit or (lambda e: None)
        self._warn = warn or (lambda m: None)
        self.roles = tuple(roles) if roles is not None else self._configured_roles(config)
        self._staleness_cache: tuple[object, tuple[str, ...], tuple[tuple[str, float], ...]] | None = None
        self._wheel_limit_of: object = None  # the config ``_wheel_limit`` was found in
        self._drive_limits_of: object = None  # the config ``_drive_limits_cache`` was found in
        self._drive_limits_cache: _DriveLimits | None = None
        self._wheel_limit = math.inf
        self._cycle_limits_of: object = None  # the config ``_cycle_limits_cache`` was found in
        self._cycle_limits_cache: tuple[float, float, float, int, float] = (0.0, 0.0, 0.0, 0, 0.0)
        self.state = _IDLE
        self.reason = "starting"
        self.stop_category: StopCategory | None = None
        self.since_t_s = t0_s
        self.history: deque[SupervisorEvent] = deque(maxlen=1000)
        self.readings = Readings()
        self._t0 = t0_s
        self._braking = False  # a category 1/2 stop still bringing the vehicle to standstill
        self._stop_deadline_s = math.inf
        self._operator: str | None = None
        self._heartbeat_t_s: float | None = None
        self._hw_estop_pressed = False
        self._estop_request_t_s: float | None = None  # loop time of the newest drained e-stop request
        self._warned: set[str] = set()
        self._calibration_return: SupervisorState | None = None
        self._drive_warned: set[str] = set()  # drive health warnings given (battery, temperatures)
        self._battery_low_since: float | None = None
        self.last_estimate: LeanSteerEstimate | SegwayEstimate | None = None
        # the last stop's first cause and what followed (seam 4; see SupervisorStatus)
        self.first_cause: str | None = None
        self.first_cause_source: str | None = None
        self.chain: list[str] = []
        # stop with catch (perf): holding the catch speed / the operator has caught it
        self._awaiting_catch = False
        self._caught = False
        self._catch_wait_until_s = math.inf

    @staticmethod
    def _configured_roles(config: ScooterdeckConfig) -> tuple[str, ...]:
        d = config.drivers
        return tuple(r for r in ("imu", "gnss", "steering", "drive", "wheels", "estop") if getattr(d, r) is not None)

    # ------------------------------------------------------------------ any thread
    def estop(self, reason: str, source: str) -> None:
        """Latch an e-stop: lock-free; the loop acts on it before computing its next commands."""
        self.latch.request(reason, source)

    # ------------------------------------------------------------------ state queries
    @property
    def latched(self) -> bool:
        return self.state in (_ESTOP, _FAULT)

    @property
    def mode(self) -> PipelineMode:
        """What the pipeline does this cycle."""
        if self.state == _RUNNING:
            return "run"
        if self.state == _STOPPING and self._braking:
            return "catch" if self._caught else "stop"
        if self.state == _ESTOP and self._braking:
            return "estop"
        return "hold"

    @property
    def actuators_wanted(self) -> bool:
        """Should the actuator drivers be active (commands written) this cycle? (``mode`` is not "hold")"""
        state = self.state
        return state == _RUNNING or (self._braking and state in _BRAKING_STATES)

    def status(self, t_s: float) -> SupervisorStatus:
        # the supervisor's own values, of the fields' types: built without validation (``trusted``)
        return trusted(
            SupervisorStatus,
            t_s=float(t_s), state=self.state, reason=self.reason, stop_category=self.stop_category,
            first_cause=self.first_cause, first_cause_source=self.first_cause_source, chain=tuple(self.chain),
            awaiting_catch=self.awaiting_catch,
        )

    @property
    def stop_deadline_s(self) -> float:
        """When the stop in progress is cut (category 0) if it has not reached standstill (inf: none)."""
        return self._stop_deadline_s if self._braking else math.inf

    @property
    def awaiting_catch(self) -> bool:
        """A controlled stop holds the catch speed and waits for the operator to catch the vehicle."""
        return self.state == _STOPPING and self._awaiting_catch and not self._caught

    @property
    def operator(self) -> str | None:
        return self._operator

    # ------------------------------------------------------------------ transitions
    def _go(
        self,
        t_s: float,
        state: SupervisorState,
        reason: str,
        source: str,
        category: StopCategory | None = None,
    ) -> None:
        event = SupervisorEvent(
            t_s=t_s, previous=self.state, state=state, reason=reason, source=source, stop_category=category
        )
        if state in _STOPPED_STATES:
            self._note_cause(reason, source, first=self.state not in _STOPPED_STATES)
        self.state = state
        self.reason = reason
        self.stop_category = category
        self.since_t_s = t_s
        self._awaiting_catch = self._caught = False  # a catch belongs to the stop it was raised in
        self.history.append(event)
        self._emit(event)

    def note(self, t_s: float, reason: str, source: str) -> None:
        """Record an event that is not a transition (e.g. the recorder stopped)."""
        event = SupervisorEvent(
            t_s=t_s, previous=self.state, state=self.state, reason=reason, source=source,
            stop_category=self.stop_category,
        )
        self.history.append(event)
        self._emit(event)

    def _note_cause(self, reason: str, source: str, *, first: bool) -> None:
        """Keep the first cause of a stop and, after it, the chain of what followed."""
        if first:
            self.first_cause, self.first_cause_source, self.chain = reason, source, []
        elif reason != self.first_cause and (not self.chain or self.chain[-1] != reason) and len(self.chain) < 20:
            self.chain.append(reason)

    def _stop_timeout(self, decel: float) -> float:
        """How long a stop at ``decel`` (m/s^2) may take: the time to brake from the present speed
        (the estimate, at most ``safety.max_speed_m_s``) plus ``STOP_TIMEOUT_SLACK_S``. Past it the
        drive power is cut whatever the controller does (``check_cycle``)."""
        speed = self.config.safety.max_speed_m_s
        est = self.last_estimate
        if est is not None and math.isfinite(est.speed_m_s):
            speed = min(speed, abs(est.speed_m_s))
        return speed / decel + STOP_TIMEOUT_SLACK_S

    def trip(self, t_s: float, trip: Trip) -> bool:
        """Apply a monitor's verdict if it is more severe than the present state; True if applied."""
        if self.state == _FAULT:
            if trip.category == 0 or trip.state == _FAULT:
                self._note_cause(trip.reason, trip.source, first=False)
            return False
        moving = self.state in _MOVING_STATES or (self.state == _ESTOP and self._braking)
        if trip.state == _FAULT or trip.category == 0:
            state = _FAULT if trip.state == _FAULT else _ESTOP
            if self.state == _ESTOP and self.stop_category == 0 and state == _ESTOP:
                return False
            self._braking = False
            self._go(t_s, state, trip.reason, trip.source, 0)
            return True
        if trip.state == _ESTOP:
            if self.state == _ESTOP:
                self._note_cause(trip.reason, trip.source, first=False)
                return False  # latched already; a stop in progress goes on
            self._braking = moving
            self._stop_deadline_s = t_s + self._stop_timeout(self.config.safety.estop_decel_m_s2)
            self._go(t_s, _ESTOP, trip.reason, trip.source, 1)
            return True
        # a controlled stop only stops a run
        if self.state == _RUNNING:
            self._braking = True
            self._stop_deadline_s = t_s + self._stop_timeout(self.config.safety.stop_decel_m_s2)
            self._go(t_s, _STOPPING, trip.reason, trip.source, 2)
            return True
        return False

    def service_estop(self, t_s: float) -> bool:
        """Act on e-stop requests from any thread; True if one latched now."""
        if not self.latch.pending():
            return False
        requests = self.latch.drain()
        if not requests:
            return False
        self._estop_request_t_s = t_s
        was_latched = self.state == _ESTOP
        reason, source = requests[0]
        # Requests drained together latch once; their other reasons (e.g. the one a REST
        # e-stop reads from its body after it latched) go into the reason, not lost.
        others = list(dict.fromkeys(r for r, _ in requests[1:9] if r and r != reason))
        if others:
            reason = f"{reason or 'e-stop'} ({'; '.join(others)})"
        latched = self.trip(t_s, Trip(_ESTOP, 1, reason or "e-stop", source or "estop"))
        if was_latched:
            # Requests that come after the latch (another button, or the reason a REST e-stop
            # reads from its body after latching) are kept as notes: no operator's words lost.
            self.note(t_s, f"e-stop requested again: {reason or 'e-stop'}", source or "estop")
        return latched

    # ------------------------------------------------------------------ requests (loop thread)
    def config_changed(self, t_s: float, config: ScooterdeckConfig) -> None:
        """A new config is in use; IDLE becomes READY once a gyro calibration is present."""
        self.config = config
        if self.state == _IDLE and config.calibration.gyro_present:
            self._go(t_s, _READY, "gyro calibration present", "config")
        elif self.state == _READY and not config.calibration.gyro_present:
            self._go(t_s, _IDLE, "gyro calibration missing", "config")

    def boot(self, t_s: float) -> None:
        """Called once the drivers are open: IDLE, or READY with a calibration."""
        self.since_t_s = t_s
        self._t0 = t_s
        self.reason = "drivers open"
        if self.config.calibration.gyro_present:
            self._go(t_s, _READY, "drivers open, gyro calibration present", "runtime")
        else:
            self._go(t_s, _IDLE, "drivers open, gyro calibration missing", "runtime")

    def start_problems(self, t_s: float, speed_m_s: float, faulted: Sequence[str] = ()) -> list[str]:
        """Every reason the vehicle may not start now (empty: it may)."""
        cfg = self.config
        problems: list[str] = []
        if self.state != _READY:
            problems.append(
                {
                    _IDLE: "not ready: no gyro calibration in the config",
                    _CALIBRATING: "calibration in progress",
                    _RUNNING: "already running",
                    _STOPPING: "a stop is in progress",
                    _ESTOP: "e-stop latched: reset it first",
                    _FAULT: f"fault latched ({self.reason}): reset it first",
                }.get(self.state, f"state is {self.state}")
            )
        if not cfg.calibration.gyro_present:
            problems.append("gyro calibration missing")
        if self.latch.pending():
            problems.append("an e-stop was requested")
        if self._hw_estop_pressed:
            problems.append("hardware e-stop pressed")
        for role in faulted:
            problems.append(f"{role} driver in fault")
        problems.extend(self._stale(t_s, ignore_gnss=cfg.control.active != "path"))
        if cfg.control.active == "path":
            fix = self.readings.gnss
            if fix is None or not fix.has_fix:
                problems.append("no GNSS fix (the path controller needs one)")
        est = self.last_estimate
        if est is None:
            problems.append("no state estimate yet")
        elif isinstance(est, LeanSteerEstimate):
            lim = cfg.safety.start_max_roll_deg
            if not (abs(math.degrees(est.roll_rad)) <= lim):
                problems.append(
                    f"|roll| {abs(math.degrees(est.roll_rad)):.1f} deg exceeds the start limit {lim:g} deg"
                )
        else:
            lim = cfg.safety.start_max_pitch_deg
            if not (abs(math.degrees(est.pitch_rad)) <= lim):
                problems.append(
                    f"|pitch| {abs(math.degrees(est.pitch_rad)):.1f} deg exceeds the start limit {lim:g} deg"
                )
        if "steering" in self.roles:
            steer = self.readings.steering
            lim = cfg.safety.start_max_steer_deg
            if steer is not None and not (abs(math.degrees(steer.angle_rad)) <= lim):
                problems.append(
                    f"|steer| {abs(math.degrees(steer.angle_rad)):.1f} deg exceeds the start limit {lim:g} deg"
                )
        if self.require_operator:
            if self._operator is None:
                problems.append("no operator holds control")
            elif self._heartbeat_age(t_s) > cfg.safety.heartbeat_timeout_s:
                problems.append("operator heartbeat missing")
        problems.extend(self.drive_limit_problems())
        if not (0.0 <= speed_m_s <= cfg.safety.max_speed_m_s):
            problems.append(f"speed {speed_m_s:g} m/s outside 0..{cfg.safety.max_speed_m_s:g} m/s")
        return problems

    def start(self, t_s: float, speed_m_s: float, source: str = "operator", faulted: Sequence[str] = ()) -> None:
        """READY -> RUNNING after the start checks; raises Refused with every failed check."""
        problems = self.start_problems(t_s, speed_m_s, faulted)
        if problems:
            raise Refused("; ".join(problems))
        self._braking = False
        self._go(t_s, _RUNNING, f"run started at {speed_m_s:g} m/s", source)

    def stop(self, t_s: float, reason: str = "operator stop", source: str = "operator") -> None:
        """A controlled stop (category 2); refused when nothing is running."""
        if self.state == _STOPPING:
            return
        if self.state != _RUNNING:
            raise Refused(f"nothing to stop: state is {self.state}")
        self.trip(t_s, Trip(_STOPPING, 2, reason, source))

    def reset(self, t_s: float, source: str, faulted: Sequence[str] = ()) -> None:
        """Clear a latched ESTOP or FAULT: READY (or IDLE without calibration), never RUNNING."""
        if self.state not in (_ESTOP, _FAULT):
            raise Refused(f"nothing to reset: state is {self.state}")
        problems = []
        if self.latch.pending():
            problems.append("an e-stop was requested again")
        if self._estop_request_t_s == t_s:
            problems.append("an e-stop was requested in this very cycle")
        if self._hw_estop_pressed:
            problems.append("hardware e-stop is still pressed")
        if self._braking:
            left = max(0.0, self._stop_deadline_s - t_s)
            problems.append(f"the stop is still in progress (drive power is cut within {left:.1f} s at the latest)")
        problems.extend(f"{role} driver still in fault" for role in faulted)
        if problems:
            raise Refused("; ".join(problems))
        was = self.state
        self._braking = False
        target = _READY if self.config.calibration.gyro_present else _IDLE
        self._go(t_s, target, f"{was} reset", source)

    def begin_calibration(self, t_s: float, source: str = "operator") -> None:
        if self.state not in (_IDLE, _READY):
            raise Refused(f"calibration needs IDLE or READY, state is {self.state}")
        self._calibration_return = self.state
        self._go(t_s, _CALIBRATING, "gyro calibration: keep the vehicle still", source)

    def end_calibration(self, t_s: float, outcome: str) -> None:
        if self.state != _CALIBRATING:
            return
        back = self._calibration_return or _IDLE
        if back == _READY and not self.config.calibration.gyro_present:
            back = _IDLE
        self._go(t_s, back, f"gyro calibration {outcome}", "calibration")

    def set_operator(self, t_s: float, holder: str | None) -> None:
        previous = self._operator
        self._operator = holder
        self._heartbeat_t_s = t_s if holder is not None else None
        if previous is not None and holder is not None:  # a take-over (a release sets None first)
            during = " during the run" if self.state in _MOVING_STATES else ""
            self.note(t_s, f"control taken over by {holder} from {previous}{during}", "operator")
        if holder is None and previous is not None and self.state == _RUNNING and self.require_operator:
            self.trip(t_s, Trip(_STOPPING, 2, f"operator {previous} released control", "operator"))

    def heartbeat(self, t_s: float) -> None:
        if self._operator is not None or not self.require_operator:
            self._heartbeat_t_s = t_s

    def _heartbeat_age(self, t_s: float) -> float:
        return math.inf if self._heartbeat_t_s is None else t_s - self._heartbeat_t_s

    # ------------------------------------------------------------------ monitors
    def _stale(self, t_s: float, *, ignore_gnss: bool) -> list[str]:
        out = []
        seen_t_s = self.readings.seen_t_s
        for role, limit in self._staleness_limits():
            if role == "gnss" and ignore_gnss:
                continue
            seen = seen_t_s.get(role, self._t0)
            age = t_s - seen
            if age > limit:
                never = role not in self.readings.seen_t_s
                what = "no reading yet" if never else f"no reading for {age:.3f} s"
                out.append(f"{role} stale: {what} (limit {limit:g} s)")
        return out

    def _cycle_limits(self) -> tuple[float, float, float, int, float]:
        """``config.safety``'s limits that every cycle checks, looked up once per config: max_roll_deg,
        max_pitch_deg, steer_stop_limit_deg, max_loop_overruns, heartbeat_timeout_s.

        (Each attribute of a pydantic model is read through ``BaseModel.__getattr__``'s slow path.)
        """
        config = self.config
        if config is not self._cycle_limits_of:
            safety = config.safety
            self._cycle_limits_cache = (
                safety.max_roll_deg, safety.max_pitch_deg, safety.steer_stop_limit_deg, safety.max_loop_overruns,
                safety.heartbeat_timeout_s,
            )
            self._cycle_limits_of = config
        return self._cycle_limits_cache

    def _staleness_limits(self) -> tuple[tuple[str, float], ...]:
        """(role, staleness limit s) of each sensor role this supervisor watches, in SENSOR_ROLES order.

        Looked up once per (staleness config, roles), not by name every cycle.
        """
        st, roles = self.config.safety.staleness, self.roles
        cached = self._staleness_cache
        if cached is None or cached[0] is not st or cached[1] is not roles:
            limits = tuple((role, float(getattr(st, f"{role}_s"))) for role in SENSOR_ROLES if role in roles)
            cached = self._staleness_cache = (st, roles, limits)
        return cached[2]

    def _invalid(self, role: str, reading: object) -> str | None:
        """Why a reading is not plausible (NaN, inf, beyond any full scale), or None.

        One check per message type, found by the reading's type (a dict look-up, not a
        chain of isinstance tests each cycle); a subclass finds its base's check once.
        """
        check = _READING_CHECKS.get(type(reading))
        if check is None:
            check = next((c for cls, c in _READING_CHECKS.items() if isinstance(reading, cls)), _no_check)
            _READING_CHECKS[type(reading)] = check
        return check(self, reading)

    # The checks read a reading's fields from its ``__dict__`` (one attribute read of the model,
    # then plain dict look-ups: each attribute of a pydantic model goes through its ``__getattr__``
    # hook, which the interpreter cannot specialize).
    def _imu_invalid(self, reading: ImuSample) -> str | None:
        fields = reading.__dict__
        gx, gy, gz = fields["gyro_rad_s"]
        ax, ay, az = fields["accel_m_s2"]
        g, a = MAX_GYRO_RAD_S, MAX_ACCEL_M_S2
        # a plausible reading in one pass (NaN and inf fail every comparison); the verdict below
        if -g <= gx <= g and -g <= gy <= g and -g <= gz <= g and -a <= ax <= a and -a <= ay <= a and -a <= az <= a:
            return None
        if not (_isfinite(gx) and _isfinite(gy) and _isfinite(gz) and _isfinite(ax) and _isfinite(ay)
                and _isfinite(az)):
            return "imu reading not finite"
        if max(abs(gx), abs(gy), abs(gz)) > MAX_GYRO_RAD_S:
            return f"imu gyro beyond {MAX_GYRO_RAD_S:g} rad/s"
        if max(abs(ax), abs(ay), abs(az)) > MAX_ACCEL_M_S2:
            return f"imu accelerometer beyond {MAX_ACCEL_M_S2:.0f} m/s^2"
        return None

    def _steering_invalid(self, reading: SteeringReading) -> str | None:
        angle = reading.angle_rad
        if not _isfinite(angle):
            return "steering angle not finite"
        if abs(angle) > MAX_STEER_READING_RAD:
            return f"steering angle {angle:.2f} rad out of range"
        return None

    def _drive_invalid(self, reading: DriveReading) -> str | None:
        fields = reading.__dict__
        speed, volts = fields["wheel_speed_rad_s"], fields["input_voltage_v"]
        if not (_isfinite(fields["erpm"]) and _isfinite(speed) and _isfinite(fields["motor_current_a"])
                and _isfinite(volts)):
            return "drive reading not finite"
        if abs(speed) > (self._wheel_limit if self.config is self._wheel_limit_of else self._max_wheel_speed()):
            return f"drive wheel speed {speed:.1f} rad/s out of range"
        if not (0.0 <= volts <= MAX_INPUT_VOLTAGE_V):
            return f"drive input voltage {volts:.1f} V out of range"
        if fields["fault_code"] != 0:
            return f"drive controller fault code {reading.fault_code} ({fault_name(reading.fault_code)})"
        return None

    def _max_wheel_speed(self) -> float:
        """The drive wheel speed beyond which a reading is implausible (rad/s), looked up once per config."""
        config = self.config
        if config is not self._wheel_limit_of:
            drive = config.motors.drive
            self._wheel_limit = (drive.max_wheel_speed_rad_s if drive else 100.0) * MAX_WHEEL_SPEED_FACTOR
            self._wheel_limit_of = config
        return self._wheel_limit

    def _wheels_invalid(self, reading: WheelsReading) -> str | None:
        fields = reading.__dict__
        left, right = fields["left_speed_rad_s"], fields["right_speed_rad_s"]
        if not (_isfinite(left) and _isfinite(right) and _isfinite(fields["left_angle_rad"])
                and _isfinite(fields["right_angle_rad"])):
            return "wheel reading not finite"
        if max(abs(left), abs(right)) > MAX_SEGWAY_WHEEL_SPEED_RAD_S:
            return "wheel speed out of range"
        return None

    def _gnss_invalid(self, reading: GnssFix) -> str | None:
        fields = reading.__dict__
        lat, lon, h_acc = fields["lat_deg"], fields["lon_deg"], fields["h_acc_m"]
        if not (_isfinite(lat) and _isfinite(lon) and _isfinite(h_acc) and _isfinite(fields["speed_m_s"])
                and _isfinite(fields["heading_deg"])):
            return "gnss fix not finite"
        if abs(lat) > 90 or abs(lon) > 180 or h_acc < 0:
            return "gnss fix out of range"
        return None

    def _gnss_problem(self, t_s: float, problem: str) -> Trip | None:
        """GNSS matters only to the path controller: there it stops a run, elsewhere it warns."""
        if self.config.control.active == "path" and self.state == _RUNNING:
            return Trip(_STOPPING, 2, problem, "monitor:gnss")
        key = "gnss:" + problem.split(":", 1)[0]  # one warning per kind of problem, not per cycle
        if key not in self._warned:
            self._warned.add(key)
            self._warn(f"{problem} (only the path controller needs GNSS: no stop)")
        return None

    def check_readings(
        self,
        t_s: float,
        readings: Mapping[str, object | None],
        errors: Mapping[str, str],
    ) -> dict[str, object]:
        """Check what the drivers returned this cycle; returns the valid readings.

        ``readings`` maps role -> new reading or None, ``errors`` role -> driver error text.
        Invalid readings are dropped (they never reach the estimator) and trip a stop.
        """
        valid: dict[str, object] = {}
        trips: list[Trip] = []
        for role, message in errors.items() if errors else ():
            if role == "gnss":
                trip = self._gnss_problem(t_s, f"gnss driver error: {message}")
                if trip:
                    trips.append(trip)
            elif role == "estop":
                trips.append(Trip(_ESTOP, 1, f"e-stop input driver error: {message}", "driver:estop"))
            else:
                trips.append(Trip(_FAULT, 0, f"{role} driver error: {message}", f"driver:{role}"))
        checks, seen_t_s = _READING_CHECKS, self.readings.seen_t_s
        newest = vars(self.readings)  # a plain dataclass's attributes: setattr without its call
        for role, reading in readings.items():
            if reading is None:
                continue
            check = checks.get(type(reading))  # ``_invalid``'s look-up, without its call
            why = check(self, reading) if check is not None else self._invalid(role, reading)
            if why is not None:
                if role == "gnss":
                    trip = self._gnss_problem(t_s, why)
                    if trip:
                        trips.append(trip)
                else:
                    trips.append(Trip(_FAULT, 0, why, f"monitor:{role}"))
                continue
            valid[role] = reading
            seen_t_s[role] = t_s
            if self._warned and role == "gnss":
                self._warned = {k for k in self._warned if not k.startswith("gnss:")}
            newest[role] = reading
        estop_reading = valid.get("estop")
        if isinstance(estop_reading, EstopReading):
            was = self._hw_estop_pressed
            self._hw_estop_pressed = estop_reading.pressed
            if estop_reading.pressed and not was:
                trips.append(Trip(_ESTOP, 1, "hardware e-stop pressed", "estop:hardware"))
        if trips:
            for trip in sorted(trips, key=lambda tr: tr.category):
                self.trip(t_s, trip)
        return valid

    def check_output(self, t_s: float, output: PipelineOutput | None, error: str | None = None) -> None:
        """Check what the pipeline computed: a failure, NaN, roll/pitch limits, standstill."""
        if error is not None:
            if self.state in (_RUNNING, _STOPPING, _ESTOP):
                self.trip(t_s, Trip(_FAULT, 0, f"pipeline failed: {error}", "monitor:pipeline"))
            elif "pipeline" not in self._warned:
                self._warned.add("pipeline")
                self._warn(f"pipeline failed while holding: {error}")
            return
        if output is None:
            return
        est = output.estimate
        if not _estimate_finite(est):
            self.trip(t_s, Trip(_FAULT, 0, "state estimate not finite", "monitor:estimate"))
            return
        self.last_estimate = est
        bad_cmd = _command_problem(output.steering, output.drive, output.wheels)
        if bad_cmd and self.actuators_wanted:
            self.trip(t_s, Trip(_FAULT, 0, bad_cmd, "monitor:command"))
            return
        moving = self.state in _MOVING_STATES or (self.state == _ESTOP and self._braking)
        if moving:
            if isinstance(est, LeanSteerEstimate):
                lim = self._cycle_limits()[0]
                if abs(math.degrees(est.roll_rad)) > lim:
                    self.trip(t_s, Trip(_ESTOP, 0,
                                        f"roll {math.degrees(est.roll_rad):.1f} deg beyond the limit {lim:g} deg",
                                        "monitor:roll"))
                    return
            else:
                lim = self._cycle_limits()[1]
                if abs(math.degrees(est.pitch_rad)) > lim:
                    self.trip(t_s, Trip(_ESTOP, 0,
                                        f"pitch {math.degrees(est.pitch_rad):.1f} deg beyond the limit {lim:g} deg",
                                        "monitor:pitch"))
                    return
        if self._braking and self.state == _STOPPING and self._check_catch(t_s, output):
            return
        if self._braking and self.mode in ("stop", "estop"):
            if output.standstill:
                self._braking = False
                if self.state == _STOPPING:
                    self._go(t_s, _READY, "controlled stop reached standstill", "supervisor")
                else:
                    self.reason = f"{self.reason}; standstill reached, drive power cut"
            elif t_s > self._stop_deadline_s:
                self.trip(t_s, Trip(_ESTOP, 0, "stop did not reach standstill in time", "monitor:stop_timeout"))

    def check_deadlines(self, t_s: float, missed: int) -> None:
        """Once per control cycle with the control deadlines skipped just before it.

        A loop starved of CPU (normal priority under load) wakes up late by whole periods:
        the overrun monitor does not see it (the cycle itself is short), but the vehicle
        went that long without a correction. More than ``safety.max_missed_deadlines`` in a
        row while moving is a category 1 stop. (Scattered single misses lower the rate a
        little; the longest blind stretch is what lets a vehicle fall.)
        """
        limit = self.config.safety.max_missed_deadlines
        if missed > limit and (self.state in _MOVING_STATES or (self.state == _ESTOP and self._braking)):
            period = self.config.tasks.control_period_s
            self.trip(t_s, Trip(
                _ESTOP, 1,
                f"loop missed {missed} control deadlines in a row ({missed * period * 1e3:.0f} ms without "
                f"control, limit {limit})",
                "monitor:deadlines",
            ))

    # ------------------------------------------------------------------ stop with catch (perf)
    def catch(self, t_s: float, source: str = "operator") -> None:
        """The operator has caught the vehicle: cut the drive, centre the steering, then READY.

        Refused unless a controlled stop is waiting for the catch (``awaiting_catch``).
        """
        if not self.awaiting_catch:
            what = "the stop is not holding the catch speed yet" if self.state == _STOPPING else (
                f"no stop is waiting for a catch: state is {self.state}")
            raise Refused(what)
        self._caught = True
        self._stop_deadline_s = t_s + STOP_TIMEOUT_SLACK_S  # to centre the steering
        self.note(t_s, "caught by the operator: drive cut, centring the steering", source)

    def _check_catch(self, t_s: float, output: PipelineOutput) -> bool:
        """The catch part of a controlled stop; True when it decided this cycle."""
        mode = self.mode
        if mode == "catch":
            if output.standstill:
                self._braking = False
                self._go(t_s, _READY, "caught by the operator: drive cut, steering centred", "supervisor")
            elif t_s > self._stop_deadline_s:
                self.trip(t_s, Trip(_ESTOP, 0, "steering did not centre after the catch", "monitor:catch"))
            return True
        if mode == "stop" and output.at_catch_speed and not output.standstill:
            if not self._awaiting_catch:
                self._awaiting_catch = True
                self._catch_wait_until_s = t_s + self.config.safety.catch_wait_s
                speed = self.last_estimate.speed_m_s if self.last_estimate is not None else math.nan
                self.note(t_s, f"catch the scooter: holding {speed:.1f} m/s until the operator confirms the catch",
                          "supervisor")
            elif t_s > self._catch_wait_until_s:
                # the stop must end even if nobody confirms: brake out of the catch speed and cut
                wait = self.config.safety.catch_wait_s
                self.trip(t_s, Trip(_ESTOP, 1, f"nobody caught the scooter within {wait:g} s", "monitor:catch"))
                return True
            self._stop_deadline_s = math.inf  # waits for the operator (the link monitor still runs)
            return True
        return False

    def check_cycle(self, t_s: float, consecutive_overruns: int) -> None:
        """Once per control cycle: staleness, the steering stop limit, loop timing, operator link."""
        limits = self._cycle_limits()
        trips: list[Trip] = []
        moving = self.state in _MOVING_STATES or (self.state == _ESTOP and self._braking)
        if self._braking and t_s > self._stop_deadline_s:
            # whatever the controller does (or fails to compute): the stop ends here
            if self.mode == "catch":
                trips.append(Trip(_ESTOP, 0, "steering did not centre after the catch", "monitor:catch"))
            else:
                trips.append(Trip(_ESTOP, 0, "stop did not reach standstill in time: drive power cut",
                                  "monitor:stop_timeout"))
        if moving:
            # ``_stale``'s test of each role, without its texts: they are made only when one is stale
            seen_t_s, t0 = self.readings.seen_t_s, self._t0
            for role, stale_after_s in self._staleness_limits():
                if t_s - seen_t_s.get(role, t0) > stale_after_s:
                    self._stale_trips(t_s, trips)
                    break
            steer = self.readings.steering
            if steer is not None and "steering" in self.roles:
                lim = limits[2]
                if abs(math.degrees(steer.angle_rad)) >= lim:
                    trips.append(Trip(
                        _ESTOP, 1,
                        f"steering angle {math.degrees(steer.angle_rad):.1f} deg reached the stop limit {lim:g} deg",
                        "monitor:steering_limit",
                    ))
            limit = limits[3]
            if consecutive_overruns >= limit:
                trips.append(Trip(
                    _ESTOP, 1, f"loop overran {consecutive_overruns} consecutive deadlines (limit {limit})",
                    "monitor:loop",
                ))
        if self.require_operator and self.state in _MOVING_STATES:
            age = self._heartbeat_age(t_s)
            timeout = limits[4]
            if age > timeout:
                text = "no heartbeat yet" if math.isinf(age) else f"no heartbeat for {age:.2f} s"
                trips.append(Trip(_ESTOP, 1, f"operator link lost ({text}, timeout {timeout:g} s)",
                                  "monitor:heartbeat"))
        if trips:
            for trip in sorted(trips, key=lambda tr: tr.category):
                self.trip(t_s, trip)

    def _stale_trips(self, t_s: float, trips: list[Trip]) -> None:
        """``check_cycle``'s staleness verdicts: GNSS staleness goes to the GNSS rule, the others stop."""
        gnss_stale: list[str] = []
        for problem in self._stale(t_s, ignore_gnss=False):
            if problem.startswith("gnss"):
                gnss_stale.append(problem)
            else:
                trips.append(Trip(_FAULT, 0, problem, "monitor:stale:" + problem.split(" ", 1)[0]))
        for problem in gnss_stale:
            trip = self._gnss_problem(t_s, problem)
            if trip:
                trips.append(trip)

    # ------------------------------------------------------------------ drive health (seam 3)
    def drive_limit_problems(self) -> list[str]:
        """Start checks on the newest drive reading: battery above its cut-off end, temperatures below their end."""
        d = self.config.motors.drive
        reading = self.readings.drive
        if d is None or reading is None or "drive" not in self.roles:
            return []
        out = []
        v = reading.input_voltage_v
        if d.battery_cut_end_v is not None and v < d.battery_cut_end_v:
            out.append(f"battery: input voltage {v:.1f} V below the cut-off end {d.battery_cut_end_v:g} V")
        for what, temp, end in (("FET", reading.fet_temp_c, d.fet_temp_end_c),
                                ("motor", reading.motor_temp_c, d.motor_temp_end_c)):
            if temp is not None and end is not None and temp >= end:
                out.append(f"temperature: {what} {temp:.1f} degC at or past its end {end:g} degC")
        return out

    def check_drive_limits(self, t_s: float, reading: DriveReading) -> None:
        """Battery and temperature limits of ``motors.drive`` on each new drive reading.

        Input voltage below ``battery_cut_start_v`` warns (the VESC is limiting current);
        below ``battery_cut_end_v`` for ``BATTERY_STOP_PERSIST_S`` it stops a run
        (category 2, reason "battery: ..."): the VESC is about to allow no current at all.
        A FET or motor temperature past its start warns; at its end (the VESC allows no
        current) it stops a run with the reason "temperature: ...". Each warning is given
        once per excursion.
        """
        limits = self._drive_limits()
        if limits is None:
            return
        fields = reading.__dict__
        v = fields["input_voltage_v"]
        start, end, temperatures, v_quiet, temperatures_quiet = limits
        if v > v_quiet and self._battery_low_since is None and not self._drive_warned:
            # well inside every limit and nothing warned or pending: the checks below would
            # change nothing (no warning, no stop, no hysteresis to reset); a NaN fails ``>``
            for field_name, quiet_below in temperatures_quiet:
                temp = fields[field_name]
                if temp is not None and not temp < quiet_below:
                    break
            else:
                return
        if not math.isfinite(v):
            return  # the plausibility monitor (check_readings) already acted on it
        if end is not None and v < end:
            if self._battery_low_since is None:
                self._battery_low_since = t_s
            if t_s - self._battery_low_since >= BATTERY_STOP_PERSIST_S and self.state == _RUNNING:
                self.trip(t_s, Trip(_STOPPING, 2,
                                    f"battery: input voltage {v:.1f} V below the cut-off end {end:g} V",
                                    "monitor:battery"))
        else:
            self._battery_low_since = None
        warned = self._drive_warned
        # each warning's text is made only when it is given (formatting it every cycle cost
        # more than the checks); a figure back past its hysteresis allows the warning again
        if start is not None:
            if v < start:
                if "battery" not in warned:
                    self._drive_warn("battery",
                                     f"battery low: input voltage {v:.1f} V below the cut-off start {start:g} V "
                                     "(the VESC is limiting current)")
            elif warned and v > start + BATTERY_HYSTERESIS_V:
                warned.discard("battery")
        for key, what, field_name, t_start, t_end in temperatures:  # FET, then motor: those with a limit
            temp = fields[field_name]
            if temp is None or not math.isfinite(temp):
                continue
            if t_start is not None:
                if temp > t_start:
                    if key not in warned:
                        self._drive_warn(key,
                                         f"{what} temperature {temp:.1f} degC past its limit start {t_start:g} degC "
                                         "(the VESC is limiting current)")
                elif warned and temp < t_start - TEMP_HYSTERESIS_C:
                    warned.discard(key)
            if t_end is not None and temp >= t_end and self.state == _RUNNING:
                self.trip(t_s, Trip(_STOPPING, 2,
                                    f"temperature: {what} {temp:.1f} degC at its limit end {t_end:g} degC "
                                    "(the VESC allows no current)",
                                    f"monitor:{key}_temperature"))

    def _drive_limits(self) -> _DriveLimits | None:
        """``motors.drive``'s battery cut-off start and end (V) and its temperature limits, looked up
        once per config; None without a drive motor.

        The temperatures as (key, name, reading field, start, end) in degC, FET then motor, only
        those with a start or an end (one with neither is never judged). Then the quiet band: an
        input voltage above ``v_quiet`` and each temperature below its ``quiet_below`` (with no
        warning given and no low battery pending) is one the checks would do nothing with:
        above the cut-off end and past the start's hysteresis; below the start's hysteresis and
        the end.
        """
        config = self.config
        if config is not self._drive_limits_of:
            d = config.motors.drive
            if d is None:
                self._drive_limits_cache = None
            else:
                start, end = d.battery_cut_start_v, d.battery_cut_end_v
                temperatures = tuple(
                    entry for entry in (
                        ("fet", "FET", "fet_temp_c", d.fet_temp_start_c, d.fet_temp_end_c),
                        ("motor", "motor", "motor_temp_c", d.motor_temp_start_c, d.motor_temp_end_c),
                    ) if entry[3] is not None or entry[4] is not None
                )
                v_quiet = max(-math.inf if end is None else end,
                              -math.inf if start is None else start + BATTERY_HYSTERESIS_V)
                temperatures_quiet = tuple(
                    (field_name, min(math.inf if t_start is None else t_start - TEMP_HYSTERESIS_C,
                                     math.inf if t_end is None else t_end))
                    for _, _, field_name, t_start, t_end in temperatures
                )
                self._drive_limits_cache = (start, end, temperatures, v_quiet, temperatures_quiet)
            self._drive_limits_of = config
        return self._drive_limits_cache

    def _drive_warn(self, key: str, text: str) -> None:
        """Give a drive health warning once per excursion (``check_drive_limits`` says when)."""
        self._drive_warned.add(key)
        self._warn(text)


def _no_check(sup: Supervisor, reading: object) -> str | None:
    return None


_READING_CHECKS: dict[type, Callable[[Supervisor, Any], str | None]] = {
    ImuSample: Supervisor._imu_invalid,
    SteeringReading: Supervisor._steering_invalid,
    DriveReading: Supervisor._drive_invalid,
    WheelsReading: Supervisor._wheels_invalid,
    GnssFix: Supervisor._gnss_invalid,
}
"""The plausibility check of each reading type (``Supervisor._invalid``); other types pass."""


def _command_problem(
    steering: SteeringCommand | None, drive: DriveCommand | None, wheels: WheelsCommand | None
) -> str | None:
    if steering is not None and not _isfinite(steering.steer_rate_rad_s):
        return "steering command not finite"
    if drive is not None and not _isfinite(drive.value):
        return "drive command not finite"
    if wheels is not None and not (_isfinite(wheels.left_torque_nm) and _isfinite(wheels.right_torque_nm)):
        return "wheel command not finite"
    return None

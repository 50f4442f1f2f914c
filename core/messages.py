"""Typed messages shared by drivers, the loop, the topic bus, the recorder and the server.

One set of models: a driver returns them, the loop publishes them, the recorder writes
their ``model_json_schema()`` as MCAP channel schemas, the server sends them as JSON.
Times ``t_s`` are seconds on the loop's monotonic clock (since the runtime started).
Frames (REP-103 style, right-handed): body x forward, y left, z up; world x east, y north,
z up. With these axes the thesis' equations hold with their printed signs:
roll phi about +x is positive when leaning RIGHT; steer delta about +z is positive when
steering LEFT; yaw psi about +z, counter-clockwise from east; the segway's pitch theta about
+y is positive when leaning FORWARD (S0: theta_ref = 18 deg drives forward).
"""

from __future__ import annotations

from enum import StrEnum
from typing import Any, Literal, TypeVar

from pydantic import BaseModel, ConfigDict

Vec3 = tuple[float, float, float]


class Message(BaseModel):
    """Base of every message: frozen, no unknown fields."""

    model_config = ConfigDict(frozen=True, extra="forbid")


# --------------------------------------------------------------------------- raw sensors


class ImuSample(Message):
    """One IMU reading, calibration applied (gyro bias removed, accel offsets removed)."""

    t_s: float
    gyro_rad_s: Vec3
    accel_m_s2: Vec3


class GnssFix(Message):
    """One GNSS navigation solution (u-blox NAV-PVT fields)."""

    t_s: float
    fix_type: int  # 0 no fix, 2 2D, 3 3D, (u-blox numbering)
    carr_soln: int  # 0 none, 1 RTK float, 2 RTK fixed
    num_sv: int
    lat_deg: float
    lon_deg: float
    h_acc_m: float
    speed_m_s: float
    heading_deg: float

    @property
    def has_fix(self) -> bool:
        return self.fix_type >= 2


class SteeringReading(Message):
    """Steering encoder: raw counts and the angle at the steering axis (encoder zero applied)."""

    t_s: float
    counts: int
    angle_rad: float


class DriveReading(Message):
    """Drive motor controller telemetry (VESC GET_VALUES subset)."""

    t_s: float
    erpm: float
    wheel_speed_rad_s: float
    motor_current_a: float
    input_voltage_v: float
    fault_code: int = 0
    # battery current and temperatures, where the device reports them (None: it does not)
    input_current_a: float | None = None
    fet_temp_c: float | None = None
    motor_temp_c: float | None = None


class DriveHealth(Message):
    """The drive controller's battery, current, temperature and fault figures (topic /drive/health).

    Published by the loop at the telemetry period from the newest drive reading, also when
    that reading carried a fault (the supervisor drops such a reading from control).
    ``fault_name`` is the firmware's name of ``fault_code`` (VESC ``mc_fault_code``).
    """

    t_s: float
    input_voltage_v: float
    input_current_a: float
    motor_current_a: float
    fet_temp_c: float | None = None
    motor_temp_c: float | None = None
    fault_code: int = 0
    fault_name: str = "NONE"


class WheelsReading(Message):
    """The segway's two wheels: speed and angle from the Hall sensors."""

    t_s: float
    left_speed_rad_s: float
    right_speed_rad_s: float
    left_angle_rad: float
    right_angle_rad: float


class EstopReading(Message):
    """The hardware e-stop input (True = pressed)."""

    t_s: float
    pressed: bool


# --------------------------------------------------------------------------- actuator commands


class SteeringCommand(Message):
    """Steering motor set-point in speed mode; disabled means the ESCON enable line is low."""

    t_s: float
    steer_rate_rad_s: float
    enabled: bool


DriveMode = Literal["current", "rpm", "brake", "release"]


class DriveCommand(Message):
    """Drive motor set-point: motor current (A), electrical rpm, brake current (A), or release."""

    t_s: float
    mode: DriveMode
    value: float = 0.0


class WheelsCommand(Message):
    """Segway wheel torques (N m) at the wheels; ``released`` cuts both motors."""

    t_s: float
    left_torque_nm: float
    right_torque_nm: float
    released: bool = False


# --------------------------------------------------------------------------- estimates


class LeanSteerEstimate(Message):
    """E-scooter / bicycle state estimate (Autobike states) with its covariance diagonal."""

    t_s: float
    x_m: float
    y_m: float
    yaw_rad: float
    roll_rad: float
    roll_rate_rad_s: float
    steer_rad: float
    speed_m_s: float
    covariance_diag: tuple[float, ...]


class SegwayEstimate(Message):
    """Segway pitch filter and wheel odometry estimate."""

    t_s: float
    pitch_rad: float
    pitch_rate_rad_s: float
    gyro_bias_rad_s: float
    position_m: float
    speed_m_s: float
    yaw_rad: float
    x_m: float
    y_m: float
    covariance_diag: tuple[float, ...]


class ControllerInternals(Message):
    """What the controller computed this cycle, for plots and logs."""

    t_s: float
    controller: str
    roll_ref_rad: float = 0.0
    pitch_ref_rad: float = 0.0
    lateral_error_m: float = 0.0
    heading_error_rad: float = 0.0
    speed_ref_m_s: float = 0.0
    steer_rate_cmd_rad_s: float = 0.0
    drive_current_a: float = 0.0
    torque_nm: float = 0.0
    turn_torque_nm: float = 0.0
    steer_limit_hit: bool = False


class OperatorCommand(Message):
    """What the operator asks for: speed and turn (lean-steer) or pitch/speed/turn (segway)."""

    t_s: float
    speed_m_s: float = 0.0
    turn: float = 0.0  # -1 (full left) .. 1 (full right); lean-steer: roll ref, segway: yaw torque
    follow_trajectory: bool = False


# --------------------------------------------------------------------------- simulation truth


class SimTruth(Message):
    """Ground truth of the simulator (topic /sim/truth): never reaches the estimator."""

    t_s: float
    x_m: float
    y_m: float
    yaw_rad: float
    roll_rad: float = 0.0
    roll_rate_rad_s: float = 0.0
    steer_rad: float = 0.0
    pitch_rad: float = 0.0
    pitch_rate_rad_s: float = 0.0
    speed_m_s: float = 0.0
    fallen: bool = False


# --------------------------------------------------------------------------- supervisor


class SupervisorState(StrEnum):
    IDLE = "IDLE"
    CALIBRATING = "CALIBRATING"
    READY = "READY"
    RUNNING = "RUNNING"
    STOPPING = "STOPPING"
    ESTOP = "ESTOP"
    FAULT = "FAULT"


StopCategory = Literal[0, 1, 2]


class SupervisorStatus(Message):
    t_s: float
    state: SupervisorState
    reason: str
    stop_category: StopCategory | None = None
    # The last stop: what began it (the first cause, e.g. "operator link lost") and what
    # followed from it, in order (e.g. the roll limit as the vehicle fell); kept after a reset
    # until the next stop begins.
    first_cause: str | None = None
    first_cause_source: str | None = None
    chain: tuple[str, ...] = ()
    # perf (stop with catch, lean-steer): the controlled stop holds the catch speed and
    # waits for the operator to confirm the catch (POST /api/run/catch)
    awaiting_catch: bool = False


class SupervisorEvent(Message):
    """One transition of the supervisor, with its reason and who caused it."""

    t_s: float
    previous: SupervisorState
    state: SupervisorState
    reason: str
    source: str  # "operator", "monitor:<name>", "estop:<client>", "driver:<role>", ...
    stop_category: StopCategory | None = None


class LoopStats(Message):
    """Timing of the control loop over the last telemetry period."""

    t_s: float
    cycles: int
    period_s: float
    lateness_p50_s: float
    lateness_p99_s: float
    lateness_max_s: float
    compute_p99_s: float
    overruns: int
    consecutive_overruns: int


# --------------------------------------------------------------------------- trusted construction

_M = TypeVar("_M", bound=Message)
_Template = tuple[dict[str, Any], frozenset[str], tuple[str, ...], frozenset[str]]
_TEMPLATES: dict[type[Message], _Template] = {}
_REQUIRED = object()
# BaseModel's own slot descriptors, set directly: what ``object.__setattr__`` finds for each
# name through the class's MRO on every call (a frozen model refuses plain attribute sets)
_NEW = object.__new__
_SET_DICT = BaseModel.__dict__["__dict__"].__set__
_SET_FIELDS_SET = BaseModel.__dict__["__pydantic_fields_set__"].__set__
_SET_EXTRA = BaseModel.__dict__["__pydantic_extra__"].__set__
_SET_PRIVATE = BaseModel.__dict__["__pydantic_private__"].__set__


def _template(cls: type[Message]) -> _Template:
    """Every field in declaration order with its default (or a marker), the required names, all
    names in order, and all names as a set (copied for a message given every field)."""
    fields = cls.model_fields
    template = {n: (_REQUIRED if f.is_required() else f.default) for n, f in fields.items()}
    entry = (template, frozenset(n for n, f in fields.items() if f.is_required()), tuple(fields), frozenset(fields))
    _TEMPLATES[cls] = entry
    return entry


def trusted(cls: type[_M], /, **values: Any) -> _M:
    """A message of ``cls`` built WITHOUT validation, for values the loop computed itself.

    Validation belongs at the boundaries (drivers, the network, files); inside the cycle
    the pipeline builds its estimates, internals and commands from Python floats, bools
    and strings of the declared types, and validating them again costs more than the
    arithmetic. The result is the same frozen model, equal to and serialized exactly as
    ``cls(**values)`` (tests/core/test_messages.py) provided the values already have the
    field types (a Python float for a float field: an int would serialize as ``1``, not
    ``1.0``). A missing or unknown field raises TypeError. ``model_construct`` would do the
    same but costs more than the validation it skips (pydantic 2 builds it in Python).
    """
    try:
        entry = _TEMPLATES[cls]
    except KeyError:
        entry = _template(cls)
    if tuple(values) == entry[2]:
        data = values  # every field, in declaration order: the call's own kwargs dict is the field dict
        fields_set = set(entry[3])  # the same set as ``set(values)``, from names already hashed
    else:
        template, required, _, _ = entry
        data = dict(template)  # field order, which the serializer keeps
        data.update(values)  # an existing key keeps its place
        if len(data) != len(template) or not required <= values.keys():
            unknown = sorted(set(values) - set(template))
            missing = sorted(required - values.keys())
            raise TypeError(f"{cls.__name__}: unknown fields {unknown}, missing fields {missing}")
        fields_set = set(values)
    message = _NEW(cls)
    _SET_DICT(message, data)
    _SET_FIELDS_SET(message, fields_set)
    _SET_EXTRA(message, None)
    _SET_PRIVATE(message, None)
    return message


def released_commands(t_s: float) -> tuple[SteeringCommand, DriveCommand, WheelsCommand]:
    """Every actuator released: steering disabled, drive released, wheels released (the cut)."""
    return (
        trusted(SteeringCommand, t_s=t_s, steer_rate_rad_s=0.0, enabled=False),
        trusted(DriveCommand, t_s=t_s, mode="release", value=0.0),
        trusted(WheelsCommand, t_s=t_s, left_torque_nm=0.0, right_torque_nm=0.0, released=True),
    )

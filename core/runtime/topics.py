"""The one registry of topics: name, message model, nominal rate, recorded or not, thinning.

The loop publishes to these names; the recorder, the server's websocket streamer and the 3D
view subscribe to the same names on the bus. A topic's ``rate`` names the task period in
``config.tasks`` it is published at (``event`` topics appear when something happens);
``thinning_hz`` is the most a browser subscriber receives (None: every message).
``keep`` says what a subscriber that falls behind keeps: the newest message (``latest``) or
a bounded queue (``all``, for events). Foxglove's well-known types carry Foxglove's schema
names so Foxglove shows them natively; every other topic's JSON schema is generated from
its model, with local ``$ref`` inlined (``scooterdeck.<Model>``).

Also here: the few runtime-only message models (per-cycle timing, driver states,
calibration progress) and ``derive()``, which makes the Foxglove views (``/tf``,
``/gnss/fix``, ``/log``) from the loop's own messages on the publishing side.
"""

from __future__ import annotations

import copy
import json
import math
from collections.abc import Iterable
from dataclasses import dataclass
from functools import cache
from typing import Any, Literal

from pydantic import BaseModel

from core.config import TasksConfig
from core.drivers.vesc_codec import fault_name
from core.messages import (
    ControllerInternals,
    DriveCommand,
    DriveHealth,
    DriveReading,
    EstopReading,
    GnssFix,
    ImuSample,
    LeanSteerEstimate,
    LoopStats,
    Message,
    OperatorCommand,
    SegwayEstimate,
    SimTruth,
    SteeringCommand,
    SteeringReading,
    SupervisorEvent,
    SupervisorStatus,
    WheelsCommand,
    WheelsReading,
    trusted,
)
from core.runtime import foxglove
from core.runtime.api import CalibrationProgress

# --------------------------------------------------------------------------- runtime-only models


class LoopCycle(Message):
    """Timing of one control cycle: how late it woke and how long it computed (s)."""

    t_s: float
    cycle: int
    lateness_s: float
    compute_s: float
    overrun: bool
    missed: int = 0  # deadlines skipped before this cycle


class DriverStates(Message):
    """Each configured role's driver kind and lifecycle state, e.g. ``{"imu": "sim (inactive)"}``."""

    t_s: float
    drivers: dict[str, str]


class CalibrationStatus(Message, CalibrationProgress):
    """Progress of the gyro calibration job (topic /calibration): CalibrationProgress at a time."""

    t_s: float


# --------------------------------------------------------------------------- registry

RateSource = Literal["imu", "gnss", "control", "telemetry", "event", "slow"]
_PERIOD_FIELD: dict[str, str] = {
    "imu": "imu_period_s",
    "gnss": "gnss_period_s",
    "control": "control_period_s",
    "telemetry": "telemetry_period_s",
}
SLOW_PERIOD_S = 1.0


@dataclass(frozen=True)
class Topic:
    name: str
    models: tuple[type[BaseModel], ...]
    rate: RateSource
    recorded: bool
    thinning_hz: float | None
    keep: Literal["latest", "all"]
    description: str

    def nominal_rate_hz(self, tasks: TasksConfig) -> float | None:
        """Messages per second at the configured task periods (None for event topics)."""
        if self.rate == "event":
            return None
        if self.rate == "slow":
            return 1.0 / SLOW_PERIOD_S
        return 1.0 / float(getattr(tasks, _PERIOD_FIELD[self.rate]))

    def accepts(self, model: type[BaseModel]) -> bool:
        return model in self.models


def _t(
    name: str,
    models: type[BaseModel] | tuple[type[BaseModel], ...],
    rate: RateSource,
    description: str,
    *,
    recorded: bool = True,
    thinning_hz: float | None = 30.0,
    keep: Literal["latest", "all"] = "latest",
) -> Topic:
    ms = models if isinstance(models, tuple) else (models,)
    return Topic(name, ms, rate, recorded, thinning_hz, keep, description)


TOPICS: tuple[Topic, ...] = (
    # raw sensors, as the drivers returned them
    _t("/imu", ImuSample, "imu", "IMU gyro and accelerometer, calibration applied"),
    _t("/gnss", GnssFix, "gnss", "GNSS navigation solution", thinning_hz=None),
    _t("/steering", SteeringReading, "control", "Steering encoder"),
    _t("/drive", DriveReading, "control", "Drive motor telemetry"),
    _t("/drive/health", DriveHealth, "telemetry", "Drive controller battery, temperatures and fault",
       thinning_hz=None),
    _t("/wheels", WheelsReading, "control", "Segway wheel speeds and angles"),
    _t("/estop_input", EstopReading, "control", "Hardware e-stop input", thinning_hz=10.0),
    # actuator commands as written to the drivers
    _t("/cmd/steering", SteeringCommand, "control", "Steering rate command"),
    _t("/cmd/drive", DriveCommand, "control", "Drive motor command"),
    _t("/cmd/wheels", WheelsCommand, "control", "Segway wheel torques"),
    _t("/operator", OperatorCommand, "event", "Operator command the loop took", thinning_hz=None),
    # estimator and controller
    _t("/estimate", (LeanSteerEstimate, SegwayEstimate), "control", "State estimate"),
    _t("/controller", ControllerInternals, "control", "Controller internals"),
    # supervisor and loop
    _t("/supervisor/state", SupervisorStatus, "telemetry", "Supervisor state (and on change)",
       thinning_hz=None),
    _t("/supervisor/events", SupervisorEvent, "event", "Every supervisor transition",
       thinning_hz=None, keep="all"),
    _t("/loop", LoopStats, "telemetry", "Loop timing over the last telemetry period",
       thinning_hz=None),
    _t("/loop/cycle", LoopCycle, "control", "Lateness and compute time of every cycle",
       thinning_hz=10.0),
    _t("/runtime/drivers", DriverStates, "slow", "Driver lifecycle per role", thinning_hz=None),
    _t("/calibration", CalibrationStatus, "event", "Gyro calibration progress", thinning_hz=None),
    # simulation ground truth (never reaches the estimator)
    _t("/sim/truth", SimTruth, "control", "Simulator ground truth"),
    # (logs) imported and replayed runs: what the vehicle's own computer estimated and
    # commanded, and, in a replay, what the replayed recording held, beside ours
    _t("/onboard/estimate", LeanSteerEstimate, "control", "On-board (LabVIEW) state estimate of an imported log"),
    _t("/onboard/controller", ControllerInternals, "control", "On-board (LabVIEW) controller of an imported log"),
    _t("/recorded/estimate", (LeanSteerEstimate, SegwayEstimate), "control", "The replayed recording's estimate"),
    _t("/recorded/controller", ControllerInternals, "control", "The replayed recording's controller internals"),
    _t("/recorded/cmd/steering", SteeringCommand, "control", "The replayed recording's steering command"),
    _t("/recorded/cmd/drive", DriveCommand, "control", "The replayed recording's drive command"),
    _t("/recorded/cmd/wheels", WheelsCommand, "control", "The replayed recording's wheel torques"),
    # Foxglove's well-known views
    _t("/tf", foxglove.FrameTransform, "control", "Vehicle pose world -> base_link (and truth)"),
    _t("/gnss/fix", foxglove.LocationFix, "gnss", "GNSS fix for Foxglove's map", thinning_hz=None),
    _t("/log", foxglove.Log, "event", "Supervisor and recorder events as log lines",
       thinning_hz=None, keep="all"),
)

TOPIC_BY_NAME: dict[str, Topic] = {t.name: t for t in TOPICS}
MODEL_BY_NAME: dict[str, type[BaseModel]] = {m.__name__: m for t in TOPICS for m in t.models}


def topic(name: str) -> Topic:
    try:
        return TOPIC_BY_NAME[name]
    except KeyError:
        raise KeyError(f"unknown topic {name!r}") from None


def recorded_topics() -> list[Topic]:
    return [t for t in TOPICS if t.recorded]


# --------------------------------------------------------------------------- schemas


def inline_refs(schema: dict[str, Any]) -> dict[str, Any]:
    """A copy of a pydantic JSON schema with every local ``#/$defs/...`` reference inlined.

    Foxglove reads the schema for field names and types; a self-contained schema without
    ``$ref`` reads the same in every consumer.
    """
    defs: dict[str, Any] = schema.get("$defs", {})

    def resolve(node: Any, seen: tuple[str, ...]) -> Any:
        if isinstance(node, dict):
            ref = node.get("$ref")
            if isinstance(ref, str) and ref.startswith("#/$defs/"):
                key = ref.removeprefix("#/$defs/")
                if key in seen:
                    raise ValueError(f"recursive schema through {key}")
                target = resolve(copy.deepcopy(defs[key]), (*seen, key))
                rest = {k: resolve(v, seen) for k, v in node.items() if k != "$ref"}
                return {**target, **rest}
            return {k: resolve(v, seen) for k, v in node.items() if k != "$defs"}
        if isinstance(node, list):
            return [resolve(v, seen) for v in node]
        return node

    out = resolve(schema, ())
    assert isinstance(out, dict)
    return out


@cache
def schema_of(model: type[BaseModel]) -> tuple[str, bytes]:
    """(schema name, JSON schema bytes) of a model: Foxglove's for its types, else generated."""
    fox = foxglove.SCHEMA_NAME_OF.get(model)
    if fox is not None:
        return fox, json.dumps(foxglove.SCHEMAS[fox]).encode()
    schema = inline_refs(model.model_json_schema(mode="serialization"))
    return f"scooterdeck.{model.__name__}", json.dumps(schema).encode()


SCHEMA_ENCODING = "jsonschema"
MESSAGE_ENCODING = "json"


@dataclass(frozen=True)
class ChannelSpec:
    """How one (topic, message model) is described to Foxglove: in the MCAP recording and live."""

    topic: str
    schema_name: str
    schema: bytes
    metadata: dict[str, str]
    schema_encoding: str = SCHEMA_ENCODING
    message_encoding: str = MESSAGE_ENCODING


def channel_spec(topic_name: str, model_name: str, tasks: TasksConfig) -> ChannelSpec:
    """The channel of a topic's message model: the recorder and the live Foxglove server both use it."""
    spec = TOPIC_BY_NAME[topic_name]
    model = next((m for m in spec.models if m.__name__ == model_name), spec.models[0])
    schema_name, schema = schema_of(model)
    rate = spec.nominal_rate_hz(tasks)
    metadata = {"description": spec.description, "nominal_rate_hz": "" if rate is None else f"{rate:g}"}
    return ChannelSpec(topic_name, schema_name, schema, metadata)


def encode(message: BaseModel) -> bytes:
    """The JSON bytes of a message as recorded and streamed (unset optional Foxglove fields left out).

    The same bytes as ``model_dump_json(...).encode()`` (tests/core/runtime/test_topics.py),
    from the model's pydantic-core serializer directly: no str made and encoded again, and
    none of ``model_dump_json``'s argument handling, about 40 % of the cost per message.
    """
    cls = type(message)
    if cls in foxglove.SCHEMA_NAME_OF:
        return cls.__pydantic_serializer__.to_json(message, exclude_none=True)
    return cls.__pydantic_serializer__.to_json(message)


def decode(model_name: str, data: bytes) -> BaseModel:
    return MODEL_BY_NAME[model_name].model_validate_json(data)


# --------------------------------------------------------------------------- derived views


def derive(topic_name: str, message: BaseModel, epoch_ns: int) -> Iterable[tuple[str, BaseModel]]:
    """The Foxglove views of one message: /tf from an estimate or the truth, /gnss/fix, /log.

    ``epoch_ns`` is the Unix time (ns) of loop time 0; Foxglove timestamps are epoch time.
    """
    t_s = float(getattr(message, "t_s", 0.0))
    stamp = epoch_ns + round(t_s * 1e9)
    if topic_name == "/estimate" and isinstance(message, LeanSteerEstimate | SegwayEstimate):
        tf = foxglove.pose_transform(message, stamp)
        if tf is not None:
            yield "/tf", tf
    elif topic_name == "/sim/truth" and isinstance(message, SimTruth):
        tf = foxglove.pose_transform(message, stamp, child=foxglove.TRUTH_BODY_FRAME)
        if tf is not None:
            yield "/tf", tf
    elif topic_name == "/gnss" and isinstance(message, GnssFix):
        fix = foxglove.location_fix(message, stamp)
        if fix is not None:
            yield "/gnss/fix", fix
    elif topic_name == "/supervisor/events" and isinstance(message, SupervisorEvent):
        yield "/log", foxglove.event_log(message, stamp)


DERIVED_VIEWS: dict[str, str] = {"/estimate": "/tf", "/sim/truth": "/tf", "/gnss": "/gnss/fix",
                                 "/supervisor/events": "/log"}
"""The topic of the Foxglove view ``derive`` makes of each source topic."""
DERIVED_FROM: frozenset[str] = frozenset(DERIVED_VIEWS)


def drive_health(reading: DriveReading, t_s: float | None = None) -> DriveHealth | None:
    """The /drive/health view of a drive reading (input current 0 where the device gives none).

    None when a figure is NaN or infinite: such a reading is the plausibility monitor's
    (it stops with FAULT), and JSON has no NaN, so it would not survive the pipe or a client.
    """
    figures = (reading.input_voltage_v, reading.motor_current_a, reading.input_current_a,
               reading.fet_temp_c, reading.motor_temp_c)
    if not all(v is None or math.isfinite(v) for v in figures):
        return None
    # a reading's own values (validated by its driver), of the fields' types: built ``trusted``
    fet, motor = reading.fet_temp_c, reading.motor_temp_c
    return trusted(
        DriveHealth,
        t_s=float(reading.t_s if t_s is None else t_s),
        input_voltage_v=float(reading.input_voltage_v),
        input_current_a=float(reading.input_current_a) if reading.input_current_a is not None else 0.0,
        motor_current_a=float(reading.motor_current_a),
        fet_temp_c=None if fet is None else float(fet),
        motor_temp_c=None if motor is None else float(motor),
        fault_code=int(reading.fault_code),
        fault_name=fault_name(reading.fault_code),
    )

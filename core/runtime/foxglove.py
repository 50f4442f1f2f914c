"""Foxglove's well-known message types, as the project's own models and JSON schemas.

Foxglove Studio recognises a channel by its schema *name* (``foxglove.FrameTransform``,
``foxglove.LocationFix``, ``foxglove.Log``) and uses the JSON schema for field lists. The
schemas below are written here, field for field, after Foxglove's published schemas
(``foxglove-sdk``, JSON encoding); the tests check them and every recorded message against
the copies kept in ``../shared/reference/foxglove-schemas/``. Times are ``{sec, nsec}``
since the Unix epoch; lengths in metres, angles in radians.

The converters at the bottom turn the project's messages into these types: the vehicle
pose from an estimate (``world`` -> ``base_link``), a GNSS fix, a supervisor event.
"""

from __future__ import annotations

import math
from enum import IntEnum
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from core.messages import (
    GnssFix,
    LeanSteerEstimate,
    SegwayEstimate,
    SimTruth,
    SupervisorEvent,
    SupervisorState,
)

WORLD_FRAME = "world"
BODY_FRAME = "base_link"
TRUTH_BODY_FRAME = "truth/base_link"
GNSS_FRAME = "gnss"


class _Fox(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class Time(_Fox):
    """A point in time: whole seconds and nanoseconds since the Unix epoch."""

    sec: int = Field(ge=0)
    nsec: int = Field(ge=0, le=999_999_999)

    @classmethod
    def from_ns(cls, ns: int) -> Time:
        ns = max(0, int(ns))
        return cls(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)

    def to_ns(self) -> int:
        return self.sec * 1_000_000_000 + self.nsec


class Vector3(_Fox):
    x: float
    y: float
    z: float


class Quaternion(_Fox):
    """Rotation as a unit quaternion (Foxglove order x, y, z, w)."""

    x: float
    y: float
    z: float
    w: float


class FrameTransform(_Fox):
    """Pose of ``child_frame_id`` in ``parent_frame_id`` (foxglove.FrameTransform)."""

    timestamp: Time
    parent_frame_id: str
    child_frame_id: str
    translation: Vector3
    rotation: Quaternion


class PositionCovarianceType(IntEnum):
    UNKNOWN = 0
    APPROXIMATED = 1
    DIAGONAL_KNOWN = 2
    KNOWN = 3


class LocationFix(_Fox):
    """A GNSS fix (foxglove.LocationFix); covariance in m^2, east-north-up, row-major."""

    timestamp: Time
    frame_id: str
    latitude: float
    longitude: float
    altitude: float
    position_covariance: tuple[float, float, float, float, float, float, float, float, float]
    position_covariance_type: PositionCovarianceType
    heading: float | None = None  # rad, clockwise from north
    velocity: Vector3 | None = None  # m/s, east-north-up


class LogLevel(IntEnum):
    UNKNOWN = 0
    DEBUG = 1
    INFO = 2
    WARNING = 3
    ERROR = 4
    FATAL = 5


class Log(_Fox):
    """A log line (foxglove.Log)."""

    timestamp: Time
    level: LogLevel
    message: str
    name: str
    file: str
    line: int = Field(ge=0)


# --------------------------------------------------------------------------- schemas

_TIME: dict[str, Any] = {
    "type": "object",
    "title": "time",
    "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999},
    },
}


def _vector3(description: str) -> dict[str, Any]:
    return {
        "title": "foxglove.Vector3",
        "description": description,
        "type": "object",
        "properties": {c: {"type": "number", "description": f"{c} component"} for c in "xyz"},
        "required": ["x", "y", "z"],
    }


def _enum(title: str, members: type[IntEnum], description: str) -> dict[str, Any]:
    return {
        "title": title,
        "description": description,
        "oneOf": [{"title": m.name, "const": int(m.value)} for m in members],
    }


FRAME_TRANSFORM_SCHEMA: dict[str, Any] = {
    "title": "foxglove.FrameTransform",
    "description": "Position and orientation of a child frame within a parent frame",
    "type": "object",
    "properties": {
        "timestamp": {**_TIME, "description": "Time of the transform"},
        "parent_frame_id": {"type": "string", "description": "Parent frame"},
        "child_frame_id": {"type": "string", "description": "Child frame"},
        "translation": _vector3("Origin of the child frame in the parent frame (m)"),
        "rotation": {
            "title": "foxglove.Quaternion",
            "description": "Orientation of the child frame in the parent frame",
            "type": "object",
            "properties": {c: {"type": "number", "description": f"{c} value"} for c in "xyzw"},
            "required": ["x", "y", "z", "w"],
        },
    },
    "required": ["timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation"],
}

LOCATION_FIX_SCHEMA: dict[str, Any] = {
    "title": "foxglove.LocationFix",
    "description": "A satellite navigation fix",
    "type": "object",
    "properties": {
        "timestamp": {**_TIME, "description": "Time of the fix"},
        "frame_id": {"type": "string", "description": "Frame of the antenna"},
        "latitude": {"type": "number", "description": "Latitude (deg)"},
        "longitude": {"type": "number", "description": "Longitude (deg)"},
        "altitude": {"type": "number", "description": "Altitude (m)"},
        "position_covariance": {
            "type": "array",
            "items": {"type": "number"},
            "minItems": 9,
            "maxItems": 9,
            "description": "Position covariance (m^2), east-north-up, row-major",
        },
        "position_covariance_type": _enum(
            "foxglove.PositionCovarianceType", PositionCovarianceType, "How the covariance is known"
        ),
        "heading": {"type": "number", "description": "Heading (rad), clockwise from north"},
        "velocity": _vector3("Velocity (m/s), east-north-up"),
        "color": {
            "title": "foxglove.Color",
            "description": "Display colour",
            "type": "object",
            "properties": {c: {"type": "number"} for c in "rgba"},
            "required": ["r", "g", "b", "a"],
        },
        "metadata": {
            "type": "array",
            "items": {
                "title": "foxglove.KeyValuePair",
                "type": "object",
                "properties": {"key": {"type": "string"}, "value": {"type": "string"}},
                "required": ["key", "value"],
            },
            "description": "Extra key-value pairs",
        },
    },
    "required": [
        "timestamp",
        "frame_id",
        "latitude",
        "longitude",
        "altitude",
        "position_covariance",
        "position_covariance_type",
    ],
}

LOG_SCHEMA: dict[str, Any] = {
    "title": "foxglove.Log",
    "description": "A log message",
    "type": "object",
    "properties": {
        "timestamp": {**_TIME, "description": "Time of the message"},
        "level": _enum("foxglove.LogLevel", LogLevel, "Severity"),
        "message": {"type": "string", "description": "Text"},
        "name": {"type": "string", "description": "Process or component"},
        "file": {"type": "string", "description": "Source file"},
        "line": {"type": "integer", "minimum": 0, "description": "Line in the file"},
    },
    "required": ["timestamp", "level", "message", "name", "file", "line"],
}

SCHEMAS: dict[str, dict[str, Any]] = {
    "foxglove.FrameTransform": FRAME_TRANSFORM_SCHEMA,
    "foxglove.LocationFix": LOCATION_FIX_SCHEMA,
    "foxglove.Log": LOG_SCHEMA,
}
SCHEMA_NAME_OF: dict[type[BaseModel], str] = {
    FrameTransform: "foxglove.FrameTransform",
    LocationFix: "foxglove.LocationFix",
    Log: "foxglove.Log",
}


# --------------------------------------------------------------------------- converters


def quaternion_from_euler(roll_rad: float, pitch_rad: float, yaw_rad: float) -> Quaternion:
    """Body-to-world rotation R = Rz(yaw) Ry(pitch) Rx(roll), as a unit quaternion.

    Roll about body +x (positive leaning right), pitch about +y, yaw about +z
    (counter-clockwise from east), as in ``core.messages``.
    """
    cr, sr = math.cos(roll_rad / 2), math.sin(roll_rad / 2)
    cp, sp = math.cos(pitch_rad / 2), math.sin(pitch_rad / 2)
    cy, sy = math.cos(yaw_rad / 2), math.sin(yaw_rad / 2)
    return Quaternion(
        w=cr * cp * cy + sr * sp * sy,
        x=sr * cp * cy - cr * sp * sy,
        y=cr * sp * cy + sr * cp * sy,
        z=cr * cp * sy - sr * sp * cy,
    )


def _finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


def pose_transform(
    estimate: LeanSteerEstimate | SegwayEstimate | SimTruth, stamp_ns: int, child: str = BODY_FRAME
) -> FrameTransform | None:
    """The vehicle pose as ``world`` -> ``child``; None when the pose is not finite.

    Lean-steer vehicles rotate by roll and yaw, the segway by pitch and yaw; the ground
    truth carries both. Height is 0: the frame sits on the ground under the vehicle.
    """
    if isinstance(estimate, LeanSteerEstimate):
        roll, pitch = estimate.roll_rad, 0.0
    elif isinstance(estimate, SegwayEstimate):
        roll, pitch = 0.0, estimate.pitch_rad
    else:
        roll, pitch = estimate.roll_rad, estimate.pitch_rad
    if not _finite(estimate.x_m, estimate.y_m, estimate.yaw_rad, roll, pitch):
        return None
    return FrameTransform(
        timestamp=Time.from_ns(stamp_ns),
        parent_frame_id=WORLD_FRAME,
        child_frame_id=child,
        translation=Vector3(x=estimate.x_m, y=estimate.y_m, z=0.0),
        rotation=quaternion_from_euler(roll, pitch, estimate.yaw_rad),
    )


def location_fix(fix: GnssFix, stamp_ns: int) -> LocationFix | None:
    """A GNSS fix as foxglove.LocationFix; None without a fix or with non-finite values.

    NAV-PVT gives the horizontal accuracy only: the covariance is approximated as
    h_acc^2 east and north and (2 h_acc)^2 up, the usual ratio for a u-blox receiver.
    The fix carries no altitude here, so altitude is 0.
    """
    if not fix.has_fix or not _finite(fix.lat_deg, fix.lon_deg, fix.h_acc_m, fix.speed_m_s, fix.heading_deg):
        return None
    h2 = fix.h_acc_m**2
    heading = math.radians(fix.heading_deg)
    return LocationFix(
        timestamp=Time.from_ns(stamp_ns),
        frame_id=GNSS_FRAME,
        latitude=fix.lat_deg,
        longitude=fix.lon_deg,
        altitude=0.0,
        position_covariance=(h2, 0.0, 0.0, 0.0, h2, 0.0, 0.0, 0.0, 4 * h2),
        position_covariance_type=PositionCovarianceType.APPROXIMATED,
        heading=heading,
        velocity=Vector3(
            x=fix.speed_m_s * math.sin(heading), y=fix.speed_m_s * math.cos(heading), z=0.0
        ),
    )


_EVENT_LEVEL = {
    SupervisorState.ESTOP: LogLevel.ERROR,
    SupervisorState.FAULT: LogLevel.FATAL,
    SupervisorState.STOPPING: LogLevel.WARNING,
}


def event_log(event: SupervisorEvent, stamp_ns: int) -> Log:
    """A supervisor event as a log line: ``READY -> RUNNING: reason [source]``."""
    if event.previous == event.state:
        text = f"{event.state}: {event.reason} [{event.source}]"
    else:
        text = f"{event.previous} -> {event.state}: {event.reason} [{event.source}]"
    if event.stop_category is not None:
        text += f" (stop category {event.stop_category})"
    return log_line(_EVENT_LEVEL.get(event.state, LogLevel.INFO), text, stamp_ns, name="supervisor")


def log_line(level: LogLevel, message: str, stamp_ns: int, name: str = "runtime") -> Log:
    return Log(
        timestamp=Time.from_ns(stamp_ns), level=level, message=message, name=name, file="", line=0
    )

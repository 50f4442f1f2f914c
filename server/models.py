"""Request and response models of the REST API (they are also what the OpenAPI document shows).

Requests are strict: unknown fields, wrong JSON types (``"1"`` for a number), NaN and
infinity are refused with 422 naming the field. Vehicle data reuses the models of
``core`` (config, messages, runtime API) so nothing is described twice.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from core.config import FieldChange, ScooterdeckConfig
from core.config_store import VersionInfo
from core.messages import SupervisorEvent, SupervisorState
from core.runtime.api import CalibrationProgress, RunInfo, RuntimeStatus
from core.runtime.start_checks import StartCheck
from server.control import MAX_SEQ, MAX_SEQ_STEP, ControlSnapshot


class RequestBody(BaseModel):
    """Base of every request body: strict types, no unknown fields, finite numbers."""

    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)


class ResponseBody(BaseModel):
    model_config = ConfigDict(extra="forbid")


LeaseId = Annotated[
    str, Field(min_length=8, max_length=128, description="The secret lease id from /api/control/acquire")
]


class ErrorResponse(ResponseBody):
    """Every error: ``detail`` is a sentence naming the reason, or a list naming each bad field."""

    detail: str | list[dict[str, Any]]


# --------------------------------------------------------------------------- session


class HealthResponse(ResponseBody):
    status: Literal["ok"] = "ok"
    version: str


class OkResponse(ResponseBody):
    ok: bool = True


class SessionResponse(ResponseBody):
    role: Literal["viewer", "operator"]
    estop_requires_token: bool


# --------------------------------------------------------------------------- control


class AcquireRequest(RequestBody):
    client_name: str | None = Field(
        None,
        min_length=1,
        max_length=64,
        pattern=r"^[^\x00-\x1f\x7f]+$",
        description="Shown to other operators (default: role@address)",
    )
    take_over: bool = Field(False, description="Take control from its current holder (who is told)")


class LeaseRequest(RequestBody):
    lease: LeaseId


class LeaseResponse(ResponseBody):
    lease: str = Field(description="Secret: send it with heartbeats, drive and start")
    holder: str
    since: str
    heartbeat_timeout_s: float
    heartbeat_interval_s: float = Field(description="Suggested heartbeat period (a quarter of the timeout)")
    took_over_from: str | None = Field(None, description="The holder this take-over took control from")
    took_over_running: bool = Field(False, description="Whether a run was going on at the take-over")


#: What GET /api/control answers: the control manager's own snapshot (one definition).
ControlStatus = ControlSnapshot


class HeartbeatResponse(ResponseBody):
    ok: bool
    heartbeat_timeout_s: float
    previous_age_s: float


# --------------------------------------------------------------------------- status


class StatusResponse(RuntimeStatus):
    """The runtime's status (``RuntimeStatus``, every field) plus what the server adds."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    control: ControlStatus
    calibration: CalibrationProgress
    server_time_s: float = Field(description="The server's monotonic clock (s)")
    loop_time_s: float = Field(description="The loop clock (s) at the same instant: message t_s are on it")


class StartChecksResponse(ResponseBody):
    """GET /api/run/checks: the pre-start checklist; Start is refused unless ``ready``."""

    ready: bool
    checks: list[StartCheck]
    problems: list[str] = Field(description="The supervisor's start problems, as Start would refuse them")


class EventsResponse(ResponseBody):
    events: list[SupervisorEvent]


# --------------------------------------------------------------------------- motion


class RunStartRequest(RequestBody):
    lease: LeaseId
    speed_m_s: float | None = Field(None, ge=-15, le=15, description="Speed set-point; default the config's")
    trajectory: str | None = Field(None, min_length=1, max_length=64, description="Trajectory to follow")


class RunStopRequest(RequestBody):
    reason: str = Field("operator stop", min_length=1, max_length=200)


class StateResponse(ResponseBody):
    state: SupervisorState
    reason: str


class EstopResponse(StateResponse):
    note: str | None = Field(None, description="Set when the request body was ignored")


class DriveRequest(RequestBody):
    lease: LeaseId
    seq: int = Field(
        ge=0, le=MAX_SEQ, description=f"Strictly increasing per lease, at most {MAX_SEQ_STEP} above the last one"
    )
    t_s: float = Field(ge=0, le=1e12, description="The client's monotonic clock when sent (s)")
    speed_m_s: float = Field(0.0, ge=-15, le=15, description="Speed set-point (negative: segway backward)")
    turn: float = Field(0.0, ge=-1, le=1, description="-1 full left .. 1 full right")
    follow_trajectory: bool = False


class DriveResponse(ResponseBody):
    accepted: bool
    seq: int
    reason: str | None = Field(None, description="Why a dropped command was dropped")


# --------------------------------------------------------------------------- config


class ConfigSaved(ResponseBody):
    version: VersionInfo
    applied: bool = Field(description="True when the runtime now uses it")


class VersionDocument(ResponseBody):
    info: VersionInfo
    config: ScooterdeckConfig


class DiffResponse(ResponseBody):
    a: int
    b: int
    changes: list[FieldChange]


class RollbackRequest(RequestBody):
    version: int = Field(ge=1, le=10**9)


# --------------------------------------------------------------------------- calibration


class GyroCalibrationRequest(RequestBody):
    duration_s: float = Field(ge=0.5, le=120, description="Keep the vehicle still this long")


class AccelCalibrationRequest(RequestBody):
    offset_x_m_s2: float = Field(ge=-5, le=5)
    offset_y_m_s2: float = Field(ge=-5, le=5)
    offset_z_m_s2: float = Field(ge=-5, le=5)


# --------------------------------------------------------------------------- logs


class LogsResponse(ResponseBody):
    logs: list[RunInfo]


class DeletedResponse(ResponseBody):
    deleted: str


__all__ = [
    "AccelCalibrationRequest",
    "AcquireRequest",
    "CalibrationProgress",
    "ConfigSaved",
    "ControlStatus",
    "DeletedResponse",
    "DiffResponse",
    "DriveRequest",
    "DriveResponse",
    "ErrorResponse",
    "EstopResponse",
    "EventsResponse",
    "GyroCalibrationRequest",
    "HealthResponse",
    "HeartbeatResponse",
    "LeaseRequest",
    "LeaseResponse",
    "LogsResponse",
    "OkResponse",
    "RollbackRequest",
    "RunInfo",
    "RunStartRequest",
    "RunStopRequest",
    "SessionResponse",
    "StartCheck",
    "StartChecksResponse",
    "StateResponse",
    "StatusResponse",
    "VersionDocument",
]

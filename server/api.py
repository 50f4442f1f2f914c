"""The REST routes: status, control ownership, motion, e-stop, configuration, calibration, logs.

Every route talks to the vehicle only through ``RuntimeApi``. A refusal by the
supervisor (``Refused``) is a 409 carrying its reason; a bad field is a 422 naming it;
a missing or wrong token 401; too small a role 403. Nothing changes on any refusal.
Routes that touch the disk run on the thread pool; the e-stop route runs on the event
loop and calls the runtime's lock-free ``estop`` directly.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import re
import threading
import time
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Annotated, Any, Protocol

from fastapi import APIRouter, Depends, HTTPException, Query, Request, Response
from fastapi import Path as PathParam
from fastapi.responses import FileResponse
from starlette.concurrency import run_in_threadpool
from starlette.requests import ClientDisconnect

from core.config import (
    AccelCalibration,
    ConfigError,
    GyroCalibration,
    ScooterdeckConfig,
    config_schema,
    non_live_changes,
    parse_config,
)
from core.config_store import ConfigStore, StoreError, VersionInfo
from core.messages import OperatorCommand, SupervisorState
from core.runtime.api import CalibrationProgress, CalibrationResult, Refused, RunInfo, RuntimeApi
from core.runtime.bus import TopicBus
from server.auth import Principal, Role, TokenSet, logout_cookie, principal_of
from server.auth import operator as operator_dependency
from server.auth import viewer as viewer_dependency
from server.control import ControlError, ControlManager, ControlSnapshot
from server.models import (
    AccelCalibrationRequest,
    AcquireRequest,
    ConfigSaved,
    ControlStatus,
    DeletedResponse,
    DiffResponse,
    DriveRequest,
    DriveResponse,
    ErrorResponse,
    EstopResponse,
    EventsResponse,
    GyroCalibrationRequest,
    HealthResponse,
    HeartbeatResponse,
    LeaseRequest,
    LeaseResponse,
    LogsResponse,
    OkResponse,
    RollbackRequest,
    RunStartRequest,
    RunStopRequest,
    SessionResponse,
    StateResponse,
    StatusResponse,
    VersionDocument,
)
from server.settings import COOKIE_NAME, ServerSettings

#: The e-stop reads at most this much of its body: a stop request is never refused for its size.
ESTOP_BODY_BYTES = 4096
#: Recording names: letters, digits, '_' and '-', in dot-separated parts (no '/', no '..').
SERVER_VERSION = "0.1.0"
LOG_NAME_RE = re.compile(r"^[A-Za-z0-9_-]+(?:\.[A-Za-z0-9_-]+)*$")


class ServedRuntime(RuntimeApi, Protocol):
    """A runtime the server can serve: the RuntimeApi, its topic bus and its loop clock."""

    @property
    def bus(self) -> TopicBus: ...

    def now(self) -> float:
        """The loop clock (s), on which operator commands are stamped."""
        ...


@dataclass
class ServerContext:
    """Everything a route needs; one per app (``app.state.ctx``)."""

    runtime: ServedRuntime
    bus: TopicBus
    store: ConfigStore
    settings: ServerSettings
    tokens: TokenSet
    control: ControlManager
    config_lock: threading.RLock = field(default_factory=threading.RLock)
    accepted_gyro: CalibrationResult | None = None


async def context(request: Request) -> ServerContext:
    """The app's context (async: FastAPI would run a plain function on the thread pool)."""
    ctx: ServerContext = request.app.state.ctx
    return ctx


Ctx = Annotated[ServerContext, Depends(context)]
Viewer = Annotated[Principal, Depends(viewer_dependency)]
Operator = Annotated[Principal, Depends(operator_dependency)]


def _errors(*codes: int) -> dict[int | str, dict[str, Any]]:
    text = {
        400: "The body is not JSON text (e.g. not UTF-8)",
        401: "Missing or wrong token",
        403: "Token of too small a role, or a cross-origin request",
        404: "No such item",
        409: "Refused: the reason says why (nothing changed)",
        413: "Request body too large",
        416: "Range not satisfiable",
        422: "A field is missing, unknown, of the wrong type or out of range",
        501: "This runtime cannot answer that",
    }
    return {c: {"model": ErrorResponse, "description": text[c]} for c in codes}


def field_error(location: str, field_name: str, message: str, kind: str = "value_error") -> HTTPException:
    """A 422 shaped like FastAPI's own validation errors."""
    return HTTPException(422, detail=[{"loc": [location, field_name], "msg": message, "type": kind}])


def _refused(exc: Refused | ControlError) -> HTTPException:
    if isinstance(exc, ControlError):
        return HTTPException(exc.status, detail=exc.reason)
    return HTTPException(409, detail=exc.reason)


def client_label(request: Request, principal: Principal | None) -> str:
    host = request.client.host if request.client else "unknown"
    return f"{principal.role if principal else 'anonymous'}@{host}"


router = APIRouter(prefix="/api")

# --------------------------------------------------------------------------- session


@router.get("/health", response_model=HealthResponse, tags=["session"])
async def health() -> HealthResponse:
    """Liveness; needs no token."""
    return HealthResponse(version=SERVER_VERSION)


@router.get("/auth/whoami", response_model=SessionResponse, responses=_errors(401), tags=["session"])
async def session(ctx: Ctx, principal: Viewer) -> SessionResponse:
    """The role of the caller's token."""
    return SessionResponse(
        role=principal.role.value, estop_requires_token=ctx.runtime.config.safety.estop_requires_token
    )


@router.post("/auth/logout", response_model=OkResponse, tags=["session"])
async def logout(request: Request, response: Response) -> OkResponse:
    """End the browser's session (a copy of its cookie stops working) and forget the cookie."""
    request.app.state.sessions.revoke(request.cookies.get(COOKIE_NAME))
    response.headers["set-cookie"] = logout_cookie()
    return OkResponse()


# --------------------------------------------------------------------------- status


def _control_status(snap: ControlSnapshot) -> ControlStatus:
    return snap


@router.get("/status", response_model=StatusResponse, responses=_errors(401), tags=["status"])
def status(ctx: Ctx, _: Viewer) -> StatusResponse:
    """Supervisor state and reason, vehicle, drivers, run, loop timing, control, calibration."""
    st = ctx.runtime.status()
    return StatusResponse(
        **dict(st),
        control=_control_status(ctx.control.snapshot()),
        calibration=ctx.runtime.gyro_calibration(),
        server_time_s=time.monotonic(),
        loop_time_s=ctx.runtime.now(),
    )


@router.get("/events", response_model=EventsResponse, responses=_errors(401, 422), tags=["status"])
def events(ctx: Ctx, _: Viewer, limit: Annotated[int, Query(ge=1, le=1000)] = 100) -> EventsResponse:
    """The newest supervisor transitions, oldest first."""
    return EventsResponse(events=list(ctx.runtime.events(limit)))


# --------------------------------------------------------------------------- control


@router.get("/control", response_model=ControlStatus, responses=_errors(401), tags=["control"])
def control_status(ctx: Ctx, _: Viewer) -> ControlStatus:
    """Who holds control, and how old its newest heartbeat is."""
    return _control_status(ctx.control.snapshot())


@router.post(
    "/control/acquire", response_model=LeaseResponse, responses=_errors(400, 401, 413, 403, 409, 422), tags=["control"]
)
def acquire(ctx: Ctx, principal: Operator, request: Request, body: AcquireRequest | None = None) -> LeaseResponse:
    """Take control. 409 if another operator holds it, unless ``take_over`` (the holder is told)."""
    body = body or AcquireRequest()
    try:
        lease = ctx.control.acquire(body.client_name or client_label(request, principal), body.take_over)
    except ControlError as exc:
        raise _refused(exc) from None
    timeout = ctx.control.timeout_s
    return LeaseResponse(
        lease=lease.lease_id,
        holder=lease.holder,
        since=lease.acquired_at,
        heartbeat_timeout_s=timeout,
        heartbeat_interval_s=timeout / 4,
        took_over_from=lease.took_over_from,
        took_over_running=lease.took_over_running,
    )


@router.post(
    "/control/release", response_model=ControlStatus, responses=_errors(400, 401, 413, 403, 409, 422), tags=["control"]
)
def release(ctx: Ctx, _: Operator, body: LeaseRequest) -> ControlStatus:
    """Give control back; a run in progress is stopped first (controlled stop)."""
    try:
        ctx.control.release(body.lease)
    except ControlError as exc:
        raise _refused(exc) from None
    return _control_status(ctx.control.snapshot())


@router.post(
    "/control/heartbeat",
    response_model=HeartbeatResponse,
    responses=_errors(400, 401, 413, 403, 409, 422),
    tags=["control"],
)
async def heartbeat(ctx: Ctx, _: Operator, body: LeaseRequest) -> HeartbeatResponse:
    """The holder's heartbeat over REST (the control websocket is the usual way)."""
    try:
        age = ctx.control.heartbeat(body.lease)
    except ControlError as exc:
        raise _refused(exc) from None
    return HeartbeatResponse(ok=True, heartbeat_timeout_s=ctx.control.timeout_s, previous_age_s=age)


# --------------------------------------------------------------------------- motion


def _state(ctx: ServerContext) -> StateResponse:
    st = ctx.runtime.status()
    return StateResponse(state=st.state, reason=st.reason)


@router.post(
    "/run/start", response_model=StateResponse, responses=_errors(400, 401, 413, 403, 409, 422), tags=["motion"]
)
def run_start(ctx: Ctx, _: Operator, body: RunStartRequest) -> StateResponse:
    """Start a run: only the control holder, with a fresh heartbeat; the supervisor checks the rest."""
    if body.speed_m_s is not None:
        check_drive_speed(ctx, body.speed_m_s, "body")
    try:
        ctx.control.require_fresh(body.lease)
        ctx.runtime.start_run(body.speed_m_s, body.trajectory)
    except (Refused, ControlError) as exc:
        raise _refused(exc) from None
    return _state(ctx)


@router.post(
    "/run/stop", response_model=StateResponse, responses=_errors(400, 401, 413, 403, 409, 422), tags=["motion"]
)
def run_stop(ctx: Ctx, _: Operator, body: RunStopRequest | None = None) -> StateResponse:
    """Controlled stop to standstill; any operator may stop."""
    try:
        ctx.runtime.stop_run((body or RunStopRequest()).reason)
    except Refused as exc:
        raise _refused(exc) from None
    return _state(ctx)


def _clean_reason(value: Any) -> str | None:
    if not isinstance(value, str):
        return None
    text = "".join(c for c in value if c.isprintable()).strip()
    return text[:200] or None


ESTOP_OPENAPI: dict[str, Any] = {
    "requestBody": {
        "required": False,
        "description": (
            'Optional: {"reason": "..."} (at most 200 characters are kept). The e-stop latches '
            "before the body is read; any other body, however malformed, nested or large, is "
            "ignored and the e-stop holds anyway."
        ),
        "content": {"application/json": {"schema": {}}},
    }
}
#: Longest the e-stop waits for the head of its body after it has latched (s).
ESTOP_BODY_WAIT_S = 1.0
DEFAULT_ESTOP_REASON = "remote e-stop"


def estop_reason(head: bytes) -> tuple[str | None, str | None]:
    """The reason in an e-stop body (or None) and a note when the body was ignored; never raises."""
    if not head.strip():
        return None, None
    try:
        data = json.loads(head) if len(head) <= ESTOP_BODY_BYTES else None
    except (ValueError, RecursionError):  # deep nesting raises RecursionError, not ValueError
        data = None
    reason = _clean_reason(data.get("reason")) if isinstance(data, dict) else None
    if reason is None:
        return None, 'body ignored (expected {"reason": string}); stopped anyway'
    return reason, None


async def read_head(request: Request, limit: int, timeout_s: float) -> bytes:
    """At most about ``limit`` bytes of the body, within ``timeout_s``; whatever came on failure."""
    head = bytearray()

    async def read() -> None:
        with contextlib.suppress(ClientDisconnect):
            async for chunk in request.stream():
                head.extend(chunk)
                if len(head) > limit:
                    return

    with contextlib.suppress(TimeoutError, Exception):
        await asyncio.wait_for(read(), timeout_s)
    return bytes(head)


#: The e-stop routes alone: in the main app, and on the optional dedicated e-stop listener.
estop_router = APIRouter(prefix="/api")


@estop_router.post("/estop", response_model=EstopResponse, responses=_errors(401), tags=["motion"],
                   openapi_extra=ESTOP_OPENAPI)
@estop_router.post("/estop/", response_model=EstopResponse, responses=_errors(401), tags=["motion"],
                   include_in_schema=False)
async def estop(ctx: Ctx, request: Request) -> EstopResponse:
    """Latch an e-stop. Needs no token unless ``safety.estop_requires_token`` (then any valid token).

    Latches first, from the request's head alone; only then reads (at most 4 KiB, at most a
    second) and parses the body, whose ``reason`` the supervisor records with the stop.
    Never refused for its body.
    """
    principal = principal_of(request)
    if ctx.runtime.config.safety.estop_requires_token and principal is None:
        raise HTTPException(
            401,
            detail="invalid or missing token (safety.estop_requires_token is set)",
            headers={"WWW-Authenticate": "Bearer"},
        )
    source = f"estop:{client_label(request, principal)}"
    requested = time.monotonic()
    ctx.runtime.estop(DEFAULT_ESTOP_REASON, source)
    reason, note = estop_reason(await read_head(request, ESTOP_BODY_BYTES, ESTOP_BODY_WAIT_S))
    if reason is not None:
        ctx.runtime.estop(reason, source)  # latched already: the supervisor keeps it as a note
    return await latched_state(ctx, requested, note)


async def latched_state(ctx: ServerContext, requested_mono: float, note: str | None) -> EstopResponse:
    """The state once the loop has latched the e-stop (bounded wait), for the e-stop's answer.

    A script reading "IDLE" back would think the stop was lost, so the answer waits (a few
    control periods at most) for the latched state.
    """
    deadline = requested_mono + min(0.25, max(0.05, 5 * ctx.runtime.config.tasks.control_period_s))
    st = ctx.runtime.status()
    while st.state != SupervisorState.ESTOP and time.monotonic() < deadline:
        await asyncio.sleep(0.001)
        st = ctx.runtime.status()
    return EstopResponse(state=st.state, reason=st.reason, note=note)


@router.post("/estop/reset", response_model=StateResponse, responses=_errors(401, 403, 409), tags=["motion"])
def estop_reset(ctx: Ctx, principal: Operator, request: Request) -> StateResponse:
    """Reset a latched e-stop to READY (never restarts motion)."""
    try:
        ctx.runtime.reset_estop(client_label(request, principal))
    except Refused as exc:
        raise _refused(exc) from None
    return _state(ctx)


@router.post("/sim/stand-up", response_model=StateResponse, responses=_errors(401, 403, 409), tags=["motion"])
def sim_stand_up(ctx: Ctx, principal: Operator, request: Request) -> StateResponse:
    """Simulation only: stand a fallen or tilted vehicle back up at rest (409 on hardware or in motion)."""
    try:
        ctx.runtime.stand_up(client_label(request, principal))
    except Refused as exc:
        raise _refused(exc) from None
    return _state(ctx)


@router.post("/run/catch", response_model=StateResponse, responses=_errors(401, 403, 409), tags=["motion"])
def run_catch(ctx: Ctx, principal: Operator, request: Request) -> StateResponse:
    """Confirm that the vehicle is caught: the stop holding the catch speed cuts the drive and centres the
    steering (409 when no stop waits for a catch)."""
    try:
        ctx.runtime.catch_vehicle(client_label(request, principal))
    except Refused as exc:
        raise _refused(exc) from None
    return _state(ctx)


def loop_command(ctx: ServerContext, speed_m_s: float, turn: float, follow: bool) -> OperatorCommand:
    """An operator command stamped on the runtime's clock."""
    return OperatorCommand(t_s=ctx.runtime.now(), speed_m_s=speed_m_s, turn=turn, follow_trajectory=follow)


def speed_problem(ctx: ServerContext, speed_m_s: float) -> str | None:
    """Why a speed set-point is out of the configured range, or None."""
    limit = ctx.runtime.config.safety.max_speed_m_s
    if abs(speed_m_s) > limit:
        return f"must be within ±{limit} m/s (safety.max_speed_m_s)"
    return None


def check_drive_speed(ctx: ServerContext, speed_m_s: float, location: str) -> None:
    problem = speed_problem(ctx, speed_m_s)
    if problem:
        raise field_error(location, "speed_m_s", problem)


@router.post("/drive", response_model=DriveResponse, responses=_errors(400, 401, 413, 403, 409, 422), tags=["motion"])
async def drive(ctx: Ctx, _: Operator, body: DriveRequest) -> DriveResponse:
    """One drive command from the control holder; stale or out-of-order ones are dropped (200, accepted false)."""
    check_drive_speed(ctx, body.speed_m_s, "body")
    try:
        verdict = ctx.control.drive(
            body.lease,
            body.seq,
            body.t_s,
            lambda: loop_command(ctx, body.speed_m_s, body.turn, body.follow_trajectory),
        )
    except (Refused, ControlError) as exc:
        raise _refused(exc) from None
    return DriveResponse(accepted=verdict.accepted, seq=body.seq, reason=verdict.reason)


# --------------------------------------------------------------------------- configuration


def config_problems(exc: ConfigError) -> list[dict[str, Any]]:
    """ConfigError as a FastAPI-style 422 detail, with the field's dotted path, unit and range."""
    out = []
    for p in exc.problems:
        loc: list[str | int] = ["body", *p.loc]
        out.append(
            {
                "loc": loc,
                "path": p.path,
                "msg": p.message,
                "type": "config",
                "value": p.value,
                "unit": p.unit,
                "allowed": p.allowed,
            }
        )
    return out


def save_and_apply(ctx: ServerContext, new: ScooterdeckConfig, author: str, source: str) -> ConfigSaved:
    """Apply ``new`` to the runtime, then save it as the next version; nothing changes on refusal."""
    with ctx.config_lock:
        current = ctx.runtime.config
        if ctx.runtime.status().state == SupervisorState.RUNNING:
            fixed = non_live_changes(current, new)
            if fixed:
                shown = ", ".join(fixed[:10]) + (f" and {len(fixed) - 10} more" if len(fixed) > 10 else "")
                raise HTTPException(
                    409, detail=f"while RUNNING only live-tunable fields may change; not live-tunable: {shown}"
                )
        previous_version = ctx.store.latest_version()
        try:
            ctx.runtime.apply_config(new, (previous_version or 0) + 1)
        except Refused as exc:
            raise _refused(exc) from None
        try:
            info = ctx.store.save(new, author=author, source=source)
        except OSError as exc:
            ctx.runtime.apply_config(current, previous_version)
            raise HTTPException(507, detail=f"cannot save the config: {exc.strerror}") from None
        if info.version != (previous_version or 0) + 1:
            ctx.runtime.apply_config(new, info.version)
        return ConfigSaved(version=info, applied=True)


@router.get("/config", response_model=ScooterdeckConfig, responses=_errors(401), tags=["config"])
def get_config(ctx: Ctx, _: Viewer) -> ScooterdeckConfig:
    """The document the runtime uses now."""
    return ctx.runtime.config


@router.put(
    "/config",
    response_model=ConfigSaved,
    responses=_errors(400, 401, 403, 409, 413, 422),
    tags=["config"],
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {"application/json": {"schema": {"$ref": "#/components/schemas/ScooterdeckConfig"}}},
        }
    },
)
async def put_config(ctx: Ctx, principal: Operator, request: Request) -> ConfigSaved:
    """Replace the whole document.

    422 names each bad field; while RUNNING, 409 unless only live-tunable fields change.
    """
    try:
        raw = await request.body()
    except ClientDisconnect:
        raise HTTPException(400, detail="the client went away while sending the body") from None
    try:
        data = json.loads(raw)
    except ValueError:
        raise HTTPException(
            422, detail=[{"loc": ["body"], "msg": "the body is not valid JSON", "type": "json"}]
        ) from None
    try:
        new = parse_config(data, "request body")
    except ConfigError as exc:
        raise HTTPException(422, detail=config_problems(exc)) from None
    return await run_in_threadpool(save_and_apply, ctx, new, client_label(request, principal), "PUT /api/config")


@router.get("/config/schema", response_model=dict[str, Any], responses=_errors(401), tags=["config"])
def get_config_schema(_: Viewer) -> dict[str, Any]:
    """The JSON schema of the document, with units, ranges and live-tunable flags."""
    return config_schema()


@router.get("/config/versions", response_model=list[VersionInfo], responses=_errors(401), tags=["config"])
def versions(ctx: Ctx, _: Viewer) -> list[VersionInfo]:
    """Every saved version, oldest first."""
    return ctx.store.versions()


VersionNumber = Annotated[int, PathParam(ge=1, le=10**9)]


@router.get("/config/versions/{n}", response_model=VersionDocument, responses=_errors(401, 404, 422), tags=["config"])
def version(ctx: Ctx, _: Viewer, n: VersionNumber) -> VersionDocument:
    """One saved version and its document."""
    try:
        return VersionDocument(info=ctx.store.info(n), config=ctx.store.get(n))
    except StoreError:
        raise HTTPException(404, detail=f"no config version {n}") from None
    except ConfigError as exc:
        raise HTTPException(409, detail=f"version {n} is no longer a valid config: {exc}") from None


@router.get("/config/diff", response_model=DiffResponse, responses=_errors(401, 404, 422), tags=["config"])
def diff(
    ctx: Ctx,
    _: Viewer,
    a: Annotated[int, Query(ge=1, le=10**9)],
    b: Annotated[int, Query(ge=1, le=10**9)],
) -> DiffResponse:
    """Field-by-field difference between versions ``a`` and ``b``."""
    try:
        return DiffResponse(a=a, b=b, changes=ctx.store.diff(a, b))
    except StoreError as exc:
        raise HTTPException(404, detail=str(exc)) from None


@router.post(
    "/config/rollback",
    response_model=ConfigSaved,
    responses=_errors(400, 401, 413, 403, 404, 409, 422),
    tags=["config"],
)
def rollback(ctx: Ctx, principal: Operator, request: Request, body: RollbackRequest) -> ConfigSaved:
    """A new version with the content of ``version`` (the same RUNNING rule as PUT)."""
    try:
        old = ctx.store.get(body.version)
    except StoreError:
        raise HTTPException(404, detail=f"no config version {body.version}") from None
    except ConfigError as exc:
        raise HTTPException(409, detail=f"version {body.version} is no longer a valid config: {exc}") from None
    return save_and_apply(ctx, old, client_label(request, principal), f"rollback to version {body.version}")


# --------------------------------------------------------------------------- calibration


@router.post(
    "/calibration/gyro",
    response_model=CalibrationProgress,
    responses=_errors(400, 401, 413, 403, 409, 422),
    tags=["calibration"],
)
def start_gyro(ctx: Ctx, _: Operator, body: GyroCalibrationRequest) -> CalibrationProgress:
    """Start measuring the gyro bias and noise; the vehicle must be still and READY or IDLE."""
    try:
        ctx.runtime.start_gyro_calibration(body.duration_s)
    except Refused as exc:
        raise _refused(exc) from None
    return ctx.runtime.gyro_calibration()


@router.get("/calibration/gyro", response_model=CalibrationProgress, responses=_errors(401), tags=["calibration"])
def gyro_progress(ctx: Ctx, _: Viewer) -> CalibrationProgress:
    """Progress, then the result (bias and noise per axis) or the reason it was rejected."""
    return ctx.runtime.gyro_calibration()


def _now_iso() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


@router.post(
    "/calibration/gyro/accept",
    response_model=ConfigSaved,
    responses=_errors(401, 403, 409),
    tags=["calibration"],
)
def accept_gyro(ctx: Ctx, principal: Operator, request: Request) -> ConfigSaved:
    """Make the finished calibration's result a new config version."""
    with ctx.config_lock:
        progress = ctx.runtime.gyro_calibration()
        result = progress.result
        if progress.state != "done" or result is None:
            raise HTTPException(409, detail=f"no finished gyro calibration to accept (state {progress.state})")
        if ctx.accepted_gyro == result:
            raise HTTPException(409, detail="this calibration result was already accepted")
        config = ctx.runtime.config
        values = {
            "bias_x_rad_s": result.bias_rad_s[0],
            "bias_y_rad_s": result.bias_rad_s[1],
            "bias_z_rad_s": result.bias_rad_s[2],
            "noise_x_rad_s": result.noise_rad_s[0],
            "noise_y_rad_s": result.noise_rad_s[1],
            "noise_z_rad_s": result.noise_rad_s[2],
        }
        try:
            gyro = GyroCalibration.model_validate({"obtained_at": _now_iso(), "method": "gyro-calibration", **values})
        except ValueError as exc:
            raise HTTPException(409, detail=f"the calibration result is out of range: {exc}") from None
        new = with_calibration(config, gyro=gyro)
        saved = save_and_apply(ctx, new, client_label(request, principal), "gyro calibration")
        ctx.accepted_gyro = result
        return saved


def with_calibration(config: ScooterdeckConfig, **parts: Any) -> ScooterdeckConfig:
    """``config`` with some calibration parts replaced, validated as a whole document."""
    calibration = config.calibration.model_copy(update=parts)
    new = config.model_copy(update={"calibration": calibration})
    return parse_config(new.model_dump(mode="json"), "calibration")


@router.put(
    "/calibration/accel",
    response_model=ConfigSaved,
    responses=_errors(400, 401, 413, 403, 409, 422),
    tags=["calibration"],
)
def set_accel(ctx: Ctx, principal: Operator, request: Request, body: AccelCalibrationRequest) -> ConfigSaved:
    """Accelerometer offsets set by hand (as in the thesis); a new config version."""
    config = ctx.runtime.config
    accel = AccelCalibration(obtained_at=_now_iso(), method="manual", **body.model_dump())
    new = with_calibration(config, accel=accel)
    return save_and_apply(ctx, new, client_label(request, principal), "accelerometer offsets")


# --------------------------------------------------------------------------- logs

LogName = Annotated[
    str,
    PathParam(min_length=1, max_length=128, pattern=LOG_NAME_RE.pattern, description="A name from GET /api/logs"),
]


def _inside(path: Path, root: Path) -> bool:
    try:
        return path.resolve().is_relative_to(root.resolve())
    except (OSError, RuntimeError):
        return False


def find_log(ctx: ServerContext, name: str) -> RunInfo:
    """The recording called ``name``: 422 for a malformed name, 404 for an unknown one."""
    if not LOG_NAME_RE.fullmatch(name):
        raise field_error("path", "name", "a log name is letters, digits, '_' and '-' in dot-separated parts")
    for info in ctx.runtime.runs():
        if info.name == name:
            return info
    raise HTTPException(404, detail=f"no log named {name!r}")


def _checked_file(ctx: ServerContext, path: Path, name: str) -> Path:
    if not _inside(path, ctx.settings.data_dir) or not path.is_file():
        raise HTTPException(404, detail=f"no log named {name!r}")
    return path


def log_file(ctx: ServerContext, name: str) -> Path:
    """The MCAP of ``name``, inside the data directory, or 404."""
    try:
        path = ctx.runtime.run_path(name)
    except (ValueError, OSError):
        raise HTTPException(404, detail=f"no log named {name!r}") from None
    return _checked_file(ctx, path, name)


@router.get("/logs", response_model=LogsResponse, responses=_errors(401), tags=["logs"])
def logs(ctx: Ctx, _: Viewer) -> LogsResponse:
    """Every recording: name, start, duration, size, vehicle, recovered, active."""
    return LogsResponse(logs=ctx.runtime.runs())


MCAP_RESPONSE: dict[int | str, dict[str, Any]] = {
    200: {"content": {"application/octet-stream": {}}, "description": "The MCAP file"},
    206: {"content": {"application/octet-stream": {}}, "description": "The requested byte range"},
    **_errors(401, 404, 409, 416, 422),
}


@router.get("/logs/{name}", response_class=FileResponse, responses=MCAP_RESPONSE, tags=["logs"])
def download_log(ctx: Ctx, _: Viewer, name: LogName) -> FileResponse:
    """The MCAP file; honours ``Range`` (206) so a broken download resumes."""
    info = find_log(ctx, name)
    if info.active:
        raise HTTPException(409, detail=f"{name!r} is being recorded; download it when the run has ended")
    path = log_file(ctx, name)
    return FileResponse(path, media_type="application/octet-stream", filename=path.name)


@router.get(
    "/logs/{name}/csv",
    response_class=FileResponse,
    responses={
        200: {"content": {"text/csv": {}}, "description": "One row per control cycle"},
        **_errors(401, 404, 409, 422),
    },
    tags=["logs"],
)
def download_csv(ctx: Ctx, _: Viewer, name: LogName) -> FileResponse:
    """The run as CSV (the thesis' log format)."""
    info = find_log(ctx, name)
    if info.active:
        raise HTTPException(409, detail=f"{name!r} is being recorded; export it when the run has ended")
    log_file(ctx, name)
    try:
        csv_path = ctx.runtime.export_csv(name)
    except Refused as exc:
        raise _refused(exc) from None
    except (ValueError, OSError) as exc:
        raise HTTPException(404, detail=f"cannot export {name!r}: {exc}") from None
    path = _checked_file(ctx, csv_path, name)
    return FileResponse(path, media_type="text/csv", filename=path.name)


@router.delete(
    "/logs/{name}", response_model=DeletedResponse, responses=_errors(401, 403, 404, 409, 422), tags=["logs"]
)
def delete_log(ctx: Ctx, _: Operator, name: LogName) -> DeletedResponse:
    """Delete a recording (never the one being recorded)."""
    info = find_log(ctx, name)
    if info.active:
        raise HTTPException(409, detail=f"{name!r} is being recorded and cannot be deleted")
    log_file(ctx, name)
    try:
        ctx.runtime.delete_run(name)
    except Refused as exc:
        raise _refused(exc) from None
    except (ValueError, OSError):
        raise HTTPException(404, detail=f"no log named {name!r}") from None
    return DeletedResponse(deleted=name)


__all__ = ["ESTOP_BODY_BYTES", "Role", "ServerContext", "estop_router", "router"]

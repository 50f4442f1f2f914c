"""The two websockets: ``/ws/telemetry`` (topics, thinned per client) and ``/ws/control``.

Both authenticate by the login cookie or, without it, by a first message
``{"type": "auth", "token": "..."}`` within a few seconds; the server then sends
``{"type": "hello", "role": "operator"|"viewer", ...}``. A refused login gets an error
frame and close code 4401 (4403 for a cross-origin page). Every client frame is a JSON
object with a ``type``; anything else (binary, not JSON, unknown type, bad fields) gets
``{"type": "error", "id": <echo>, "detail": "..."}`` and changes nothing; the connection
stays up. An ``auth`` message after login is acknowledged and ignored.

Telemetry (viewer): ``/ws/telemetry?topics=/estimate,/controller&rate_hz=20`` (default:
every topic, 20 Hz; at most 100 Hz; each topic's browser thinning from the registry
applies too). Frames::

    {"type": "telemetry", "messages": [{"topic": "/estimate", "t_s": 12.34, "seq": 991,
                                        "data": {...the message model as JSON...}}, ...]}

Each frame holds the newest message of every subscribed topic that changed since the
previous frame, plus every queued event (``/supervisor/events``, ``/log``). A client that
reads slowly loses old messages, never slows another client or the loop. Re-subscribe
with ``{"type": "subscribe", "topics": [...], "rate_hz": 10}``.

Control (operator; a viewer may only send ``estop``). Client messages; ``id`` is optional
and echoed::

    {"type": "acquire", "id": 1, "client_name": "panel", "take_over": false}
    {"type": "attach", "lease": "..."}          # after a reconnect, with the lease held
    {"type": "release"}
    {"type": "heartbeat", "seq": 17}            # well inside safety.heartbeat_timeout_s
    {"type": "drive", "seq": 42, "t_s": 1234.5, "speed_m_s": 2.0, "turn": 0.1,
     "follow_trajectory": false}                # t_s: the client's monotonic clock, s
    {"type": "estop", "reason": "..."}          # never refused; a bad body still stops

Each gets ``{"type": "ack", "of": <type>, "id": <echo>, "seq": <echo>, "ok": true|false,
...}``; when ``ok`` is false, ``status`` (409, 403, 422) and ``detail`` say why. The acquire
ack carries ``lease``; acquire and attach bind this connection to the lease, so later
heartbeats and drives need no lease field (a ``lease`` field may still be given). A drive
ack carries ``accepted`` and, for a dropped command, ``reason`` (stale, out of order). The
heartbeat ack carries the supervisor ``state`` and ``reason``. The server pushes
``{"type": "control_lost", "holder": <new holder or null>, "reason": "..."}`` to a holder
whose control was taken over, and ``{"type": "superseded", ...}`` to a connection replaced
by a reconnect on the same lease.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import re
import time
from collections.abc import Callable
from typing import Annotated, Any, Literal

from fastapi import APIRouter, WebSocket, WebSocketDisconnect
from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError

from core.runtime.api import Refused
from core.runtime.bus import Envelope, TopicBus
from core.runtime.topics import TOPIC_BY_NAME
from server.api import ServerContext, loop_command, speed_problem
from server.auth import Principal, Role, authenticate_websocket
from server.control import MAX_SEQ, ControlError

log = logging.getLogger(__name__)

#: An unparseable frame that names the e-stop type is taken as an e-stop (first characters only).
ESTOP_IN_TEXT = re.compile(r'"type"\s*:\s*"estop"')
ESTOP_SNIFF_CHARS = 4096
CLOSE_UNAUTHORIZED = 4401
CLOSE_FORBIDDEN = 4403
CLOSE_INVALID = 4422
SEND_TIMEOUT_S = 10.0

router = APIRouter()


def _ctx(ws: WebSocket) -> ServerContext:
    ctx: ServerContext = ws.app.state.ctx
    return ctx


class _Msg(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)

    id: int | str | None = Field(None, description="Echoed in the ack")


class AuthMsg(_Msg):
    type: Literal["auth"]
    token: str = Field(max_length=512)


class AcquireMsg(_Msg):
    type: Literal["acquire"]
    client_name: str | None = Field(None, min_length=1, max_length=64, pattern=r"^[^\x00-\x1f\x7f]+$")
    take_over: bool = False


class AttachMsg(_Msg):
    type: Literal["attach"]
    lease: str = Field(min_length=8, max_length=128)


class ReleaseMsg(_Msg):
    type: Literal["release"]
    lease: str | None = Field(None, min_length=8, max_length=128)


class HeartbeatMsg(_Msg):
    type: Literal["heartbeat"]
    seq: int | None = Field(None, ge=0, le=MAX_SEQ)
    t_s: float | None = Field(None, ge=0, le=1e12)
    lease: str | None = Field(None, min_length=8, max_length=128)


class DriveMsg(_Msg):
    type: Literal["drive"]
    seq: int = Field(ge=0, le=MAX_SEQ)
    t_s: float = Field(ge=0, le=1e12)
    speed_m_s: float = Field(0.0, ge=-15, le=15)
    turn: float = Field(0.0, ge=-1, le=1)
    follow_trajectory: bool = False
    lease: str | None = Field(None, min_length=8, max_length=128)


class SubscribeMsg(_Msg):
    type: Literal["subscribe"]
    topics: list[str] | None = Field(None, max_length=64)
    rate_hz: float | None = Field(None, gt=0, le=1000)


ControlMsg = Annotated[
    AuthMsg | AcquireMsg | AttachMsg | ReleaseMsg | HeartbeatMsg | DriveMsg, Field(discriminator="type")
]
TelemetryMsg = Annotated[AuthMsg | SubscribeMsg, Field(discriminator="type")]
CONTROL_TYPES = ("auth", "acquire", "attach", "release", "heartbeat", "drive", "estop")
TELEMETRY_TYPES = ("auth", "subscribe")
_control_adapter: TypeAdapter[Any] = TypeAdapter(ControlMsg)
_telemetry_adapter: TypeAdapter[Any] = TypeAdapter(TelemetryMsg)


def _echo(data: dict[str, Any]) -> int | str | None:
    """The client's message id, if it is one we can echo."""
    value = data.get("id")
    if isinstance(value, bool) or not isinstance(value, int | str):
        return None
    return value if isinstance(value, int) else value[:64]


def _validation_text(exc: ValidationError) -> str:
    parts = []
    for err in exc.errors(include_url=False):
        loc = ".".join(str(p) for p in err["loc"][1:] if p is not None) or str(err["loc"][0] if err["loc"] else "")
        parts.append(f"{loc}: {err['msg']}" if loc else err["msg"])
    return "; ".join(parts[:5])


class Link:
    """One websocket: parsing, sending (one writer at a time) and error frames."""

    def __init__(self, ws: WebSocket, max_bytes: int) -> None:
        self.ws = ws
        self.max_bytes = max_bytes
        self._send_lock = asyncio.Lock()
        self.open = True

    async def send(self, obj: dict[str, Any] | str) -> None:
        text = obj if isinstance(obj, str) else json.dumps(obj, separators=(",", ":"))
        async with self._send_lock:
            await asyncio.wait_for(self.ws.send_text(text), SEND_TIMEOUT_S)

    async def error(self, detail: str, msg_id: Any = None) -> None:
        await self.send({"type": "error", "id": msg_id, "detail": detail})

    async def receive(self) -> tuple[dict[str, Any] | None, str | None]:
        """The next frame as a JSON object, or None and the reason it is malformed.

        Raises WebSocketDisconnect when the client has gone.
        """
        message = await self.ws.receive()
        if message["type"] == "websocket.disconnect":
            self.open = False
            raise WebSocketDisconnect(message.get("code", 1000))
        text = message.get("text")
        if text is None:
            return None, "binary frames are not accepted: send JSON text"
        if len(text) > self.max_bytes:
            return None, f"message too large (over {self.max_bytes} bytes)"
        try:
            data = json.loads(text)
        except (ValueError, RecursionError):  # deep nesting raises RecursionError
            if ESTOP_IN_TEXT.search(text[:ESTOP_SNIFF_CHARS]):
                # An e-stop is never lost to its form: unreadable, it still stops.
                return {"type": "estop", "reason": None}, None
            return None, "not valid JSON"
        if not isinstance(data, dict):
            return None, "a message must be a JSON object with a 'type'"
        return data, None


async def _login(link: Link, ctx: ServerContext) -> Principal | None:
    """Authenticate by cookie or first message; sends hello or refuses and closes."""
    ws = link.ws

    async def first_text() -> str:
        message = await asyncio.wait_for(ws.receive(), ctx.settings.ws_auth_timeout_s)
        if message["type"] == "websocket.disconnect":
            raise WebSocketDisconnect(message.get("code", 1000))
        text = message.get("text")
        return text if isinstance(text, str) and len(text) <= link.max_bytes else ""

    try:
        principal, reason = await authenticate_websocket(
            ws.cookies, ctx.tokens, first_text, ws.headers.get("origin"), ws.headers.get("host"),
            ws.app.state.sessions,
        )
    except TimeoutError:
        principal, reason = None, "no auth message in time"
    if principal is None:
        code = CLOSE_FORBIDDEN if reason.startswith("cross-origin") else CLOSE_UNAUTHORIZED
        with contextlib.suppress(Exception):
            await link.error(reason)
            await ws.close(code, reason)
        return None
    await link.send(
        {
            "type": "hello",
            "role": principal.role.value,
            "heartbeat_timeout_s": ctx.control.timeout_s,
            "server_time_s": time.monotonic(),
        }
    )
    return principal


# --------------------------------------------------------------------------- telemetry


def _parse_topics(raw: str | list[str] | None) -> tuple[list[str] | None, str | None]:
    if raw is None or raw == "" or raw == []:
        return None, None
    names = [n.strip() for n in raw.split(",")] if isinstance(raw, str) else list(raw)
    names = [n for n in names if n]
    unknown = sorted({n for n in names if n not in TOPIC_BY_NAME})
    if unknown:
        shown = ", ".join(repr(u[:64]) for u in unknown[:5])
        return None, f"unknown topic(s): {shown}; known: {', '.join(sorted(TOPIC_BY_NAME))}"
    return sorted(set(names)), None


def _parse_rate(raw: str | float | None, default: float, highest: float) -> tuple[float, str | None]:
    if raw is None or raw == "":
        return default, None
    try:
        rate = float(raw)
    except ValueError:
        return default, "rate_hz: not a number"
    if not (0 < rate <= highest):  # also refuses NaN
        return default, f"rate_hz: must be above 0 and at most {highest}"
    return rate, None


def telemetry_frame(envelopes: list[Envelope]) -> str:
    """One frame for a batch of envelopes; each envelope's JSON is made once for all clients."""
    parts = [
        f'{{"topic":{json.dumps(e.topic)},"t_s":{json.dumps(e.t_s)},"seq":{e.seq},"data":{e.json.decode()}}}'
        for e in envelopes
    ]
    return '{"type":"telemetry","messages":[' + ",".join(parts) + "]}"


class TelemetryClient:
    """One telemetry websocket: its bus subscription and the pace of its frames."""

    def __init__(self, bus: TopicBus, link: Link, topics: list[str] | None, rate_hz: float) -> None:
        self.bus = bus
        self.link = link
        self.rate_hz = rate_hz
        self.sub = bus.subscribe(topics, rate_hz=rate_hz, thin=True)
        self.frames = 0

    def resubscribe(self, topics: list[str] | None, rate_hz: float) -> None:
        old = self.sub
        self.sub = self.bus.subscribe(topics, rate_hz=rate_hz, thin=True)
        self.rate_hz = rate_hz
        old.close()

    async def pump(self) -> None:
        """Send frames at most ``rate_hz`` times a second, newest data first."""
        loop = asyncio.get_running_loop()
        next_slot = loop.time()
        while self.link.open:
            sub = self.sub
            envelopes = await sub.next(timeout=1.0)
            if sub is not self.sub:
                continue
            if envelopes:
                await self.link.send(telemetry_frame(envelopes))
                self.frames += 1
            # Sleep out the rest of this client's slot: between slots the bus keeps only
            # the newest message per topic, so a slow client loses old frames, not time.
            next_slot = max(next_slot + 1.0 / self.rate_hz, loop.time())
            await asyncio.sleep(max(0.0, next_slot - loop.time()))

    def close(self) -> None:
        self.sub.close()


@router.websocket("/ws/telemetry")
async def telemetry_ws(ws: WebSocket) -> None:
    """Telemetry frames of the chosen topics, thinned per client (see the module docstring)."""
    ctx = _ctx(ws)
    await ws.accept()
    link = Link(ws, ctx.settings.max_ws_message_bytes)
    client: TelemetryClient | None = None
    pump: asyncio.Task[None] | None = None
    receive: asyncio.Future[tuple[dict[str, Any] | None, str | None]] | None = None
    try:
        if await _login(link, ctx) is None:
            return
        topics, problem = _parse_topics(ws.query_params.get("topics"))
        rate, rate_problem = _parse_rate(
            ws.query_params.get("rate_hz"),
            ctx.settings.default_telemetry_rate_hz,
            ctx.settings.max_telemetry_rate_hz,
        )
        if problem or rate_problem:
            detail = "; ".join(p for p in (problem, rate_problem) if p)
            await link.error(detail)
            await ws.close(CLOSE_INVALID, detail[:120])
            return
        client = TelemetryClient(ctx.bus, link, topics, rate)
        pump = asyncio.create_task(client.pump())
        while True:
            receive = asyncio.ensure_future(link.receive())
            done, _ = await asyncio.wait({receive, pump}, return_when=asyncio.FIRST_COMPLETED)
            if pump in done:
                receive.cancel()
                pump.result()  # re-raise why the sender stopped
                return
            data, bad = receive.result()
            if data is None:
                await link.error(bad or "malformed")
                continue
            if data.get("type") not in TELEMETRY_TYPES:
                kind = data.get("type")
                shown = repr(kind)[:40] if kind is not None else "missing"
                await link.error(f"unknown message type {shown}; known: {', '.join(TELEMETRY_TYPES)}", _echo(data))
                continue
            try:
                msg = _telemetry_adapter.validate_python(data)
            except ValidationError as exc:
                await link.error(_validation_text(exc), _echo(data))
                continue
            if isinstance(msg, AuthMsg):
                await link.send({"type": "ack", "of": "auth", "id": msg.id, "ok": True})
                continue
            new_topics, problem = _parse_topics(msg.topics)
            new_rate, rate_problem = _parse_rate(
                msg.rate_hz, client.rate_hz, ctx.settings.max_telemetry_rate_hz
            )
            if problem or rate_problem:
                await link.error("; ".join(p for p in (problem, rate_problem) if p), msg.id)
                continue
            client.resubscribe(new_topics, new_rate)
            await link.send({"type": "ack", "of": "subscribe", "id": msg.id, "ok": True,
                             "topics": new_topics, "rate_hz": new_rate})
    except (WebSocketDisconnect, TimeoutError, RuntimeError, ConnectionError):
        pass
    finally:
        link.open = False
        if receive is not None:
            receive.cancel()
        if pump is not None:
            pump.cancel()
            with contextlib.suppress(BaseException):
                await pump
        if client is not None:
            client.close()


# --------------------------------------------------------------------------- control


def _clean_reason(value: Any) -> str | None:
    if not isinstance(value, str):
        return None
    text = "".join(c for c in value if c.isprintable()).strip()
    return text[:200] or None


class ControlSession:
    """The messages of one control websocket, handled in order."""

    def __init__(self, ctx: ServerContext, link: Link, principal: Principal, label: str) -> None:
        self.ctx = ctx
        self.link = link
        self.principal = principal
        self.label = label
        self.connection = 0

    def ack(self, of: str, msg: dict[str, Any] | _Msg, ok: bool = True, **extra: Any) -> dict[str, Any]:
        get: Callable[[str], Any] = (
            msg.get if isinstance(msg, dict) else (lambda k: getattr(msg, k, None))
        )
        out: dict[str, Any] = {"type": "ack", "of": of, "id": get("id"), "ok": ok}
        seq = get("seq")
        if isinstance(seq, int) and not isinstance(seq, bool):
            out["seq"] = seq
        out.update(extra)
        return out

    def refusal(self, of: str, msg: _Msg, status: int, detail: str) -> dict[str, Any]:
        return self.ack(of, msg, ok=False, status=status, detail=detail)

    def estop(self, data: dict[str, Any]) -> dict[str, Any]:
        reason = _clean_reason(data.get("reason"))
        self.ctx.runtime.estop(reason or "remote e-stop", f"estop:ws {self.label}")
        extra: dict[str, Any] = {}
        try:
            st = self.ctx.runtime.status()
            extra.update(state=st.state.value, reason=st.reason)
        except Exception as exc:  # the stop is latched; the answer says what it could not read
            extra.update(state=None, reason=f"status unavailable: {type(exc).__name__}")
        if set(data) - {"type", "id", "reason", "seq", "t_s"} or (reason is None and "reason" in data):
            extra["note"] = "fields ignored; stopped anyway"
        return self.ack("estop", data, **extra)

    def lease_for(self, given: str | None) -> str | None:
        return given or self.ctx.control.lease_of(self.connection)

    def handle(self, msg: _Msg) -> dict[str, Any]:
        control = self.ctx.control
        if isinstance(msg, AuthMsg):
            return self.ack("auth", msg)
        kind = str(getattr(msg, "type", "?"))
        if not self.principal.allows(Role.OPERATOR):
            return self.refusal(kind, msg, 403, f"{kind} needs the operator role; this is a viewer token")
        try:
            if isinstance(msg, AcquireMsg):
                name = msg.client_name or self.label
                lease = control.acquire(name, msg.take_over)
                control.attach(lease.lease_id, self.connection)
                timeout = control.timeout_s
                return self.ack(
                    "acquire", msg, lease=lease.lease_id, holder=lease.holder,
                    heartbeat_timeout_s=timeout, heartbeat_interval_s=timeout / 4,
                    took_over_from=lease.took_over_from, took_over_running=lease.took_over_running,
                )
            if isinstance(msg, AttachMsg):
                lease = control.attach(msg.lease, self.connection)
                return self.ack("attach", msg, holder=lease.holder, last_seq=lease.last_seq)
            lease_id = self.lease_for(getattr(msg, "lease", None))
            if lease_id is None:
                return self.refusal(kind, msg, 409, control.why_not_holding(self.connection))
            if isinstance(msg, ReleaseMsg):
                control.release(lease_id)
                return self.ack("release", msg)
            if isinstance(msg, HeartbeatMsg):
                age = control.heartbeat(lease_id, self.connection if msg.lease is None else None)
                st = self.ctx.runtime.status()
                return self.ack("heartbeat", msg, previous_age_s=round(age, 4),
                                state=st.state.value, reason=st.reason)
            if isinstance(msg, DriveMsg):
                problem = speed_problem(self.ctx, msg.speed_m_s)
                if problem:
                    return self.refusal("drive", msg, 422, f"speed_m_s: {problem}")
                verdict = control.drive(
                    lease_id, msg.seq, msg.t_s,
                    lambda: loop_command(self.ctx, msg.speed_m_s, msg.turn, msg.follow_trajectory),
                    self.connection if msg.lease is None else None,
                )
                return self.ack("drive", msg, accepted=verdict.accepted, reason=verdict.reason)
        except ControlError as exc:
            return self.refusal(kind, msg, exc.status, exc.reason)
        except Refused as exc:
            return self.refusal(kind, msg, 409, exc.reason)
        return self.refusal(kind, msg, 422, "unknown message")


@router.websocket("/ws/control")
async def control_ws(ws: WebSocket) -> None:
    """Heartbeats, drive commands and e-stop, one ack per message (see the module docstring)."""
    ctx = _ctx(ws)
    await ws.accept()
    link = Link(ws, ctx.settings.max_ws_message_bytes)
    loop = asyncio.get_running_loop()
    notices: asyncio.Queue[dict[str, Any]] = asyncio.Queue(maxsize=64)

    def notify(message: dict[str, Any]) -> None:  # called from any thread
        def put() -> None:
            with contextlib.suppress(asyncio.QueueFull):
                notices.put_nowait(message)

        with contextlib.suppress(RuntimeError):
            loop.call_soon_threadsafe(put)

    async def forward_notices() -> None:
        while True:
            await link.send(await notices.get())

    connection: int | None = None
    forwarder: asyncio.Task[None] | None = None
    try:
        principal = await _login(link, ctx)
        if principal is None:
            return
        host = ws.client.host if ws.client else "unknown"
        session = ControlSession(ctx, link, principal, f"{principal.role.value}@{host}")
        connection = ctx.control.connect(notify)
        session.connection = connection
        forwarder = asyncio.create_task(forward_notices())
        while True:
            data, bad = await link.receive()
            if data is None:
                await link.error(bad or "malformed")
                continue
            kind = data.get("type")
            if kind not in CONTROL_TYPES:
                shown = repr(kind)[:40] if kind is not None else "missing"
                await link.error(f"unknown message type {shown}; known: {', '.join(CONTROL_TYPES)}", _echo(data))
                continue
            if kind == "estop":
                # First, before any validation: a stop request is never refused for its form.
                await link.send(session.estop(data))
                continue
            try:
                msg = _control_adapter.validate_python(data)
            except ValidationError as exc:
                await link.error(_validation_text(exc), _echo(data))
                continue
            except (RecursionError, ValueError, TypeError) as exc:
                await link.error(f"malformed message: {type(exc).__name__}", _echo(data))
                continue
            try:
                reply = session.handle(msg)
            except Exception as exc:  # never lose the connection (and its e-stop) to one message
                log.exception("control message %s failed", kind)
                reply = session.refusal(str(kind), msg, 500, f"internal error: {type(exc).__name__}")
            await link.send(reply)
    except (WebSocketDisconnect, TimeoutError, RuntimeError, ConnectionError):
        pass
    finally:
        link.open = False
        if forwarder is not None:
            forwarder.cancel()
            with contextlib.suppress(BaseException):
                await forwarder
        if connection is not None:
            ctx.control.disconnect(connection)

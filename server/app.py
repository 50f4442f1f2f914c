"""The operator server: ``create_app`` wires the REST routes, websockets and guards around a runtime.

The app talks to the vehicle only through ``RuntimeApi`` (plus the runtime's topic bus
for telemetry). Around the routes sit four guards: security headers; authentication
before any body is read (``server.guard.AuthFirst``: 401 from the headers, small bodies
for anonymous requests); a request body limit (413; the e-stop is exempt and reads only
the head of its body) and the Jupyter-style login (``/?token=...`` -> session cookie ->
redirect on this site). ``serve`` runs uvicorn with h11 and bounded request heads
(``server.guard.guarded_h11``). The heartbeat watchdog thread runs for as
long as the app is being served (its lifespan).

``serve`` is what ``scooterdeck serve`` runs: config store in the data directory (seeded
from the YAML file on first start), runtime with the configured (by default simulated)
drivers, tokens, the login URL on the terminal, and uvicorn on the chosen address, with
everything built at start-up frozen out of the garbage collector's sight (``gc.freeze``).
"""

from __future__ import annotations

import contextlib
import gc
import json
import logging
import os
import sys
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any, TextIO

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from core.config_store import ConfigStore
from server.api import SERVER_VERSION, ServedRuntime, ServerContext, estop_router
from server.api import router as api_router
from server.auth import (
    OPERATOR_ENV,
    VIEWER_ENV,
    LoginMiddleware,
    SessionStore,
    TokenSet,
    TokenSource,
    install_log_redaction,
    load_tokens,
)
from server.autobike_api import router as autobike_router
from server.checks import router as checks_router
from server.control import ControlManager
from server.guard import AuthFirst, guarded_h11
from server.jobs import JobPool
from server.playback import router as playback_router
from server.reference import RunFrameTracker
from server.reference import router as reference_router
from server.settings import ServerSettings, is_loopback
from server.web import WebMount
from server.web import mount as mount_web
from server.ws import router as ws_router

log = logging.getLogger(__name__)

#: Paths whose body the size limit does not guard (they read only what they need).
BODY_LIMIT_EXEMPT = frozenset({"/api/estop", "/api/estop/"})


# --------------------------------------------------------------------------- guards


class BodyLimit:
    """Answer 413 to a request whose body is (or turns out to be) over ``max_bytes``."""

    def __init__(self, app: ASGIApp, max_bytes: int, exempt: frozenset[str] = BODY_LIMIT_EXEMPT) -> None:
        self.app = app
        self.max_bytes = max_bytes
        self.exempt = exempt

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["path"] in self.exempt:
            await self.app(scope, receive, send)
            return
        declared = None
        for name, value in scope.get("headers", []):
            if name == b"content-length":
                try:
                    declared = int(value)
                except ValueError:
                    await _json_reply(send, 400, "content-length is not a number")
                    return
        if declared is not None and declared > self.max_bytes:
            await _json_reply(send, 413, f"request body over {self.max_bytes} bytes")
            return
        seen = 0
        started = False
        rejected = False

        async def limited_receive() -> Message:
            nonlocal seen, rejected
            message = await receive()
            if message["type"] == "http.request" and not rejected:
                seen += len(message.get("body", b""))
                if seen > self.max_bytes:
                    # Answer now and tell the app the client went away: it stops reading, and
                    # whatever it still tries to send is dropped below.
                    rejected = True
                    if not started:
                        await _json_reply(send, 413, f"request body over {self.max_bytes} bytes")
                    return {"type": "http.disconnect"}
            return message

        async def guarded_send(message: Message) -> None:
            nonlocal started
            if rejected:
                return
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        await self.app(scope, limited_receive, guarded_send)


async def _json_reply(send: Send, status: int, detail: str) -> None:
    body = json.dumps({"detail": detail}).encode()
    await send(
        {
            "type": "http.response.start",
            "status": status,
            "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())],
        }
    )
    await send({"type": "http.response.body", "body": body})


class SecurityHeaders:
    """nosniff and no-referrer everywhere; API answers are never cached."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        is_api = scope["path"].startswith("/api/")

        async def with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = list(message.get("headers", []))
                headers.append((b"x-content-type-options", b"nosniff"))
                headers.append((b"referrer-policy", b"no-referrer"))
                if is_api and not any(k == b"cache-control" for k, _ in headers):
                    headers.append((b"cache-control", b"no-store"))
                message = {**message, "headers": headers}
            await send(message)

        await self.app(scope, receive, with_headers)


# --------------------------------------------------------------------------- app


async def validation_error(_: Request, exc: Exception) -> JSONResponse:
    """422 naming each bad field; unlike FastAPI's default, never echoing the input back.

    Echoing breaks on bytes that are not UTF-8 and on NaN (a 500 where a 422 belongs) and
    would copy secrets such as a lease into logs and screens.
    """
    errors = exc.errors() if isinstance(exc, RequestValidationError) else []
    detail = [
        {"loc": [p if isinstance(p, int) else str(p) for p in e.get("loc", ())],
         "msg": str(e.get("msg", "")), "type": str(e.get("type", ""))}
        for e in errors
    ]
    return JSONResponse({"detail": detail}, status_code=422)



def resolve_tokens(settings: ServerSettings) -> tuple[TokenSet, TokenSource, list[str]]:
    """Tokens from the settings, else the environment, else the token file (generated if absent)."""
    env = dict(os.environ)
    if settings.operator_token:
        env[OPERATOR_ENV] = settings.operator_token
    if settings.viewer_token:
        env[VIEWER_ENV] = settings.viewer_token
    return load_tokens(settings.token_file, env)


def create_app(runtime: ServedRuntime, store: ConfigStore, settings: ServerSettings) -> FastAPI:
    """The FastAPI app serving ``runtime`` (which the caller starts and stops)."""
    tokens, source, warnings = resolve_tokens(settings)
    control = ControlManager(runtime, drive_max_age_s=settings.drive_max_age_s)
    ctx = ServerContext(
        runtime=runtime, bus=runtime.bus, store=store, settings=settings, tokens=tokens, control=control
    )

    web: WebMount | None = None
    # The run's frame for the served reference path (GET /api/trajectory/reference).
    run_frame = RunFrameTracker().attach(runtime.bus)
    jobs = JobPool()  # imports, replays, previews: worker processes at normal priority (server.jobs)

    @asynccontextmanager
    async def lifespan(_: FastAPI) -> AsyncIterator[None]:
        control.start()
        try:
            yield
        finally:
            control.stop()
            run_frame.close()
            jobs.close()
            if web is not None:
                web.close()

    app = FastAPI(
        title="scooterdeck operator server",
        version=SERVER_VERSION,
        description=(
            "REST and websockets for the browser panel and scripts. Send "
            "`Authorization: Bearer TOKEN` (or log in with the start-up URL for the cookie). "
            "Errors are `{\"detail\": ...}`: 401 no or wrong token, 403 too small a role, "
            "409 refused (the reason says why; nothing changed), 413 body too large, "
            "422 a field is missing, unknown, of the wrong type or out of range."
        ),
        lifespan=lifespan,
        separate_input_output_schemas=False,
        # FastAPI's /docs and /redoc pages load their scripts from the internet; the console
        # serves nothing from outside, so only the OpenAPI document itself is offered.
        docs_url=None,
        redoc_url=None,
    )
    app.add_exception_handler(RequestValidationError, validation_error)
    app.state.ctx = ctx
    app.state.jobs = jobs
    app.state.tokens = tokens
    sessions = SessionStore()
    app.state.sessions = sessions
    app.state.token_source = source
    app.state.token_warnings = warnings
    app.include_router(api_router)
    app.include_router(estop_router)
    app.include_router(autobike_router)  # (logs) LabVIEW import, trajectory files, past runs, player
    app.include_router(ws_router)
    app.state.run_frame = run_frame
    app.include_router(reference_router)
    app.include_router(checks_router)
    app.include_router(playback_router)  # (logsweb) the player's vehicle in the 3D view, the upload limit
    # The browser panel and the 3D view (issue 8) on the same port.
    web = mount_web(app, runtime, start_scene=settings.start_scene)
    app.state.web = web
    app.add_middleware(LoginMiddleware, tokens_of=lambda: tokens, sessions_of=lambda: sessions)
    app.add_middleware(BodyLimit, max_bytes=settings.max_body_bytes)
    app.add_middleware(
        AuthFirst,
        tokens_of=lambda: tokens,
        sessions_of=lambda: sessions,
        unauthenticated_max_bytes=settings.unauthenticated_max_body_bytes,
    )
    app.add_middleware(SecurityHeaders)
    install_log_redaction()
    return app


# --------------------------------------------------------------------------- serve


def login_url(host: str, port: int, token: str) -> str:
    shown = "127.0.0.1" if host in ("0.0.0.0", "::", "") else host
    if ":" in shown and not shown.startswith("["):
        shown = f"[{shown}]"
    return f"http://{shown}:{port}/?token={token}"


def seed_store(store: ConfigStore, config_path: Path, out: TextIO) -> tuple[int, bool]:
    """The store's newest version, seeding it from ``config_path`` when the store is empty."""
    from core.config import load_config

    latest = store.latest_version()
    if latest is not None:
        return latest, False
    config = load_config(config_path)
    info = store.save(config, author="scooterdeck serve", source=str(config_path))
    print(f"config store seeded from {config_path} (version {info.version})", file=out)
    return info.version, True


def startup_messages(app: FastAPI, host: str, port: int) -> list[str]:
    """What ``serve`` prints before listening: warnings, where the tokens came from, the login URL."""
    ctx: ServerContext = app.state.ctx
    lines = [f"WARNING: {w}" for w in app.state.token_warnings]
    if not is_loopback(host):
        needs = "needs a token" if ctx.runtime.config.safety.estop_requires_token else "needs no token"
        lines.append(
            f"WARNING: listening on {host}, NOT loopback: reachable from the network. Anyone with the "
            f"viewer token can watch and anyone with the operator token can drive; the e-stop {needs}. "
            "Use --host 127.0.0.1 unless the vehicle's network is trusted."
        )
    source: TokenSource = app.state.token_source
    tokens: TokenSet = app.state.tokens
    lines.append(f"operator token from {source.operator}; viewer token from {source.viewer}")
    lines.append(f"open the panel as operator: {login_url(host, port, tokens.operator)}")
    return lines


def priority_message(runtime: object, asked: bool) -> str:
    """The loop's scheduling, said plainly (a warning when real-time priority was not obtained)."""
    priority = getattr(runtime, "loop_priority", None)
    if not asked:
        return "loop priority: normal (--no-realtime)"
    if not isinstance(priority, str):
        return "loop priority: unknown (this runtime does not say)"
    if priority.startswith("SCHED_FIFO"):
        return f"loop priority: {priority}"
    return (f"WARNING: loop priority: {priority}; could not get real-time priority, so under CPU load the "
            "loop can come late (spurious link-loss and stale-sensor stops)")


#: The server's own scheduling when the loop runs SCHED_FIFO: every thread of the server
#: process real-time too (SCHED_RR), below the loop (core.runtime.runtime.REALTIME_PRIORITY),
#: so the request path (heartbeats, e-stops) runs ahead of every ordinary process. A nice
#: level is not enough: with autogroups (Linux's default, sched_autogroup_enabled) nice only
#: orders the threads of one session, and busy processes of other sessions share the CPU
#: with the server's session as a whole. Measured with the panel under load (a busy process
#: per core and other sessions' work, tests/web/test_panel_day.py): at nice -10 the server's
#: event loop waited 81 s of 128 s runnable on the run queue and read the heartbeats up to
#: 6 s after they reached loopback (p50 97 ms); at SCHED_RR 5, 0.6 s, p50 0.2 ms, p99 1.3 ms.
SERVER_RT_PRIORITY = 5
#: Where SCHED_RR is refused: still ahead of neighbours of the same session.
SERVER_NICE = -10


def _server_tids() -> list[int]:
    tasks = Path("/proc/self/task")
    return [int(t.name) for t in tasks.iterdir()] if tasks.is_dir() else [0]


def raise_server_priority(loop_priority: object) -> str:
    """Put every thread of this process at SCHED_RR ``SERVER_RT_PRIORITY`` when the loop is real-time.

    Falls back to nice ``SERVER_NICE`` when SCHED_RR is refused; says what it got. Only
    above a SCHED_FIFO loop (and below it): a loop that fell back to nice -10 must not
    share its level with the server. Threads (and processes) started later inherit the
    scheduling of the thread that starts them.
    """
    if not (isinstance(loop_priority, str) and loop_priority.startswith("SCHED_FIFO")):
        return "server priority: normal (the loop is not real-time, so the server stays below it)"
    why = ""
    try:
        for tid in _server_tids():
            with contextlib.suppress(ProcessLookupError):  # a thread that has ended since
                os.sched_setscheduler(tid, os.SCHED_RR, os.sched_param(SERVER_RT_PRIORITY))
        return (f"server priority: SCHED_RR {SERVER_RT_PRIORITY} (heartbeats and e-stops ahead of every "
                "ordinary process, below the loop)")
    except (AttributeError, OSError) as exc:
        why = getattr(exc, "strerror", None) or str(exc)
    try:
        for tid in _server_tids():
            with contextlib.suppress(ProcessLookupError):
                os.setpriority(os.PRIO_PROCESS, tid, SERVER_NICE)
    except (AttributeError, OSError) as exc:
        also = getattr(exc, "strerror", None) or str(exc)
        return (f"WARNING: server priority: normal (SCHED_RR {SERVER_RT_PRIORITY} refused: {why}; nice "
                f"{SERVER_NICE} refused: {also}); under CPU load the panel's heartbeats can arrive late "
                "(spurious link-loss stops)")
    return (f"WARNING: server priority: nice {SERVER_NICE} (SCHED_RR {SERVER_RT_PRIORITY} refused: {why}); "
            "busy processes of other sessions can still delay the panel's heartbeats (spurious link-loss stops)")


RuntimeFactory = Callable[[ConfigStore, ServerSettings], ServedRuntime]


def serve(
    config_path: Path,
    host: str = "127.0.0.1",
    port: int = 8000,
    data_dir: Path = Path("data"),
    *,
    runtime_factory: RuntimeFactory | None = None,
    out: TextIO = sys.stdout,
    uvicorn_options: dict[str, Any] | None = None,
    realtime_priority: bool = True,
    foxglove_port: int | None = None,
    foxglove_allow_remote: bool = False,
    estop_port: int | None = None,
) -> int:
    """Run the server until interrupted; returns the exit code.

    ``foxglove_port``: also serve the live topics over the Foxglove WebSocket protocol
    (``core.runtime.foxglove_live``) on ``host``; refused (exit 2, nothing started) on a
    non-loopback host unless ``foxglove_allow_remote``, since that protocol has no
    authentication.
    """
    import uvicorn

    if foxglove_port is not None and not is_loopback(host) and not foxglove_allow_remote:
        print(
            f"error: refusing --foxglove-port on {host}: the Foxglove WebSocket protocol has no "
            "authentication (anyone who reaches it sees every topic); use a loopback --host, or add "
            "--foxglove-allow-remote to accept that",
            file=out,
        )
        return 2
    data_dir = data_dir.resolve()
    data_dir.mkdir(parents=True, exist_ok=True)
    settings = ServerSettings(data_dir=data_dir, host=host, port=port, realtime_priority=realtime_priority,
                              estop_port=estop_port)
    store = ConfigStore(settings.config_dir)
    version, seeded = seed_store(store, config_path, out)
    if not seeded:
        print(f"config: version {version} from {settings.config_dir} ({config_path} is only the seed)", file=out)
    fd_note = raise_file_limit()
    if fd_note:
        print(fd_note, file=out)
    runtime = (runtime_factory or default_runtime)(store, settings)
    live = None
    try:
        print(priority_message(runtime, realtime_priority), file=out, flush=True)
        if realtime_priority:
            print(raise_server_priority(getattr(runtime, "loop_priority", None)), file=out, flush=True)
        if foxglove_port is not None:
            from core.runtime.foxglove_live import FoxgloveLive

            live = FoxgloveLive(
                runtime.bus, lambda: runtime.config, int(getattr(runtime, "epoch_ns", 0)),
                host=host, port=foxglove_port, allow_remote=foxglove_allow_remote,
            ).start()
            print(f"Foxglove: ws://{host}:{live.port} (Foxglove WebSocket protocol, NO authentication)",
                  file=out, flush=True)
        app = create_app(runtime, store, settings)
        for line in startup_messages(app, host, port):
            print(line, file=out, flush=True)
        options: dict[str, Any] = {
            "host": host,
            "port": port,
            # Frames up to 1 MiB reach the app, which answers those over max_ws_message_bytes with
            # an error frame (the connection stays up); bigger ones close it (1009, too big).
            "ws_max_size": 1024 * 1024,
            "lifespan": "on",
            "log_level": "info",
            "timeout_graceful_shutdown": 3,
            # h11 with bounded request heads (httptools bounds neither their size nor their time).
            "http": guarded_h11(settings.header_timeout_s),
            "h11_max_incomplete_event_size": settings.max_header_bytes,
        }
        options.update(uvicorn_options or {})
        server = uvicorn.Server(uvicorn.Config(app, **options))
        install_log_redaction()  # again: uvicorn has just configured its loggers
        if settings.estop_port is not None:
            from server.estop_listener import EstopListener

            listener = EstopListener(app, settings, host, settings.estop_port)
            print(f"e-stop listener (its own thread): POST http://{host}:{listener.start()}/api/estop",
                  file=out, flush=True)
        web: WebMount = app.state.web
        if web.viser_port is not None:
            print(f"3D view: relayed at /viser/ (viser itself on 127.0.0.1:{web.viser_port})", file=out)
        # Everything built so far (imports, app, scene) lives as long as the server: out of the
        # collector's sight, a full collection no longer walks it. Before this, one stopped every
        # thread for 50-230 ms under the bench's telemetry load (docs/runtime.md, the e-stop path).
        gc.freeze()
        server.run()
        return 0
    finally:
        if live is not None:
            with contextlib.suppress(Exception):
                live.stop()
        with contextlib.suppress(Exception):
            stop = getattr(runtime, "stop", None)
            if callable(stop):
                stop()


def raise_file_limit(wanted: int = 65536) -> str | None:
    """Raise this process's open-file limit toward ``wanted`` (idle sockets must not starve the
    recorder of descriptors); a line for the terminal when it stays low, else None."""
    try:
        import resource
    except ImportError:  # pragma: no cover - not on Linux
        return None
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    target = wanted if hard == resource.RLIM_INFINITY else min(wanted, hard)
    if soft != resource.RLIM_INFINITY and soft < target:
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (target, hard))
            soft = target
        except (OSError, ValueError):
            pass
    if soft != resource.RLIM_INFINITY and soft < 4096:
        return f"WARNING: the open-file limit is {soft}: many idle connections can exhaust it (ulimit -n)"
    return None


def default_runtime(store: ConfigStore, settings: ServerSettings) -> ServedRuntime:
    """The real runtime with the configured drivers (simulated in the shipped configs), started.

    The loop runs in its own process (the runtime's default), so however busy this server's
    event loop and threads are, the loop keeps its timing; ``require_operator`` makes an
    operator holding control with a live heartbeat a start condition and a monitor.
    """
    from core.runtime.runtime import Runtime

    latest = store.latest()
    if latest is None:
        raise RuntimeError(f"the config store {store.directory} is empty")
    version, config = latest
    runtime = Runtime(config, data_dir=settings.runs_dir, config_version=version, require_operator=True,
                      realtime_priority=settings.realtime_priority)
    runtime.start()
    return runtime

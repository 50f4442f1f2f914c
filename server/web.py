"""The browser panel and the 3D view on the console's own port.

``mount(app, runtime)`` adds to a FastAPI app:

- ``/`` and the panel's files from ``web/`` (plain ES modules, no build step);
- ``/vendor/uplot/`` the uPlot files that ``npm ci`` put in ``web/node_modules`` (nothing
  is fetched from the internet);
- ``/viser/`` viser's client page (the single HTML file inside the viser wheel) and
  ``/viser/ws``, a websocket relay to the viser server on its loopback port, so one
  port serves everything and viser's own port never has to be reachable from the WiFi;
- ``/viser/status``: whether the 3D server runs and how many browsers it has.

The relay authenticates by the login session cookie (viewer or operator) like the other
websockets. viser's own port listens on 127.0.0.1 only and closes any websocket that does
not carry the scene's per-start secret, which only the relay sends: the scene is ours
alone. The relay drops viser's ``ShareUrl*`` messages (a public tunnel to the scene), and
the scene has no Share button and no handlers for them.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgspec
import viser
import websockets
from fastapi import FastAPI, Request, WebSocket
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, RedirectResponse, Response
from fastapi.staticfiles import StaticFiles
from starlette.websockets import WebSocketDisconnect, WebSocketState
from websockets.asyncio.client import ClientConnection

from server.viser_scene import RELAY_SECRET_HEADER, ViserScene, scene_for_runtime

log = logging.getLogger(__name__)

WEB_ROOT = Path(__file__).resolve().parent.parent / "web"
UPLOT_DIST = Path("node_modules") / "uplot" / "dist"
VISER_CLIENT = Path(viser.__file__).resolve().parent / "client" / "build" / "index.html"
#: viser sends whole scenes in one message; match its own limit.
VISER_MAX_MESSAGE_BYTES = 50 * 1024 * 1024
NO_CACHE = {"Cache-Control": "no-cache"}


class _NoCacheFiles(StaticFiles):
    """Static files that the browser revalidates each time (the panel changes with the server)."""

    def file_response(self, *args: Any, **kwargs: Any) -> Response:
        response = super().file_response(*args, **kwargs)
        response.headers["Cache-Control"] = "no-cache"
        return response


@dataclass
class WebMount:
    """What ``mount`` started: the 3D scene (if any) and the relay's counters."""

    scene: ViserScene | None
    relays_open: int = 0
    relays_total: int = 0

    @property
    def viser_port(self) -> int | None:
        return None if self.scene is None else self.scene.port

    def close(self) -> None:
        """Stop the 3D scene (its thread and viser's server)."""
        if self.scene is not None:
            self.scene.close()
            self.scene = None


def _viewer_allowed(app: FastAPI, cookies: dict[str, str], origin: str | None, host: str | None) -> bool:
    """A session cookie of any role, from a page of this origin (as the other websockets)."""
    from server.auth import same_origin
    from server.settings import COOKIE_NAME

    sessions = getattr(app.state, "sessions", None)
    if sessions is None:
        return False
    return sessions.identify(cookies.get(COOKIE_NAME)) is not None and same_origin(origin, host)


def mount(
    app: FastAPI,
    runtime: Any = None,
    *,
    web_root: Path = WEB_ROOT,
    scene: ViserScene | None = None,
    start_scene: bool = True,
    viser_port: int = 0,
    require_auth: bool = True,
) -> WebMount:
    """Serve the panel, uPlot and the relayed 3D view on ``app``.

    With a runtime that has a bus and no ``scene`` given, a scene is made and started
    (``start_scene``); the caller closes it with ``WebMount.close()`` on shutdown.
    ``require_auth=False`` opens the 3D relay and its status to anyone: only for tests
    of the static panel on an app without tokens.
    """
    if scene is None and runtime is not None and start_scene:
        scene = scene_for_runtime(runtime, port=viser_port)
    state = WebMount(scene=scene)
    index = web_root / "index.html"
    uplot = web_root / UPLOT_DIST

    def page(path: Path, media_type: str) -> FileResponse:
        return FileResponse(path, media_type=media_type, headers=NO_CACHE)

    @app.get("/", include_in_schema=False)
    def panel() -> FileResponse:
        return page(index, "text/html")

    @app.get("/app.js", include_in_schema=False)
    def app_js() -> FileResponse:
        return page(web_root / "app.js", "text/javascript")

    @app.get("/style.css", include_in_schema=False)
    def style_css() -> FileResponse:
        return page(web_root / "style.css", "text/css")

    app.mount("/lib", _NoCacheFiles(directory=web_root / "lib"), name="panel-lib")
    if uplot.is_dir():
        app.mount("/vendor/uplot", StaticFiles(directory=uplot), name="uplot")
    else:
        log.warning("uPlot is missing (%s): run `cd web && npm ci`; the panel's plots are off", uplot)

        @app.get("/vendor/uplot/{rest:path}", include_in_schema=False)
        def uplot_missing(rest: str) -> Response:
            return Response(
                f"uPlot is not installed on the server: run `cd web && npm ci` ({rest})",
                status_code=503,
                media_type="text/plain",
            )

    # ------------------------------------------------------------------ 3D view

    def check_viewer(request: Request) -> None:
        if not require_auth:
            return
        from server.auth import require_viewer

        require_viewer(request)

    @app.get("/viser", include_in_schema=False)
    def viser_redirect() -> RedirectResponse:
        return RedirectResponse("/viser/", status_code=307)

    @app.get("/viser/", include_in_schema=False)
    def viser_page() -> Response:
        # viser's own client, from the installed wheel: a single self-contained HTML file.
        if not VISER_CLIENT.is_file():
            return HTMLResponse("viser's client page is missing from the installed wheel", status_code=503)
        return FileResponse(VISER_CLIENT, media_type="text/html", headers=NO_CACHE)

    @app.get("/viser/status", include_in_schema=False)
    def viser_status(request: Request) -> JSONResponse:
        check_viewer(request)
        sc = state.scene
        return JSONResponse(
            {
                "available": sc is not None,
                "clients": 0 if sc is None else sc.client_count,
                "updates": 0 if sc is None else sc.updates,
                "relays_open": state.relays_open,
                "relays_total": state.relays_total,
            },
            headers={"Cache-Control": "no-store"},
        )

    async def relay(ws: WebSocket) -> None:
        sc = state.scene
        if require_auth and not _viewer_allowed(
            app, dict(ws.cookies), ws.headers.get("origin"), ws.headers.get("host")
        ):
            await ws.close(code=1008, reason="log in first (open the start-up URL)")
            return
        if sc is None:
            await ws.close(code=1011, reason="the 3D view is not running")
            return
        offered = list(ws.scope.get("subprotocols") or [])
        try:
            upstream = await websockets.asyncio.client.connect(
                f"ws://127.0.0.1:{sc.port}/",
                subprotocols=[websockets.Subprotocol(p) for p in offered] or None,
                additional_headers={RELAY_SECRET_HEADER: sc.relay_secret},
                max_size=VISER_MAX_MESSAGE_BYTES,
                compression=None,
                open_timeout=5,
            )
        except (OSError, websockets.WebSocketException, TimeoutError) as exc:
            log.warning("3D relay: cannot reach viser on port %d: %s", sc.port, exc)
            await ws.close(code=1011, reason="the 3D server does not answer")
            return
        await ws.accept(subprotocol=upstream.subprotocol)
        state.relays_open += 1
        state.relays_total += 1
        try:
            await _pipe(ws, upstream)
        finally:
            state.relays_open -= 1
            await upstream.close()
            if ws.application_state == WebSocketState.CONNECTED:
                with contextlib.suppress(RuntimeError, WebSocketDisconnect):
                    await ws.close()

    app.add_api_websocket_route("/viser/ws", relay)
    # viser's page opened on its own (/viser/) connects to its own path: the same relay,
    # behind the same login cookie.
    app.add_api_websocket_route("/viser", relay)
    app.add_api_websocket_route("/viser/", relay)

    return state


#: Browser-to-viser messages the relay never passes on (they open a public share tunnel).
DROPPED_UPSTREAM = frozenset({"ShareUrlRequest", "ShareUrlDisconnect"})


def relayed_upstream(frame: bytes) -> bool:
    """Whether a browser's frame goes on to viser: not ``ShareUrl*``, and a viser message at all."""
    try:
        message = msgspec.msgpack.decode(frame)
    except (msgspec.DecodeError, RecursionError, ValueError):
        return False
    if not isinstance(message, dict):
        return False
    kind = message.get("type")
    return isinstance(kind, str) and kind not in DROPPED_UPSTREAM


async def _pipe(ws: WebSocket, upstream: ClientConnection) -> None:
    """Copy frames both ways until either side closes."""

    async def down() -> None:
        async for message in upstream:
            if isinstance(message, bytes):
                await ws.send_bytes(message)
            else:
                await ws.send_text(message)

    async def up() -> None:
        while True:
            msg = await ws.receive()
            if msg["type"] == "websocket.disconnect":
                return
            if msg.get("bytes") is not None:
                if relayed_upstream(msg["bytes"]):
                    await upstream.send(msg["bytes"])
            elif msg.get("text") is not None:
                await upstream.send(msg["text"])

    tasks = {asyncio.create_task(down()), asyncio.create_task(up())}
    try:
        done, _ = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        for t in done:
            exc = t.exception()
            if exc is not None and not isinstance(
                exc, WebSocketDisconnect | websockets.ConnectionClosed | RuntimeError
            ):
                log.warning("3D relay ended: %r", exc)
    finally:
        for t in tasks:
            t.cancel()
        for t in tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await t

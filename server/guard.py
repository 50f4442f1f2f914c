"""Guards in front of the app: authenticate before any body is read, bound heads in size and time.

``AuthFirst`` (ASGI) looks only at a request's headers. An API request that needs a
token and carries none that is valid is answered 401 at once: its body is never read
(the connection is closed, so the rest of an upload is not read either). A request that
needs no token (the e-stop, health, logout, the pages) may carry at most
``unauthenticated_max_bytes`` of body unless it is authenticated; the e-stop reads only
the head of its body anyway. So a client without a token cannot make the server parse
megabytes on the event loop that also answers the e-stop.

``guarded_h11(...)`` is the HTTP protocol for uvicorn: h11 (httptools has no limit on
header size) with a bound on the size of a request head and on the time a client may
take to send it, from the moment it connects or finishes the previous request. A client
that opens a socket and sends nothing, or a partial head, is disconnected when that time
is up; a head over the size limit gets 400 and a close.
"""

from __future__ import annotations

import asyncio
import json
from collections.abc import Callable
from typing import Any

from starlette.types import ASGIApp, Receive, Scope, Send
from uvicorn.protocols.http.h11_impl import H11Protocol

from server.auth import Principal, SessionStore, TokenSet, cookie_value, principal_from_headers

#: API paths that answer without a token (the e-stop checks its own rule).
PUBLIC_API_PATHS = frozenset({"/api/health", "/api/auth/logout", "/api/estop", "/api/estop/"})
MISSING_TOKEN = "missing token: send 'Authorization: Bearer TOKEN' or open the start-up URL"


def _header(scope: Scope, name: bytes) -> str | None:
    for key, value in scope.get("headers", []):
        if key == name:
            return str(value.decode("latin-1"))
    return None


def _declared_length(scope: Scope) -> int | None:
    text = _header(scope, b"content-length")
    if text is None:
        return None
    try:
        return int(text)
    except ValueError:
        return None


def _has_body(scope: Scope) -> bool:
    length = _declared_length(scope)
    return (length is not None and length > 0) or _header(scope, b"transfer-encoding") is not None


async def refuse(send: Send, status: int, detail: str, *, close: bool, extra: list[tuple[bytes, bytes]] | None = None
                 ) -> None:
    """A JSON error answer; ``close`` ends the connection (the body is never read)."""
    body = json.dumps({"detail": detail}).encode()
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
    if close:
        headers.append((b"connection", b"close"))
    await send({"type": "http.response.start", "status": status, "headers": [*headers, *(extra or [])]})
    await send({"type": "http.response.body", "body": body})


class AuthFirst:
    """401 before the body for API requests without a valid token; a small body for anonymous ones."""

    def __init__(
        self,
        app: ASGIApp,
        tokens_of: Callable[[], TokenSet],
        sessions_of: Callable[[], SessionStore],
        unauthenticated_max_bytes: int,
    ) -> None:
        self.app = app
        self.tokens_of = tokens_of
        self.sessions_of = sessions_of
        self.unauthenticated_max_bytes = unauthenticated_max_bytes

    def principal(self, scope: Scope) -> Principal | None:
        return principal_from_headers(
            self.tokens_of(),
            self.sessions_of(),
            _header(scope, b"authorization"),
            cookie_value(_header(scope, b"cookie")),
        )

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        path: str = scope["path"]
        principal = self.principal(scope)
        if principal is not None:
            await self.app(scope, receive, send)
            return
        if path.startswith("/api/") and path not in PUBLIC_API_PATHS and scope["method"] != "OPTIONS":
            credentials = _header(scope, b"authorization") is not None or cookie_value(_header(scope, b"cookie"))
            await refuse(
                send, 401, "invalid token" if credentials else MISSING_TOKEN, close=_has_body(scope),
                extra=[(b"www-authenticate", b"Bearer")],
            )
            return
        if path in ("/api/estop", "/api/estop/"):
            await self.app(scope, receive, send)  # reads only the head of its body
            return
        declared = _declared_length(scope)
        limit = self.unauthenticated_max_bytes
        if declared is not None and declared > limit:
            await refuse(send, 413, f"request body over {limit} bytes without a token", close=True)
            return
        seen = 0
        refused = False

        async def limited_receive() -> Any:
            nonlocal seen, refused
            message = await receive()
            if message["type"] == "http.request" and not refused:
                seen += len(message.get("body", b""))
                if seen > limit:
                    refused = True
                    return {"type": "http.disconnect"}
            return message

        await self.app(scope, limited_receive, send)


def guarded_h11(head_timeout_s: float) -> type[H11Protocol]:
    """uvicorn's h11 protocol with a time limit on each request head (see the module docstring)."""

    class GuardedH11Protocol(H11Protocol):
        head_timeout = head_timeout_s

        def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
            super().connection_made(transport)
            self._head_timer: asyncio.TimerHandle | None = None
            self._arm()

        def _waiting_for_head(self) -> bool:
            return self.cycle is None or self.cycle.response_complete

        def _arm(self) -> None:
            if self._head_timer is None:
                self._head_timer = self.loop.call_later(self.head_timeout, self._head_timed_out)

        def _disarm(self) -> None:
            if self._head_timer is not None:
                self._head_timer.cancel()
                self._head_timer = None

        def _head_timed_out(self) -> None:
            self._head_timer = None
            if self._waiting_for_head() and not self.transport.is_closing():
                self.transport.close()

        def data_received(self, data: bytes) -> None:
            if self._waiting_for_head():
                self._arm()
            super().data_received(data)
            if self.transport.get_protocol() is not self or not self._waiting_for_head():
                self._disarm()  # a head arrived (or the socket became a websocket)

        def on_response_complete(self) -> None:
            super().on_response_complete()
            if not self.transport.is_closing() and self._waiting_for_head():
                self._arm()

        def connection_lost(self, exc: Exception | None) -> None:
            self._disarm()
            super().connection_lost(exc)

    return GuardedH11Protocol

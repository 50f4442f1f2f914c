"""Roles and tokens: who may read (viewer) and who may command the vehicle (operator).

Two secrets, one per role, come from ``SCOOTERDECK_OPERATOR_TOKEN`` /
``SCOOTERDECK_VIEWER_TOKEN`` or are generated on first start into ``tokens.json`` in the
data directory (mode 0600). A script sends ``Authorization: Bearer TOKEN``; a browser
opens the start-up URL ``/?token=...`` once, which starts a *session* and sets an
HttpOnly, SameSite=Strict cookie holding the session's id (never the token), then
redirects to the same page (on this site only) without the token. Logout revokes the
session, so a copied cookie stops working. Websockets authenticate by that cookie or by
a first ``{"type": "auth", "token": ...}`` message.

A missing or wrong token is 401; a right token with too small a role is 403. Tokens are
compared in constant time (``hmac.compare_digest``) and never written to a log: the
uvicorn access log passes through :class:`RedactTokens`.
"""

from __future__ import annotations

import contextlib
import hmac
import json
import logging
import os
import re
import secrets
import threading
import time
from collections import OrderedDict
from collections.abc import Awaitable, Callable, Mapping
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from typing import Any
from urllib.parse import parse_qsl, quote, urlencode, urlsplit

from fastapi import HTTPException, Request
from starlette.types import ASGIApp, Receive, Scope, Send

from server.settings import COOKIE_NAME

log = logging.getLogger(__name__)

OPERATOR_ENV = "SCOOTERDECK_OPERATOR_TOKEN"
VIEWER_ENV = "SCOOTERDECK_VIEWER_TOKEN"
MIN_TOKEN_CHARS = 16
MAX_TOKEN_CHARS = 512


class Role(StrEnum):
    VIEWER = "viewer"
    OPERATOR = "operator"


_RANK = {Role.VIEWER: 0, Role.OPERATOR: 1}


@dataclass(frozen=True)
class TokenSet:
    """The two secrets. ``repr`` never shows them."""

    operator: str
    viewer: str

    def __repr__(self) -> str:
        return "TokenSet(operator=<hidden>, viewer=<hidden>)"

    def identify(self, token: str | None) -> Role | None:
        """The role of ``token``, or None; both secrets are always compared, in constant time."""
        if not token or len(token) > MAX_TOKEN_CHARS:
            return None
        given = token.encode("utf-8", "surrogateescape")
        is_operator = hmac.compare_digest(given, self.operator.encode())
        is_viewer = hmac.compare_digest(given, self.viewer.encode())
        if is_operator:
            return Role.OPERATOR
        if is_viewer:
            return Role.VIEWER
        return None


@dataclass(frozen=True)
class TokenSource:
    """Where each token came from (for the start-up message; never the token itself)."""

    operator: str
    viewer: str


class SessionStore:
    """Browser sessions: a random id per login, mapped to its role; revoked on logout.

    At most ``max_sessions`` live at once (the oldest is dropped first), each for at most
    ``max_age_s``. Safe to call from any thread.
    """

    def __init__(self, max_sessions: int = 256, max_age_s: float = 7 * 24 * 3600.0) -> None:
        self.max_sessions = max_sessions
        self.max_age_s = max_age_s
        self._lock = threading.Lock()
        self._sessions: OrderedDict[str, tuple[Role, float]] = OrderedDict()

    def create(self, role: Role) -> str:
        sid = secrets.token_urlsafe(32)
        with self._lock:
            self._sessions[sid] = (role, time.monotonic())
            while len(self._sessions) > self.max_sessions:
                self._sessions.popitem(last=False)
        return sid

    def identify(self, sid: str | None) -> Role | None:
        """The role of a live session, or None (unknown, revoked or expired)."""
        if not sid or len(sid) > MAX_TOKEN_CHARS:
            return None
        with self._lock:
            entry = self._sessions.get(sid)
            if entry is None:
                return None
            role, created = entry
            if time.monotonic() - created > self.max_age_s:
                del self._sessions[sid]
                return None
            return role

    def revoke(self, sid: str | None) -> bool:
        """End a session; True if it was live."""
        if not sid:
            return False
        with self._lock:
            return self._sessions.pop(sid, None) is not None

    def __len__(self) -> int:
        with self._lock:
            return len(self._sessions)


def _new_token() -> str:
    """A random token (256 bits, URL-safe) that does not begin with ``-``: one that did was read
    as an option by every command line it was given to (``--token -x...``: argparse refuses it)."""
    while True:
        token = secrets.token_urlsafe(32)
        if not token.startswith("-"):
            return token


def load_tokens(
    token_file: Path, env: Mapping[str, str] | None = None
) -> tuple[TokenSet, TokenSource, list[str]]:
    """Tokens from the environment, else from ``token_file``, else generated into it (0600).

    Returns the tokens, where each came from, and warnings for the operator's terminal.
    """
    env = os.environ if env is None else env
    warnings: list[str] = []
    stored: dict[str, str] = {}
    if token_file.exists():
        mode = token_file.stat().st_mode & 0o777
        if mode & 0o077:
            os.chmod(token_file, 0o600)
            warnings.append(f"{token_file} was readable by others (mode {mode:o}); set it to 600")
        try:
            data = json.loads(token_file.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise RuntimeError(f"cannot read the token file {token_file}: {exc}") from None
        if isinstance(data, dict):
            stored = {k: v for k, v in data.items() if isinstance(v, str) and v}
    values: dict[str, str] = {}
    sources: dict[str, str] = {}
    changed = False
    for role, var in (("operator", OPERATOR_ENV), ("viewer", VIEWER_ENV)):
        from_env = env.get(var, "").strip()
        if from_env:
            if len(from_env) < MIN_TOKEN_CHARS:
                warnings.append(f"{var} is shorter than {MIN_TOKEN_CHARS} characters: easy to guess")
            if len(from_env) > MAX_TOKEN_CHARS:
                raise RuntimeError(f"{var} is longer than {MAX_TOKEN_CHARS} characters")
            values[role], sources[role] = from_env, f"${var}"
        elif role in stored:
            values[role], sources[role] = stored[role], str(token_file)
        else:
            values[role], sources[role] = _new_token(), f"{token_file} (generated)"
            stored[role] = values[role]
            changed = True
    if values["operator"] == values["viewer"]:
        raise RuntimeError("the operator and viewer tokens must differ")
    if changed:
        _write_private(token_file, json.dumps(stored, indent=2) + "\n")
    return TokenSet(values["operator"], values["viewer"]), TokenSource(**sources), warnings


def _write_private(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` with mode 0600 from the first byte (atomic replace)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    with contextlib.suppress(FileNotFoundError):
        tmp.unlink()
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


# --------------------------------------------------------------------------- HTTP


@dataclass(frozen=True)
class Principal:
    """An authenticated client: its role and how it proved it."""

    role: Role
    via: str  # "bearer" or "cookie"

    def allows(self, needed: Role) -> bool:
        return _RANK[self.role] >= _RANK[needed]


def bearer_token(authorization: str | None) -> str | None:
    if not authorization:
        return None
    scheme, _, value = authorization.partition(" ")
    if scheme.lower() != "bearer":
        return None
    return value.strip() or None


_UNSAFE_METHODS = frozenset({"POST", "PUT", "PATCH", "DELETE"})


def same_origin(origin: str | None, host: str | None) -> bool:
    """True when a browser's Origin header names the host it sent the request to."""
    if origin is None:
        return True  # not a browser, or a same-origin GET
    parts = urlsplit(origin)
    return bool(host) and parts.netloc.lower() == (host or "").lower()


def principal_from_headers(
    tokens: TokenSet, sessions: SessionStore, authorization: str | None, session_id: str | None
) -> Principal | None:
    """Who sent a request with these headers (Bearer header first, then the session cookie)."""
    if authorization is not None:
        role = tokens.identify(bearer_token(authorization))
        return Principal(role, "bearer") if role else None
    role = sessions.identify(session_id)
    return Principal(role, "cookie") if role else None


def cookie_value(cookie_header: str | None, name: str = COOKIE_NAME) -> str | None:
    """One cookie's value from a raw ``Cookie`` header (for the guards in front of the app)."""
    if not cookie_header:
        return None
    for part in cookie_header.split(";"):
        key, sep, value = part.strip().partition("=")
        if sep and key == name:
            return value.strip()
    return None


def principal_of(request: Request) -> Principal | None:
    """Who sent ``request`` (Bearer header first, then the session cookie), or None."""
    return principal_from_headers(
        request.app.state.tokens,
        request.app.state.sessions,
        request.headers.get("authorization"),
        request.cookies.get(COOKIE_NAME),
    )


def _unauthorized(detail: str) -> HTTPException:
    return HTTPException(401, detail=detail, headers={"WWW-Authenticate": "Bearer"})


def authenticate(request: Request, needed: Role) -> Principal:
    """The request's principal if it has at least ``needed``; raises 401 or 403."""
    principal = principal_of(request)
    if principal is None:
        has_header = request.headers.get("authorization") is not None
        if has_header or COOKIE_NAME in request.cookies:
            raise _unauthorized("invalid token")
        raise _unauthorized(
            "missing token: send 'Authorization: Bearer TOKEN' or open the start-up URL"
        )
    # SameSite=Strict keeps other sites out; this also keeps out other ports of this host.
    if (
        principal.via == "cookie"
        and request.method in _UNSAFE_METHODS
        and not same_origin(request.headers.get("origin"), request.headers.get("host"))
    ):
        raise HTTPException(403, detail="cross-origin request refused")
    if not principal.allows(needed):
        raise HTTPException(403, detail=f"this needs the {needed} role; the token is a {principal.role} token")
    return principal


def require_viewer(request: Request) -> Principal:
    """Any valid token, or raise 401. (Plain function: callable directly, e.g. by server.web.)"""
    return authenticate(request, Role.VIEWER)


def require_operator(request: Request) -> Principal:
    """The operator token, or raise 401/403."""
    return authenticate(request, Role.OPERATOR)


async def viewer(request: Request) -> Principal:
    """FastAPI dependency for :func:`require_viewer`; async, so it runs on the event loop
    instead of taking a trip through the thread pool on every request."""
    return authenticate(request, Role.VIEWER)


async def operator(request: Request) -> Principal:
    """FastAPI dependency for :func:`require_operator` (async, as :func:`viewer`)."""
    return authenticate(request, Role.OPERATOR)

# --------------------------------------------------------------------------- login URL


def same_site_location(path: str, query: str) -> str:
    """A redirect target on this site: ``//host/...`` or ``/\\host`` never leaves it."""
    local = quote("/" + path.lstrip("/\\"), safe="/-._~!$&'()*+,;=:@")
    return local + (f"?{query}" if query else "")


class LoginMiddleware:
    """``GET /any/page?token=...``: start a session, set its cookie and redirect to the page.

    Only for pages (not ``/api`` or ``/ws``), so a token never sits in an API URL. A wrong
    token gets 401 and no cookie. The redirect stays on this site whatever the path.
    """

    def __init__(
        self,
        app: ASGIApp,
        tokens_of: Callable[[], TokenSet],
        sessions_of: Callable[[], SessionStore] | None = None,
    ) -> None:
        self.app = app
        self.tokens_of = tokens_of
        fallback = SessionStore()
        self.sessions_of = sessions_of or (lambda: fallback)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["method"] not in ("GET", "HEAD"):
            await self.app(scope, receive, send)
            return
        path: str = scope["path"]
        query = scope.get("query_string", b"").decode("latin-1")
        if path.startswith(("/api/", "/ws/")) or "token=" not in query:
            await self.app(scope, receive, send)
            return
        pairs = parse_qsl(query, keep_blank_values=True)
        token = next((v for k, v in pairs if k == "token"), None)
        if token is None:
            await self.app(scope, receive, send)
            return
        role = self.tokens_of().identify(token)
        if role is None:
            await _send_simple(send, 401, b'{"detail":"invalid token"}', [(b"content-type", b"application/json")])
            return
        sid = self.sessions_of().create(role)
        rest = urlencode([(k, v) for k, v in pairs if k != "token"])
        location = same_site_location(path, rest)
        cookie = f"{COOKIE_NAME}={sid}; HttpOnly; SameSite=Strict; Path=/"
        await _send_simple(
            send,
            303,
            b"",
            [
                (b"location", location.encode("latin-1", "replace")),
                (b"set-cookie", cookie.encode("latin-1")),
                (b"cache-control", b"no-store"),
            ],
        )


async def _send_simple(send: Send, status: int, body: bytes, headers: list[tuple[bytes, bytes]]) -> None:
    await send(
        {
            "type": "http.response.start",
            "status": status,
            "headers": [*headers, (b"content-length", str(len(body)).encode())],
        }
    )
    await send({"type": "http.response.body", "body": body})


def logout_cookie() -> str:
    return f"{COOKIE_NAME}=; HttpOnly; SameSite=Strict; Path=/; Max-Age=0"


# --------------------------------------------------------------------------- websockets


async def authenticate_websocket(
    cookies: Mapping[str, str],
    tokens: TokenSet,
    receive_text: Callable[[], Awaitable[str]],
    origin: str | None,
    host: str | None,
    sessions: SessionStore | None = None,
) -> tuple[Principal | None, str]:
    """A websocket's principal from its session cookie, else from its first message.

    Returns the principal (None when refused) and the reason for a refusal. A cookie from
    a page of another origin is refused (cross-site websocket hijacking).
    """
    role = sessions.identify(cookies.get(COOKIE_NAME)) if sessions is not None else None
    if role is not None:
        if not same_origin(origin, host):
            return None, "cross-origin websocket refused"
        return Principal(role, "cookie"), ""
    text = await receive_text()
    try:
        message: Any = json.loads(text)
    except ValueError:
        return None, "the first message must be {\"type\": \"auth\", \"token\": ...}"
    if not isinstance(message, dict) or message.get("type") != "auth" or not isinstance(message.get("token"), str):
        return None, "the first message must be {\"type\": \"auth\", \"token\": ...}"
    role = tokens.identify(message["token"])
    if role is None:
        return None, "invalid token"
    return Principal(role, "message"), ""


# --------------------------------------------------------------------------- logs

_TOKEN_IN_TEXT = re.compile(r"(token=)[^&\s\"']+", re.IGNORECASE)


def _redact(value: object) -> object:
    return _TOKEN_IN_TEXT.sub(r"\1***", value) if isinstance(value, str) else value


class RedactTokens(logging.Filter):
    """Replace ``token=...`` in log records (uvicorn logs every request line) by ``token=***``."""

    def filter(self, record: logging.LogRecord) -> bool:
        if isinstance(record.args, tuple):
            record.args = tuple(_redact(a) for a in record.args)
        elif isinstance(record.args, dict):
            record.args = {k: _redact(v) for k, v in record.args.items()}
        if isinstance(record.msg, str):
            record.msg = _TOKEN_IN_TEXT.sub(r"\1***", record.msg)
        return True


def install_log_redaction() -> None:
    """Attach :class:`RedactTokens` to the loggers that print request lines."""
    for name in ("uvicorn.access", "uvicorn.error", "uvicorn"):
        logger = logging.getLogger(name)
        if not any(isinstance(f, RedactTokens) for f in logger.filters):
            logger.addFilter(RedactTokens())

"""Settings of the operator server: where it listens, its data directory and its limits."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from core.netaddr import is_loopback

__all__ = ["COOKIE_NAME", "ServerSettings", "is_loopback"]

#: Name of the HttpOnly, SameSite=Strict cookie that logs a browser in (its value is a session id).
COOKIE_NAME = "scooterdeck_token"


@dataclass(frozen=True)
class ServerSettings:
    """What the server needs beyond the runtime and the config store.

    ``data_dir`` holds the token file, the config store (``config/``) and the recordings
    (``runs/``). Limits guard the server against clients that send too much.
    """

    data_dir: Path
    host: str = "127.0.0.1"
    port: int = 8000
    #: Largest accepted request body (bytes); a table trajectory of 100 000 points is ~3 MB.
    max_body_bytes: int = 4 * 1024 * 1024
    #: Largest body a request without a valid token may carry (bytes; the e-stop reads only its head).
    unauthenticated_max_body_bytes: int = 4096
    #: Largest request head (request line + headers, bytes); bigger ones get 400 and a close.
    max_header_bytes: int = 32 * 1024
    #: Seconds a client has to send a whole request head, from connecting or from the previous answer.
    header_timeout_s: float = 10.0
    #: Port of the dedicated e-stop listener (its own thread; None: none, 0: any free port).
    estop_port: int | None = None
    #: Largest accepted websocket message (bytes).
    max_ws_message_bytes: int = 64 * 1024
    #: Seconds a websocket without the cookie has to send its ``auth`` message.
    ws_auth_timeout_s: float = 5.0
    #: Highest telemetry rate a client may ask for (Hz), and the default.
    max_telemetry_rate_hz: float = 100.0
    default_telemetry_rate_hz: float = 20.0
    #: How often the telemetry hub looks at the bus for new messages (s).
    telemetry_poll_s: float = 0.005
    #: A drive command older than this, beyond the least delay seen on its link, is dropped (s).
    drive_max_age_s: float = 0.25
    #: Start the viser 3D scene (tests of the API turn it off; the panel's pages are served anyway).
    start_scene: bool = True
    #: Ask for real-time priority for the loop process (``serve --no-realtime`` turns it off).
    realtime_priority: bool = True
    #: Tokens from the environment (None: read or generate the token file in ``data_dir``).
    operator_token: str | None = None
    viewer_token: str | None = None

    @property
    def config_dir(self) -> Path:
        return self.data_dir / "config"

    @property
    def runs_dir(self) -> Path:
        return self.data_dir / "runs"

    @property
    def token_file(self) -> Path:
        return self.data_dir / "tokens.json"

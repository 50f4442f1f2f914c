"""A dedicated e-stop listener: its own thread, event loop and port, serving only the REST e-stop.

The main server answers the e-stop on the same event loop that sends telemetry to every
browser; ``scooterdeck serve --estop-port N`` adds this listener, on which an e-stop never
queues behind that work: its own uvicorn (the same guarded h11 protocol) on its own
thread serves ``POST /api/estop`` (and ``/api/estop/``) with the same handler, tokens and
sessions as the main app. ``bench/bench_server.py`` measures both (docs/runtime.md).
"""

from __future__ import annotations

import threading
import time

import uvicorn
from fastapi import FastAPI

from server.api import estop_router
from server.guard import AuthFirst, guarded_h11
from server.settings import ServerSettings


def estop_app(main: FastAPI, settings: ServerSettings) -> FastAPI:
    """An app with the e-stop routes only, sharing ``main``'s context, tokens and sessions."""
    app = FastAPI(openapi_url=None, docs_url=None, redoc_url=None)
    app.state.ctx = main.state.ctx
    app.state.tokens = main.state.tokens
    app.state.sessions = main.state.sessions
    app.include_router(estop_router)
    app.add_middleware(
        AuthFirst,
        tokens_of=lambda: main.state.tokens,
        sessions_of=lambda: main.state.sessions,
        unauthenticated_max_bytes=settings.unauthenticated_max_body_bytes,
    )
    return app


class EstopListener:
    """The e-stop app on its own thread and port (``port`` 0: any free one)."""

    def __init__(self, main: FastAPI, settings: ServerSettings, host: str, port: int) -> None:
        config = uvicorn.Config(
            estop_app(main, settings), host=host, port=port, lifespan="off", log_level="warning",
            http=guarded_h11(settings.header_timeout_s),
            h11_max_incomplete_event_size=settings.max_header_bytes,
        )
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self.server.run, name="estop-listener", daemon=True)

    def start(self, timeout_s: float = 10.0) -> int:
        """Start serving; returns the port."""
        self.thread.start()
        deadline = time.monotonic() + timeout_s
        while not self.server.started:
            if not self.thread.is_alive() or time.monotonic() > deadline:
                raise RuntimeError("the e-stop listener did not start")
            time.sleep(0.01)
        return self.port

    @property
    def port(self) -> int:
        port: int = self.server.servers[0].sockets[0].getsockname()[1]
        return port

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(5.0)

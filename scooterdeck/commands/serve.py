"""``scooterdeck serve``: the operator server on a runtime with the configured (simulated) drivers.

Imported by ``scooterdeck.cli`` when the parser is built; the server itself (FastAPI, uvicorn)
is imported only when the command runs, so the rest of the CLI stays fast.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

DEFAULT_CONFIG = Path("configs/escooter.yaml")
DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8000
DEFAULT_DATA_DIR = Path("data")


def _port(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a port number: {text!r}") from None
    if not 1 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"port must be 1..65535, got {value}")
    return value


def _any_port(text: str) -> int:
    return 0 if text.strip() == "0" else _port(text)


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "serve",
        help="run the operator server (REST, websockets, browser panel)",
        description=(
            "Run the operator server on a runtime with the drivers of the config (simulated in the "
            "shipped configs). The config store, tokens and recordings live in the data directory; "
            "on first start the store is seeded from --config. Prints a URL that logs a browser in "
            "as operator."
        ),
    )
    parser.add_argument("--config", type=Path, default=DEFAULT_CONFIG,
                        help=f"YAML config that seeds an empty store (default {DEFAULT_CONFIG})")
    parser.add_argument("--host", default=DEFAULT_HOST,
                        help=f"address to listen on (default {DEFAULT_HOST}; anything else is reachable "
                             "from the network)")
    parser.add_argument("--port", type=_port, default=DEFAULT_PORT, help=f"TCP port (default {DEFAULT_PORT})")
    parser.add_argument("--data-dir", type=Path, default=DEFAULT_DATA_DIR,
                        help=f"config store, tokens and recordings (default ./{DEFAULT_DATA_DIR}; created)")
    parser.add_argument("--realtime", action=argparse.BooleanOptionalAction, default=True,
                        help="ask for real-time (SCHED_FIFO) priority for the control loop's process, and "
                             "SCHED_RR below it for the server's threads; says so when the OS refuses (default: on)")
    parser.add_argument("--foxglove-port", type=_port, default=None, metavar="N",
                        help="also serve the live topics over the Foxglove WebSocket protocol on this port, "
                             "on the same host (off by default; the protocol has no authentication)")
    parser.add_argument("--foxglove-allow-remote", action="store_true",
                        help="allow --foxglove-port on a non-loopback --host: anyone who reaches it sees "
                             "every topic")
    parser.add_argument("--estop-port", type=_any_port, default=None,
                        help="also answer POST /api/estop on this port, from its own thread and event loop "
                             "(0: any free port; default: none)")
    parser.set_defaults(handler=run_serve)


def run_serve(args: argparse.Namespace) -> int:
    import sys

    from core.config import ConfigError

    try:
        from server.app import serve

        return serve(args.config, args.host, args.port, args.data_dir, realtime_priority=args.realtime,
                     foxglove_port=args.foxglove_port, foxglove_allow_remote=args.foxglove_allow_remote,
                     estop_port=args.estop_port)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1

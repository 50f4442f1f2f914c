"""A standalone remote e-stop with its heartbeat: a dead man's handle for the operator server.

It opens the control websocket, takes control (``--take-over`` takes it from whoever holds
it; that holder is told), and sends a heartbeat every quarter of the server's timeout.
Press Enter (or Ctrl-C) to latch the e-stop; if this script, its laptop or the WiFi dies,
the heartbeats stop and the server latches the e-stop by itself ("operator link lost")
while the vehicle is RUNNING. With ``--start`` it also starts a run once it holds control.

The token comes from ``--token`` or ``$SCOOTERDECK_OPERATOR_TOKEN`` (the server prints it
in its start-up URL). Example::

    SCOOTERDECK_OPERATOR_TOKEN=... python examples/estop_client.py --url http://127.0.0.1:8000
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from typing import Any

import httpx
from websockets.sync.client import ClientConnection, connect


def ws_url(url: str, path: str) -> str:
    return url.replace("https://", "wss://").replace("http://", "ws://").rstrip("/") + path


def rest_estop(url: str, reason: str, token: str) -> None:
    """The fallback when the websocket is gone: the REST e-stop (needs no token by default)."""
    r = httpx.post(f"{url.rstrip('/')}/api/estop", json={"reason": reason},
                   headers={"Authorization": f"Bearer {token}"}, timeout=2.0)
    print(f"REST e-stop: HTTP {r.status_code} {r.text}")


class Link:
    """The control websocket: a reader thread, a heartbeat thread, and the e-stop."""

    def __init__(self, ws: ClientConnection, interval_s: float) -> None:
        self.ws = ws
        self.interval_s = interval_s
        self.alive = True
        self.state = "?"
        self.last_ack = time.monotonic()
        threading.Thread(target=self._read, daemon=True).start()
        threading.Thread(target=self._beat, daemon=True).start()

    def _read(self) -> None:
        try:
            for raw in self.ws:
                msg: dict[str, Any] = json.loads(raw)
                if msg.get("type") == "ack" and msg.get("of") == "heartbeat":
                    self.last_ack = time.monotonic()
                    if msg.get("ok") and msg.get("state") != self.state:
                        self.state = msg["state"]
                        print(f"state {self.state}: {msg.get('reason', '')}")
                    elif not msg.get("ok"):
                        print(f"heartbeat refused: {msg.get('detail')}")
                elif msg.get("type") in ("control_lost", "superseded"):
                    print(f"CONTROL LOST: {msg.get('reason')}")
                elif msg.get("type") == "ack" and msg.get("of") == "estop":
                    print(f"e-stop acknowledged: state {msg.get('state')} ({msg.get('reason')})")
                elif msg.get("type") == "error":
                    print(f"server: {msg.get('detail')}")
        except Exception as exc:  # the link is gone: say so; the server's watchdog does the rest
            print(f"link lost: {exc}")
        self.alive = False

    def _beat(self) -> None:
        seq = 0
        while self.alive:
            seq += 1
            try:
                self.ws.send(json.dumps({"type": "heartbeat", "seq": seq}))
            except Exception:
                self.alive = False
                return
            time.sleep(self.interval_s)

    def estop(self, reason: str) -> None:
        self.ws.send(json.dumps({"type": "estop", "reason": reason}))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--url", default="http://127.0.0.1:8000", help="the server (default %(default)s)")
    parser.add_argument("--token", default=os.environ.get("SCOOTERDECK_OPERATOR_TOKEN"),
                        help="operator token (default $SCOOTERDECK_OPERATOR_TOKEN)")
    parser.add_argument("--name", default="estop-client", help="the name other operators see")
    parser.add_argument("--take-over", action="store_true", help="take control from its current holder")
    parser.add_argument("--start", action="store_true", help="start a run once holding control")
    parser.add_argument("--seconds", type=float, default=None,
                        help="latch the e-stop by itself after this long (for tests and demos)")
    args = parser.parse_args(argv)
    if not args.token:
        parser.error("no token: give --token or set SCOOTERDECK_OPERATOR_TOKEN")
    reason = f"{args.name}: e-stop pressed"
    try:
        ws = connect(ws_url(args.url, "/ws/control"), open_timeout=5)
    except OSError as exc:
        print(f"cannot reach {args.url}: {exc}; sending the REST e-stop instead")
        rest_estop(args.url, reason, args.token)
        return 1
    with ws:
        ws.send(json.dumps({"type": "auth", "token": args.token}))
        hello = json.loads(ws.recv(timeout=5))
        if hello.get("type") != "hello":
            print(f"login refused: {hello.get('detail')}")
            return 1
        ws.send(json.dumps({"type": "acquire", "client_name": args.name, "take_over": args.take_over}))
        ack = json.loads(ws.recv(timeout=5))
        if not ack.get("ok"):
            print(f"control refused: {ack.get('detail')}")
            return 1
        interval = float(ack["heartbeat_interval_s"])
        print(f"holding control as {ack['holder']!r}; heartbeat every {interval * 1000:.0f} ms "
              f"(timeout {ack['heartbeat_timeout_s']} s)")
        link = Link(ws, interval)
        if args.start:
            r = httpx.post(f"{args.url.rstrip('/')}/api/run/start", json={"lease": ack["lease"]},
                           headers={"Authorization": f"Bearer {args.token}"}, timeout=10)
            print(f"start: HTTP {r.status_code} {r.text}")
        try:
            if args.seconds is not None:
                time.sleep(args.seconds)
            else:
                input("press Enter to E-STOP (Ctrl-C also stops)\n")
        except (KeyboardInterrupt, EOFError):
            pass
        if link.alive:
            link.estop(reason)
            time.sleep(0.3)  # let the acknowledgement arrive
        else:
            rest_estop(args.url, reason, args.token)
    return 0


if __name__ == "__main__":
    sys.exit(main())

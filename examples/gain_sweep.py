"""Sweep a live-tunable controller gain on the real loop and print how well the vehicle balanced.

It takes control (heartbeats on the control websocket), starts a run, and for each value
of ``--field`` (a dotted path of a live-tunable field, default ``control.balance.kp``)
replaces the config with that value (``PUT /api/config``: a new config version each),
lets it settle, then records the roll angle from the telemetry websocket and prints its
RMS and peak. At the end it stops the run (an e-scooter's stop waits at the catch speed
until the operator confirms the catch in the panel), rolls the config back to what it
was, and gives control back. If the supervisor stops the run (an e-stop, a fall) the sweep ends
there and says why. Needs the operator token (``--token`` or
``$SCOOTERDECK_OPERATOR_TOKEN``). Example::

    python examples/gain_sweep.py --values 0.8 1.0 1.2 --seconds 5
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import os
import sys
import threading
import time
from typing import Any

import httpx
from websockets.sync.client import connect


def ws_url(url: str, path: str) -> str:
    return url.replace("https://", "wss://").replace("http://", "ws://").rstrip("/") + path


def set_path(doc: dict[str, Any], path: str, value: float) -> None:
    *parents, last = path.split(".")
    node = doc
    for key in parents:
        node = node[key]
    if last not in node:
        raise KeyError(f"{path}: no such field in the config")
    node[last] = value


class Heartbeat(threading.Thread):
    """Keeps control alive: a heartbeat every ``interval_s`` on the control websocket."""

    def __init__(self, ws: Any, interval_s: float) -> None:
        super().__init__(daemon=True)
        self.ws = ws
        self.interval_s = interval_s
        self.running = True
        self.state = "?"
        self.reason = ""

    def run(self) -> None:
        seq = 0
        while self.running:
            seq += 1
            self.ws.send(json.dumps({"type": "heartbeat", "seq": seq}))
            ack = json.loads(self.ws.recv(timeout=5))
            if ack.get("of") == "heartbeat" and ack.get("ok"):
                self.state, self.reason = ack["state"], ack["reason"]
            time.sleep(self.interval_s)


def wait_for_the_catch(beat: Heartbeat, timeout_s: float = 120.0) -> None:
    """Keep control while the stop runs: an e-scooter's stop holds its catch speed until the
    operator catches it and confirms (the panel's prompt, or ``POST /api/run/catch``)."""
    time.sleep(2 * beat.interval_s)  # the heartbeat's ack reports the stop
    if beat.state == "STOPPING":
        print("stopping: catch the scooter when the panel asks, and confirm the catch")
    deadline = time.monotonic() + timeout_s
    while beat.state == "STOPPING" and time.monotonic() < deadline:
        time.sleep(0.1)


def roll_stats(url: str, token: str, seconds: float) -> tuple[float, float, int]:
    """RMS and peak |roll| (deg) and the sample count from /estimate over ``seconds``."""
    rolls: list[float] = []
    with connect(ws_url(url, "/ws/telemetry?topics=/estimate&rate_hz=50"), open_timeout=5) as ws:
        ws.send(json.dumps({"type": "auth", "token": token}))
        ws.recv(timeout=5)
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            frame = json.loads(ws.recv(timeout=5))
            for m in frame.get("messages", []):
                roll = m["data"].get("roll_rad", m["data"].get("pitch_rad"))
                if roll is not None:
                    rolls.append(math.degrees(roll))
    if not rolls:
        return math.nan, math.nan, 0
    return math.sqrt(sum(r * r for r in rolls) / len(rolls)), max(abs(r) for r in rolls), len(rolls)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--url", default="http://127.0.0.1:8000", help="the server (default %(default)s)")
    parser.add_argument("--token", default=os.environ.get("SCOOTERDECK_OPERATOR_TOKEN"),
                        help="operator token (default $SCOOTERDECK_OPERATOR_TOKEN)")
    parser.add_argument("--field", default="control.balance.kp", help="live-tunable field (default %(default)s)")
    parser.add_argument("--values", type=float, nargs="+", default=[0.8, 1.0, 1.2], help="values to try")
    parser.add_argument("--seconds", type=float, default=5.0, help="measuring time per value (s)")
    parser.add_argument("--settle", type=float, default=1.0, help="time after each change before measuring (s)")
    parser.add_argument("--speed", type=float, default=None, help="run speed (m/s; default the config's)")
    args = parser.parse_args(argv)
    if not args.token:
        parser.error("no token: give --token or set SCOOTERDECK_OPERATOR_TOKEN")
    http = httpx.Client(base_url=args.url, headers={"Authorization": f"Bearer {args.token}"}, timeout=30)
    original = http.get("/api/config").json()
    start_version = http.get("/api/status").json()["config_version"]
    with connect(ws_url(args.url, "/ws/control"), open_timeout=5) as ctl:
        ctl.send(json.dumps({"type": "auth", "token": args.token}))
        ctl.recv(timeout=5)
        ctl.send(json.dumps({"type": "acquire", "client_name": "gain-sweep"}))
        ack = json.loads(ctl.recv(timeout=5))
        if not ack.get("ok"):
            print(f"control refused: {ack.get('detail')}")
            return 1
        beat = Heartbeat(ctl, float(ack["heartbeat_interval_s"]))
        beat.start()
        try:
            body: dict[str, Any] = {"lease": ack["lease"]}
            if args.speed is not None:
                body["speed_m_s"] = args.speed
            r = http.post("/api/run/start", json=body)
            if r.status_code != 200:
                print(f"start refused: {r.json()['detail']}")
                return 1
            print(f"{args.field:>24}  {'RMS roll':>9}  {'peak':>7}  samples  version")
            for value in args.values:
                doc = copy.deepcopy(original)
                set_path(doc, args.field, value)
                r = http.put("/api/config", json=doc)
                if r.status_code != 200:
                    print(f"{value:>24g}  refused: {r.json()['detail']}")
                    break
                version = r.json()["version"]["version"]
                time.sleep(args.settle)
                rms, peak, n = roll_stats(args.url, args.token, args.seconds)
                if beat.state != "RUNNING":
                    print(f"the run ended ({beat.state}: {beat.reason}); sweep stopped")
                    break
                print(f"{value:>24g}  {rms:8.2f}°  {peak:6.2f}°  {n:7d}  {version}")
        finally:
            if beat.state == "RUNNING":
                http.post("/api/run/stop", json={"reason": "gain sweep done"})
                wait_for_the_catch(beat)
            if start_version is not None:
                http.post("/api/config/rollback", json={"version": start_version})
            beat.running = False
            beat.join(5)
            http.post("/api/control/release", json={"lease": ack["lease"]})
    return 0


if __name__ == "__main__":
    sys.exit(main())

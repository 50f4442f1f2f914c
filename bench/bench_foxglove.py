"""Live Foxglove: the loop's lateness with and without a Foxglove client, and what the client receives.

One run, three cases of ``SCOOTERDECK_BENCH_SECONDS`` (default 10 s) each, on the
e-scooter simulation with the loop in its own process (as ``scooterdeck serve`` runs it)
and the recorder on:

1. baseline: no Foxglove server;
2. the Foxglove server (``core.runtime.foxglove_live``) running, no client;
3. the server with one client (the protocol spoken with ``websockets``) subscribed to every
   channel, reading as fast as it can;

and the three again, so that a change in the machine's load between cases shows.

Printed per case: the loop's lateness p50 / p99 / max (from ``/loop``, the loop's own
measurement) as ratios against the baseline of this run, and in case 3 the client's
message rates of ``/tf`` and ``/estimate`` against the configured control rate.
"""

from __future__ import annotations

import json
import os
import statistics
import struct
import tempfile
import threading
import time
from pathlib import Path

from websockets.sync.client import connect

from core.config import load_config
from core.messages import LoopStats
from core.runtime.foxglove_live import FoxgloveLive
from core.runtime.runtime import Runtime

REPO = Path(__file__).resolve().parent.parent
SECONDS = float(os.environ.get("SCOOTERDECK_BENCH_SECONDS", "10"))
SUBPROTOCOLS = ["foxglove.websocket.v1", "foxglove.sdk.v1"]


def _client(port: int, stop: threading.Event, counts: dict[str, int]) -> None:
    topics: dict[int, str] = {}
    with connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS, open_timeout=10) as ws:  # type: ignore[arg-type]
        while not stop.is_set():
            try:
                frame = ws.recv(timeout=0.1)
            except TimeoutError:
                continue
            if isinstance(frame, str):
                msg = json.loads(frame)
                if msg.get("op") == "advertise":
                    subs = []
                    for ch in msg["channels"]:
                        sid = len(topics) + 1
                        topics[sid] = ch["topic"]
                        subs.append({"id": sid, "channelId": ch["id"]})
                    ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                continue
            if frame[0] == 0x01:
                (sid,) = struct.unpack_from("<I", frame, 1)
                topic = topics.get(sid, "?")
                counts[topic] = counts.get(topic, 0) + 1


def _case(rt: Runtime, seconds: float) -> dict[str, float]:
    tap = rt.bus.tap(["/loop"])
    cpu0, t0 = time.process_time(), time.monotonic()
    time.sleep(seconds)
    cpu = (time.process_time() - cpu0) / (time.monotonic() - t0)
    stats = [e.message for e in tap.drain() if isinstance(e.message, LoopStats)]
    tap.close()
    return {
        "p50": statistics.median(s.lateness_p50_s for s in stats),
        "p99": statistics.median(s.lateness_p99_s for s in stats),
        "max": max(s.lateness_max_s for s in stats),
        "windows": float(len(stats)),
        "cpu": cpu,
    }


def main() -> None:
    config = load_config(REPO / "configs" / "escooter.yaml")
    rate = 1.0 / config.tasks.control_period_s
    results: list[tuple[str, dict[str, float]]] = []
    counts: dict[str, int] = {}
    elapsed = forwarded = dropped = 0.0
    with tempfile.TemporaryDirectory() as tmp:
        rt = Runtime(config, data_dir=Path(tmp), isolation="process")
        rt.start()
        try:
            time.sleep(2.0)  # let the loop settle
            for rnd in (1, 2):  # twice, alternating, so a change of the machine's load shows
                results.append((f"{rnd}. baseline: no Foxglove", _case(rt, SECONDS)))
                live = FoxgloveLive(rt.bus, lambda: rt.config, rt.epoch_ns, port=0).start()
                try:
                    results.append((f"{rnd}. Foxglove server, no client", _case(rt, SECONDS)))
                    stop = threading.Event()
                    counts = {}
                    t = threading.Thread(target=_client, args=(live.port, stop, counts), daemon=True)
                    t.start()
                    time.sleep(1.0)
                    counts.clear()
                    t0 = time.monotonic()
                    results.append((f"{rnd}. Foxglove server, 1 client on every channel", _case(rt, SECONDS)))
                    elapsed = time.monotonic() - t0
                    stop.set()
                    t.join(timeout=5)
                    forwarded, dropped = live.messages, live.dropped
                finally:
                    live.stop()
        finally:
            rt.stop()
    base = results[0][1]
    print(f"loop lateness over {SECONDS:g} s per case (medians of the /loop windows; max over the case);")
    print("host CPU: this process (bus, recorder, Foxglove bridge and server, client), % of one core")
    print(f"{'case':<49} {'p50':>9} {'p99':>9} {'max':>9} {'host CPU':>8}   p50 / p99 / max vs the first baseline")
    for name, r in results:
        print(f"{name:<49} {r['p50'] * 1e3:7.3f}ms {r['p99'] * 1e3:7.3f}ms {r['max'] * 1e3:7.3f}ms "
              f"{r['cpu'] * 100:7.1f}%   {r['p50'] / base['p50']:.2f} / {r['p99'] / base['p99']:.2f} / "
              f"{r['max'] / base['max']:.2f}")
    for topic in ("/estimate", "/tf"):
        got = counts.get(topic, 0) / elapsed if elapsed else 0.0
        print(f"client received {topic}: {got:7.1f} msg/s = {got / rate:.2f} x the control rate ({rate:g} Hz)")
    print(f"bridge forwarded {forwarded:g} messages in the last round, dropped {dropped:g}")


if __name__ == "__main__":
    main()

"""The browser's heartbeat worker (web/lib/control_worker.js) under Node, with a fake socket.

A page whose timers are throttled (hidden, occluded or busy: its own periodic "alive"
stops) but whose message handler still runs must keep the heartbeat going: the worker
asks it by message. A page that does not answer at all (hung) must not: the server's
watchdog then stops the vehicle.
"""

from __future__ import annotations

import itertools
import json
import shutil
import subprocess
from pathlib import Path

import pytest

WORKER = Path(__file__).resolve().parents[2] / "web" / "lib" / "control_worker.js"

HARNESS = r"""
const fs = require("fs");
const vm = require("vm");
const answerPings = process.argv[2] === "answer";
const sent = [];
class FakeSocket {
  constructor(url) { this.url = url; this.readyState = 0; FakeSocket.last = this;
    setTimeout(() => { this.readyState = 1; this.onopen && this.onopen(); }, 5); }
  send(text) {
    const msg = JSON.parse(text);
    sent.push({ t: performance.now(), msg });
    const ack = JSON.stringify({ type: "ack", of: "attach", ok: true });
    if (msg.type === "attach") setTimeout(() => this.onmessage({ data: ack }), 1);
  }
  close() { this.readyState = 3; }
}
FakeSocket.OPEN = 1;
const self = {
  postMessage(m) {
    if (m.kind === "ping" && answerPings) setImmediate(() => self.onmessage({ data: { cmd: "alive" } }));
  },
};
const context = { self, WebSocket: FakeSocket, performance, setInterval, clearInterval, setTimeout,
                  JSON, Map, Math, fetch: async () => { throw new Error("no REST here"); }, console };
vm.createContext(context);
vm.runInContext(fs.readFileSync(process.argv[3], "utf8"), context);
const t0 = performance.now();
self.onmessage({ data: { cmd: "start", lease: "lease-0123456789", intervalMs: 100, wsUrl: "ws://x/ws/control" } });
// the page sends no periodic "alive" here (its timers throttled): only its message handler answers
setTimeout(() => {
  const beats = sent.filter((s) => s.msg.type === "heartbeat").map((s) => s.t - t0);
  console.log(JSON.stringify({ beats }));
  process.exit(0);
}, 3500);
"""


def run_worker(tmp_path: Path, mode: str) -> list[float]:
    node = shutil.which("node")
    if node is None:
        pytest.skip("node is not installed (it comes with the panel's npm toolchain)")
    harness = tmp_path / "harness.js"
    harness.write_text(HARNESS, encoding="utf-8")
    out = subprocess.run([node, str(harness), mode, str(WORKER)], capture_output=True, text=True, timeout=30,
                         check=True)
    beats: list[float] = json.loads(out.stdout.strip().splitlines()[-1])["beats"]
    return beats


def test_a_page_with_throttled_timers_keeps_the_heartbeat(tmp_path: Path) -> None:
    beats = run_worker(tmp_path, "answer")
    assert beats and beats[-1] > 3000  # still beating at the end, long after the page's timers stopped
    gaps = [b - a for a, b in itertools.pairwise(beats)]
    assert max(gaps) < 500  # never a gap the server's 0.5 s watchdog would trip on


def test_a_hung_page_stops_the_heartbeat(tmp_path: Path) -> None:
    beats = run_worker(tmp_path, "silent")
    assert beats  # it beat at first
    assert beats[-1] < 2000  # and stopped once the page was silent for UI_STALL_MS (1.5 s)

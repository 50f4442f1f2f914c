"""End to end: ``scooterdeck serve`` as its own process on a free loopback port, driven with httpx
and websockets like the panel and the example scripts, then restarted on the same data dir.

It proves: the start-up URL logs a browser in (cookie, redirect) and the token never reaches
the server's log; the panel is served; telemetry flows; control is acquired over the control
websocket and heartbeats keep a run alive; a real calibration is accepted as a config
version and makes the vehicle READY; a run starts, drives, e-stops over REST and resets;
a lost link latches the e-stop; the active recording cannot be deleted; after SIGINT the
server exits cleanly, and on restart it keeps its config version and tokens and serves the
finished recording with Range; and the three example scripts work against it.
"""

from __future__ import annotations

import json
import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, urlsplit

import httpx
import pytest
from server_testkit import REPO
from websockets.sync.client import ClientConnection, connect

from server.settings import COOKIE_NAME

START_TIMEOUT_S = 90.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


class Server:
    """One ``scooterdeck serve`` process; its stdout lines arrive on a queue."""

    def __init__(self, data_dir: Path, port: int) -> None:
        self.port = port
        self.base = f"http://127.0.0.1:{port}"
        env = {k: v for k, v in os.environ.items() if not k.startswith("SCOOTERDECK_")}
        self.log = data_dir.parent / f"server-{port}.log"
        self._err = self.log.open("wb")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "scooterdeck.cli", "serve", "--config", str(REPO / "configs" / "escooter.yaml"),
             "--host", "127.0.0.1", "--port", str(port), "--data-dir", str(data_dir)],
            cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=self._err, text=True,
        )
        self.lines: queue.Queue[str] = queue.Queue()
        self.output: list[str] = []
        threading.Thread(target=self._pump, daemon=True).start()

    def _pump(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.output.append(line)
            self.lines.put(line)

    def login_url(self) -> str:
        deadline = time.monotonic() + START_TIMEOUT_S
        while time.monotonic() < deadline:
            try:
                line = self.lines.get(timeout=1.0)
            except queue.Empty:
                assert self.proc.poll() is None, self.log.read_text()
                continue
            if "open the panel as operator:" in line:
                url = line.split(": ", 1)[1].strip()
                self._wait_listening(deadline)
                return url
        raise AssertionError(f"no login URL; output {self.output}; log {self.log.read_text()[-2000:]}")

    def _wait_listening(self, deadline: float) -> None:
        while time.monotonic() < deadline:
            try:
                if httpx.get(f"{self.base}/api/health", timeout=1.0).status_code == 200:
                    return
            except httpx.HTTPError:
                time.sleep(0.1)
        raise AssertionError("the server never listened")

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self._err.close()
        return self.proc.returncode


@pytest.fixture
def data_dir(tmp_path: Path) -> Path:
    return tmp_path / "data"


@pytest.fixture
def server(data_dir: Path) -> Iterator[Server]:
    s = Server(data_dir, free_port())
    try:
        yield s
    finally:
        s.stop()


def run_example(script: str, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, str(REPO / "examples" / script), *args], cwd=REPO,
                          capture_output=True, text=True, timeout=120)


def wait_state(http: httpx.Client, *states: str, timeout_s: float = 15.0) -> str:
    deadline = time.monotonic() + timeout_s
    while True:
        st: str = http.get("/api/status").json()["state"]
        if st in states:
            return st
        assert time.monotonic() < deadline, f"state {st}, waited for {states}"
        time.sleep(0.05)


class Heartbeat:
    """The holder's control websocket beating every 0.1 s on its own thread."""

    def __init__(self, ws: ClientConnection) -> None:
        self.ws = ws
        self.running = True
        self.acks: list[dict[str, Any]] = []
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        seq = 0
        while self.running:
            seq += 1
            self.ws.send(json.dumps({"type": "heartbeat", "seq": seq}))
            self.acks.append(json.loads(self.ws.recv(timeout=5)))
            time.sleep(0.1)

    def stop(self) -> None:
        self.running = False
        self.thread.join(5)


@pytest.mark.slow
def test_serve_end_to_end(server: Server, data_dir: Path) -> None:
    url = server.login_url()
    token = parse_qs(urlsplit(url).query)["token"][0]
    assert url == f"{server.base}/?token={token}"
    assert (data_dir / "tokens.json").stat().st_mode & 0o777 == 0o600

    # the start-up URL logs the browser in: cookie, redirect without the token, the panel
    login = httpx.get(url, follow_redirects=False)
    assert login.status_code == 303 and login.headers["location"] == "/"
    assert "HttpOnly" in login.headers["set-cookie"] and "SameSite=Strict" in login.headers["set-cookie"]
    session = login.headers["set-cookie"].split(";", 1)[0].split("=", 1)[1]
    assert session != token  # the cookie holds a session id, never the token
    http = httpx.Client(base_url=server.base, cookies={COOKIE_NAME: session}, timeout=10)
    assert "<html" in http.get("/").text.lower()
    assert http.get("/api/auth/whoami").json()["role"] == "operator"
    assert httpx.get(f"{server.base}/api/status").status_code == 401
    assert wait_state(http, "IDLE", "READY") == "IDLE"  # the shipped config has no gyro calibration yet

    # telemetry, authenticated by the cookie
    cookie = {"Cookie": f"{COOKIE_NAME}={session}"}
    with connect(f"ws://127.0.0.1:{server.port}/ws/telemetry?topics=/supervisor/state,/estimate&rate_hz=20",
                 additional_headers=cookie) as tele:
        assert json.loads(tele.recv(timeout=5))["role"] == "operator"
        topics = set()
        deadline = time.monotonic() + 10
        while topics != {"/supervisor/state", "/estimate"} and time.monotonic() < deadline:
            topics |= {m["topic"] for m in json.loads(tele.recv(timeout=5))["messages"]}
        assert topics == {"/supervisor/state", "/estimate"}

    # calibration: a real result, accepted as a new config version -> READY
    assert http.post("/api/calibration/gyro", json={"duration_s": 1.0}).status_code == 200
    deadline = time.monotonic() + 20
    while (p := http.get("/api/calibration/gyro").json())["state"] != "done":
        assert p["state"] == "running" and time.monotonic() < deadline, p
        time.sleep(0.1)
    accepted = http.post("/api/calibration/gyro/accept")
    assert accepted.status_code == 200, accepted.text
    version = accepted.json()["version"]["version"]
    assert version == 2
    assert wait_state(http, "READY") == "READY"

    # the gain-sweep example on the real loop: it takes control, sweeps, rolls back, releases
    sweep = run_example("gain_sweep.py", "--url", server.base, "--token", token, "--values", "1.0", "1.1",
                        "--seconds", "0.5", "--settle", "0.2")
    assert sweep.returncode == 0, sweep.stdout + sweep.stderr
    assert "control.balance.kp" in sweep.stdout
    assert http.get("/api/control").json()["holder"] is None
    wait_state(http, "READY", "ESTOP")
    deadline = time.monotonic() + 20
    while wait_state(http, "READY", "ESTOP") == "ESTOP":  # the sim may have fallen during the sweep
        http.post("/api/estop/reset")
        assert time.monotonic() < deadline
        time.sleep(0.1)

    # control over the control websocket (first-message auth), heartbeats, a run, drive, e-stop
    with connect(f"ws://127.0.0.1:{server.port}/ws/control") as ctl:
        ctl.send(json.dumps({"type": "auth", "token": token}))
        assert json.loads(ctl.recv(timeout=5))["type"] == "hello"
        ctl.send(json.dumps({"type": "acquire", "client_name": "e2e"}))
        lease = json.loads(ctl.recv(timeout=5))["lease"]
        beat = Heartbeat(ctl)
        try:
            r = http.post("/api/run/start", json={"lease": lease, "speed_m_s": 2.5})
            assert r.status_code == 200, r.text
            assert wait_state(http, "RUNNING") == "RUNNING"
            for seq in range(1, 6):
                d = http.post("/api/drive", json={"lease": lease, "seq": seq, "t_s": time.monotonic(),
                                                  "speed_m_s": 2.5, "turn": 0.1})
                assert d.json()["accepted"] is True, d.text
                time.sleep(0.05)
            logs = http.get("/api/logs").json()["logs"]
            active = [e["name"] for e in logs if e["active"]]
            assert len(active) == 1
            assert http.delete(f"/api/logs/{active[0]}").status_code == 409
            stop = httpx.post(f"{server.base}/api/estop", json={"reason": "e2e stop"})  # no token needed
            assert stop.status_code == 200
            assert wait_state(http, "ESTOP") == "ESTOP"
            deadline = time.monotonic() + 20
            while http.post("/api/estop/reset").status_code != 200:  # resets once at standstill
                assert time.monotonic() < deadline
                time.sleep(0.1)
            assert wait_state(http, "READY") == "READY"
            # an e-stop at 2.5 m/s leaves the simulated e-scooter on the ground unless it was caught
            # in time (as a real one): stand it up, as an operator would, before the next start
            assert http.post("/api/sim/stand-up").status_code == 200
            # the link goes quiet during a run: e-stop, "operator link lost"
            again = http.post("/api/run/start", json={"lease": lease})
            assert again.status_code == 200, again.text
            assert wait_state(http, "RUNNING") == "RUNNING"
        finally:
            beat.stop()
        assert all(a["ok"] for a in beat.acks)
        t0 = time.monotonic()
        assert wait_state(http, "ESTOP", timeout_s=5) == "ESTOP"
        assert time.monotonic() - t0 < 0.5 + 1.0
    events = http.get("/api/events?limit=50").json()["events"]
    assert any(e["state"] == "ESTOP" and "e2e stop" in e["reason"] for e in events)
    latched = [e for e in events if e["state"] == "ESTOP" and e["previous"] != "ESTOP"]  # not the notes after it
    assert latched[-1]["reason"].startswith("operator link lost"), latched

    final_version = http.get("/api/status").json()["config_version"]
    assert final_version >= 2  # the calibration, then the sweep's versions and its rollback
    assert server.stop() == 130  # SIGINT: a clean shutdown, reported as interrupted (scooterdeck.cli)
    # uvicorn logs errors to stderr and request lines to stdout: the token is in neither
    logged = server.log.read_text() + "".join(line for line in server.output if "open the panel" not in line)
    assert token not in logged
    assert '"GET /?token=*** HTTP/1.1" 303' in logged  # the login request was logged, redacted

    # restart on the same data dir: same tokens, the accepted config version, the finished run
    again = Server(data_dir, free_port())
    try:
        url2 = again.login_url()
        assert parse_qs(urlsplit(url2).query)["token"][0] == token
        assert any(f"config: version {final_version}" in line for line in again.output)
        http2 = httpx.Client(base_url=again.base, headers={"Authorization": f"Bearer {token}"}, timeout=10)
        assert http2.get("/api/status").json()["config_version"] == final_version
        assert http2.get("/api/config").json()["calibration"]["gyro"]["method"] == "gyro-calibration"
        finished = [e for e in http2.get("/api/logs").json()["logs"] if e["name"] == active[0]]
        assert finished and finished[0]["active"] is False
        name = active[0]
        whole = http2.get(f"/api/logs/{name}").content
        tail = http2.get(f"/api/logs/{name}", headers={"Range": "bytes=100-"})
        assert tail.status_code == 206 and whole[:100] + tail.content == whole
        assert whole[:8] == b"\x89MCAP0\r\n"
        assert http2.get(f"/api/logs/{name}/csv").status_code == 200
        # the examples: download the finished logs (resuming a partial file), then the e-stop client
        out = data_dir.parent / "downloads"
        out.mkdir()
        (out / f"{name}.mcap").write_bytes(whole[:1000])  # a broken earlier download
        got = run_example("download_logs.py", "--url", again.base, "--token", token, "--out", str(out), "--all")
        assert got.returncode == 0, got.stderr
        assert f"{name}.mcap: resumed at byte 1000" in got.stdout
        assert (out / f"{name}.mcap").read_bytes() == whole
        assert wait_state(http2, "READY") == "READY"
        stop = run_example("estop_client.py", "--url", again.base, "--token", token, "--seconds", "1.0")
        assert stop.returncode == 0, stop.stdout + stop.stderr
        assert "holding control" in stop.stdout and "e-stop acknowledged" in stop.stdout
        assert wait_state(http2, "ESTOP") == "ESTOP"
        assert "estop-client" in http2.get("/api/status").json()["reason"]
    finally:
        assert again.stop() == 130

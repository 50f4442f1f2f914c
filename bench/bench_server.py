"""Operator server figures: e-stop latency end to end, heartbeat-loss trip time, telemetry latency.

Everything runs on loopback against a real ``scooterdeck serve`` process (its loop in its
own process, simulated drivers, MCAP recording on), started on a free port with a fresh
data directory whose config already holds a gyro calibration (so it starts READY).

- **E-stop latency**: from the client sending ``POST /api/estop`` (or the control
  websocket's ``estop``) to the control cycle that latches it. The client is a process of
  its own (``EstopSender``: one thread, above the server's priority where allowed), so its
  send time is not delayed by this process's threads or the load; that cycle writes the first
  stop command to the actuators after computing it (its compute time, printed, is the
  rest). The cycle's time comes from its ``/supervisor/events`` message (loop clock),
  mapped to this process's clock through ``/api/status`` (``server_time_s`` and
  ``loop_time_s``; one ``CLOCK_MONOTONIC`` on one host). Trials from READY (fast to
  repeat) and a few from RUNNING, idle and under load: 20 telemetry clients at 50 Hz and
  50 REST requests/s from a second process, with the recording running. Goal under load:
  p99 <= 1 control period + 1 ms (the loop's wait wakes on the e-stop).
- **Under attack**: 4 clients without a token sending 4 MB bodies in a loop and 2000 idle
  sockets held open (reopened when the server's head timeout closes them), from a third
  process. Goal: p99 within the idle figure + 5 ms.
- **Where the REST e-stop is answered**: the main event loop (which also sends the
  telemetry) and the dedicated e-stop listener (``serve --estop-port``: its own thread,
  event loop and port), side by side in every condition.
- **Heartbeat loss**: the holder stops beating during a run; time from its last heartbeat
  to the e-stop, against ``safety.heartbeat_timeout_s``.
- **Telemetry**: delivery latency (publish on the loop clock to receipt) p50/p99 over the
  20 clients, and the loop's lateness with and without them (from ``/loop``).

``SCOOTERDECK_BENCH_TRIALS`` sets the e-stop trials per kind and condition (default 1000
idle, a fifth of that under load and attack, whose trials take longer); each condition
also has a time budget. Loopback only; the load and the attack are bounded in count and
time (40 s each).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import queue
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
from websockets.sync.client import ClientConnection, connect

REPO = Path(__file__).resolve().parent.parent
TOKEN = "bench-operator-token-0123456789abcdef"
VIEWER = "bench-viewer-token-0123456789abcdef"
LOAD_CLIENTS = 20
LOAD_RATE_HZ = 50.0
LOAD_REST_PER_S = 50.0
ATTACK_UPLOADERS = 4
ATTACK_BODY_BYTES = 4 * 1024 * 1024
ATTACK_IDLE_SOCKETS = 2000
TELEMETRY_TOPIC = "/estimate"


def pct(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    ordered = sorted(values)
    k = min(len(ordered) - 1, max(0, round(q / 100 * (len(ordered) - 1))))
    return ordered[k]


def ms(v: float) -> str:
    return f"{v * 1000:7.2f} ms"


# --------------------------------------------------------------------------- the server


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def seed_calibrated(data_dir: Path, config: str = "escooter.yaml") -> None:
    from core.config import load_config
    from core.config_store import ConfigStore

    cfg = load_config(REPO / "configs" / config)
    gyro = cfg.calibration.gyro.model_copy(update={"obtained_at": "2025-01-01T00:00:00Z", "method": "manual"})
    cfg = cfg.model_copy(update={"calibration": cfg.calibration.model_copy(update={"gyro": gyro})})
    ConfigStore(data_dir / "config").save(cfg, author="bench", source="bench_server")


class ServerProcess:
    """``scooterdeck serve`` on a free loopback port, its data in ``data_dir``, until it answers.

    ``env`` adds to the environment (the tokens are this bench's); ``estop_port`` also opens
    the dedicated e-stop listener; ``launcher`` replaces ``-m scooterdeck.cli`` (a module
    that wraps the CLI, as ``bench.estop_split`` does); ``log`` takes the server's output
    (``priority_lines`` reads it), which is dropped otherwise.
    """

    def __init__(self, data_dir: Path, *, env: dict[str, str] | None = None, estop_port: bool = True,
                 launcher: list[str] | None = None, log: Path | None = None) -> None:
        self.port = free_port()
        self.base = f"http://127.0.0.1:{self.port}"
        self.estop_port = free_port() if estop_port else None
        self.estop_base = f"http://127.0.0.1:{self.estop_port}" if estop_port else None
        self.log = log
        full_env = {**os.environ, "SCOOTERDECK_OPERATOR_TOKEN": TOKEN, "SCOOTERDECK_VIEWER_TOKEN": VIEWER,
                    "PYTHONPATH": str(REPO), **(env or {})}
        argv = [sys.executable, *(launcher or ["-m", "scooterdeck.cli"]), "serve", "--port", str(self.port),
                "--data-dir", str(data_dir)]
        if self.estop_port is not None:
            argv += ["--estop-port", str(self.estop_port)]
        out = log.open("wb") if log is not None else subprocess.DEVNULL
        try:
            self.proc = subprocess.Popen(argv, cwd=REPO, env=full_env, stdout=out, stderr=subprocess.STDOUT)
        finally:
            if log is not None:
                out.close()  # type: ignore[union-attr]
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            try:
                if httpx.get(f"{self.base}/api/health", timeout=1).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            if self.proc.poll() is not None:
                raise RuntimeError("the server exited during start-up" + (f"; see {log}" if log else ""))
            time.sleep(0.2)
        self.stop()
        raise RuntimeError("the server did not start in time")

    def priority_lines(self) -> list[str]:
        """The server's lines about its scheduling (with ``log`` only)."""
        if self.log is None:
            return []
        return [line.strip() for line in self.log.read_text(errors="replace").splitlines() if "priority" in line]

    def stop(self) -> None:
        self.proc.send_signal(signal.SIGINT)
        try:
            self.proc.wait(30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(10)


# --------------------------------------------------------------------------- the probe


class Probe:
    """One operator: REST, the control websocket (heartbeats on a thread), an event stream, and the e-stop sender."""

    def __init__(self, base: str, estop_base: str | None = None) -> None:
        self.base = base
        self.sender = EstopSender(base, estop_base or base)
        self.http = httpx.Client(base_url=base, headers={"Authorization": f"Bearer {TOKEN}"}, timeout=10)
        ws_base = base.replace("http://", "ws://")
        self.events: queue.Queue[dict[str, Any]] = queue.Queue()
        self.tele = connect(f"{ws_base}/ws/telemetry?topics=/supervisor/events,/loop&rate_hz=100")
        self._login(self.tele)
        self.loop_stats: list[dict[str, Any]] = []
        self.ctl = connect(f"{ws_base}/ws/control")
        self._login(self.ctl)
        self.ctl.send(json.dumps({"type": "acquire", "client_name": "bench"}))
        ack = json.loads(self.ctl.recv(timeout=5))
        self.lease: str = ack["lease"]
        self.beating = threading.Event()
        self.beating.set()
        self.last_beat = time.monotonic()
        self.closed = False
        for target in (self._read_events, self._read_control, self._beat):
            threading.Thread(target=target, daemon=True).start()
        self.offset = self.clock_offset()

    @staticmethod
    def _login(ws: ClientConnection) -> None:
        ws.send(json.dumps({"type": "auth", "token": TOKEN}))
        json.loads(ws.recv(timeout=5))

    def clock_offset(self) -> float:
        """This process's monotonic time minus the loop clock (best of a few samples)."""
        best = None
        for _ in range(5):
            t0 = time.monotonic()
            st = self.http.get("/api/status").json()
            t1 = time.monotonic()
            offset = st["server_time_s"] - st["loop_time_s"]
            if best is None or t1 - t0 < best[0]:
                best = (t1 - t0, offset)
        assert best is not None
        return float(best[1])

    def _read_events(self) -> None:
        try:
            while True:
                frame = json.loads(self.tele.recv())
                for m in frame.get("messages", []):
                    if m["topic"] == "/supervisor/events":
                        self.events.put(m["data"])
                    elif m["topic"] == "/loop":
                        self.loop_stats.append(m["data"])
        except Exception:
            pass

    def _read_control(self) -> None:
        try:
            for _ in self.ctl:
                pass
        except Exception:
            pass

    def _beat(self) -> None:
        seq = 0
        while not self.closed:
            if self.beating.is_set():
                seq += 1
                try:
                    self.ctl.send(json.dumps({"type": "heartbeat", "seq": seq}))
                except Exception:
                    return
                self.last_beat = time.monotonic()
            time.sleep(0.05)

    def wait_event(self, state: str, after_mono: float, timeout_s: float = 10.0) -> dict[str, Any]:
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                recent = self.http.get("/api/events?limit=5").json()["events"]
                raise TimeoutError(f"no {state} event after {after_mono - self.offset:.3f} (loop clock); "
                                   f"the newest events: {recent}")
            try:
                ev = self.events.get(timeout=remaining)
            except queue.Empty:
                continue
            if ev["state"] == state and ev["t_s"] + self.offset >= after_mono - 0.002:
                return ev

    def state(self) -> str:
        st: str = self.http.get("/api/status").json()["state"]
        return st

    def reset_after_estop(self, timeout_s: float = 30.0) -> None:
        """Reset the latched stop as soon as the supervisor allows it, and wait for READY."""
        deadline = time.monotonic() + timeout_s
        t = time.monotonic()
        while self.http.post("/api/estop/reset").status_code != 200:
            if time.monotonic() > deadline:
                raise TimeoutError("the e-stop never reset")
            time.sleep(0.01)
        self.wait_event("READY", t)

    def to_ready(self, timeout_s: float = 30.0) -> None:
        deadline = time.monotonic() + timeout_s
        while (st := self.state()) != "READY":
            if st in ("ESTOP", "FAULT"):
                self.http.post("/api/estop/reset")
            elif st == "RUNNING":
                self.http.post("/api/run/stop", json={})
            if time.monotonic() > deadline:
                raise TimeoutError(f"stuck in {st}")
            time.sleep(0.01)

    def start_run(self) -> str | None:
        """Start a run; None, or the supervisor's reason for refusing (the sim may lie tilted)."""
        r = self.http.post("/api/run/start", json={"lease": self.lease})
        if r.status_code != 200:
            reason: str = r.json().get("detail", r.text)
            return reason
        self.wait_event("RUNNING", time.monotonic() - 5)
        return None

    def estop_rest(self) -> float:
        return self.sender.send("rest")

    def estop_listener(self) -> float:
        return self.sender.send("listener")

    def estop_ws(self) -> float:
        return self.sender.send("ws")

    def close(self) -> None:
        self.closed = True
        self.sender.close()
        for ws in (self.tele, self.ctl):
            with contextlib.suppress(Exception):
                ws.close()


REFUSED: dict[str, int] = {}
OTHER_STOPS: list[str] = []


def estop_trials(probe: Probe, send: Callable[[], float], n: int, running: bool, budget_s: float) -> list[float]:
    """Latencies of up to ``n`` e-stops (from READY, or from a fresh run), within ``budget_s``."""
    out: list[float] = []
    t_end = time.monotonic() + budget_s
    refusals = 0
    probe.to_ready()
    while len(out) < n and time.monotonic() < t_end:
        if running:
            refused = probe.start_run()
            if refused is not None:
                REFUSED[refused] = REFUSED.get(refused, 0) + 1
                refusals += 1
                if refusals >= 3:
                    break  # the vehicle cannot start any more (it fell): no point waiting
                time.sleep(0.5)
                continue
            refusals = 0
            time.sleep(0.3)
            if probe.state() != "RUNNING":  # the run ended by itself (the sim fell): not a trial
                OTHER_STOPS.append(probe.http.get("/api/status").json()["reason"])
                probe.to_ready()
                continue
        else:
            time.sleep(0.002 + 0.011 * (len(out) % 11) / 11)  # spread the sends over the control period
        t_send = send()
        ev = probe.wait_event("ESTOP", t_send)
        out.append(ev["t_s"] + probe.offset - t_send)
        probe.reset_after_estop()
    return out


def heartbeat_trips(probe: Probe, n: int) -> list[float]:
    """Time from the holder's last heartbeat to the e-stop, for up to ``n`` runs."""
    out: list[float] = []
    refusals = 0
    probe.to_ready()
    while len(out) < n and refusals < 3:
        probe.beating.set()
        time.sleep(0.1)
        refused = probe.start_run()
        if refused is not None:
            REFUSED[refused] = REFUSED.get(refused, 0) + 1
            refusals += 1
            time.sleep(0.5)
            continue
        time.sleep(0.3)
        if probe.state() != "RUNNING":  # the run ended by itself (the sim fell): not a trial
            OTHER_STOPS.append(probe.http.get("/api/status").json()["reason"])
            probe.to_ready()
            continue
        probe.beating.clear()
        time.sleep(0.06)  # let a heartbeat in flight land
        last = probe.last_beat
        ev = probe.wait_event("ESTOP", last)
        probe.beating.set()
        if ev["reason"].startswith("operator link lost"):
            out.append(ev["t_s"] + probe.offset - last)
        else:
            OTHER_STOPS.append(ev["reason"])
        probe.reset_after_estop()
    return out


def loop_lateness(probe: Probe, seconds: float) -> tuple[float, float, int]:
    """(median of the windows' p99, max, overruns) of the loop over ``seconds``."""
    probe.loop_stats.clear()
    time.sleep(seconds)
    stats = list(probe.loop_stats)
    if not stats:
        return float("nan"), float("nan"), 0
    return (statistics.median(s["lateness_p99_s"] for s in stats), max(s["lateness_max_s"] for s in stats),
            sum(s["overruns"] for s in stats))


# --------------------------------------------------------------------------- the e-stop client (its own process)


class EstopSender:
    """The e-stop client in a process of its own: one thread, nothing else to run.

    Its send time is the trial's start. In this process (which also reads the probe's event
    stream and beats on threads, at normal priority beside the load and attack processes)
    the stamp and the bytes reaching loopback were up to tens of ms apart under the load
    (measured against the packets' capture times): the bench measured itself. The sender
    waits on its stdin, takes the stamp, sends, prints the stamp, then reads the answer. It
    runs at SCHED_RR one above the server's threads where allowed (on the field the operator's
    device is another computer; its own scheduling is not the console's), else as it is.
    """

    def __init__(self, base: str, estop_base: str) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "bench.bench_server", "--sender", base, estop_base],
            cwd=REPO, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, bufsize=1,
        )
        assert self.proc.stdout is not None
        self.priority = self.proc.stdout.readline().strip()
        if not self.priority.startswith("ready"):
            raise RuntimeError(f"the e-stop sender did not start: {self.priority!r}")

    def send(self, kind: str) -> float:
        """Send one e-stop (``rest``, ``listener`` or ``ws``); its send time on CLOCK_MONOTONIC."""
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.write(kind + "\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError("the e-stop sender exited")
        return float(line)

    def close(self) -> None:
        with contextlib.suppress(Exception):
            assert self.proc.stdin is not None
            self.proc.stdin.close()
            self.proc.wait(5)
        if self.proc.poll() is None:
            self.proc.kill()


def _sender_main(base: str, estop_base: str) -> None:
    from server.app import SERVER_RT_PRIORITY

    try:
        os.sched_setscheduler(0, os.SCHED_RR, os.sched_param(SERVER_RT_PRIORITY + 1))
        priority = f"SCHED_RR {SERVER_RT_PRIORITY + 1}"
    except (AttributeError, OSError) as exc:
        priority = f"normal ({exc})"
    body = json.dumps({"reason": "bench"})
    rest = httpx.Client(base_url=base, timeout=10)
    listener = httpx.Client(base_url=estop_base, timeout=10)
    for client in (rest, listener):
        client.get("/api/estop")  # open the keep-alive connection (405: a GET does not stop)
    ctl = connect(base.replace("http://", "ws://") + "/ws/control")
    Probe._login(ctl)
    print(f"ready {priority}", flush=True)
    for line in sys.stdin:
        kind = line.strip()
        t = time.monotonic()
        if kind == "ws":
            ctl.send(json.dumps({"type": "estop", "reason": "bench"}))
        else:
            (rest if kind == "rest" else listener).post(
                "/api/estop", content=body, headers={"Content-Type": "application/json"})
        print(repr(t), flush=True)
        if kind == "ws":
            while json.loads(ctl.recv(timeout=10)).get("of") != "estop":
                pass


# --------------------------------------------------------------------------- the load (its own process)


async def _load(base: str, seconds: float, offset: float) -> dict[str, Any]:
    import websockets

    ws_base = base.replace("http://", "ws://")
    latencies: list[float] = []
    frames = [0]
    rest = {"ok": 0, "other": 0}
    t_end = time.monotonic() + seconds

    async def client(i: int) -> None:
        url = f"{ws_base}/ws/telemetry?topics={TELEMETRY_TOPIC},/controller,/supervisor/state&rate_hz={LOAD_RATE_HZ}"
        async with websockets.connect(url) as ws:
            await ws.send(json.dumps({"type": "auth", "token": VIEWER}))
            await ws.recv()
            while time.monotonic() < t_end:
                raw = await asyncio.wait_for(ws.recv(), 5)
                now = time.monotonic()
                frames[0] += 1
                for m in json.loads(raw)["messages"]:
                    if m["topic"] == TELEMETRY_TOPIC:
                        latencies.append(now - (m["t_s"] + offset))

    async def rest_load() -> None:
        async with httpx.AsyncClient(base_url=base, headers={"Authorization": f"Bearer {VIEWER}"}) as http:
            period = 1.0 / LOAD_REST_PER_S
            nxt = time.monotonic()
            paths = ["/api/status", "/api/config", "/api/logs", "/api/control", "/api/events?limit=20"]
            k = 0
            while time.monotonic() < t_end:
                r = await http.get(paths[k % len(paths)])
                k += 1
                rest["ok" if r.status_code == 200 else "other"] += 1
                nxt += period
                await asyncio.sleep(max(0.0, nxt - time.monotonic()))

    await asyncio.gather(*(client(i) for i in range(LOAD_CLIENTS)), rest_load())
    return {"latencies": latencies, "frames": frames[0], "rest": rest, "seconds": seconds}


def _load_main(base: str, seconds: float, offset: float) -> None:
    result = asyncio.run(_load(base, seconds, offset))
    lat = result["latencies"]
    print(json.dumps({"p50": pct(lat, 50), "p99": pct(lat, 99), "n": len(lat), "frames": result["frames"],
                      "rest": result["rest"], "seconds": seconds}), flush=True)


# --------------------------------------------------------------------------- the attack (its own process)


def _idle_pool(port: int, n: int, t_end: float, counts: dict[str, int]) -> None:
    """Hold ``n`` idle sockets open until ``t_end``, reopening those the server closes."""
    socks: list[socket.socket | None] = [None] * n
    while time.monotonic() < t_end:
        for i, s in enumerate(socks):
            if s is not None:
                try:
                    if s.recv(1, socket.MSG_PEEK | socket.MSG_DONTWAIT) == b"":
                        s.close()
                        s = None
                except BlockingIOError:
                    continue  # open and silent: as wanted
                except OSError:
                    s.close()
                    s = None
            if s is None:
                try:
                    socks[i] = socket.create_connection(("127.0.0.1", port), timeout=2)
                    counts["opened"] += 1
                except OSError:
                    socks[i] = None
                    counts["failed"] += 1
        counts["open"] = sum(1 for s in socks if s is not None)
        time.sleep(0.2)
    for s in socks:
        if s is not None:
            s.close()


async def _attack(port: int, seconds: float) -> dict[str, int]:
    t_end = time.monotonic() + seconds
    counts = {"bodies": 0, "answered_401": 0, "cut": 0, "opened": 0, "failed": 0, "open": 0}
    pool = threading.Thread(target=_idle_pool, args=(port, ATTACK_IDLE_SOCKETS, t_end, counts), daemon=True)
    pool.start()
    body = b'{"lease": "' + b"x" * ATTACK_BODY_BYTES + b'", "seq": 1, "t_s": 1}'
    head = (b"POST /api/drive HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
            b"Content-Length: " + str(len(body)).encode() + b"\r\n\r\n")

    async def uploader() -> None:
        # Sends the whole body regardless of the answer, as the attack did; counts what came back.
        while time.monotonic() < t_end:
            writer = None
            try:
                reader, writer = await asyncio.open_connection("127.0.0.1", port)
                writer.write(head + body)
                counts["bodies"] += 1
                with contextlib.suppress(OSError):
                    await asyncio.wait_for(writer.drain(), 10)
                answer = await asyncio.wait_for(reader.read(64), 10)
                counts["answered_401" if answer.startswith(b"HTTP/1.1 401") else "cut"] += 1
            except (OSError, TimeoutError):
                counts["cut"] += 1  # closed by the server before it had read the body
                await asyncio.sleep(0.01)
            finally:
                if writer is not None:
                    writer.close()

    await asyncio.gather(*(uploader() for _ in range(ATTACK_UPLOADERS)))
    pool.join(5)
    return counts


def _attack_main(port: int, seconds: float) -> None:
    print(json.dumps(asyncio.run(_attack(port, seconds))), flush=True)


# --------------------------------------------------------------------------- main


def main() -> None:
    trials = int(os.environ.get("SCOOTERDECK_BENCH_TRIALS", "1000"))
    load_trials = max(20, trials // 5)
    rows: list[tuple[str, list[float]]] = []
    with tempfile.TemporaryDirectory(prefix="bench-server-") as tmp:
        # ---- the e-scooter (the default config): READY trials, telemetry, loop timing
        data = Path(tmp) / "escooter"
        seed_calibrated(data)
        t0 = time.monotonic()
        server = ServerProcess(data)
        print(f"e-scooter server up on 127.0.0.1:{server.port} in {time.monotonic() - t0:.1f} s "
              "(loop in its own process, simulated drivers, recording)")
        probe = Probe(server.base, server.estop_base)
        try:
            cfg = probe.http.get("/api/config").json()
            period = cfg["tasks"]["control_period_s"]
            goal = period + 0.001
            status = probe.http.get("/api/status").json()
            compute = (status.get("loop") or {}).get("compute_p99_s", float("nan"))
            print(f"control period {period * 1000:.1f} ms; goal: e-stop p99 <= 1 period + 1 ms = {goal * 1000:.1f} ms;"
                  f" cycle compute p99 {compute * 1000:.2f} ms (the stop command is written within it)")
            idle_loop = loop_lateness(probe, 5.0)
            rows.append(("e-scooter idle, REST", estop_trials(probe, probe.estop_rest, trials, False, 150)))
            rows.append(("e-scooter idle, websocket", estop_trials(probe, probe.estop_ws, trials, False, 150)))
            rows.append(("e-scooter idle, listener", estop_trials(probe, probe.estop_listener, trials, False, 150)))
            load_seconds = 40.0
            load = subprocess.Popen(
                [sys.executable, "-m", "bench.bench_server", "--load", server.base, str(load_seconds),
                 repr(probe.offset)],
                cwd=REPO, stdout=subprocess.PIPE, text=True,
            )
            time.sleep(3.0)
            load_loop = loop_lateness(probe, 5.0)
            rows.append(("e-scooter load, REST", estop_trials(probe, probe.estop_rest, load_trials, False, 10)))
            rows.append(("e-scooter load, websocket", estop_trials(probe, probe.estop_ws, load_trials, False, 10)))
            rows.append(("e-scooter load, listener", estop_trials(probe, probe.estop_listener, load_trials, False, 10)))
            out, _ = load.communicate(timeout=load_seconds + 60)
            tele = json.loads(out.strip().splitlines()[-1])
            # ---- under attack: anonymous 4 MB bodies and 2000 idle sockets (a third process)
            attack_seconds = 40.0
            attack = subprocess.Popen(
                [sys.executable, "-m", "bench.bench_server", "--attack", str(server.port), str(attack_seconds)],
                cwd=REPO, stdout=subprocess.PIPE, text=True,
            )
            time.sleep(5.0)  # the idle sockets open, the uploads run
            rows.append(("e-scooter attack, REST", estop_trials(probe, probe.estop_rest, load_trials, False, 10)))
            rows.append(("e-scooter attack, websocket", estop_trials(probe, probe.estop_ws, load_trials, False, 10)))
            rows.append(("e-scooter attack, listener",
                         estop_trials(probe, probe.estop_listener, load_trials, False, 10)))
            attack_out, _ = attack.communicate(timeout=attack_seconds + 60)
            attacked = json.loads(attack_out.strip().splitlines()[-1])
        finally:
            probe.close()
            server.stop()
        # ---- the segway: e-stops while RUNNING and link loss. After a stop its drives are cut at
        # standstill and the simulated body may fall, so each fresh server gives a few runs only.
        trips: list[float] = []
        running: list[tuple[str, list[float]]] = [("segway RUNNING, REST", []), ("segway RUNNING, websocket", [])]
        seg_period, timeout = float("nan"), float("nan")
        for round_ in range(3):
            data = Path(tmp) / f"segway-{round_}"
            seed_calibrated(data, "segway.yaml")
            server = ServerProcess(data)
            probe = Probe(server.base, server.estop_base)
            try:
                seg_cfg = probe.http.get("/api/config").json()
                seg_period = seg_cfg["tasks"]["control_period_s"]
                timeout = seg_cfg["safety"]["heartbeat_timeout_s"]
                time.sleep(1.0)  # the estimator's first estimate
                trips += heartbeat_trips(probe, 1)
                for i in range(4):
                    _, values = running[i % 2]
                    got = estop_trials(probe, probe.estop_rest if i % 2 == 0 else probe.estop_ws, 1, True, 20)
                    values += got
                    if not got:
                        break
            finally:
                probe.close()
                server.stop()
            if len(trips) >= 3 and all(len(v) >= 3 for _, v in running):
                break

    print("\ne-stop latency, client send -> the control cycle that latches it (loopback)")
    print(f"  {'condition':28} {'trials':>6} {'p50':>10} {'p99':>10} {'max':>10}  p99 <= goal")
    seg_goal = seg_period + 0.001
    idle_p99 = {kind: pct(v, 99) for name, v in rows if name.startswith("e-scooter idle")
                for kind in [name.split(", ")[1]]}
    for name, values in [*rows, *running]:
        goal = seg_goal if name.startswith("segway") else period + 0.001
        if name.startswith("e-scooter attack"):
            goal = idle_p99.get(name.split(", ")[1], float("nan")) + 0.005
        if not values:
            print(f"  {name:28} {0:6d}  (no trial: the vehicle could not be started)")
            continue
        p99 = pct(values, 99)
        print(f"  {name:28} {len(values):6d} {ms(pct(values, 50))} {ms(p99)} {ms(max(values) if values else 0)}"
              f"  {'yes' if p99 <= goal else 'NO'} ({ms(goal).strip()}; p99/goal {p99 / goal:.2f})")
    print("  (goals: idle and load 1 period + 1 ms; attack: the same kind's idle p99 + 5 ms. 'listener' is the "
          "REST e-stop on the dedicated listener, its own thread and event loop)")
    print(f"  (attack: {ATTACK_UPLOADERS} anonymous uploaders sent {attacked['bodies']} bodies of "
          f"{ATTACK_BODY_BYTES >> 20} MB: {attacked['answered_401']} got their 401, {attacked['cut']} connections "
          "the server closed without reading the body; "
          f"{attacked['open']} of {ATTACK_IDLE_SOCKETS} idle sockets open at the end, {attacked['opened']} opened "
          f"in all (the server's head timeout closes idle ones), {attacked['failed']} connects failed)")
    print(f"  (e-scooter trials from READY: {trials} asked per kind idle, {load_trials} under load, within a "
          "time budget (the counts show what fitted); each needs an e-stop reset. Segway trials from RUNNING, goal "
          f"{seg_goal * 1000:.1f} ms at its {seg_period * 1000:.0f} ms period: a start, a stop to standstill and a "
          "reset each, and the simulated body tends to fall after it, so a few fresh servers give a few)")
    if REFUSED:
        shown = "; ".join(f"{k} ({v}x)" for k, v in REFUSED.items())
        print(f"  (RUNNING trials skipped when the supervisor refused the start: {shown})")
    if OTHER_STOPS:
        print(f"  (runs that the supervisor stopped by itself before the trial, not counted: {len(OTHER_STOPS)}, "
              f"e.g. {OTHER_STOPS[0]!r})")
    if trips:
        print(f"\nheartbeat loss -> e-stop: timeout {timeout * 1000:.0f} ms, {len(trips)} trips: "
              f"min {ms(min(trips))}, median {ms(statistics.median(trips))}, max {ms(max(trips))} "
              f"(excess over the timeout: median {ms(statistics.median(trips) - timeout)})")
    else:
        print("\nheartbeat loss -> e-stop: no trip measured (the vehicle could not be started)")
    print(f"\ntelemetry under load ({LOAD_CLIENTS} clients at {LOAD_RATE_HZ:g} Hz + {LOAD_REST_PER_S:g} REST req/s, "
          f"{tele['frames']} frames, {tele['rest']['ok']} REST answers in {tele['seconds']:g} s):")
    print(f"  {TELEMETRY_TOPIC} delivery latency (publish -> receipt) p50 {ms(tele['p50'])}, p99 {ms(tele['p99'])} "
          f"over {tele['n']} messages (includes waiting for the client's {1000 / LOAD_RATE_HZ:.0f} ms slot)")
    print(f"loop lateness (median of 50 ms windows' p99 / max / overruns over 5 s; load average "
          f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs at the end):")
    print(f"  without clients: {ms(idle_loop[0])} / {ms(idle_loop[1])} / {idle_loop[2]}")
    print(f"  with the load:   {ms(load_loop[0])} / {ms(load_loop[1])} / {load_loop[2]}")


if __name__ == "__main__":
    if len(sys.argv) == 5 and sys.argv[1] == "--load":
        _load_main(sys.argv[2], float(sys.argv[3]), float(sys.argv[4]))
    elif len(sys.argv) == 4 and sys.argv[1] == "--sender":
        _sender_main(sys.argv[2], sys.argv[3])
    elif len(sys.argv) == 4 and sys.argv[1] == "--attack":
        _attack_main(int(sys.argv[2]), float(sys.argv[3]))
    else:
        main()

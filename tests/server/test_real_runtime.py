"""The server on the real runtime (simulated drivers, real supervisor, loop and recorder).

One runtime serves the whole module (it takes seconds to start), with its loop in its own
process as ``scooterdeck serve`` runs it; every test begins from READY with nobody
holding control. These check what the fake runtime cannot: the real
supervisor's refusals and stops reach the client, heartbeats reach the loop, a real
calibration becomes a config version, real recordings download and export.
"""

from __future__ import annotations

import contextlib
import io
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from mcap.reader import make_reader
from server_testkit import OPERATOR, REPO, VIEWER

from core.config import ScooterdeckConfig, load_config
from core.config_store import ConfigStore
from core.messages import SupervisorState
from core.runtime.recorder import Recorder
from core.runtime.runtime import Runtime
from core.runtime.topics import recorded_topics
from server.app import create_app
from server.settings import ServerSettings

OP = {"Authorization": f"Bearer {OPERATOR}"}
VIEW = {"Authorization": f"Bearer {VIEWER}"}


def calibrated(config: ScooterdeckConfig) -> ScooterdeckConfig:
    gyro = config.calibration.gyro.model_copy(update={"obtained_at": "2025-01-01T00:00:00Z", "method": "manual"})
    return config.model_copy(update={"calibration": config.calibration.model_copy(update={"gyro": gyro})})


class Real:
    def __init__(self, client: TestClient, runtime: Runtime, store: ConfigStore, settings: ServerSettings) -> None:
        self.client = client
        self.runtime = runtime
        self.store = store
        self.settings = settings

    def state(self) -> str:
        st: str = self.client.get("/api/status", headers=VIEW).json()["state"]
        return st

    def wait(self, *states: str, timeout_s: float = 10.0) -> str:
        deadline = time.monotonic() + timeout_s
        while (st := self.state()) not in states:
            assert time.monotonic() < deadline, f"state {st}, waited for {states}"
            time.sleep(0.02)
        return st

    def acquire(self) -> str:
        r = self.client.post("/api/control/acquire", json={"client_name": "test", "take_over": True}, headers=OP)
        assert r.status_code == 200, r.text
        lease: str = r.json()["lease"]
        return lease

    def beat(self, lease: str) -> None:
        assert self.client.post("/api/control/heartbeat", json={"lease": lease}, headers=OP).status_code == 200

    @contextlib.contextmanager
    def heartbeats(self, lease: str, period_s: float = 0.1) -> Iterator[None]:
        """The holder's client beating in the background, as a panel does."""
        stop = threading.Event()

        def run() -> None:
            while not stop.wait(period_s):
                self.client.post("/api/control/heartbeat", json={"lease": lease}, headers=OP)

        t = threading.Thread(target=run, daemon=True)
        t.start()
        try:
            yield
        finally:
            stop.set()
            t.join()


@pytest.fixture(scope="module")
def real(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Real]:
    data = tmp_path_factory.mktemp("real") / "data"
    settings = ServerSettings(data_dir=data, operator_token=OPERATOR, viewer_token=VIEWER, start_scene=False)
    store = ConfigStore(settings.config_dir)
    config = calibrated(load_config(REPO / "configs" / "escooter.yaml"))
    # 2 s: a test process starved on a busy machine must not lose its link by accident
    # (and its loop may miss deadlines: the missed-deadline monitor is tested in tests/core)
    config = config.model_copy(update={"safety": config.safety.model_copy(
        update={"heartbeat_timeout_s": 2.0, "max_missed_deadlines": 1000})})
    info = store.save(config, author="test", source="fixture")
    runtime = Runtime(store.get(info.version), data_dir=settings.runs_dir, config_version=info.version,
                      isolation="process", require_operator=True)
    runtime.start()
    try:
        runtime.wait_for_state(SupervisorState.READY, timeout_s=30)
        client = TestClient(create_app(runtime, store, settings), base_url="http://127.0.0.1:8000")
        with client:
            yield Real(client, runtime, store, settings)
    finally:
        runtime.stop()


@pytest.fixture
def ready(real: Real) -> Real:
    """The shared runtime, READY, nobody holding control."""
    st = real.state()
    if st == "RUNNING":
        real.runtime.stop_run("test cleanup")
    deadline = time.monotonic() + 20
    while (st := real.state()) != "READY":
        # a latched stop resets only once the vehicle is at standstill: retry until then
        if st in ("ESTOP", "FAULT"):
            real.client.post("/api/estop/reset", headers=OP)
        elif st == "STOPPING":  # the e-scooter's stop waits at the catch speed for the catch
            real.client.post("/api/run/catch", headers=OP)
        assert time.monotonic() < deadline, f"stuck in {st}"
        time.sleep(0.05)
    ctx = real.client.app.state.ctx  # type: ignore[attr-defined]
    lease = ctx.control._lease
    if lease is not None:
        ctx.control.release(lease.lease_id)
    return real


def test_calibration_result_is_accepted_as_a_version(ready: Real) -> None:
    """First in the module: the simulated vehicle stands still (no run has moved it yet)."""
    versions = len(ready.store.versions())
    rejections = []
    for _ in range(3):  # on a loaded machine the loop may miss samples: the runtime rejects, we retry
        r = ready.client.post("/api/calibration/gyro", json={"duration_s": 0.5}, headers=OP)
        assert r.status_code == 200, r.text
        deadline = time.monotonic() + 10
        while (p := ready.client.get("/api/calibration/gyro", headers=VIEW).json())["state"] in ("running", "idle"):
            assert time.monotonic() < deadline, p
            time.sleep(0.05)
        if p["state"] == "done":
            break
        rejections.append(p["reason"])
        ready.wait("READY")
    assert p["state"] == "done", rejections
    early = ready.client.post("/api/calibration/gyro", json={"duration_s": 0.5}, headers=VIEW)
    assert early.status_code == 403
    assert len(p["result"]["bias_rad_s"]) == 3 and len(p["result"]["noise_rad_s"]) == 3
    r = ready.client.post("/api/calibration/gyro/accept", headers=OP)
    assert r.status_code == 200, r.text
    assert len(ready.store.versions()) == versions + 1
    status = ready.client.get("/api/status", headers=VIEW).json()
    assert status["config_version"] == r.json()["version"]["version"]
    assert ready.runtime.config.calibration.gyro.method == "gyro-calibration"
    ready.wait("READY")


def test_start_is_refused_by_the_real_supervisor_without_control(ready: Real) -> None:
    lease = ready.acquire()
    ready.client.post("/api/control/release", json={"lease": lease}, headers=OP)
    r = ready.client.post("/api/run/start", json={"lease": lease}, headers=OP)
    assert r.status_code == 409
    assert ready.state() == "READY"


def set_heartbeat_timeout(real: Real, timeout_s: float) -> None:
    doc = real.client.get("/api/config", headers=VIEW).json()
    doc["safety"]["heartbeat_timeout_s"] = timeout_s
    r = real.client.put("/api/config", json=doc, headers=OP)
    assert r.status_code == 200, r.text


def test_run_drive_then_link_loss_latches_the_estop(ready: Real) -> None:
    set_heartbeat_timeout(ready, 0.5)  # the shipped value (the module runs with 2 s)
    try:
        link_loss_scenario(ready)
    finally:
        ready.wait("ESTOP", "READY", "FAULT")
        deadline = time.monotonic() + 20
        while ready.state() != "READY":
            ready.client.post("/api/estop/reset", headers=OP)
            assert time.monotonic() < deadline
            time.sleep(0.05)
        set_heartbeat_timeout(ready, 2.0)


def link_loss_scenario(ready: Real) -> None:
    lease = ready.acquire()
    ready.beat(lease)
    r = ready.client.post("/api/run/start", json={"lease": lease, "speed_m_s": 2.5}, headers=OP)
    assert r.status_code == 200, r.text
    assert ready.wait("RUNNING") == "RUNNING"
    with ready.client.websocket_connect("/ws/control") as ws:
        ws.send_json({"type": "auth", "token": OPERATOR})
        ws.receive_json()
        ws.send_json({"type": "attach", "lease": lease})
        assert ws.receive_json()["ok"]
        for seq in range(1, 6):
            ws.send_json({"type": "drive", "seq": seq, "t_s": time.monotonic(), "speed_m_s": 2.5, "turn": 0.0})
            ack = ws.receive_json()
            assert ack["accepted"], ack
            ws.send_json({"type": "heartbeat", "seq": seq})
            assert ws.receive_json()["state"] == "RUNNING"
            time.sleep(0.1)
        # the operator's link goes quiet
        t0 = time.monotonic()
        ready.wait("ESTOP", timeout_s=5.0)
        tripped = time.monotonic() - t0
    timeout = ready.runtime.config.safety.heartbeat_timeout_s
    assert tripped < timeout + 0.5
    events = ready.client.get("/api/events?limit=20", headers=VIEW).json()["events"]
    # the latch itself (from RUNNING): the server's watchdog or the supervisor's own heartbeat
    # monitor, whichever saw it first; the other one's request, if it came, is a note after it
    # ("e-stop requested again: ...", state ESTOP from ESTOP)
    estop = [e for e in events if e["state"] == "ESTOP" and e["previous"] == "RUNNING"][-1]
    assert estop["reason"].startswith("operator link lost"), events


def test_a_stop_is_caught_over_rest(ready: Real) -> None:
    """Stop with catch on the real cycle: the stop holds the catch speed, POST /api/run/catch ends it upright."""
    assert ready.client.post("/api/run/catch", headers=OP).status_code == 409  # nothing to catch
    lease = ready.acquire()
    with ready.heartbeats(lease):
        r = ready.client.post("/api/run/start", json={"lease": lease, "speed_m_s": 2.8}, headers=OP)
        assert r.status_code == 200, r.text
        assert ready.wait("RUNNING") == "RUNNING"
        time.sleep(3.0)
        assert ready.client.post("/api/run/stop", json={}, headers=OP).status_code == 200
        deadline = time.monotonic() + 20
        while True:
            status = ready.runtime.bus.latest_message("/supervisor/state")
            if status is not None and status.awaiting_catch:
                break
            assert status is not None and status.state == SupervisorState.STOPPING, status
            assert time.monotonic() < deadline, "the stop never reached the catch speed"
            time.sleep(0.05)
        r = ready.client.post("/api/run/catch", headers=OP)
        assert r.status_code == 200, r.text
        assert ready.wait("READY") == "READY"
    truth = ready.runtime.bus.latest_message("/sim/truth")
    assert truth is not None and not truth.fallen
    events = ready.client.get("/api/events?limit=30", headers=VIEW).json()["events"]
    reasons = [e["reason"] for e in events]
    assert any(r.startswith("catch the scooter") for r in reasons)
    assert any("steering centred" in r for r in reasons)


def test_rest_and_websocket_estop_reach_the_real_supervisor(ready: Real) -> None:
    r = ready.client.post("/api/estop", json={"reason": "rest stop"})
    assert r.status_code == 200
    assert ready.wait("ESTOP") == "ESTOP"
    assert ready.client.post("/api/estop/reset", headers=VIEW).status_code == 403
    assert ready.client.post("/api/estop/reset", headers=OP).status_code == 200
    assert ready.wait("READY") == "READY"
    again = ready.client.post("/api/estop/reset", headers=OP)
    assert again.status_code == 409 and again.json()["detail"]  # the supervisor's reason
    with ready.client.websocket_connect("/ws/control") as ws:
        ws.send_json({"type": "auth", "token": VIEWER})
        ws.receive_json()
        ws.send_json({"type": "estop", "reason": "ws stop"})
        assert ws.receive_json()["ok"]
    assert ready.wait("ESTOP") == "ESTOP"
    reasons = [e["reason"] for e in ready.client.get("/api/events", headers=VIEW).json()["events"]]
    assert any("rest stop" in x for x in reasons) and any("ws stop" in x for x in reasons)


def test_live_tuning_while_running_and_refusal_of_fixed_fields(ready: Real) -> None:
    lease = ready.acquire()
    with ready.heartbeats(lease):
        assert ready.client.post("/api/run/start", json={"lease": lease}, headers=OP).status_code == 200
        ready.wait("RUNNING")
        doc = ready.client.get("/api/config", headers=VIEW).json()
        doc["vehicle"]["m_kg"] = 25.0
        doc["control"]["balance"]["kd"] = 3.2
        r = ready.client.put("/api/config", json=doc, headers=OP)
        events = ready.client.get("/api/events?limit=5", headers=VIEW).json()["events"]
        assert r.status_code == 409 and "vehicle.m_kg" in r.json()["detail"], (r.text, events)
        assert ready.runtime.config.vehicle.m_kg != 25.0  # type: ignore[union-attr]
        doc["vehicle"]["m_kg"] = ready.runtime.config.vehicle.m_kg  # type: ignore[union-attr]
        r = ready.client.put("/api/config", json=doc, headers=OP)
        assert r.status_code == 200, r.text
        balance = ready.runtime.config.control.balance
        assert balance is not None and balance.kd == 3.2
        ready.client.post("/api/run/stop", json={}, headers=OP)


def test_telemetry_carries_the_loop_topics(ready: Real) -> None:
    with ready.client.websocket_connect("/ws/telemetry?topics=/estimate,/supervisor/state,/loop&rate_hz=20") as ws:
        ws.send_json({"type": "auth", "token": VIEWER})
        ws.receive_json()
        seen: dict[str, Any] = {}
        deadline = time.monotonic() + 5
        while len(seen) < 3 and time.monotonic() < deadline:
            for m in ws.receive_json()["messages"]:
                seen[m["topic"]] = m["data"]
    assert set(seen) == {"/estimate", "/supervisor/state", "/loop"}
    assert "roll_rad" in seen["/estimate"] and seen["/supervisor/state"]["state"] in ("READY", "RUNNING")


def test_a_finished_recording_downloads_resumes_and_exports(ready: Real) -> None:
    # a finished run beside the runtime's own (active) recording
    rec = Recorder(ready.settings.runs_dir, ready.runtime.config, config_version=1, epoch_ns=time.time_ns(),
                   fsync=False)
    tap = ready.runtime.bus.tap([t.name for t in recorded_topics()])
    rec.start(tap)
    time.sleep(0.5)
    rec.stop()
    tap.close()
    name = rec.run_name
    assert name is not None
    logs = {e["name"]: e for e in ready.client.get("/api/logs", headers=VIEW).json()["logs"]}
    assert logs[name]["active"] is False and logs[name]["size_bytes"] > 0
    active = [n for n, e in logs.items() if e["active"]]
    assert active and ready.client.delete(f"/api/logs/{active[0]}", headers=OP).status_code == 409
    full = ready.client.get(f"/api/logs/{name}", headers=VIEW).content
    half = len(full) // 2
    rest = ready.client.get(f"/api/logs/{name}", headers={**VIEW, "Range": f"bytes={half}-"})
    assert rest.status_code == 206
    joined = full[:half] + rest.content
    assert joined == full
    reader = make_reader(io.BytesIO(joined))
    topics = {ch.topic for ch in reader.get_summary().channels.values()}  # type: ignore[union-attr]
    assert "/estimate" in topics
    csv = ready.client.get(f"/api/logs/{name}/csv", headers=VIEW)
    assert csv.status_code == 200 and csv.text.count("\n") > 1
    assert ready.client.delete(f"/api/logs/{name}", headers=OP).status_code == 200
    assert not Path(ready.settings.runs_dir / f"{name}.mcap").exists()


def test_configs_that_cannot_run_are_refused_and_the_old_one_keeps_running(ready: Real) -> None:
    """Issue 12: the benchmark bicycle, lambda = 1e-300, an e-stop at 1e-300 m/s^2 bricked the loop."""
    import yaml

    before = ready.client.get("/api/config", headers=VIEW).json()
    version = ready.store.latest_version()
    bench = yaml.safe_load((REPO / "configs" / "benchmark-bicycle.yaml").read_text())
    r = ready.client.put("/api/config", json=bench, headers=OP)
    assert r.status_code == 409 and "analysis only" in r.json()["detail"], r.text
    for path, value in ((("vehicle", "lambda_deg"), 1e-300), (("safety", "estop_decel_m_s2"), 1e-300),
                        (("vehicle", "m_kg"), 1e-300), (("trajectory", "reference_speed_m_s"), "2.5"),
                        (("name",), "E-scooter \u202e")):
        doc = yaml.safe_load(yaml.safe_dump(before))
        node = doc
        for k in path[:-1]:
            node = node[k]
        node[path[-1]] = value
        r = ready.client.put("/api/config", json=doc, headers=OP)
        assert r.status_code == 422, (path, r.text)
        assert any(d["path"] == ".".join(path) for d in r.json()["detail"]), r.text
    # nothing changed: the same config and version, still READY, and it starts
    assert ready.client.get("/api/config", headers=VIEW).json() == before
    assert ready.store.latest_version() == version and ready.state() == "READY"
    status = ready.client.get("/api/status", headers=VIEW).json()
    assert status["recording"] is True and status["recording_problem"] is None
    lease = ready.acquire()
    with ready.heartbeats(lease):
        assert ready.client.post("/api/run/start", json={"lease": lease}, headers=OP).status_code == 200
        ready.wait("RUNNING")
        ready.client.post("/api/run/stop", json={}, headers=OP)

"""A low battery on an emulated VESC (pty, real driver) stops the run with "battery": MCAP and /api/status show it."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from mcap.reader import make_reader
from server_testkit import OPERATOR, VIEWER

from core.config import ScooterdeckConfig, VescDriver, load_config
from core.config_store import ConfigStore
from core.emulators import VescEmulator
from core.messages import SupervisorState
from core.runtime.api import Refused
from core.runtime.runtime import Runtime
from server.app import create_app
from server.settings import ServerSettings

pytestmark = pytest.mark.timeout(90)
S = SupervisorState
REPO = Path(__file__).resolve().parents[2]
VIEW = {"Authorization": f"Bearer {VIEWER}"}
OP = {"Authorization": f"Bearer {OPERATOR}"}


def _config(port: str) -> ScooterdeckConfig:
    base = load_config(REPO / "configs" / "escooter.yaml")
    gyro = base.calibration.gyro.model_copy(update={"obtained_at": "2025-01-01T00:00:00Z", "method": "manual"})
    drive = base.motors.drive
    assert drive is not None
    # the scooter's VESC Tool limits (../shared/reference/vesc-configs/scooter)
    drive = drive.model_copy(update={"battery_cut_start_v": 34.0, "battery_cut_end_v": 30.0,
                                     "fet_temp_start_c": 85.0, "fet_temp_end_c": 100.0})
    return base.model_copy(update={
        # 2 s: a test process starved on a busy machine must not lose its link by accident
        "safety": base.safety.model_copy(update={"heartbeat_timeout_s": 2.0}),
        "calibration": base.calibration.model_copy(update={"gyro": gyro}),
        "motors": base.motors.model_copy(update={"drive": drive}),
        "drivers": base.drivers.model_copy(update={"drive": VescDriver(kind="vesc", port=port, timeout_s=0.05)}),
    })


def _wait(predicate: Any, timeout_s: float, what: str) -> Any:
    deadline = time.monotonic() + timeout_s
    while not (value := predicate()):
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.02)
    return value


def test_low_battery_on_the_emulated_vesc_stops_the_run(tmp_path: Path) -> None:
    settings = ServerSettings(data_dir=tmp_path / "data", operator_token=OPERATOR,
                              viewer_token=VIEWER, start_scene=False)
    store = ConfigStore(settings.config_dir)
    with VescEmulator() as vesc:
        assert isinstance(vesc, VescEmulator)
        config = _config(vesc.port)
        info = store.save(config, author="test", source="test")
        rt = Runtime(config, data_dir=settings.runs_dir, config_version=info.version, isolation="thread",
                     require_operator=True)
        rt.start()
        try:
            client = TestClient(create_app(rt, store, settings), base_url="http://127.0.0.1:8000")
            with client:
                assert rt.wait_for_state([S.READY, S.FAULT], timeout_s=30) == S.READY, rt.status().reason

                def status() -> dict[str, Any]:
                    r = client.get("/api/status", headers=VIEW)
                    assert r.status_code == 200, r.text
                    body: dict[str, Any] = r.json()
                    return body

                health = _wait(lambda: status()["drive_health"], 5, "drive health in /api/status")
                assert health["input_voltage_v"] == pytest.approx(36.0) and health["fault_name"] == "NONE"
                assert health["fet_temp_c"] == pytest.approx(30.0)
                r = client.post("/api/control/acquire", json={"client_name": "test", "take_over": True}, headers=OP)
                assert r.status_code == 200, r.text
                lease = r.json()["lease"]
                beating = threading.Event()

                def beat() -> None:  # the holder's panel, beating in the background
                    while not beating.wait(0.1):
                        client.post("/api/control/heartbeat", json={"lease": lease}, headers=OP)

                beater = threading.Thread(target=beat, daemon=True)
                beater.start()
                r = client.post("/api/run/start", json={"lease": lease, "speed_m_s": 1.0}, headers=OP)
                assert r.status_code == 200, r.text
                assert rt.wait_for_state([S.RUNNING, S.FAULT, S.ESTOP], timeout_s=10) == S.RUNNING
                vesc.set_health(input_voltage_v=33.0, temp_fet_c=90.0)  # below the cut-off start: warn only
                _wait(lambda: status()["drive_health"]["input_voltage_v"] < 34, 5, "33 V in /api/status")
                time.sleep(1.0)
                assert status()["state"] == "RUNNING"
                vesc.set_health(input_voltage_v=29.0)  # below the cut-off end: stop
                st = _wait(lambda: (s := status())["state"] != "RUNNING" and s, 10, "the battery stop")
                assert st["state"] in ("STOPPING", "READY"), st
                assert st["drive_health"]["input_voltage_v"] == pytest.approx(29.0)
                events = client.get("/api/events", headers=VIEW).json()["events"]
                stop = next(e for e in events if e["previous"] == "RUNNING" != e["state"])
                assert stop["state"] == "STOPPING" and stop["stop_category"] == 2
                assert stop["reason"].startswith("battery:") and "30 V" in stop["reason"]
                assert stop["source"] == "monitor:battery"
                if st["state"] == "STOPPING":
                    assert st["reason"].startswith("battery:")
                # a controlled stop of the e-scooter ends in the operator's catch (docs/runtime.md)
                _wait(lambda: (s := status())["awaiting_catch"] or s["state"] == "READY", 20, "the catch prompt")
                if status()["state"] == "STOPPING":
                    r = client.post("/api/run/catch", json={"lease": lease}, headers=OP)
                    assert r.status_code == 200, r.text
                rt.wait_for_state(S.READY, timeout_s=20)
                r = client.post("/api/run/start", json={"lease": lease, "speed_m_s": 1.0}, headers=OP)
                assert r.status_code == 409, r.text
                assert "battery: input voltage 29.0 V below the cut-off end 30 V" in r.text
                with pytest.raises(Refused, match=r"battery: input voltage 29\.0 V below the cut-off end"):
                    rt.start_run(1.0)
                beating.set()
                beater.join()
        finally:
            rt.stop()
    assert vesc.error is None
    messages: list[tuple[str, bytes]] = []
    for path in rt.recording_paths:
        with path.open("rb") as f:
            messages += [(ch.topic, m.data) for _, ch, m in make_reader(f).iter_messages()]
    health = [json.loads(d) for t, d in messages if t == "/drive/health"]
    assert any(h["input_voltage_v"] == pytest.approx(29.0) for h in health)
    assert any(h["fet_temp_c"] == pytest.approx(90.0) for h in health)
    events = [json.loads(d) for t, d in messages if t == "/supervisor/events"]
    warnings = [e["reason"] for e in events if e["previous"] == e["state"]]
    assert any(w.startswith("battery low: input voltage 33.0 V") for w in warnings), warnings
    assert any(w.startswith("FET temperature 90.0 degC past its limit start 85") for w in warnings), warnings
    stops = [e for e in events if e["previous"] == "RUNNING" != e["state"]]
    assert stops and stops[0]["reason"].startswith("battery:") and stops[0]["source"] == "monitor:battery"
    logs = [json.loads(d)["message"] for t, d in messages if t == "/log"]
    assert any("battery:" in line for line in logs)

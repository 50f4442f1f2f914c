"""Config over REST: whole-document PUT (422 naming fields, 409 while RUNNING for fixed fields),
versions, diff, rollback, calibration results as new versions."""

from __future__ import annotations

import copy
import threading
import time
from typing import Any

from server_testkit import Served

from core.config import config_to_data
from core.messages import SupervisorState


def document(served: Served) -> dict[str, Any]:
    r = served.client.get("/api/config", headers=served.viewer())
    assert r.status_code == 200
    return copy.deepcopy(r.json())


def start_running(served: Served) -> str:
    lease = served.acquire()
    assert served.client.post("/api/run/start", json={"lease": lease}, headers=served.op()).status_code == 200
    return lease


def test_get_config_is_the_runtime_document(served: Served) -> None:
    assert document(served) == config_to_data(served.runtime.config)


def test_put_valid_document_makes_a_version_and_applies_it(served: Served) -> None:
    doc = document(served)
    doc["control"]["balance"]["kp"] = 1.5
    r = served.client.put("/api/config", json=doc, headers=served.op())
    assert r.status_code == 200, r.text
    saved = r.json()
    assert saved["version"]["version"] == 2 and saved["applied"] is True
    assert saved["version"]["author"].startswith("operator@")
    assert served.runtime.config.control.balance is not None
    assert served.runtime.config.control.balance.kp == 1.5
    assert served.runtime.applied == [2]
    versions = served.client.get("/api/config/versions", headers=served.viewer()).json()
    assert [v["version"] for v in versions] == [1, 2]
    d = served.client.get("/api/config/diff?a=1&b=2", headers=served.viewer()).json()
    assert d["changes"] == [{"path": "control.balance.kp", "a": 1.0, "b": 1.5}]
    v1 = served.client.get("/api/config/versions/1", headers=served.viewer()).json()
    assert v1["info"]["version"] == 1 and v1["config"]["control"]["balance"]["kp"] == 1.0


def test_put_invalid_document_is_422_naming_each_field_and_changes_nothing(served: Served) -> None:
    doc = document(served)
    doc["vehicle"]["h_m"] = -1
    doc["control"]["balance"]["kd"] = "three"
    doc["safety"]["bogus"] = 1
    r = served.client.put("/api/config", json=doc, headers=served.op())
    assert r.status_code == 422
    problems = {p["path"]: p for p in r.json()["detail"]}
    assert set(problems) == {"vehicle.h_m", "control.balance.kd", "safety.bogus"}
    assert problems["vehicle.h_m"]["unit"] == "m" and "> 0.01" in problems["vehicle.h_m"]["allowed"]
    assert problems["vehicle.h_m"]["loc"] == ["body", "vehicle", "h_m"]
    assert len(served.store.versions()) == 1 and served.runtime.applied == []


def test_put_non_documents_are_422(served: Served) -> None:
    for body in (b"[]", b'"x"', b"{", b"null", b"{}"):
        r = served.client.put("/api/config", content=body, headers={**served.op(), "Content-Type": "application/json"})
        assert r.status_code == 422, body
    assert len(served.store.versions()) == 1


def test_while_running_only_live_tunable_fields_may_change(served: Served) -> None:
    start_running(served)
    doc = document(served)
    doc["vehicle"]["m_kg"] = 20.0
    doc["control"]["balance"]["kp"] = 2.0
    r = served.client.put("/api/config", json=doc, headers=served.op())
    assert r.status_code == 409
    assert "vehicle.m_kg" in r.json()["detail"] and "control.balance.kp" not in r.json()["detail"]
    assert len(served.store.versions()) == 1 and served.runtime.applied == []
    doc["vehicle"]["m_kg"] = served.runtime.config.vehicle.m_kg  # type: ignore[union-attr]
    r = served.client.put("/api/config", json=doc, headers=served.op())
    assert r.status_code == 200, r.text
    assert served.runtime.state == SupervisorState.RUNNING


def test_rollback_is_a_new_version_with_the_old_content(served: Served) -> None:
    doc = document(served)
    doc["name"] = "tuned"
    assert served.client.put("/api/config", json=doc, headers=served.op()).status_code == 200
    r = served.client.post("/api/config/rollback", json={"version": 1}, headers=served.op())
    assert r.status_code == 200
    info = r.json()["version"]
    assert info["version"] == 3 and info["source"] == "rollback to version 1"
    assert served.runtime.config.name != "tuned"
    assert served.client.get("/api/config/diff?a=1&b=3", headers=served.viewer()).json()["changes"] == []


def test_rollback_while_running_follows_the_live_rule(served: Served) -> None:
    doc = document(served)
    doc["vehicle"]["m_kg"] = 20.0
    assert served.client.put("/api/config", json=doc, headers=served.op()).status_code == 200
    start_running(served)
    r = served.client.post("/api/config/rollback", json={"version": 1}, headers=served.op())
    assert r.status_code == 409 and "vehicle.m_kg" in r.json()["detail"]
    assert len(served.store.versions()) == 2


def test_schema_has_units_and_live_flags(served: Served) -> None:
    schema = served.client.get("/api/config/schema", headers=served.viewer()).json()
    text = str(schema)
    assert "live_tunable" in text and "'unit': 'm'" in text


# --------------------------------------------------------------------------- calibration


def test_gyro_calibration_result_becomes_a_version(served: Served) -> None:
    r = served.client.post("/api/calibration/gyro", json={"duration_s": 0.5}, headers=served.op())
    assert r.status_code == 200 and r.json()["state"] == "running"
    # a second start while it runs is refused by the supervisor
    again = served.client.post("/api/calibration/gyro", json={"duration_s": 0.5}, headers=served.op())
    assert again.status_code == 409 and "CALIBRATING" in again.json()["detail"]
    early = served.client.post("/api/calibration/gyro/accept", headers=served.op())
    assert early.status_code == 409
    deadline = time.monotonic() + 5
    while served.client.get("/api/calibration/gyro", headers=served.viewer()).json()["state"] != "done":
        assert time.monotonic() < deadline
        time.sleep(0.05)
    r = served.client.post("/api/calibration/gyro/accept", headers=served.op())
    assert r.status_code == 200, r.text
    assert r.json()["version"]["source"] == "gyro calibration"
    gyro = served.runtime.config.calibration.gyro
    assert gyro.method == "gyro-calibration" and gyro.bias_y_rad_s == -0.002 and gyro.obtained_at
    twice = served.client.post("/api/calibration/gyro/accept", headers=served.op())
    assert twice.status_code == 409 and "already accepted" in twice.json()["detail"]
    assert len(served.store.versions()) == 2


def test_calibration_refused_while_running(served: Served) -> None:
    start_running(served)
    r = served.client.post("/api/calibration/gyro", json={"duration_s": 1.0}, headers=served.op())
    assert r.status_code == 409 and "READY or IDLE" in r.json()["detail"]
    assert served.runtime.calibration.state == "idle"


def test_accel_offsets_by_hand_make_a_version(served: Served) -> None:
    body = {"offset_x_m_s2": 0.12, "offset_y_m_s2": -0.05, "offset_z_m_s2": 0.0}
    r = served.client.put("/api/calibration/accel", json=body, headers=served.op())
    assert r.status_code == 200
    accel = served.runtime.config.calibration.accel
    assert (accel.offset_x_m_s2, accel.offset_y_m_s2, accel.method) == (0.12, -0.05, "manual")
    assert served.store.get(2).calibration.accel.offset_x_m_s2 == 0.12


# --------------------------------------------------------------------------- e-stop during slow work


def test_estop_during_calibration(served: Served) -> None:
    served.client.post("/api/calibration/gyro", json={"duration_s": 1.0}, headers=served.op())
    r = served.client.post("/api/estop", json={"reason": "moved"})
    assert r.status_code == 200 and r.json()["state"] == "ESTOP"
    time.sleep(1.1)
    assert served.client.get("/api/calibration/gyro", headers=served.viewer()).json()["state"] == "rejected"
    assert served.client.post("/api/calibration/gyro/accept", headers=served.op()).status_code == 409


def test_estop_during_a_config_save(served: Served) -> None:
    """A save that holds the config lock (slow disk) does not delay the e-stop."""
    original = served.store.save
    entered = threading.Event()

    def slow_save(*args: Any, **kwargs: Any) -> Any:
        entered.set()
        time.sleep(1.0)
        return original(*args, **kwargs)

    served.store.save = slow_save  # type: ignore[method-assign]
    doc = document(served)
    doc["control"]["balance"]["kp"] = 1.2
    result: dict[str, int] = {}

    def put() -> None:
        result["status"] = served.client.put("/api/config", json=doc, headers=served.op()).status_code

    t = threading.Thread(target=put)
    t.start()
    assert entered.wait(5)
    t0 = time.monotonic()
    r = served.client.post("/api/estop", json={"reason": "during save"})
    latency = time.monotonic() - t0
    assert r.status_code == 200 and served.runtime.state == SupervisorState.ESTOP
    assert latency < 0.5, latency
    assert t.is_alive()  # the save was still in progress when the stop landed
    t.join(5)
    assert result["status"] == 200  # the save finished too

"""Both websockets: login by cookie or first message, garbage and binary frames answered with an
error frame (connection stays up, nothing changes), telemetry thinned per client."""

from __future__ import annotations

import threading
import time
from typing import Any

import pytest
from server_testkit import OPERATOR, VIEWER, Served
from starlette.websockets import WebSocketDisconnect

from core.messages import SupervisorState, SupervisorStatus

GARBAGE_TEXT = ["", "not json", "{", "[1,2,3]", "42", '"string"', "null", '{"no_type": 1}', '{"type": 7}',
                '{"type": "unknown"}', '{"type": "drive"}', '{"type": "drive", "seq": "1", "t_s": 0}',
                '{"type": "heartbeat", "seq": -5}', '{"type": "acquire", "client_name": ""}',
                '{"type": "heartbeat", "extra": true}', '{"type": "attach", "lease": 5}',
                '{"type": "drive", "seq": 1, "t_s": 1, "speed_m_s": NaN}', '{"type": "subscribe", "topics": 3}',
                "\u0000\u0001\u0002", "x" * 70_000]
GARBAGE_BYTES = [b"\x00", b"\xff\xfe\xfd", b'{"type": "heartbeat"}', b"\x89PNG\r\n"]


def login(ws: Any, token: str = OPERATOR) -> dict[str, Any]:
    ws.send_json({"type": "auth", "token": token})
    hello: dict[str, Any] = ws.receive_json()
    return hello


def control_snapshot(served: Served) -> tuple[Any, ...]:
    rt = served.runtime
    return rt.state, rt.operator, len(rt.drives), len(rt.estops), rt.heartbeats


# --------------------------------------------------------------------------- login


@pytest.mark.parametrize("path", ["/ws/control", "/ws/telemetry"])
def test_first_message_login(served: Served, path: str) -> None:
    with served.client.websocket_connect(path) as ws:
        hello = login(ws, VIEWER)
        assert hello["type"] == "hello" and hello["role"] == "viewer"


@pytest.mark.parametrize("path", ["/ws/control", "/ws/telemetry"])
@pytest.mark.parametrize("first", ['{"type": "auth", "token": "wrong"}', "garbage", '{"type": "heartbeat"}',
                                   '{"type": "auth", "token": 5}'])
def test_refused_login_closes_4401(served: Served, path: str, first: str) -> None:
    with served.client.websocket_connect(path) as ws:
        ws.send_text(first)
        error = ws.receive_json()
        assert error["type"] == "error"
        with pytest.raises(WebSocketDisconnect) as closed:
            ws.receive_json()
        assert closed.value.code == 4401
    assert control_snapshot(served)[1:] == (None, 0, 0, 0)


@pytest.mark.parametrize("path", ["/ws/control", "/ws/telemetry"])
def test_binary_first_message_is_refused(served: Served, path: str) -> None:
    with served.client.websocket_connect(path) as ws:
        ws.send_bytes(OPERATOR.encode())
        assert ws.receive_json()["type"] == "error"
        with pytest.raises(WebSocketDisconnect) as closed:
            ws.receive_json()
        assert closed.value.code == 4401


def test_cookie_login_and_cross_origin_refusal(served: Served) -> None:
    served.login()
    with served.client.websocket_connect("/ws/control") as ws:
        assert ws.receive_json()["role"] == "operator"
    headers = {"origin": "http://evil.example:8000"}
    with served.client.websocket_connect("/ws/control", headers=headers) as ws:
        assert "cross-origin" in ws.receive_json()["detail"]
        with pytest.raises(WebSocketDisconnect) as closed:
            ws.receive_json()
        assert closed.value.code == 4403


def test_login_times_out(tmp_path: Any, escooter: Any) -> None:
    from server_testkit import make_served

    client, _, _, _ = make_served(tmp_path, escooter, ws_auth_timeout_s=0.2)
    with client, client.websocket_connect("/ws/control") as ws:
        assert ws.receive_json()["detail"] == "no auth message in time"
        with pytest.raises(WebSocketDisconnect):
            ws.receive_json()


# --------------------------------------------------------------------------- garbage frames


@pytest.mark.parametrize("path", ["/ws/control", "/ws/telemetry"])
def test_garbage_frames_get_an_error_and_the_connection_stays_up(served: Served, path: str) -> None:
    lease = served.acquire("someone")
    before = control_snapshot(served)
    with served.client.websocket_connect(path) as ws:
        login(ws)
        for text in GARBAGE_TEXT:
            ws.send_text(text)
            frame = ws.receive_json()
            assert frame["type"] == "error" and frame["detail"], text[:40]
        for data in GARBAGE_BYTES:
            ws.send_bytes(data)
            frame = ws.receive_json()
            assert frame == {"type": "error", "id": None, "detail": "binary frames are not accepted: send JSON text"}
        # still up and answering
        ws.send_json({"type": "auth", "token": OPERATOR, "id": "still-there"})
        assert ws.receive_json() == {"type": "ack", "of": "auth", "id": "still-there", "ok": True}
    assert control_snapshot(served) == before
    assert served.client.post("/api/control/heartbeat", json={"lease": lease}, headers=served.op()).status_code == 200


def test_error_frames_name_the_field_and_echo_the_id(served: Served) -> None:
    with served.client.websocket_connect("/ws/control") as ws:
        login(ws)
        ws.send_json({"type": "drive", "id": 9, "seq": 1, "t_s": 1.0, "turn": 3})
        frame = ws.receive_json()
        assert frame["type"] == "error" and frame["id"] == 9 and "turn" in frame["detail"]


# --------------------------------------------------------------------------- control websocket


def test_control_flow_over_websocket(served: Served) -> None:
    with served.client.websocket_connect("/ws/control") as ws:
        login(ws)
        ws.send_json({"type": "acquire", "id": "a", "client_name": "panel"})
        ack = ws.receive_json()
        assert ack["ok"] and ack["of"] == "acquire"
        assert ack["heartbeat_interval_s"] == pytest.approx(ack["heartbeat_timeout_s"] / 4)
        lease = ack["lease"]
        ws.send_json({"type": "heartbeat", "seq": 1})
        assert ws.receive_json()["state"] == "READY"
        assert served.client.post("/api/run/start", json={"lease": lease}, headers=served.op()).status_code == 200
        ws.send_json({"type": "drive", "seq": 1, "t_s": 50.0, "speed_m_s": 2.0, "turn": -0.5})
        drive = ws.receive_json()
        assert drive["accepted"] is True and drive["seq"] == 1
        ws.send_json({"type": "drive", "seq": 1, "t_s": 50.1, "speed_m_s": 3.0})
        assert ws.receive_json()["accepted"] is False
        ws.send_json({"type": "drive", "seq": 2, "t_s": 50.2, "speed_m_s": 9.0})
        too_fast = ws.receive_json()
        assert too_fast["ok"] is False and too_fast["status"] == 422 and "speed_m_s" in too_fast["detail"]
        assert [(c.speed_m_s, c.turn) for c in served.runtime.drives] == [(2.0, -0.5)]
        ws.send_json({"type": "estop", "id": 3, "reason": "cone"})
        stop = ws.receive_json()
        assert stop["ok"] and stop["state"] == "ESTOP" and stop["id"] == 3
        assert served.runtime.estops[-1][0] == "cone"
        ws.send_json({"type": "release"})
        assert ws.receive_json()["ok"] is True
    assert served.runtime.operator is None


def test_reconnect_attaches_and_supersedes_the_old_connection(served: Served) -> None:
    with served.client.websocket_connect("/ws/control") as old:
        login(old)
        old.send_json({"type": "acquire", "client_name": "panel"})
        lease = old.receive_json()["lease"]
        served.client.post("/api/run/start", json={"lease": lease}, headers=served.op())
        old.send_json({"type": "drive", "seq": 1, "t_s": 1.0, "speed_m_s": 1.0})
        assert old.receive_json()["accepted"]
        with served.client.websocket_connect("/ws/control") as new:
            login(new)
            new.send_json({"type": "attach", "lease": lease})
            attached = new.receive_json()
            assert attached["ok"] and attached["last_seq"] == 1
            assert old.receive_json()["type"] == "superseded"
            old.send_json({"type": "drive", "seq": 5, "t_s": 1.1, "speed_m_s": 4.0})
            refused = old.receive_json()
            assert refused["ok"] is False and "superseded" in refused["detail"]
            new.send_json({"type": "drive", "seq": 2, "t_s": 1.2, "speed_m_s": 2.0})
            assert new.receive_json()["accepted"]
    assert [c.speed_m_s for c in served.runtime.drives] == [1.0, 2.0]


def test_viewer_may_stop_but_not_command(served: Served) -> None:
    with served.client.websocket_connect("/ws/control") as ws:
        login(ws, VIEWER)
        ws.send_json({"type": "acquire"})
        refused = ws.receive_json()
        assert refused["ok"] is False and refused["status"] == 403
        assert served.runtime.operator is None
        ws.send_json({"type": "estop"})
        assert ws.receive_json()["state"] == "ESTOP"


def test_estop_frame_with_bad_fields_still_stops(served: Served) -> None:
    with served.client.websocket_connect("/ws/control") as ws:
        login(ws)
        ws.send_json({"type": "estop", "reason": ["not", "text"], "junk": 1})
        ack = ws.receive_json()
        assert ack["ok"] and ack["note"] and served.runtime.state == SupervisorState.ESTOP
        assert served.runtime.estops[-1][0] == "remote e-stop"


# --------------------------------------------------------------------------- telemetry


def publish(served: Served, hz: float, seconds: float, stop: threading.Event) -> None:
    t_end = time.monotonic() + seconds
    i = 0
    while time.monotonic() < t_end and not stop.is_set():
        i += 1
        served.runtime.bus.publish(
            "/supervisor/state", SupervisorStatus(t_s=served.runtime.now(), state=SupervisorState.READY,
                                                  reason=f"tick {i}"))
        time.sleep(1 / hz)


@pytest.mark.parametrize("query", ["topics=/nope", "topics=/estimate,../etc", "rate_hz=0", "rate_hz=-1",
                                   "rate_hz=1e9", "rate_hz=fast", "rate_hz=nan"])
def test_bad_telemetry_query_is_an_error_and_close(served: Served, query: str) -> None:
    with served.client.websocket_connect(f"/ws/telemetry?{query}") as ws:
        login(ws, VIEWER)
        assert ws.receive_json()["type"] == "error"
        with pytest.raises(WebSocketDisconnect) as closed:
            ws.receive_json()
        assert closed.value.code == 4422


def test_telemetry_is_thinned_to_the_client_rate(served: Served) -> None:
    stop = threading.Event()
    with served.client.websocket_connect("/ws/telemetry?topics=/supervisor/state&rate_hz=10") as ws:
        login(ws, VIEWER)
        t = threading.Thread(target=publish, args=(served, 200, 2.0, stop))
        t.start()
        first = ws.receive_json()
        t0 = time.monotonic()
        frames = [first]
        while time.monotonic() - t0 < 1.0:
            frames.append(ws.receive_json())
        stop.set()
        t.join()
    assert all(f["type"] == "telemetry" for f in frames)
    assert 3 <= len(frames) <= 13, len(frames)  # at most about 10 Hz, however fast the publisher
    ticks = [int(m["data"]["reason"].split()[1]) for f in frames for m in f["messages"]]
    assert ticks == sorted(ticks)
    assert ticks[-1] - ticks[0] > 2 * len(frames)  # the newest each time: the ones between were dropped
    assert {m["topic"] for f in frames for m in f["messages"]} == {"/supervisor/state"}


def test_resubscribe_changes_topics_and_rate(served: Served) -> None:
    with served.client.websocket_connect("/ws/telemetry?topics=/loop") as ws:
        login(ws, VIEWER)
        ws.send_json({"type": "subscribe", "id": 1, "topics": ["/supervisor/state"], "rate_hz": 50})
        ack = ws.receive_json()
        assert ack["ok"] and ack["topics"] == ["/supervisor/state"] and ack["rate_hz"] == 50
        ws.send_json({"type": "subscribe", "topics": ["/secret"]})
        assert ws.receive_json()["type"] == "error"
        served.runtime.bus.publish("/supervisor/state", SupervisorStatus(t_s=1.0, state=SupervisorState.READY,
                                                                          reason="x"))
        frame = ws.receive_json()
        assert frame["messages"][0]["topic"] == "/supervisor/state"


def test_a_client_that_never_reads_does_not_slow_another(served: Served) -> None:
    stop = threading.Event()
    publisher = threading.Thread(target=publish, args=(served, 200, 4.0, stop))
    with served.client.websocket_connect("/ws/telemetry?rate_hz=50") as idle, \
            served.client.websocket_connect("/ws/telemetry?rate_hz=50") as busy:
        login(idle, VIEWER)
        login(busy, VIEWER)
        publisher.start()
        t0 = time.monotonic()
        count = 0
        while time.monotonic() - t0 < 2.0:
            busy.receive_json()
            count += 1
        stop.set()
        publisher.join()
    # the reader keeps getting frames (50 Hz here; fewer only when this machine is starved)
    # while the other client has not read a single one
    assert count >= 30, count

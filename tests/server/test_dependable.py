"""Issue 12, the server's rows: the e-stop path cannot be starved, auth details, the 3D view ours alone.

Each test reproduces a failure found by the outside attack and then holds: bodies are
not read before authentication, heads are bounded in size and time (on a real uvicorn
with the console's protocol), the e-stop latches whatever its body or path, the
websocket e-stop survives any frame, sessions are revocable, redirects stay on the
site, sequence numbers cannot lock a lease out, and a take-over is announced.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import uvicorn
from server_testkit import OPERATOR, VIEWER, FakeRuntime, Served, make_served

from core.config import ScooterdeckConfig
from core.messages import SupervisorState
from server.guard import guarded_h11
from server.settings import COOKIE_NAME

S = SupervisorState
DEEP = "[" * 2000


# --------------------------------------------------------------------------- the ASGI app alone


def _scope(method: str, path: str, headers: list[tuple[bytes, bytes]]) -> dict[str, Any]:
    return {
        "type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": method,
        "scheme": "http", "path": path, "raw_path": path.encode(), "query_string": b"",
        "root_path": "", "headers": [(b"host", b"127.0.0.1:8000"), *headers],
        "client": ("127.0.0.1", 5555), "server": ("127.0.0.1", 8000), "state": {},
    }


async def _call(app: Any, scope: dict[str, Any], receive: Any) -> list[dict[str, Any]]:
    sent: list[dict[str, Any]] = []

    async def send(message: dict[str, Any]) -> None:
        sent.append(message)

    await app(scope, receive, send)
    return sent


def test_an_unauthenticated_body_is_never_read(served: Served) -> None:
    """/api/drive used to parse a 4 MB body on the event loop before it checked the token."""
    reads = 0

    async def receive() -> dict[str, Any]:
        nonlocal reads
        reads += 1
        return {"type": "http.request", "body": b"[" + b"1," * 100 + b"1]", "more_body": False}

    app = served.client.app
    for headers in ([], [(b"authorization", b"Bearer wrong-token-0123456789")]):
        scope = _scope("POST", "/api/drive", [(b"content-type", b"application/json"),
                                             (b"content-length", str(4 * 1024 * 1024).encode()), *headers])
        sent = asyncio.run(_call(app, scope, receive))
        start = sent[0]
        assert start["status"] == 401
        assert (b"connection", b"close") in start["headers"]  # the rest of the upload is not read either
    assert reads == 0
    assert served.runtime.drives == []


def test_anonymous_requests_get_a_small_body_limit(served: Served) -> None:
    r = served.client.post("/api/auth/logout", content=b"x" * 10_000)
    assert r.status_code == 413 and "without a token" in r.json()["detail"]
    # with a token the normal limit applies
    assert served.client.post("/api/auth/logout", content=b"x" * 10_000, headers=served.op()).status_code == 200


# --------------------------------------------------------------------------- e-stop


def test_a_deeply_nested_estop_body_latches_and_answers_200(served: Served) -> None:
    r = served.client.post("/api/estop", content=DEEP, headers={"content-type": "application/json"})
    assert r.status_code == 200, r.text
    assert r.json()["state"] == "ESTOP" and r.json()["note"]
    assert served.runtime.state == S.ESTOP


def test_the_trailing_slash_estop_stops_too(served: Served) -> None:
    r = served.client.post("/api/estop/", json={"reason": "slash"}, follow_redirects=False)
    assert r.status_code == 200 and r.json()["state"] == "ESTOP"
    assert served.runtime.estops[-1][0] == "slash"


def test_the_estop_latches_before_its_body_arrives(served: Served) -> None:
    """A client that sends the head and never the body still stops the vehicle at once."""
    runtime: FakeRuntime = served.runtime
    latched_while_waiting: list[bool] = []
    body_wanted = asyncio.Event()

    async def receive() -> dict[str, Any]:
        latched_while_waiting.append(runtime.state == S.ESTOP)
        body_wanted.set()
        await asyncio.sleep(5)  # the body never comes (the route gives up after a second)
        return {"type": "http.disconnect"}

    scope = _scope("POST", "/api/estop", [(b"content-type", b"application/json"), (b"content-length", b"20")])
    t0 = time.monotonic()
    sent = asyncio.run(_call(served.client.app, scope, receive))
    assert latched_while_waiting and all(latched_while_waiting)
    assert sent[0]["status"] == 200
    assert json.loads(sent[1]["body"])["state"] == "ESTOP"
    assert time.monotonic() - t0 < 4.0  # bounded: it did not wait for the body to come


def test_the_estop_reason_from_the_body_is_kept(served: Served) -> None:
    served.client.post("/api/estop", json={"reason": "pedestrian"})
    assert [r for r, _ in served.runtime.estops] == ["remote e-stop", "pedestrian"]


def test_the_websocket_estop_survives_any_frame(served: Served) -> None:
    with served.client.websocket_connect("/ws/control") as ws:
        ws.send_json({"type": "auth", "token": VIEWER})
        assert ws.receive_json()["type"] == "hello"
        ws.send_text(DEEP)  # used to drop the connection (RecursionError)
        assert ws.receive_json()["type"] == "error"
        ws.send_text('{"type": "estop", "reason": ' + DEEP)  # unparseable, but an e-stop
        ack = ws.receive_json()
        assert ack["of"] == "estop" and ack["ok"] and ack["state"] == "ESTOP"
        assert served.runtime.state == S.ESTOP
        ws.send_text('{"type": "heartbeat", "seq": ' + "[" * 500 + "1" + "]" * 500 + "}")
        answer = ws.receive_json()  # refused, and the link is still up
        assert answer["type"] == "error" or answer.get("ok") is False, answer
        ws.send_json({"type": "estop", "reason": "still here"})
        assert ws.receive_json()["of"] == "estop"


# --------------------------------------------------------------------------- auth details


def test_logout_revokes_the_session_so_a_copied_cookie_stops_working(served: Served) -> None:
    sid = served.login()
    assert served.client.get("/api/auth/whoami").status_code == 200
    assert served.client.post("/api/auth/logout").status_code == 200
    served.client.cookies.set(COOKIE_NAME, sid)  # the copy
    assert served.client.get("/api/auth/whoami").status_code == 401
    with served.client.websocket_connect("/ws/telemetry") as ws:
        ws.send_json({"type": "auth", "token": "not-it"})
        assert ws.receive_json()["type"] == "error"


@pytest.mark.parametrize("path", ["//other.host/", "///other.host/x", "/\\other.host/", "/%2F%2Fother.host/"])
def test_the_login_redirect_never_leaves_the_site(served: Served, path: str) -> None:
    r = served.client.get(f"http://127.0.0.1:8000{path}?token={OPERATOR}", follow_redirects=False)
    assert r.status_code == 303
    location = r.headers["location"]
    assert location.startswith("/") and not location.startswith(("//", "/\\")), location


def test_a_huge_sequence_number_does_not_lock_the_lease_out(served: Served) -> None:
    lease = served.acquire()
    served.runtime.state = S.RUNNING
    r = served.client.post("/api/drive", json={"lease": lease, "seq": 2**53, "t_s": 1.0}, headers=served.op())
    assert r.status_code == 422 and "seq" in r.text
    jump = served.client.post("/api/drive", json={"lease": lease, "seq": 2**30, "t_s": 1.0}, headers=served.op())
    assert jump.status_code == 422 and "jumps" in jump.json()["detail"]
    served.client.post("/api/drive", json={"lease": lease, "seq": 1, "t_s": 1.0}, headers=served.op())
    far = served.client.post("/api/drive", json={"lease": lease, "seq": 3, "t_s": 1e9}, headers=served.op())
    assert far.status_code == 422 and "t_s" in far.json()["detail"]
    ok = served.client.post("/api/drive", json={"lease": lease, "seq": 2, "t_s": 1.1}, headers=served.op())
    assert ok.status_code == 200 and ok.json()["accepted"], ok.text


def test_a_take_over_during_a_run_is_announced_to_both(served: Served) -> None:
    with served.client.websocket_connect("/ws/control") as first:
        first.send_json({"type": "auth", "token": OPERATOR})
        first.receive_json()
        first.send_json({"type": "acquire", "client_name": "alice"})
        assert first.receive_json()["ok"]
        served.runtime.state = S.RUNNING
        r = served.client.post("/api/control/acquire", json={"client_name": "bob", "take_over": True},
                               headers=served.op())
        assert r.status_code == 200
        assert r.json()["took_over_from"] == "alice" and r.json()["took_over_running"] is True
        lost = first.receive_json()
        assert lost["type"] == "control_lost" and lost["holder"] == "bob" and "during a run" in lost["reason"]


# --------------------------------------------------------------------------- real uvicorn: heads


@contextlib.contextmanager
def live_server(tmp_path: Path, config: ScooterdeckConfig, head_timeout_s: float) -> Iterator[int]:
    client, _, _, settings = make_served(tmp_path, config)
    server = uvicorn.Server(uvicorn.Config(
        client.app, host="127.0.0.1", port=0, log_level="warning", lifespan="off",
        http=guarded_h11(head_timeout_s), h11_max_incomplete_event_size=settings.max_header_bytes,
    ))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 10
    while not server.started:
        assert time.monotonic() < deadline and thread.is_alive()
        time.sleep(0.01)
    port = server.servers[0].sockets[0].getsockname()[1]
    try:
        yield port
    finally:
        server.should_exit = True
        thread.join(10)


def _closed_by_server(sock: socket.socket, within_s: float) -> bool:
    sock.settimeout(within_s)
    try:
        while True:
            data = sock.recv(65536)
            if not data:
                return True
    except TimeoutError:
        return False
    except ConnectionResetError:
        return True


def test_partial_heads_and_idle_sockets_are_closed(tmp_path: Path, escooter: ScooterdeckConfig) -> None:
    with live_server(tmp_path, escooter, head_timeout_s=0.5) as port:
        idle = [socket.create_connection(("127.0.0.1", port)) for _ in range(50)]
        partial = [socket.create_connection(("127.0.0.1", port)) for _ in range(50)]
        for s in partial:
            s.sendall(b"GET /api/health HTTP/1.1\r\nHost: x\r\nX-Slow: ")
        try:
            assert all(_closed_by_server(s, 5.0) for s in idle + partial)
            # a whole request still works, and its keep-alive connection gets a head timer too
            with socket.create_connection(("127.0.0.1", port)) as s:
                s.sendall(b"GET /api/health HTTP/1.1\r\nHost: x\r\n\r\n")
                assert s.recv(65536).startswith(b"HTTP/1.1 200")
                s.sendall(b"GET /api/health HTTP/1.1\r\nHost: x\r\n")  # then stalls
                assert _closed_by_server(s, 5.0)
        finally:
            for s in idle + partial:
                s.close()


def test_a_16_mb_head_is_refused(tmp_path: Path, escooter: ScooterdeckConfig) -> None:
    with live_server(tmp_path, escooter, head_timeout_s=10.0) as port, \
            socket.create_connection(("127.0.0.1", port)) as s:
        s.sendall(b"GET /api/health HTTP/1.1\r\nHost: x\r\nX-Big: ")
        sent = 0
        answer = b""
        with contextlib.suppress(OSError):
            while sent < 16 * 1024 * 1024:
                s.sendall(b"a" * 65536)
                sent += 65536
        s.settimeout(5)
        with contextlib.suppress(OSError):
            answer = s.recv(65536)
        assert sent < 16 * 1024 * 1024 or answer.startswith(b"HTTP/1.1 400")
        assert not answer.startswith(b"HTTP/1.1 200")


# --------------------------------------------------------------------------- the 3D view: ours alone


@pytest.fixture
def scene(escooter: ScooterdeckConfig) -> Iterator[Any]:
    from core.runtime.bus import TopicBus
    from server.viser_scene import ViserScene

    sc = ViserScene(TopicBus(), lambda: escooter, port=0)
    try:
        yield sc
    finally:
        sc.close()


def _viser_connect(port: int, headers: dict[str, str] | None) -> tuple[int | None, int]:
    """(close code or None, frames received within a second) of a direct client of viser's port."""
    import viser
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    frames = 0
    with connect(f"ws://127.0.0.1:{port}/", subprotocols=[f"viser-v{viser.__version__}"],  # type: ignore[list-item]
                 additional_headers=headers, open_timeout=5) as ws:
        deadline = time.monotonic() + 1.0
        try:
            while time.monotonic() < deadline:
                with contextlib.suppress(TimeoutError):
                    ws.recv(timeout=0.2)
                    frames += 1
        except ConnectionClosed as exc:
            return (exc.rcvd.code if exc.rcvd else -1), frames
    return None, frames


def test_viser_own_port_needs_the_relay_secret(scene: Any) -> None:
    from server.viser_scene import RELAY_SECRET_HEADER

    code, frames = _viser_connect(scene.port, None)
    assert code == 4401 and frames == 0 and scene.refused_clients >= 1
    code, frames = _viser_connect(scene.port, {RELAY_SECRET_HEADER: scene.relay_secret})
    assert code is None and frames > 0


def test_no_share_tunnel_and_no_share_button(scene: Any) -> None:
    import msgspec
    import viser._messages as vm

    from server.web import relayed_upstream

    handlers = scene.server._websock_server._incoming_handlers
    assert vm.ShareUrlRequest not in handlers and vm.ShareUrlDisconnect not in handlers
    themes = [m for m in scene.server._websock_server._broadcast_buffer.message_from_id.values()
              if isinstance(m, vm.ThemeConfigurationMessage)]
    assert themes and all(not t.show_share_button for t in themes)
    assert not relayed_upstream(msgspec.msgpack.encode({"type": "ShareUrlRequest"}))
    assert not relayed_upstream(msgspec.msgpack.encode({"type": "ShareUrlDisconnect"}))
    assert not relayed_upstream(b"\xc1 not msgpack")
    assert relayed_upstream(msgspec.msgpack.encode({"type": "ViewerCameraMessage", "wxyz": [1, 0, 0, 0]}))


def test_the_authenticated_relay_still_reaches_the_scene(tmp_path: Path, escooter: ScooterdeckConfig) -> None:
    import viser

    client, _, _, _ = make_served(tmp_path, escooter, start_scene=True)
    with client:
        served = Served(client, None, None, None)  # type: ignore[arg-type]
        served.login(VIEWER)
        with client.websocket_connect("/viser/ws", subprotocols=[f"viser-v{viser.__version__}"]) as ws:
            assert len(ws.receive_bytes()) > 0  # the scene, through the relay's secret
        assert client.app.state.web.scene.refused_clients == 0  # type: ignore[attr-defined]


def test_the_dedicated_estop_listener_stops_and_serves_nothing_else(served: Served) -> None:
    import httpx

    from server.estop_listener import EstopListener

    listener = EstopListener(served.client.app, served.settings, "127.0.0.1", 0)  # type: ignore[arg-type]
    port = listener.start()
    try:
        base = f"http://127.0.0.1:{port}"
        assert httpx.get(f"{base}/api/status", headers=served.op(), timeout=5).status_code == 404
        r = httpx.post(f"{base}/api/estop", content=DEEP, timeout=5)
        assert r.status_code == 200 and r.json()["state"] == "ESTOP"
        assert served.runtime.state == S.ESTOP
    finally:
        listener.stop()

"""Control ownership: one holder, take-over told to the previous holder, heartbeats and the watchdog,
drive commands in order and fresh, nothing from before a reconnect executed after it."""

from __future__ import annotations

import threading
import time
from pathlib import Path

from server_testkit import OPERATOR, FakeRuntime, Served

from core.config import ScooterdeckConfig
from core.messages import OperatorCommand, SupervisorState
from server.control import LINK_LOST_REASON, ControlError, ControlManager


class Clock:
    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


def manager(tmp_path: Path, config: ScooterdeckConfig) -> tuple[ControlManager, FakeRuntime, Clock]:
    runtime = FakeRuntime(config, tmp_path / "runs")
    clock = Clock()
    return ControlManager(runtime, drive_max_age_s=0.25, clock=clock), runtime, clock


def cmd() -> OperatorCommand:
    return OperatorCommand(t_s=0.0, speed_m_s=1.0)


# --------------------------------------------------------------------------- ownership


def test_second_operator_gets_conflict_unless_taking_over(tmp_path: Path, escooter: ScooterdeckConfig) -> None:
    control, runtime, _ = manager(tmp_path, escooter)
    first = control.acquire("alice")
    try:
        control.acquire("bob")
        raise AssertionError("expected a conflict")
    except ControlError as exc:
        assert exc.status == 409 and "alice" in exc.reason
    assert runtime.operator == "alice"
    told: list[dict[str, object]] = []
    conn = control.connect(told.append)
    control.attach(first.lease_id, conn)
    second = control.acquire("bob", take_over=True)
    assert runtime.operator == "bob"
    assert told == [{"type": "control_lost", "holder": "bob", "reason": "control was taken over by 'bob'"}]
    # alice's lease is dead, and says why
    try:
        control.heartbeat(first.lease_id)
        raise AssertionError("expected a refusal")
    except ControlError as exc:
        assert "taken over by 'bob'" in exc.reason
    assert control.holds(second.lease_id) and not control.holds(first.lease_id)


def test_release_while_running_stops_the_run_first(tmp_path: Path, escooter: ScooterdeckConfig) -> None:
    control, runtime, _ = manager(tmp_path, escooter)
    lease = control.acquire("alice")
    runtime.start_run()
    control.release(lease.lease_id)
    assert runtime.state == SupervisorState.READY and runtime.reason == "operator released control"
    assert runtime.operator is None


def test_race_for_control_has_exactly_one_winner(served: Served) -> None:
    results: list[int] = []
    barrier = threading.Barrier(8)

    def grab(i: int) -> None:
        barrier.wait()
        r = served.client.post("/api/control/acquire", json={"client_name": f"op{i}"}, headers=served.op())
        results.append(r.status_code)

    threads = [threading.Thread(target=grab, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(results) == [200] + [409] * 7
    holder = served.client.get("/api/control", headers=served.op()).json()["holder"]
    assert holder == served.runtime.operator and holder.startswith("op")


def test_take_over_tells_the_previous_holder_over_its_websocket(served: Served) -> None:
    with served.client.websocket_connect("/ws/control") as ws:
        ws.send_json({"type": "auth", "token": OPERATOR})
        assert ws.receive_json()["type"] == "hello"
        ws.send_json({"type": "acquire", "id": 1, "client_name": "panel"})
        ack = ws.receive_json()
        assert ack["ok"] and ack["holder"] == "panel" and ack["id"] == 1
        r = served.client.post("/api/control/acquire", json={"client_name": "script"}, headers=served.op())
        assert r.status_code == 409
        r = served.client.post("/api/control/acquire", json={"client_name": "script", "take_over": True},
                               headers=served.op())
        assert r.status_code == 200
        notice = ws.receive_json()
        assert notice == {"type": "control_lost", "holder": "script", "reason": "control was taken over by 'script'"}
        ws.send_json({"type": "heartbeat", "seq": 5})
        refused = ws.receive_json()
        assert refused["ok"] is False and refused["status"] == 409 and refused["seq"] == 5


# --------------------------------------------------------------------------- drive commands


def test_drive_out_of_order_and_stale_are_dropped(tmp_path: Path, escooter: ScooterdeckConfig) -> None:
    control, runtime, clock = manager(tmp_path, escooter)
    lease = control.acquire("alice").lease_id
    runtime.start_run()
    # the client's clock is 900 s behind ours: offsets cancel out
    assert control.drive(lease, 1, 100.0, cmd).accepted
    clock.now += 0.05
    assert control.drive(lease, 2, 100.05, cmd).accepted
    dup = control.drive(lease, 2, 100.06, cmd)
    assert not dup.accepted and "out of order" in (dup.reason or "")
    back = control.drive(lease, 3, 100.0, cmd)
    assert not back.accepted and "before" in (back.reason or "")
    # a command that sat in a buffer for 2 s arrives: stale
    clock.now += 2.0
    late = control.drive(lease, 4, 100.1, cmd)
    assert not late.accepted and "stale" in (late.reason or "")
    # and a fresh one after it is taken
    assert control.drive(lease, 5, 102.1, cmd).accepted
    assert len(runtime.drives) == 3
    assert control.snapshot().dropped_drive_commands == 3


def test_nothing_from_before_a_reconnect_runs_after_it(tmp_path: Path, escooter: ScooterdeckConfig) -> None:
    control, runtime, _ = manager(tmp_path, escooter)
    lease = control.acquire("alice").lease_id
    runtime.start_run()
    notices: list[dict[str, object]] = []
    old = control.connect(notices.append)
    control.attach(lease, old)
    assert control.drive(lease, 1, 5.0, cmd, connection=old).accepted
    new = control.connect(lambda m: None)
    control.attach(lease, new)  # the client reconnected
    assert notices and notices[-1]["type"] == "superseded"
    # a command queued on the old connection arrives now, even with a higher seq: dropped
    try:
        control.drive(lease, 99, 5.01, cmd, connection=old)
        raise AssertionError("expected the old connection to be refused")
    except ControlError as exc:
        assert "superseded" in exc.reason
    try:
        control.heartbeat(lease, connection=old)
        raise AssertionError("expected the old connection to be refused")
    except ControlError:
        pass
    assert control.drive(lease, 2, 5.02, cmd, connection=new).accepted
    assert len(runtime.drives) == 2


def test_drive_over_rest_checks_holder_seq_and_speed(served: Served) -> None:
    lease = served.acquire()
    r = served.client.post("/api/run/start", json={"lease": lease}, headers=served.op())
    assert r.status_code == 200, r.text
    post = lambda body: served.client.post("/api/drive", json=body, headers=served.op())  # noqa: E731
    assert post({"lease": lease, "seq": 1, "t_s": 10.0, "speed_m_s": 2.0}).json()["accepted"] is True
    assert post({"lease": lease, "seq": 1, "t_s": 10.1}).json() == {
        "accepted": False, "seq": 1, "reason": "out of order: seq 1 is not above 1"}
    too_fast = post({"lease": lease, "seq": 2, "t_s": 10.2, "speed_m_s": 7.0})
    assert too_fast.status_code == 422 and too_fast.json()["detail"][0]["loc"] == ["body", "speed_m_s"]
    assert post({"lease": "not-the-lease", "seq": 3, "t_s": 10.3}).status_code == 409
    assert [c.speed_m_s for c in served.runtime.drives] == [2.0]


# --------------------------------------------------------------------------- heartbeat watchdog


def test_watchdog_trips_only_while_running(tmp_path: Path, escooter_watchdog: ScooterdeckConfig) -> None:
    control, runtime, clock = manager(tmp_path, escooter_watchdog)
    lease = control.acquire("alice").lease_id
    clock.now += 10.0
    assert control.check_link() is None  # READY: a silent holder is no danger
    control.heartbeat(lease)
    runtime.start_run()
    clock.now += 0.4
    assert control.check_link() is None
    control.heartbeat(lease)
    clock.now += 0.51
    trip = control.check_link()
    assert trip is not None and trip.heartbeat_age_s > 0.5
    assert runtime.state == SupervisorState.ESTOP and runtime.reason == LINK_LOST_REASON
    assert control.check_link() is None  # latched once, not again and again


def test_watchdog_trips_while_the_event_loop_is_blocked(served_watchdog: Served) -> None:
    served = served_watchdog
    lease = served.acquire()
    served.client.post("/api/control/heartbeat", json={"lease": lease}, headers=served.op())
    assert served.client.post("/api/run/start", json={"lease": lease}, headers=served.op()).status_code == 200
    t0 = time.monotonic()
    # Block the server's asyncio event loop for 1.5 s (a stuck handler, a flood of requests).
    served.client.portal.call(time.sleep, 1.5)  # type: ignore[union-attr]
    assert served.runtime.state == SupervisorState.ESTOP
    reason, source = served.runtime.estops[-1]
    assert reason == LINK_LOST_REASON and source == "server:heartbeat-watchdog"
    trips = served.client.app.state.ctx.control.trips  # type: ignore[attr-defined]
    assert trips and trips[-1].mono - t0 < 1.0  # tripped during the block, near the 0.5 s timeout


def test_start_needs_the_holder_with_a_fresh_heartbeat(served_watchdog: Served) -> None:
    served = served_watchdog
    r = served.client.post("/api/run/start", json={"lease": "x" * 20}, headers=served.op())
    assert r.status_code == 409 and "nobody holds control" in r.json()["detail"]
    lease = served.acquire()
    time.sleep(0.6)
    r = served.client.post("/api/run/start", json={"lease": lease}, headers=served.op())
    assert r.status_code == 409 and "no heartbeat" in r.json()["detail"]
    assert served.runtime.state == SupervisorState.READY
    served.client.post("/api/control/heartbeat", json={"lease": lease}, headers=served.op())
    assert served.client.post("/api/run/start", json={"lease": lease}, headers=served.op()).status_code == 200


def test_heartbeats_over_websocket_keep_a_run_alive(served_watchdog: Served) -> None:
    served = served_watchdog
    with served.client.websocket_connect("/ws/control") as ws:
        ws.send_json({"type": "auth", "token": OPERATOR})
        ws.receive_json()
        ws.send_json({"type": "acquire", "client_name": "panel"})
        lease = ws.receive_json()["lease"]
        assert served.client.post("/api/run/start", json={"lease": lease}, headers=served.op()).status_code == 200
        for seq in range(12):  # 1.2 s, over twice the timeout
            ws.send_json({"type": "heartbeat", "seq": seq})
            ack = ws.receive_json()
            assert ack["ok"] and ack["state"] == "RUNNING"
            time.sleep(0.1)
        assert served.runtime.state == SupervisorState.RUNNING
        # then the link goes quiet
        time.sleep(0.8)
        assert served.runtime.state == SupervisorState.ESTOP
        assert served.runtime.reason == LINK_LOST_REASON

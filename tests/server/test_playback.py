"""The player's hooks on the server: its vehicle in the 3D view (PUT/GET/DELETE /api/scene/playback)
and the upload limit the browser checks before sending a file."""

from __future__ import annotations

import json
import math
import time
from collections.abc import Iterator
from typing import Any

import pytest
from server_testkit import Served

from core.messages import LeanSteerEstimate
from server.viser_scene import PLAYBACK_COLOUR, ViserScene, quat_axis, quat_mul


@pytest.fixture
def scene(served: Served) -> Iterator[ViserScene]:
    """A started 3D scene on the served app's bus (the test app starts none of its own)."""
    sc = ViserScene(served.runtime.bus, lambda: served.runtime.config, port=0)
    sc.start()
    app: Any = served.client.app
    app.state.web.scene = sc
    try:
        yield sc
    finally:
        app.state.web.scene = None
        sc.close()


def pose(t: float = 3.0, x: float = 12.0, y: float = -4.0, **kw: float) -> dict[str, Any]:
    return {"run": "run-001", "t_s": t, "x_m": x, "y_m": y, "yaw_rad": 0.5, "roll_rad": 0.1, "steer_rad": -0.2, **kw}


def wait_until(predicate: Any, timeout_s: float = 3.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return False


def test_without_a_3d_view_the_hook_says_so(served: Served) -> None:
    r = served.client.get("/api/scene/playback", headers=served.viewer())
    assert r.status_code == 200 and r.json() == {"available": False, "pose": None}
    r = served.client.put("/api/scene/playback", json={"pose": pose()}, headers=served.viewer())
    assert r.status_code == 409 and "not running" in r.json()["detail"]


def test_the_played_vehicle_stands_where_the_player_says(served: Served, scene: ViserScene) -> None:
    path = [[0.0, 0.0], [5.0, 1.0], [12.0, -4.0]]
    r = served.client.put("/api/scene/playback", json={"pose": pose(), "path": path}, headers=served.viewer())
    assert r.status_code == 200, r.text
    assert r.json()["pose"]["x_m"] == 12.0
    model = scene._playback
    assert model is not None and model.tint == PLAYBACK_COLOUR
    assert tuple(model.frame.position) == pytest.approx((12.0, -4.0, 0.0))
    expected = quat_mul(quat_axis((0.0, 0.0, 1.0), 0.5), quat_axis((1.0, 0.0, 0.0), 0.1))
    assert tuple(model.frame.wxyz) == pytest.approx(expected)
    assert model.steer_frame is not None
    assert tuple(model.steer_frame.wxyz) == pytest.approx(quat_axis((0.0, 0.0, 1.0), -0.2))
    assert scene._playback_path is not None
    # the live vehicle is not moved by the player
    assert scene._vehicle is not None and tuple(scene._vehicle.frame.position) == pytest.approx((0.0, 0.0, 0.0))
    # a later pose moves the same model; the camera follows the played vehicle
    r = served.client.put("/api/scene/playback", json={"pose": pose(t=4.0, x=13.5)}, headers=served.viewer())
    assert r.status_code == 200 and scene._playback is model
    assert float(model.frame.position[0]) == pytest.approx(13.5)
    assert scene._playback_xy() == (13.5, -4.0)
    assert served.client.get("/api/scene/playback", headers=served.viewer()).json()["pose"]["t_s"] == 4.0
    r = served.client.delete("/api/scene/playback", headers=served.viewer())
    assert r.status_code == 200 and r.json()["pose"] is None
    assert scene._playback is None and scene._playback_path is None and scene._playback_xy() is None


@pytest.mark.parametrize(
    "body",
    [
        {"pose": pose(x_m=math.nan)},
        {"pose": {k: v for k, v in pose().items() if k != "y_m"}},
        {"pose": pose(), "extra": 1},
        {"pose": pose(roll_rad=1e9)},
        {"pose": pose(), "path": [[0.0, 0.0]] * 5001},
        {"pose": pose(), "path": [[0.0]]},
    ],
    ids=["nan", "missing-field", "unknown-field", "absurd-roll", "path-too-long", "path-not-pairs"],
)
def test_bad_poses_are_refused_and_change_nothing(served: Served, scene: ViserScene, body: dict[str, Any]) -> None:
    # NaN as JSON text (the test client's own encoder refuses it)
    text = json.dumps(body, allow_nan=True)
    r = served.client.put("/api/scene/playback", content=text,
                          headers={**served.viewer(), "Content-Type": "application/json"})
    assert r.status_code == 422, r.text
    assert scene._playback is None and scene.playback_pose is None


def test_needs_a_login(served: Served, scene: ViserScene) -> None:
    assert served.client.put("/api/scene/playback", json={"pose": pose()}).status_code == 401
    assert served.client.delete("/api/scene/playback").status_code == 401
    assert scene._playback is None


def test_a_live_run_owns_the_3d_view(served: Served, scene: ViserScene) -> None:
    assert served.client.put("/api/scene/playback", json={"pose": pose()}, headers=served.viewer()).status_code == 200
    # A run starting removes the played vehicle (the scene sees RUNNING on the bus) ...
    lease = served.acquire()
    r = served.client.post("/api/run/start", json={"lease": lease}, headers=served.op())
    assert r.status_code == 200 and r.json()["state"] == "RUNNING", r.text
    served.runtime.bus.publish("/estimate", LeanSteerEstimate(t_s=1.0, x_m=0.0, y_m=0.0, yaw_rad=0.0, roll_rad=0.0,
                                               roll_rate_rad_s=0.0, steer_rad=0.0, speed_m_s=1.0,
                                               covariance_diag=(0.0,)))
    assert wait_until(lambda: scene._playback is None), "the played vehicle stayed during a live run"
    # ... and while it runs the player cannot put it back.
    r = served.client.put("/api/scene/playback", json={"pose": pose()}, headers=served.viewer())
    assert r.status_code == 409 and "run is in progress" in r.json()["detail"]
    assert scene._playback is None


def test_upload_limit_is_the_servers_body_limit(served: Served) -> None:
    r = served.client.get("/api/uploads/limit", headers=served.viewer())
    assert r.status_code == 200 and r.json() == {"max_bytes": served.settings.max_body_bytes}
    # and the server holds to it: one byte more is refused before any route reads it
    big = b"0" * (served.settings.max_body_bytes + 1)
    headers = {**served.viewer(), "Content-Type": "application/json"}
    r = served.client.put("/api/scene/playback", content=big, headers=headers)
    assert r.status_code == 413

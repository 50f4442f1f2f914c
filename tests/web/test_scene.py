"""The 3D scene without a browser: sizes from the config, poses from the bus, frames and signs."""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from core.config import ScooterdeckConfig, load_config
from core.messages import LeanSteerEstimate, SegwayEstimate, SimTruth
from core.runtime.bus import TopicBus
from server.reference import reference_points
from server.viser_scene import (
    LeanSteerGeometry,
    SegwayGeometry,
    ViserScene,
    body_pose,
    geometry_of,
    quat_axis,
    quat_between,
    quat_rotate,
)

CONFIGS = Path(__file__).resolve().parents[2] / "configs"


def config(name: str) -> ScooterdeckConfig:
    return load_config(CONFIGS / name)


@pytest.mark.parametrize("name", ["escooter.yaml", "bicycle-red.yaml", "benchmark-bicycle.yaml", "segway.yaml"])
def test_geometry_comes_from_the_vehicle_parameters(name: str) -> None:
    cfg = config(name)
    g = geometry_of(cfg)
    v = cfg.vehicle
    if v.kind == "segway":
        assert isinstance(g, SegwayGeometry)
        assert (g.wheel_radius_m, g.track_m, g.com_height_m) == (v.R, v.D, v.L)
    elif v.kind == "benchmark-bicycle":
        assert isinstance(g, LeanSteerGeometry)
        assert g.wheelbase_m == v.w and g.trail_m == v.c
        assert g.steer_axis_rad == pytest.approx(math.pi / 2 - v.lam)  # tilt from vertical
        assert (g.rear_radius_m, g.front_radius_m) == (v.r_R, v.r_F)
    else:
        assert isinstance(g, LeanSteerGeometry)
        assert g.wheelbase_m == pytest.approx(v.lr_m + v.lf_m)
        assert g.steer_axis_rad == pytest.approx(math.radians(v.lambda_deg))
        assert g.com_height_m == v.h_m and g.deck == (v.kind == "escooter")
    assert g.handlebar_height_m > (g.wheel_radius_m if isinstance(g, SegwayGeometry) else g.rear_radius_m)


def test_roll_leans_right_and_yaw_turns_left() -> None:
    # core.messages: roll positive leaning RIGHT (body z towards -y), yaw counter-clockwise.
    _, q = body_pose(0.0, 0.0, 0.0, roll_rad=0.3)
    up = quat_rotate(q, (0.0, 0.0, 1.0))
    assert up[1] < 0 and up[2] == pytest.approx(math.cos(0.3))
    _, q = body_pose(0.0, 0.0, math.pi / 2)
    forward = quat_rotate(q, (1.0, 0.0, 0.0))
    assert forward == pytest.approx((0.0, 1.0, 0.0), abs=1e-12)  # east -> north


def test_quat_between_takes_one_direction_onto_another() -> None:
    for a, b in [((1.0, 0, 0), (0, 0, 1.0)), ((1.0, 0, 0), (-1.0, 0, 0)), ((0, 1.0, 0), (0.6, 0, 0.8))]:
        assert quat_rotate(quat_between(a, b), a) == pytest.approx(b, abs=1e-9)
    assert quat_axis((0.0, 0.0, 1.0), 0.0) == (1.0, 0.0, 0.0, 0.0)


def test_reference_paths_start_at_the_origin_heading_east() -> None:
    circle = np.asarray(reference_points(config("escooter.yaml")))
    assert circle[0] == pytest.approx([0.0, 0.0], abs=1e-9)
    assert circle[1][0] > 0 and abs(circle[1][1]) < circle[1][0]  # leaving eastwards
    assert np.hypot(circle[:, 0], circle[:, 1] - 5.0) == pytest.approx(np.full(len(circle), 5.0))
    line = reference_points(config("segway.yaml"))
    assert [list(p) for p in line] == [[0.0, 0.0], [50.0, 0.0]]


def test_scene_draws_the_served_reference() -> None:
    cfg = config("bicycle-red.yaml")  # the ascending sine
    scene = ViserScene(TopicBus(), lambda: cfg, port=0)
    try:
        segments = np.asarray(scene._reference_handle.points)
        served = np.asarray(reference_points(cfg))
        assert segments[:, 0, :2] == pytest.approx(served[:-1])
        assert segments[-1, 1, :2] == pytest.approx(served[-1])
    finally:
        scene.close()


@pytest.fixture
def scene_and_bus() -> Iterator[tuple[ViserScene, TopicBus]]:
    bus = TopicBus()
    cfg = config("escooter.yaml")
    scene = ViserScene(bus, lambda: cfg, port=0)
    scene.start()
    try:
        yield scene, bus
    finally:
        scene.close()


def estimate(t: float, x: float, **kw: float) -> LeanSteerEstimate:
    values = {"y_m": 0.0, "yaw_rad": 0.0, "roll_rad": 0.0, "roll_rate_rad_s": 0.0, "steer_rad": 0.0,
              "speed_m_s": 2.0, **kw}
    return LeanSteerEstimate(t_s=t, x_m=x, covariance_diag=(0.0,), **values)


def wait_until(predicate: object, timeout_s: float = 3.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():  # type: ignore[operator]
            return True
        time.sleep(0.02)
    return False


def test_scene_follows_the_bus_and_keeps_the_last_good_pose(scene_and_bus: tuple[ViserScene, TopicBus]) -> None:
    scene, bus = scene_and_bus
    assert scene.port > 0
    vehicle = scene._vehicle
    assert vehicle is not None
    for i in range(20):
        bus.publish("/estimate", estimate(0.05 * i, 0.1 * i, steer_rad=0.2, roll_rad=0.1))
        bus.publish("/sim/truth", SimTruth(t_s=0.05 * i, x_m=0.1 * i, y_m=0.3, yaw_rad=0.0))
        time.sleep(0.04)
    assert wait_until(lambda: abs(float(vehicle.frame.position[0]) - 1.9) < 1e-6), vehicle.frame.position
    assert scene._ghost is not None and scene._ghost.frame.visible
    assert float(scene._ghost.frame.position[1]) == pytest.approx(0.3)
    assert vehicle.steer_frame is not None
    assert tuple(vehicle.steer_frame.wxyz) == pytest.approx(quat_axis((0.0, 0.0, 1.0), 0.2))
    # the wheels turned by the distance covered (speed 2 m/s), not stood still
    assert vehicle.wheel_angle_rad[0] != 0.0
    assert len(scene._trail) >= 10
    # A diverged estimate leaves the model where it was.
    updates = scene.updates
    bus.publish("/estimate", estimate(2.0, float("nan")))
    assert wait_until(lambda: scene.updates > updates)
    assert float(vehicle.frame.position[0]) == pytest.approx(1.9)


def test_segway_pitches_its_body() -> None:
    bus = TopicBus()
    cfg = config("segway.yaml")
    scene = ViserScene(bus, lambda: cfg, port=0)
    try:
        bus.publish("/estimate", SegwayEstimate(
            t_s=1.0, pitch_rad=0.2, pitch_rate_rad_s=0.0, gyro_bias_rad_s=0.0, position_m=0.0,
            speed_m_s=0.0, yaw_rad=0.0, x_m=0.0, y_m=0.0, covariance_diag=(0.0,),
        ))
        scene._latest["/estimate"] = bus.latest_message("/estimate")
        scene.apply()
        body = scene._vehicle.body_frame if scene._vehicle else None
        assert body is not None
        assert tuple(body.wxyz) == pytest.approx(quat_axis((0.0, 1.0, 0.0), 0.2))
        # pitch positive leans forward: the body's top moves to +x
        assert quat_rotate(tuple(body.wxyz), (0.0, 0.0, 1.0))[0] > 0  # type: ignore[arg-type]
    finally:
        scene.close()


def test_a_fallen_vehicle_lies_on_the_ground() -> None:
    bus = TopicBus()
    cfg = config("escooter.yaml")
    scene = ViserScene(bus, lambda: cfg, port=0)
    try:
        # the estimate still reads upright; the simulator says it fell to the right
        scene._latest["/estimate"] = estimate(1.0, 2.0)
        scene._latest["/sim/truth"] = SimTruth(t_s=1.0, x_m=2.0, y_m=0.0, yaw_rad=0.0, roll_rad=1.4, fallen=True)
        scene.apply()
        vehicle = scene._vehicle
        assert vehicle is not None
        up = quat_rotate(tuple(vehicle.frame.wxyz), (0.0, 0.0, 1.0))  # type: ignore[arg-type]
        assert up[2] == pytest.approx(0.0, abs=1e-9) and up[1] < -0.99  # on its right side
        scene._latest["/sim/truth"] = SimTruth(t_s=1.1, x_m=2.0, y_m=0.0, yaw_rad=0.0, roll_rad=0.0)
        scene.apply()
        up = quat_rotate(tuple(vehicle.frame.wxyz), (0.0, 0.0, 1.0))  # type: ignore[arg-type]
        assert up[2] == pytest.approx(1.0)
    finally:
        scene.close()


class FakeCamera:
    """A browser's camera whose reports lag three updates behind what the server set."""

    LAG = 3

    def __init__(self) -> None:
        self._pos = [(-2.0, -2.0, 1.5)] * (self.LAG + 1)
        self._look = [(0.0, 0.0, 0.5)] * (self.LAG + 1)
        self.up_direction = (0.0, 0.0, 1.0)

    @property
    def position(self) -> tuple[float, ...]:
        return self._pos[-1 - self.LAG]

    @position.setter
    def position(self, v: tuple[float, ...]) -> None:
        self._pos.append(tuple(v))

    @property
    def look_at(self) -> tuple[float, ...]:
        return self._look[-1 - self.LAG]

    @look_at.setter
    def look_at(self, v: tuple[float, ...]) -> None:
        self._look.append(tuple(v))

    def latest(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        return self._pos[-1], self._look[-1]


class FakeClient:
    def __init__(self) -> None:
        self.camera = FakeCamera()

    def atomic(self) -> object:
        import contextlib

        return contextlib.nullcontext()


def test_follow_aims_at_the_vehicle_with_the_users_orbit(monkeypatch: pytest.MonkeyPatch) -> None:
    scene = ViserScene(TopicBus(), lambda: config("escooter.yaml"), port=0)
    try:
        client = FakeClient()
        monkeypatch.setattr(scene.server, "get_clients", lambda: {7: client})
        scene._placed.add(7)
        scene._followed = (0.0, 0.0)
        # at 8 m/s the camera's report lags: it is still where it was while the vehicle moved on
        for i in range(1, 30):
            scene._next_follow_s = 0.0
            scene._follow(0.8 * i, 0.0)
        position, look_at = client.camera.latest()
        assert look_at == pytest.approx((0.8 * 29, 0.0, 0.5))  # on the vehicle, not behind it
        assert np.subtract(position, look_at) == pytest.approx((-2.0, -2.0, 1.0))
    finally:
        scene.close()

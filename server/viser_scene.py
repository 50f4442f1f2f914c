"""The 3D view: the vehicle built from primitives sized from the config, posed from the bus.

A :class:`ViserScene` runs viser's own server (its websocket and HTTP on a loopback port,
on viser's thread) and one thread of its own that subscribes to ``/estimate``,
``/sim/truth``, ``/controller`` and ``/supervisor/state`` at no more than ``rate_hz``
(30 Hz): the bus keeps only the newest message for it, so the scene can never slow the
loop. It shows

- the vehicle from the estimate: for a lean-steer vehicle (e-scooter, bicycle, benchmark
  bicycle) the frame or deck, both wheels and the fork with its handlebar turning about
  the steer axis (tilted by ``lambda``, trail ``c``); for the segway the body pitching
  about the axle and two wheels ``D`` apart;
- in simulation a faint ghost of the same vehicle at the ground truth;
- roll (about body x at the ground), pitch, steering angle and wheel rotation (spokes);
- the driven path as a trail and the reference trajectory on the ground.

Frames as in ``core.messages``: world x east, y north, z up; body x forward, y left;
roll positive leaning right, steer positive left, yaw counter-clockwise from east.
"""

from __future__ import annotations

import contextlib
import hmac
import io
import logging
import math
import secrets
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np
import viser
import viser._messages as viser_messages
from pydantic import BaseModel, ConfigDict, Field

from core.config import (
    BenchmarkBicycleVehicle,
    LeanSteerVehicle,
    ScooterdeckConfig,
    SegwayVehicle,
)
from core.messages import (
    ControllerInternals,
    LeanSteerEstimate,
    SegwayEstimate,
    SimTruth,
    SupervisorState,
    SupervisorStatus,
)
from core.runtime.bus import Subscription, TopicBus
from server.reference import FramePose, RunFrameTracker, served_reference

log = logging.getLogger(__name__)

Quat = tuple[float, float, float, float]
Vec = tuple[float, float, float]

#: The handshake header that carries the relay's per-start secret to viser's own port.
RELAY_SECRET_HEADER = "X-Scooterdeck-Relay"
TOPICS = ("/estimate", "/sim/truth", "/controller", "/supervisor/state")
TRAIL_MAX_POINTS = 4000
TRAIL_MIN_STEP_M = 0.05
TRAIL_PERIOD_S = 0.5
LABEL_PERIOD_S = 0.5
FOLLOW_PERIOD_S = 0.1
AIM_STEP_M = 0.25

FRAME_COLOUR = (30, 60, 160)
TYRE_COLOUR = (25, 25, 25)
SPOKE_COLOUR = (240, 200, 0)
FORK_COLOUR = (90, 90, 90)
COM_COLOUR = (230, 120, 0)
GHOST_COLOUR = (120, 120, 120)
GHOST_OPACITY = 0.25
PLAYBACK_COLOUR = (200, 90, 0)
PLAYBACK_PATH_COLOUR = (230, 140, 40)


class PlaybackPose(BaseModel):
    """Where the player puts its vehicle in the 3D view: a recorded estimate at the scrub time.

    Run frame (m, rad) as the estimate: x east, y north, yaw from east; roll positive
    leaning right, steer positive left, segway pitch positive forward.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    run: str = Field(min_length=1, max_length=200, description="The run being played (shown as the label)")
    t_s: float = Field(allow_inf_nan=False, description="Time into the run (s)")
    x_m: float = Field(allow_inf_nan=False, ge=-1e6, le=1e6)
    y_m: float = Field(allow_inf_nan=False, ge=-1e6, le=1e6)
    yaw_rad: float = Field(allow_inf_nan=False, ge=-1e3, le=1e3)
    roll_rad: float = Field(0.0, allow_inf_nan=False, ge=-10, le=10)
    pitch_rad: float = Field(0.0, allow_inf_nan=False, ge=-10, le=10)
    steer_rad: float = Field(0.0, allow_inf_nan=False, ge=-10, le=10)


# --------------------------------------------------------------------------- rotations (wxyz)


def quat_axis(axis: Vec, angle_rad: float) -> Quat:
    """Rotation by ``angle_rad`` about the unit vector ``axis``, as w, x, y, z."""
    s = math.sin(angle_rad / 2)
    return (math.cos(angle_rad / 2), axis[0] * s, axis[1] * s, axis[2] * s)


def quat_mul(a: Quat, b: Quat) -> Quat:
    """The rotation ``a`` after ``b`` (Hamilton product a * b)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def quat_rotate(q: Quat, v: Vec) -> Vec:
    """``v`` rotated by ``q``."""
    w, x, y, z = q
    p = quat_mul(quat_mul(q, (0.0, *v)), (w, -x, -y, -z))
    return (p[1], p[2], p[3])


def quat_between(a: Vec, b: Vec) -> Quat:
    """The shortest rotation taking unit vector ``a`` onto unit vector ``b``."""
    dot = a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
    cross = (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])
    if dot < -0.999999:  # opposite: any perpendicular axis
        axis = (0.0, 0.0, 1.0) if abs(a[2]) < 0.9 else (1.0, 0.0, 0.0)
        return quat_axis(axis, math.pi)
    w = 1.0 + dot
    n = math.sqrt(w * w + cross[0] ** 2 + cross[1] ** 2 + cross[2] ** 2)
    return (w / n, cross[0] / n, cross[1] / n, cross[2] / n)


X_AXIS: Vec = (1.0, 0.0, 0.0)
Y_AXIS: Vec = (0.0, 1.0, 0.0)
Z_AXIS: Vec = (0.0, 0.0, 1.0)
#: viser's cylinders stand along their local z; a wheel's axle is body y.
WHEEL_ON_AXLE: Quat = quat_axis(X_AXIS, math.pi / 2)


def body_pose(x_m: float, y_m: float, yaw_rad: float, roll_rad: float = 0.0) -> tuple[Vec, Quat]:
    """World pose of the body frame at the ground: yaw about world z, then roll about body x."""
    q = quat_mul(quat_axis(Z_AXIS, yaw_rad), quat_axis(X_AXIS, roll_rad))
    return (x_m, y_m, 0.0), q


# --------------------------------------------------------------------------- geometry from the config


@dataclass(frozen=True)
class LeanSteerGeometry:
    """Sizes of a lean-steer vehicle (m, rad): wheelbase, trail, steer axis, wheels, CoM."""

    wheelbase_m: float
    trail_m: float
    steer_axis_rad: float  # from the horizontal
    rear_radius_m: float
    front_radius_m: float
    com_x_m: float
    com_height_m: float
    handlebar_height_m: float
    deck: bool  # e-scooter deck (True) or bicycle frame (False)


@dataclass(frozen=True)
class SegwayGeometry:
    """Sizes of the two-wheeled scooter (m): wheel radius, track, axle to CoM."""

    wheel_radius_m: float
    track_m: float
    com_height_m: float
    handlebar_height_m: float


Geometry = LeanSteerGeometry | SegwayGeometry


def geometry_of(config: ScooterdeckConfig) -> Geometry:
    """The primitives' sizes from the vehicle's parameters."""
    v = config.vehicle
    if isinstance(v, SegwayVehicle):
        return SegwayGeometry(
            wheel_radius_m=v.R,
            track_m=v.D,
            com_height_m=v.L,
            handlebar_height_m=max(v.R + 0.9, v.R + 1.4 * v.L),
        )
    if isinstance(v, BenchmarkBicycleVehicle):
        # The benchmark's lambda is the steer axis tilt from the vertical; its z points down.
        com_h = -v.z_B if v.z_B < 0 else v.r_R + 0.5
        return LeanSteerGeometry(
            wheelbase_m=v.w,
            trail_m=v.c,
            steer_axis_rad=math.pi / 2 - v.lam,
            rear_radius_m=v.r_R,
            front_radius_m=v.r_F,
            com_x_m=v.x_B,
            com_height_m=com_h,
            handlebar_height_m=max(com_h + 0.1, -v.z_H + 0.3 if v.z_H < 0 else com_h + 0.2),
            deck=False,
        )
    assert isinstance(v, LeanSteerVehicle)
    parts_top = max((p.z_m for p in v.com_parts or ()), default=0.0)
    if v.kind == "escooter":
        bar = parts_top if parts_top > 0.5 else max(1.0, 4 * v.h_m)
    else:
        bar = max(parts_top, v.h_m + 0.45, 2 * v.r_wheel_m + 0.3)
    return LeanSteerGeometry(
        wheelbase_m=v.lr_m + v.lf_m,
        trail_m=v.c_m,
        steer_axis_rad=math.radians(v.lambda_deg),
        rear_radius_m=v.r_wheel_m,
        front_radius_m=v.r_wheel_m,
        com_x_m=v.lr_m,
        com_height_m=v.h_m,
        handlebar_height_m=bar,
        deck=v.kind == "escooter",
    )


def polyline_segments(points_xy: np.ndarray, z_m: float) -> np.ndarray:
    """Consecutive points as line segments, shape (N-1, 2, 3), at height ``z_m``."""
    if len(points_xy) < 2:
        return np.zeros((0, 2, 3))
    p = np.column_stack([points_xy, np.full(len(points_xy), z_m)])
    return np.stack([p[:-1], p[1:]], axis=1)


# --------------------------------------------------------------------------- one vehicle in the scene


class VehicleModel:
    """One vehicle made of viser primitives under ``root``: pose, steer and wheel spin."""

    def __init__(
        self,
        scene: Any,
        root: str,
        geometry: Geometry,
        *,
        ghost: bool = False,
        tint: tuple[int, int, int] | None = None,
    ) -> None:
        self.scene = scene
        self.root = root
        self.geometry = geometry
        self.ghost = ghost
        #: One colour for every part (the player's vehicle), drawn solid.
        self.tint = tint
        self.wheel_angle_rad = [0.0, 0.0]
        self._handles: list[Any] = []
        self.frame = self._keep(scene.add_frame(root, show_axes=False, visible=not ghost))
        self.steer_frame: Any = None
        self.body_frame: Any = None
        self.spin: list[Any] = []
        if isinstance(geometry, SegwayGeometry):
            self._build_segway(geometry)
        else:
            self._build_lean_steer(geometry)

    # -- building --------------------------------------------------------------------
    def _keep(self, handle: Any) -> Any:
        self._handles.append(handle)
        return handle

    def _colour(self, rgb: tuple[int, int, int]) -> tuple[int, int, int]:
        if self.tint is not None:
            return self.tint
        return GHOST_COLOUR if self.ghost else rgb

    def _opacity(self) -> float | None:
        return GHOST_OPACITY if self.ghost else None

    def _box(self, name: str, dims: Vec, position: Vec, rgb: tuple[int, int, int], wxyz: Quat = (1, 0, 0, 0)) -> Any:
        return self._keep(
            self.scene.add_box(
                name,
                color=self._colour(rgb),
                dimensions=dims,
                position=position,
                wxyz=wxyz,
                opacity=self._opacity(),
                cast_shadow=not self.ghost,
            )
        )

    def _bar(self, name: str, p0: Vec, p1: Vec, thickness: float, rgb: tuple[int, int, int]) -> Any:
        """A square bar from p0 to p1 (its local x along the bar)."""
        d = (p1[0] - p0[0], p1[1] - p0[1], p1[2] - p0[2])
        length = math.sqrt(d[0] ** 2 + d[1] ** 2 + d[2] ** 2) or 1e-3
        centre = ((p0[0] + p1[0]) / 2, (p0[1] + p1[1]) / 2, (p0[2] + p1[2]) / 2)
        q = quat_between(X_AXIS, (d[0] / length, d[1] / length, d[2] / length))
        return self._box(name, (length, thickness, thickness), centre, rgb, q)

    def _wheel(self, name: str, centre: Vec, radius: float, wxyz: Quat = (1, 0, 0, 0)) -> Any:
        """A wheel about body y: a tyre and two crossed spokes on a frame that spins."""
        hub = self._keep(self.scene.add_frame(name, show_axes=False, position=centre, wxyz=wxyz))
        spin = self._keep(self.scene.add_frame(f"{name}/spin", show_axes=False))
        width = max(0.03, 0.25 * radius)
        self._keep(
            self.scene.add_cylinder(
                f"{name}/spin/tyre",
                radius=radius,
                height=width,
                color=self._colour(TYRE_COLOUR),
                wxyz=WHEEL_ON_AXLE,
                opacity=self._opacity(),
                cast_shadow=not self.ghost,
            )
        )
        spoke = (2 * radius * 0.92, width * 1.15, max(0.015, 0.12 * radius))
        self._box(f"{name}/spin/spoke_a", spoke, (0, 0, 0), SPOKE_COLOUR)
        self._box(f"{name}/spin/spoke_b", spoke, (0, 0, 0), SPOKE_COLOUR, quat_axis(Y_AXIS, math.pi / 2))
        self.spin.append(spin)
        return hub

    def _build_lean_steer(self, g: LeanSteerGeometry) -> None:
        r = self.root
        b, c, lam = g.wheelbase_m, g.trail_m, g.steer_axis_rad
        self._wheel(f"{r}/rear_wheel", (0.0, 0.0, g.rear_radius_m), g.rear_radius_m)
        # The steer axis meets the ground at x = b + c and leans back by (90 deg - lambda).
        tilt = quat_axis(Y_AXIS, -(math.pi / 2 - lam))
        axis_dir = quat_rotate(tilt, Z_AXIS)
        head = self._keep(self.scene.add_frame(f"{r}/steer", show_axes=False, position=(b + c, 0.0, 0.0), wxyz=tilt))
        del head
        self.steer_frame = self._keep(self.scene.add_frame(f"{r}/steer/turn", show_axes=False))
        untilt: Quat = (tilt[0], -tilt[1], -tilt[2], -tilt[3])
        wheel_centre = quat_rotate(untilt, (-c, 0.0, g.front_radius_m))
        bar_top = g.handlebar_height_m / math.sin(lam)
        self._wheel(f"{r}/steer/turn/front_wheel", wheel_centre, g.front_radius_m, untilt)
        axis_at_wheel = (0.0, 0.0, wheel_centre[2])
        self._bar(f"{r}/steer/turn/fork", wheel_centre, axis_at_wheel, 0.03, FORK_COLOUR)
        self._bar(f"{r}/steer/turn/column", axis_at_wheel, (0.0, 0.0, bar_top), 0.04, FORK_COLOUR)
        grip = max(0.45, 0.5 * g.wheelbase_m)
        self._box(f"{r}/steer/turn/handlebar", (0.04, grip, 0.04), (0.0, 0.0, bar_top), FORK_COLOUR, untilt)

        def on_axis(height: float) -> Vec:
            s = height / math.sin(lam)
            return (b + c + s * axis_dir[0], 0.0, s * axis_dir[2])

        if g.deck:
            z = g.rear_radius_m + 0.02
            self._box(f"{r}/deck", (0.7 * b, 0.16, 0.05), (0.45 * b, 0.0, z), FRAME_COLOUR)
            self._bar(f"{r}/neck", (0.8 * b, 0.0, z), on_axis(g.front_radius_m + 0.12), 0.06, FRAME_COLOUR)
        else:
            seat = (g.com_x_m * 0.8, 0.0, g.com_height_m + 0.15)
            bottom = (g.com_x_m, 0.0, g.rear_radius_m)
            head_low = on_axis(g.front_radius_m + 0.25)
            head_high = on_axis(min(g.handlebar_height_m - 0.1, g.front_radius_m + 0.5))
            for name, p0, p1 in (
                ("chainstay", (0.0, 0.0, g.rear_radius_m), bottom),
                ("seatstay", (0.0, 0.0, g.rear_radius_m), seat),
                ("seattube", bottom, seat),
                ("downtube", bottom, head_low),
                ("toptube", seat, head_high),
            ):
                self._bar(f"{r}/{name}", p0, p1, 0.04, FRAME_COLOUR)
            self._box(f"{r}/saddle", (0.25, 0.12, 0.05), (seat[0], 0.0, seat[2] + 0.03), (20, 20, 20))
        self._keep(
            self.scene.add_icosphere(
                f"{r}/com",
                radius=0.05,
                color=self._colour(COM_COLOUR),
                position=(g.com_x_m, 0.0, g.com_height_m),
                opacity=self._opacity(),
            )
        )

    def _build_segway(self, g: SegwayGeometry) -> None:
        r = self.root
        half = g.track_m / 2
        self._wheel(f"{r}/left_wheel", (0.0, half, g.wheel_radius_m), g.wheel_radius_m)
        self._wheel(f"{r}/right_wheel", (0.0, -half, g.wheel_radius_m), g.wheel_radius_m)
        self.body_frame = self._keep(
            self.scene.add_frame(f"{r}/body", show_axes=False, position=(0.0, 0.0, g.wheel_radius_m))
        )
        top = g.handlebar_height_m - g.wheel_radius_m
        self._box(f"{r}/body/axle", (0.06, g.track_m, 0.06), (0.0, 0.0, 0.0), FORK_COLOUR)
        self._box(f"{r}/body/platform", (0.5, 0.8 * g.track_m, 0.08), (0.0, 0.0, 0.02), FRAME_COLOUR)
        self._bar(f"{r}/body/column", (0.0, 0.0, 0.05), (0.0, 0.0, top), 0.06, FORK_COLOUR)
        self._box(f"{r}/body/handlebar", (0.05, 0.7 * g.track_m, 0.05), (0.0, 0.0, top), FORK_COLOUR)
        self._keep(
            self.scene.add_icosphere(
                f"{r}/body/com",
                radius=0.07,
                color=self._colour(COM_COLOUR),
                position=(0.0, 0.0, g.com_height_m),
                opacity=self._opacity(),
            )
        )

    # -- posing ----------------------------------------------------------------------
    def pose(
        self,
        x_m: float,
        y_m: float,
        yaw_rad: float,
        *,
        roll_rad: float = 0.0,
        pitch_rad: float = 0.0,
        steer_rad: float = 0.0,
    ) -> None:
        position, q = body_pose(x_m, y_m, yaw_rad, roll_rad)
        self.frame.position = position
        self.frame.wxyz = q
        if self.steer_frame is not None:
            self.steer_frame.wxyz = quat_axis(Z_AXIS, steer_rad)
        if self.body_frame is not None:
            self.body_frame.wxyz = quat_axis(Y_AXIS, pitch_rad)
        if not self.frame.visible:
            self.frame.visible = True

    def roll_wheels(self, distances_m: Iterable[float]) -> None:
        """Turn each wheel by the distance its contact point travelled (m)."""
        g = self.geometry
        for i, (spin, d) in enumerate(zip(self.spin, distances_m, strict=False)):
            radius = g.wheel_radius_m if isinstance(g, SegwayGeometry) else (
                g.rear_radius_m if i == 0 else g.front_radius_m
            )
            self.wheel_angle_rad[i] = (self.wheel_angle_rad[i] + d / radius) % (2 * math.pi)
            spin.wxyz = quat_axis(Y_AXIS, self.wheel_angle_rad[i])

    def remove(self) -> None:
        for h in reversed(self._handles):
            with contextlib.suppress(Exception):
                h.remove()
        self._handles.clear()


# --------------------------------------------------------------------------- the scene


class ViserScene:
    """The 3D scene on its own viser server and update thread (<= ``rate_hz``).

    ``config_of`` returns the config in use (read again every second, so a new vehicle or
    trajectory rebuilds the scene). The viser server listens on ``host`` only: the panel
    reaches it through the console's relay (``server.web``), never directly.
    """

    def __init__(
        self,
        bus: TopicBus,
        config_of: Callable[[], ScooterdeckConfig],
        *,
        host: str = "127.0.0.1",
        port: int = 0,
        rate_hz: float = 30.0,
    ) -> None:
        self.bus = bus
        self.config_of = config_of
        self.rate_hz = min(rate_hz, 30.0)
        # viser prints its own address box whatever ``verbose`` says; the console prints the
        # relayed address instead (the direct port is loopback-only).
        with contextlib.redirect_stdout(io.StringIO()):
            self.server = viser.ViserServer(host=host, port=port, label="scooterdeck", verbose=False)
        self.port: int = int(self.server.get_port())
        #: Per-start secret: a websocket to viser's own port without it is closed at once, so
        #: only the console's authenticated relay (which sends it) reaches the scene.
        self.relay_secret = secrets.token_urlsafe(32)
        self.refused_clients = 0
        self._lock_down()
        self.updates = 0
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._sub: Subscription | None = None
        self._thread: threading.Thread | None = None
        self._latest: dict[str, BaseModel] = {}
        self._config: ScooterdeckConfig | None = None
        self._vehicle: VehicleModel | None = None
        self._ghost: VehicleModel | None = None
        self._trail: list[tuple[float, float]] = []
        self._trail_handle: Any = None
        self._trail_drawn = 0
        self._reference_handle: Any = None
        self._ground: Any = None
        self._label: Any = None
        self._last: dict[str, tuple[float, float, float, float]] = {}  # root -> t, x, y, yaw
        self._next_trail_s = 0.0
        self._next_label_s = 0.0
        self._next_config_s = 0.0
        self._next_follow_s = 0.0
        self._followed: tuple[float, float] | None = None
        self._aimed: tuple[float, float] | None = None
        self._placed: set[int] = set()
        #: The run's frame in the simulator's world: the ghost (truth) is drawn in the run's frame.
        self.run_frame = RunFrameTracker()
        self._playback: VehicleModel | None = None
        self._playback_path: Any = None
        self.playback_pose: PlaybackPose | None = None
        self.server.scene.set_up_direction("+z")
        with contextlib.suppress(Exception):
            self.server.gui.configure_theme(dark_mode=False, show_logo=False, show_share_button=False)
        self.follow = self.server.gui.add_checkbox("Follow vehicle", initial_value=True)
        self._build(config_of())

    # -- access ----------------------------------------------------------------------
    def _lock_down(self) -> None:
        """No public share tunnel, and no client on viser's port without the relay's secret.

        viser registers handlers that open a public tunnel (``ShareUrlRequest``) for any
        client; they are unregistered here (the relay also drops those messages). Each new
        connection's handshake headers are checked for the secret before viser sends it
        anything; without it the connection is closed (4401).
        """
        infra = self.server._websock_server
        for message_cls in (viser_messages.ShareUrlRequest, viser_messages.ShareUrlDisconnect):
            with contextlib.suppress(AssertionError, KeyError, ValueError):
                infra.unregister_handler(message_cls)
        expected = self.relay_secret.encode()

        async def check_secret(client: Any) -> None:
            connection = infra._live_connections.get(client.client_id)
            if connection is None:
                return  # gone already
            request = connection.request
            given = "" if request is None else request.headers.get(RELAY_SECRET_HEADER, "")
            if not hmac.compare_digest(given.encode(), expected):
                self.refused_clients += 1
                await connection.close(4401, "connect through the console's relay")

        infra.on_client_connect(check_secret)

    # -- lifecycle -------------------------------------------------------------------
    def start(self) -> None:
        """Subscribe to the bus and start the update thread."""
        if self._thread is not None:
            return
        self._stop.clear()
        self._sub = self.bus.subscribe(TOPICS, rate_hz=self.rate_hz)
        self.run_frame.attach(self.bus)
        self._thread = threading.Thread(target=self._run, name="viser-scene", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop the thread, unsubscribe and stop viser's server."""
        self._stop.set()
        self.run_frame.close()
        if self._sub is not None:
            self._sub.close()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        with contextlib.suppress(Exception):
            self.server.stop()

    @property
    def client_count(self) -> int:
        return len(self.server.get_clients())

    # -- building --------------------------------------------------------------------
    def _build(self, config: ScooterdeckConfig) -> None:
        with self._lock:
            self._config = config
            scene = self.server.scene
            for model in (self._vehicle, self._ghost):
                if model is not None:
                    model.remove()
            geometry = geometry_of(config)
            # The controller's own path, as GET /api/trajectory/reference serves it.
            ref = np.asarray(served_reference(config, None).points, dtype=float).reshape(-1, 2)
            lo = ref.min(axis=0) if len(ref) else np.zeros(2)
            hi = ref.max(axis=0) if len(ref) else np.zeros(2)
            size = float(max(hi[0] - lo[0], hi[1] - lo[1], 10.0)) + 10.0
            centre = (float(lo[0] + hi[0]) / 2, float(lo[1] + hi[1]) / 2, 0.0)
            self._ground = scene.add_grid(
                "/ground",
                width=size,
                height=size,
                plane="xy",
                cell_size=1.0,
                section_size=5.0,
                position=centre,
            )
            self._reference_handle = scene.add_line_segments(
                "/reference", polyline_segments(ref, 0.01), colors=(110, 110, 110), thickness=0.06
            )
            self._trail = []
            self._trail_drawn = 0
            self._trail_handle = scene.add_line_segments(
                "/trail", np.zeros((0, 2, 3)), colors=(0, 63, 163), thickness=0.05
            )
            self._ghost = VehicleModel(scene, "/truth", geometry, ghost=True)
            self._vehicle = VehicleModel(scene, "/vehicle", geometry)
            self._vehicle.pose(0.0, 0.0, 0.0)
            self._aim_initial_camera(0.0, 0.0)
            top = geometry.handlebar_height_m + 0.35
            self._label = scene.add_label("/vehicle/label", text=config.name, position=(0.0, 0.0, top))
            self._last.clear()
            self._drop_playback()  # built for the old vehicle; the player sends its pose again

    def _aim_initial_camera(self, x: float, y: float) -> None:
        """Where a newly connected browser's camera starts (and "Reset View" returns): behind,
        left of and above the vehicle, sized to it."""
        g = self._vehicle.geometry if self._vehicle is not None else None
        size = 1.5 if g is None else max(1.2, 1.3 * g.handlebar_height_m)
        cam = self.server.initial_camera
        cam.position = (x - 1.0 * size, y - 1.25 * size, 0.75 * size)
        cam.look_at = (x, y, 0.35 * size)
        cam.up = (0.0, 0.0, 1.0)
        self._aimed = (x, y)

    # -- updating --------------------------------------------------------------------
    def _run(self) -> None:
        period = 1.0 / self.rate_hz
        assert self._sub is not None
        while not self._stop.is_set():
            began = time.monotonic()
            envs = self._sub.wait(timeout=0.25)
            for env in envs:
                self._latest[env.topic] = env.message
            try:
                if time.monotonic() >= self._next_config_s:
                    self._next_config_s = time.monotonic() + 1.0
                    config = self.config_of()
                    if self._config is None or (
                        config.vehicle != self._config.vehicle or config.trajectory != self._config.trajectory
                    ):
                        self._build(config)
                if envs:
                    self.apply()
            except Exception:  # the scene must never take the server down
                log.exception("3D scene update failed")
            rest = period - (time.monotonic() - began)
            if rest > 0:
                self._stop.wait(rest)

    def apply(self) -> None:
        """Pose everything from the newest messages (called by the thread; public for tests)."""
        with self._lock:
            vehicle, ghost = self._vehicle, self._ghost
            if vehicle is None or ghost is None:
                return
            with self.server.atomic():
                est = self._latest.get("/estimate")
                if isinstance(est, LeanSteerEstimate | SegwayEstimate):
                    self._pose(vehicle, est)
                    self._extend_trail(est.x_m, est.y_m)
                    self._follow(*(self._playback_xy() or (est.x_m, est.y_m)))
                truth = self._latest.get("/sim/truth")
                if isinstance(truth, SimTruth):
                    _, frame = self.run_frame.snapshot()
                    truth = in_run_frame(truth, frame)
                    self._pose(ghost, truth)
                    if truth.fallen:
                        # The estimate may still read upright (or have diverged): the
                        # simulator knows the vehicle lies on the ground, so draw it so.
                        self._lay_down(vehicle, truth)
                self._update_label(est)
                status = self._latest.get("/supervisor/state")
                if isinstance(status, SupervisorStatus) and status.state == SupervisorState.RUNNING:
                    self._drop_playback()  # a live run owns the view
            self.updates += 1

    def _pose(self, model: VehicleModel, m: LeanSteerEstimate | SegwayEstimate | SimTruth) -> None:
        roll = getattr(m, "roll_rad", 0.0) if isinstance(model.geometry, LeanSteerGeometry) else 0.0
        pitch = getattr(m, "pitch_rad", 0.0) if isinstance(model.geometry, SegwayGeometry) else 0.0
        steer = getattr(m, "steer_rad", 0.0)
        if not all(math.isfinite(v) for v in (m.x_m, m.y_m, m.yaw_rad, roll, pitch, steer, m.speed_m_s)):
            return  # keep the last good pose: a diverged estimate is the plots' news, not a vanished model
        # A fallen vehicle lies on the ground; it never sinks through it.
        roll = max(-math.pi / 2, min(math.pi / 2, roll))
        pitch = max(-math.pi / 2, min(math.pi / 2, pitch))
        model.pose(m.x_m, m.y_m, m.yaw_rad, roll_rad=roll, pitch_rad=pitch, steer_rad=steer)
        last = self._last.get(model.root)
        self._last[model.root] = (m.t_s, m.x_m, m.y_m, m.yaw_rad)
        if last is None or m.t_s <= last[0]:
            return
        dt = m.t_s - last[0]
        if dt > 1.0:
            return
        distance = m.speed_m_s * dt
        g = model.geometry
        if isinstance(g, SegwayGeometry):
            dyaw = math.remainder(m.yaw_rad - last[3], 2 * math.pi)
            half = g.track_m / 2
            model.roll_wheels((distance - dyaw * half, distance + dyaw * half))
        else:
            model.roll_wheels((distance, distance))

    def _lay_down(self, model: VehicleModel, truth: SimTruth) -> None:
        """Pose ``model`` lying on its side (lean-steer) or its face (segway) where the truth is."""
        tilt = truth.roll_rad if isinstance(model.geometry, LeanSteerGeometry) else truth.pitch_rad
        side = 1.0 if tilt >= 0 else -1.0
        est = self._latest.get("/estimate")
        x, y, yaw = truth.x_m, truth.y_m, truth.yaw_rad
        if isinstance(est, LeanSteerEstimate | SegwayEstimate) and all(
            math.isfinite(v) for v in (est.x_m, est.y_m, est.yaw_rad)
        ):
            x, y, yaw = est.x_m, est.y_m, est.yaw_rad
        if isinstance(model.geometry, LeanSteerGeometry):
            model.pose(x, y, yaw, roll_rad=side * math.pi / 2, steer_rad=truth.steer_rad)
        else:
            model.pose(x, y, yaw, pitch_rad=side * math.pi / 2)

    def _follow(self, x: float, y: float) -> None:
        """Start new browsers at the vehicle; when following, keep the connected ones on it
        with whatever offset their users orbited to."""
        now = time.monotonic()
        if now < self._next_follow_s or not (math.isfinite(x) and math.isfinite(y)):
            return
        self._next_follow_s = now + FOLLOW_PERIOD_S
        if self._aimed is None or math.hypot(x - self._aimed[0], y - self._aimed[1]) > AIM_STEP_M:
            self._aim_initial_camera(x, y)
        previous = self._followed or (x, y)
        self._followed = (x, y)
        dx, dy = x - previous[0], y - previous[1]
        clients = self.server.get_clients()
        for cid in set(self._placed) - set(clients):
            self._placed.discard(cid)
        for cid, client in clients.items():
            try:
                if cid not in self._placed:
                    self._place(cid, client, x, y)
                elif self.follow.value and (dx or dy):
                    # Aim at the vehicle itself with the user's orbit offset. Adding each step
                    # to the camera's last report (which lags behind at speed) let the camera
                    # fall behind until the vehicle left the frame.
                    look = np.asarray(client.camera.look_at, dtype=float)
                    offset = np.asarray(client.camera.position, dtype=float) - look
                    target = (x, y, float(look[2]))
                    with client.atomic():
                        client.camera.position = (
                            x + float(offset[0]), y + float(offset[1]), float(look[2] + offset[2])
                        )
                        client.camera.look_at = target
            except Exception:  # a browser whose camera has not reported yet, or that just left
                log.debug("camera update for client %s skipped", cid, exc_info=True)

    def _place(self, cid: int, client: Any, x: float, y: float) -> None:
        """Put a new browser's camera on the vehicle, again until its report shows it there.

        A browser that is slow to start (software WebGL) applies its own default camera
        after ours, so one assignment is not enough.
        """
        target = self.server.initial_camera
        # The camera's report raises until the browser has sent one.
        pos, look = np.asarray(client.camera.position), np.asarray(client.camera.look_at)
        if (
            np.linalg.norm(pos - target.position) < 0.5
            and np.linalg.norm(look - target.look_at) < 0.5
        ):
            self._placed.add(cid)
            return
        with client.atomic():
            client.camera.up_direction = (0.0, 0.0, 1.0)
            # viser moves look_at with the position: position first, then what to look at.
            client.camera.position = tuple(float(v) for v in target.position)
            client.camera.look_at = tuple(float(v) for v in target.look_at)

    def _extend_trail(self, x: float, y: float) -> None:
        if not (math.isfinite(x) and math.isfinite(y)):
            return
        if not self._trail or math.hypot(x - self._trail[-1][0], y - self._trail[-1][1]) >= TRAIL_MIN_STEP_M:
            self._trail.append((x, y))
            if len(self._trail) > TRAIL_MAX_POINTS:
                del self._trail[: len(self._trail) - TRAIL_MAX_POINTS]
        now = time.monotonic()
        if now >= self._next_trail_s and len(self._trail) != self._trail_drawn and len(self._trail) >= 2:
            self._next_trail_s = now + TRAIL_PERIOD_S
            self._trail_handle.points = polyline_segments(np.asarray(self._trail), 0.02)
            self._trail_drawn = len(self._trail)

    def _update_label(self, est: BaseModel | None) -> None:
        now = time.monotonic()
        if now < self._next_label_s or self._label is None:
            return
        self._next_label_s = now + LABEL_PERIOD_S
        parts: list[str] = []
        status = self._latest.get("/supervisor/state")
        if isinstance(status, SupervisorStatus):
            parts.append(str(status.state))
        if isinstance(est, LeanSteerEstimate):
            parts.append(
                f"{round(est.speed_m_s, 1) + 0.0:.1f} m/s  roll {math.degrees(est.roll_rad):+.1f}°  "
                f"steer {math.degrees(est.steer_rad):+.1f}°"
            )
        elif isinstance(est, SegwayEstimate):
            parts.append(f"{est.speed_m_s:.1f} m/s  pitch {math.degrees(est.pitch_rad):+.1f}°")
        internals = self._latest.get("/controller")
        if isinstance(internals, ControllerInternals) and isinstance(est, LeanSteerEstimate):
            parts.append(f"lat {internals.lateral_error_m:+.2f} m")
        text = "  ·  ".join(parts)
        if text and text != self._label.text:
            self._label.text = text

    # -- the player's vehicle (web/lib/player.js through PUT /api/scene/playback) -------
    def show_playback(self, pose: PlaybackPose, path_xy: list[tuple[float, float]] | None = None) -> None:
        """Draw the player's vehicle (one colour, beside the live one) at ``pose``; the camera
        follows it while it is shown. ``path_xy`` (run frame, m) replaces the played path."""
        with self._lock:
            if self._config is None:
                return
            scene = self.server.scene
            if self._playback is None:
                self._playback = VehicleModel(scene, "/playback", geometry_of(self._config), tint=PLAYBACK_COLOUR)
            if path_xy is not None:
                if self._playback_path is not None:
                    with contextlib.suppress(Exception):
                        self._playback_path.remove()
                self._playback_path = scene.add_line_segments(
                    "/playback_path", polyline_segments(np.asarray(path_xy, dtype=float).reshape(-1, 2), 0.03),
                    colors=PLAYBACK_PATH_COLOUR, thickness=0.05,
                )
            with self.server.atomic():
                lean = isinstance(self._playback.geometry, LeanSteerGeometry)
                self._playback.pose(
                    pose.x_m, pose.y_m, pose.yaw_rad,
                    roll_rad=max(-math.pi / 2, min(math.pi / 2, pose.roll_rad)) if lean else 0.0,
                    pitch_rad=0.0 if lean else max(-math.pi / 2, min(math.pi / 2, pose.pitch_rad)),
                    steer_rad=pose.steer_rad,
                )
            self.playback_pose = pose

    def hide_playback(self) -> None:
        """Remove the player's vehicle and path; the camera follows the live vehicle again."""
        with self._lock:
            self._drop_playback()

    def _drop_playback(self) -> None:
        if self._playback is not None:
            self._playback.remove()
            self._playback = None
        if self._playback_path is not None:
            with contextlib.suppress(Exception):
                self._playback_path.remove()
            self._playback_path = None
        self.playback_pose = None

    def _playback_xy(self) -> tuple[float, float] | None:
        pose = self.playback_pose
        return None if pose is None else (pose.x_m, pose.y_m)


def in_run_frame(truth: SimTruth, frame: FramePose | None) -> SimTruth:
    """The truth in the run's frame (that of the estimate and the path); as is when unknown."""
    if frame is None:
        return truth
    dx, dy = truth.x_m - frame.x_m, truth.y_m - frame.y_m
    c, s = math.cos(frame.yaw_rad), math.sin(frame.yaw_rad)
    return truth.model_copy(update={
        "x_m": c * dx + s * dy,
        "y_m": -s * dx + c * dy,
        "yaw_rad": math.remainder(truth.yaw_rad - frame.yaw_rad, 2 * math.pi),
    })


def scene_for_runtime(runtime: Any, *, port: int = 0) -> ViserScene | None:
    """A started scene for a runtime that has a bus (``runtime.bus``), else None."""
    bus = getattr(runtime, "bus", None)
    if not isinstance(bus, TopicBus):
        log.warning("no topic bus on the runtime: the 3D view is off")
        return None
    scene = ViserScene(bus, lambda: runtime.config, port=port)
    scene.start()
    return scene

"""The served reference path: the controller's own trajectory points with the run's origin.

The panel's map and the 3D view draw what ``core.control.trajectory.make_trajectory``
returns for the configured shape; nothing outside ``core`` knows a trajectory formula.

Frames. The path is in the run's frame: the e-scooter's estimator puts its origin at the
first GNSS fix after each reset (boot and every Start), so east/north metres of the
estimate and of the path start there. The simulator's ground truth (``/sim/truth``) is in
the simulator's world frame, fixed at ``simulation.origin_*``: after a first run has moved
the vehicle the two differ by the distance it drove (the "truth trace 10-20 m off").
``RunFrameTracker`` watches the bus for those resets and gives the pose of the run's frame
in the simulator's world (``truth_frame``) so the truth can be drawn in the run's frame.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from typing import Annotated

from fastapi import APIRouter, Depends, Request
from pydantic import BaseModel, ConfigDict, Field

from core.config import ScooterdeckConfig
from core.control.trajectory import make_trajectory
from core.messages import (
    GnssFix,
    LeanSteerEstimate,
    SegwayEstimate,
    SimTruth,
    SupervisorEvent,
    SupervisorState,
)
from core.runtime.bus import Envelope, Tap, TopicBus
from server.api import _errors
from server.auth import Principal
from server.auth import viewer as viewer_dependency

#: The topics the tracker reads (a tap: every message, in order).
FRAME_TOPICS = ("/gnss", "/estimate", "/sim/truth", "/supervisor/events")
#: At most this many points are served (the polyline is thinned evenly beyond it).
MAX_POINTS = 2000


class FramePose(BaseModel):
    """Pose of the run's frame in the simulator's world frame (m, rad, yaw from east)."""

    model_config = ConfigDict(frozen=True)

    x_m: float
    y_m: float
    yaw_rad: float


class RunOrigin(BaseModel):
    """Where the run's frame starts: the first GNSS fix after the estimator's reset."""

    model_config = ConfigDict(frozen=True)

    t_s: float = Field(description="Loop time of that fix (s)")
    lat_deg: float | None
    lon_deg: float | None


class ReferencePath(BaseModel):
    """``GET /api/trajectory/reference``: the reference path in the run's frame (east, north, m)."""

    model_config = ConfigDict(frozen=True)

    kind: str
    points: list[tuple[float, float]] = Field(description="(east, north) in m, from the controller's trajectory")
    spacing_m: float
    origin: RunOrigin | None = Field(description="The run's origin; None before the first fix")
    truth_frame: FramePose | None = Field(
        description="Pose of the run's frame in /sim/truth's world frame (None on hardware or before it is known)"
    )


def thinned(points: list[tuple[float, float]], limit: int = MAX_POINTS) -> list[tuple[float, float]]:
    """At most ``limit`` points, evenly, keeping the first and the last."""
    if len(points) <= limit:
        return points
    step = (len(points) - 1) / (limit - 1)
    return [points[round(i * step)] for i in range(limit)]


def reference_points(config: ScooterdeckConfig, spacing_m: float = 0.1) -> list[tuple[float, float]]:
    """The controller's reference path points (east, north) in m, at most ``MAX_POINTS``."""
    traj = make_trajectory(config.trajectory.shape, spacing_m)
    return thinned([(float(x), float(y)) for x, y in traj.points])


@dataclass
class _Reset:
    t_s: float


class RunFrameTracker:
    """Follows the estimator's resets on the bus: the run's origin and its pose in the sim world.

    ``feed`` takes messages in publish order (a tap, or a test). A reset is the boot (no
    message seen yet) or a transition to RUNNING (``Start`` resets the pipeline). After it,
    the first GNSS fix is the e-scooter estimator's origin, where its estimate is (0, 0);
    the truth at that moment is where the run's frame sits in the simulator's world. A
    vehicle without GNSS (the segway's odometry) anchors at its first estimate instead.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._pending: _Reset | None = _Reset(t_s=-math.inf)
        self._truth: SimTruth | None = None
        self._anchor_at: float | None = None  # the origin fix's time, until a truth at or after it
        self.origin: RunOrigin | None = None
        self.truth_frame: FramePose | None = None
        self._tap: Tap | None = None
        self._truth_env: Envelope | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    def feed(self, topic: str, message: BaseModel) -> None:
        with self._lock:
            if topic == "/sim/truth" and isinstance(message, SimTruth):
                self._truth = message
                if self._anchor_at is not None and message.t_s >= self._anchor_at:
                    # the first truth at or after the origin fix (they may arrive in either order)
                    self._anchor_at = None
                    self.truth_frame = FramePose(x_m=message.x_m, y_m=message.y_m, yaw_rad=0.0)
            elif topic == "/supervisor/events" and isinstance(message, SupervisorEvent):
                if message.state == SupervisorState.RUNNING and message.previous != SupervisorState.RUNNING:
                    self._pending = _Reset(t_s=message.t_s)
            elif topic == "/gnss" and isinstance(message, GnssFix):
                if self._pending is not None and message.has_fix and message.t_s >= self._pending.t_s:
                    self._pending = None
                    self.origin = RunOrigin(t_s=message.t_s, lat_deg=message.lat_deg, lon_deg=message.lon_deg)
                    self._anchor_at = message.t_s
            elif (
                topic == "/estimate"
                and isinstance(message, SegwayEstimate)
                and self._pending is not None
                and message.t_s >= self._pending.t_s
            ):
                self._pending = None
                self.origin = RunOrigin(t_s=message.t_s, lat_deg=None, lon_deg=None)
                self.truth_frame = _anchor(self._truth, message)

    def snapshot(self) -> tuple[RunOrigin | None, FramePose | None]:
        self.drain()
        with self._lock:
            return self.origin, self.truth_frame

    # -- on a bus ----------------------------------------------------------------------
    def attach(self, bus: TopicBus, period_s: float = 0.1) -> RunFrameTracker:
        """Read ``bus`` through a tap, drained by a daemon thread every ``period_s``."""
        self._tap = bus.tap(FRAME_TOPICS, maxlen=20_000)
        self._thread = threading.Thread(target=self._run, args=(period_s,), name="run-frame", daemon=True)
        self._thread.start()
        return self

    def drain(self) -> None:
        """Feed what the tap holds, decoding only what can matter now.

        /estimate and /sim/truth come at the control rate as JSON from the loop process:
        decoding each would cost the server a share of a core, so only the newest truth is
        kept undecoded and the rest is decoded only while a reset waits for its anchor.
        """
        tap = self._tap
        if tap is None:
            return
        for env in tap.drain():
            if env.topic == "/sim/truth":
                if self._anchor_at is None and self._pending is None:
                    self._truth_env = env
                    continue
            elif env.topic in ("/estimate", "/gnss") and self._pending is None:
                continue
            if self._truth_env is not None and env.topic != "/sim/truth":
                self.feed(self._truth_env.topic, self._truth_env.message)
                self._truth_env = None
            self.feed(env.topic, env.message)

    def _run(self, period_s: float) -> None:
        while not self._stop.wait(period_s):
            self.drain()

    def close(self) -> None:
        self._stop.set()
        if self._tap is not None:
            self._tap.close()


def _anchor(truth: SimTruth | None, est: LeanSteerEstimate | SegwayEstimate) -> FramePose | None:
    """The run frame's pose in the world from one truth/estimate pair at the same instant."""
    if truth is None:
        return None
    dyaw = truth.yaw_rad - est.yaw_rad
    c, s = math.cos(dyaw), math.sin(dyaw)
    return FramePose(
        x_m=truth.x_m - (c * est.x_m - s * est.y_m),
        y_m=truth.y_m - (s * est.x_m + c * est.y_m),
        yaw_rad=math.remainder(dyaw, 2 * math.pi),
    )


def served_reference(config: ScooterdeckConfig, tracker: RunFrameTracker | None) -> ReferencePath:
    """The reference path of ``config`` with what ``tracker`` knows of the run's frame."""
    spacing = 0.1
    origin, frame = tracker.snapshot() if tracker is not None else (None, None)
    return ReferencePath(
        kind=config.trajectory.shape.kind,
        points=reference_points(config, spacing),
        spacing_m=spacing,
        origin=origin,
        truth_frame=frame,
    )


router = APIRouter(prefix="/api")
Viewer = Annotated[Principal, Depends(viewer_dependency)]


@router.get("/trajectory/reference", response_model=ReferencePath, responses=_errors(401), tags=["status"])
def trajectory_reference(request: Request, _: Viewer) -> ReferencePath:
    """The reference path the controller tracks (its own points), in the run's frame."""
    runtime = request.app.state.ctx.runtime
    tracker: RunFrameTracker | None = getattr(request.app.state, "run_frame", None)
    return served_reference(runtime.config, tracker)

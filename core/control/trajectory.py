"""Reference paths of the lean-steer vehicles and the errors the path tracker works on.

The configured ``trajectory.shape`` (S1 / Autobike's trajectory generator: "circle",
"ascending_sine", a line, or a table of X, Y points as in LabVIEW's trajectory matrix)
becomes a path in the local frame of the GNSS origin (X east, Y north, metres). Every path
starts at the origin, where the simulated vehicle starts:

- ``line``: from the origin at ``heading_deg`` (counter-clockwise from east), extended
  beyond both ends;
- ``circle``: radius R, counter-clockwise, centre (0, R): through the origin heading east
  (Autobike's abort trajectory is a 5 m circle);
- ``ascending_sine``: along +X, Y = A (s / length) sin(2 pi s / wavelength): a sine whose
  amplitude grows from 0 to A over the length (our reading of the name: the path starts
  tangent to the X axis), sampled every ``spacing_m``; the last segment extends beyond the end;
- ``table``: the given points (or a trajectorymat CSV's X, Y: ``core.autobike.trajectory_file``)
  as a polyline, first and last segments extended.

``path_errors`` gives, for positions and headings (floats or arrays of N vehicles), the
closest point's arc length, the signed lateral error (positive when the vehicle is LEFT of
the path, as the heading convention makes natural), the heading error psi - psi_path
wrapped to [-pi, pi], and the path's curvature there (1/m, positive turning left). On a
polyline psi_path turns linearly along each segment between the vertices' headings (the
means of the neighbouring segments'), so a sampled curve has a continuous heading.

A polyline that passes the same place twice (Autobike's rosette runs its petals' straights
through the centre, crossing and retracing each other) is followed in order: given the
previous closest segment, the search looks only at segments within ``HINT_WINDOW_M`` of
arc length of it. Searched over all segments, the closest point at a crossing can be on
another pass (another petal, or the same line run the other way: a heading error of 90 or
180 deg), and the tracker then steers for it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from core.config import (
    AscendingSineTrajectory,
    CircleTrajectory,
    LineTrajectory,
    TableTrajectory,
    TrajectoryShape,
)

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

PREVIEW_LENGTH_M = 40.0
"""How far ahead (m of arc) ``path_errors`` lists a polyline's curvature changes for the path
tracker's preview. Its kernel (``core.control.path``) is below 1 % of its peak after
2.7 s (red bike) and 5.7 s (e-scooter) at every speed: 40 m covers it at any speed of the
schedule for the red bike (34 m at 15 m/s) and to 8 m/s for the e-scooter (whose hub
motor tops out at 6 m/s); beyond, the kernel is cut at 40 m."""

HINT_WINDOW_M = 5.0
"""Arc length (m) either side of the previous closest segment that the next search covers:
far more than one control period's travel (0.15 m at 15 m/s and 100 Hz), far less than the
arc between two passes of the rosette through one place (30 m)."""


def wrap_angle(a: FloatArray | float) -> FloatArray:
    """Angles wrapped to [-pi, pi)."""
    return np.asarray((np.asarray(a, dtype=np.float64) + np.pi) % (2.0 * np.pi) - np.pi, dtype=np.float64)


@dataclass(frozen=True, slots=True)
class PathErrors:
    """Errors of N vehicles against a path (arrays of shape (N,) or 0-d)."""

    lateral_m: FloatArray
    heading_rad: FloatArray
    curvature_1_m: FloatArray
    path_heading_rad: FloatArray
    index: IntArray  # closest segment (polylines), 0 for analytic paths
    curvature_ahead_1_m: FloatArray | None = None
    """Polylines: the curvature of the next segments (those starting within
    ``PREVIEW_LENGTH_M`` of arc ahead), shape (..., M); after the path's end it repeats the
    last. None on a line or a circle, whose curvature ahead is the curvature here."""
    ahead_m: FloatArray | None = None
    """Polylines: arc length (m) from the closest point to the start of each of those segments."""

    def take(self, members: IntArray) -> PathErrors:
        """The errors of the vehicles ``members`` (an index array into the first axis)."""
        ahead = None if self.curvature_ahead_1_m is None else self.curvature_ahead_1_m[members]
        return PathErrors(
            lateral_m=self.lateral_m[members],
            heading_rad=self.heading_rad[members],
            curvature_1_m=self.curvature_1_m[members],
            path_heading_rad=self.path_heading_rad[members],
            index=self.index[members],
            curvature_ahead_1_m=ahead,
            ahead_m=None if self.ahead_m is None else self.ahead_m[members],
        )


@dataclass(frozen=True, slots=True)
class Trajectory:
    """A reference path; ``points`` (M, 2) samples it for display and polyline tracking."""

    kind: str
    points: FloatArray
    start_heading_rad: float
    radius_m: float = 0.0  # circle
    heading_rad: float = 0.0  # line
    curvature: FloatArray | None = None  # per polyline segment (1/m)
    arc_m: FloatArray | None = None  # polylines: arc length at each point (m)
    hint_window: int = 0  # polylines: most segments starting within HINT_WINDOW_M of one segment's start
    preview_segments: int = 0  # polylines: most segments starting within PREVIEW_LENGTH_M after one segment's start

    @property
    def start(self) -> tuple[float, float, float]:
        """(X, Y, heading) at the start of the path."""
        return float(self.points[0, 0]), float(self.points[0, 1]), self.start_heading_rad


def make_trajectory(shape: TrajectoryShape, spacing_m: float = 0.1) -> Trajectory:
    """The path of a configured trajectory shape (see the module docstring)."""
    if isinstance(shape, CircleTrajectory):
        r = shape.radius_m
        th = np.linspace(-np.pi / 2, 3 * np.pi / 2, max(64, int(2 * np.pi * r / spacing_m)) + 1)
        pts = np.column_stack([r * np.cos(th), r + r * np.sin(th)])
        return Trajectory(kind="circle", points=pts, start_heading_rad=0.0, radius_m=r)
    if isinstance(shape, LineTrajectory):
        h = math.radians(shape.heading_deg)
        s = np.array([0.0, shape.length_m])
        pts = np.column_stack([s * math.cos(h), s * math.sin(h)])
        return Trajectory(kind="line", points=pts, start_heading_rad=float(wrap_angle(h)), heading_rad=h)
    if isinstance(shape, AscendingSineTrajectory):
        n = max(2, int(shape.length_m / spacing_m) + 1)
        s = np.linspace(0.0, shape.length_m, n)
        y = shape.amplitude_m * (s / shape.length_m) * np.sin(2 * np.pi * s / shape.wavelength_m)
        return _polyline("ascending_sine", np.column_stack([s, y]))
    if isinstance(shape, TableTrajectory):
        if shape.file is not None:
            from core.autobike.trajectory_file import read_trajectory_csv

            return _polyline("table", np.asarray(read_trajectory_csv(shape.file).points, dtype=np.float64))
        assert shape.points is not None
        return _polyline("table", np.asarray(shape.points, dtype=np.float64))
    raise TypeError(f"unknown trajectory shape {shape!r}")


def _polyline(kind: str, pts: FloatArray) -> Trajectory:
    keep = np.concatenate([[True], np.any(np.diff(pts, axis=0) != 0.0, axis=1)])
    pts = pts[keep]
    d = np.diff(pts, axis=0)
    heading = np.arctan2(d[:, 1], d[:, 0])
    length = np.hypot(d[:, 0], d[:, 1])
    # curvature at the interior vertices, then averaged onto the segments
    vertex_k = np.zeros(len(pts))
    if len(pts) > 2:
        dh = wrap_angle(np.diff(heading))
        vertex_k[1:-1] = dh / (0.5 * (length[:-1] + length[1:]))
    seg_k = 0.5 * (vertex_k[:-1] + vertex_k[1:])
    arc = np.concatenate([[0.0], np.cumsum(length)])
    starts = arc[:-1]
    reach = np.searchsorted(starts, starts + HINT_WINDOW_M, side="right") - np.arange(len(starts))
    ahead = np.searchsorted(starts, starts + PREVIEW_LENGTH_M, side="right") - np.arange(len(starts))
    return Trajectory(
        kind=kind, points=pts, start_heading_rad=float(heading[0]), curvature=seg_k, arc_m=arc,
        hint_window=int(reach.max()), preview_segments=int(ahead.max()),
    )


def path_errors(
    traj: Trajectory,
    x_m: FloatArray | float,
    y_m: FloatArray | float,
    yaw_rad: FloatArray | float,
    hint_index: IntArray | int | None = None,
    window: int | None = None,
) -> PathErrors:
    """Closest point, lateral and heading error and curvature for vehicles at (x, y, yaw).

    ``hint_index`` (polylines): search only near it (the previous closest segment), so a
    path that crosses itself is followed in order and a long table stays cheap: segments
    within ``window`` segments of it, or by default within ``HINT_WINDOW_M`` of arc length;
    None searches every segment.
    """
    if traj.kind in ("circle", "line") and type(x_m) is float and type(y_m) is float and type(yaw_rad) is float:
        return _analytic_errors_scalar(traj, x_m, y_m, yaw_rad)
    x = np.asarray(x_m, dtype=np.float64)
    y = np.asarray(y_m, dtype=np.float64)
    yaw = np.asarray(yaw_rad, dtype=np.float64)
    if traj.kind == "circle":
        r = traj.radius_m
        dx, dy = x, y - r
        dist = np.hypot(dx, dy)
        path_heading = np.arctan2(dy, dx) + np.pi / 2
        zero = np.zeros(np.shape(x), dtype=np.int64)
        return PathErrors(
            lateral_m=np.asarray(r - dist, dtype=np.float64),
            heading_rad=wrap_angle(yaw - path_heading),
            curvature_1_m=np.full(np.shape(x), 1.0 / r),
            path_heading_rad=wrap_angle(path_heading),
            index=zero,
        )
    if traj.kind == "line":
        h = traj.heading_rad
        lateral = -math.sin(h) * x + math.cos(h) * y
        return PathErrors(
            lateral_m=np.asarray(lateral, dtype=np.float64),
            heading_rad=wrap_angle(yaw - h),
            curvature_1_m=np.zeros(np.shape(x)),
            path_heading_rad=np.full(np.shape(x), float(wrap_angle(h))),
            index=np.zeros(np.shape(x), dtype=np.int64),
        )
    return _polyline_errors(traj, x, y, yaw, hint_index, window)


def _wrap(a: float) -> float:
    """``wrap_angle`` of one float, in Python (the same formula)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def _analytic_errors_scalar(traj: Trajectory, x: float, y: float, yaw: float) -> PathErrors:
    """``path_errors`` of one vehicle on a circle or a line, in Python floats (the loop's case).

    The fields are Python floats (the index an int): 0-dimensional like the 0-d arrays of
    array input (``np.ndim`` 0, ``float()`` of each), without making numpy scalars each cycle.
    """
    if traj.kind == "circle":
        r = traj.radius_m
        dy = y - r
        path_heading = math.atan2(dy, x) + math.pi / 2
        lateral, curvature = r - math.hypot(x, dy), 1.0 / r
    else:
        path_heading = traj.heading_rad
        lateral, curvature = -math.sin(path_heading) * x + math.cos(path_heading) * y, 0.0
    # positional (lateral, heading, curvature, path heading, index): a third cheaper than by keyword
    return PathErrors(
        lateral,  # type: ignore[arg-type]
        _wrap(yaw - path_heading),  # type: ignore[arg-type]
        curvature,  # type: ignore[arg-type]
        _wrap(path_heading),  # type: ignore[arg-type]
        0,  # type: ignore[arg-type]
    )


def _polyline_errors(
    traj: Trajectory,
    x: FloatArray,
    y: FloatArray,
    yaw: FloatArray,
    hint_index: IntArray | int | None,
    window: int | None,
) -> PathErrors:
    pts = traj.points
    a = pts[:-1]
    d = pts[1:] - a
    nseg = len(d)
    seg_len2 = np.maximum(np.einsum("ij,ij->i", d, d), 1e-18)
    shape = np.shape(x)
    px = np.atleast_1d(x).ravel()
    py = np.atleast_1d(y).ravel()
    n = len(px)
    outside: npt.NDArray[np.bool_] | None = None
    if hint_index is None:
        cand = np.broadcast_to(np.arange(nseg), (n, nseg))
    else:
        hint = np.broadcast_to(np.atleast_1d(np.asarray(hint_index, dtype=np.int64)).ravel(), (n,))
        hint = np.clip(hint, 0, nseg - 1)
        by_arc = window is None and traj.arc_m is not None
        w = (traj.hint_window if by_arc else window) or 1
        lo = np.clip(hint - w, 0, max(nseg - 2 * w - 1, 0))
        cand = np.clip(lo[:, None] + np.arange(min(2 * w + 1, nseg))[None, :], 0, nseg - 1)
        if by_arc:
            assert traj.arc_m is not None
            starts = traj.arc_m[:-1]
            outside = np.abs(starts[cand] - starts[hint][:, None]) > HINT_WINDOW_M
    ax = a[cand, 0]
    ay = a[cand, 1]
    dx = d[cand, 0]
    dy = d[cand, 1]
    t = ((px[:, None] - ax) * dx + (py[:, None] - ay) * dy) / seg_len2[cand]
    # the first and last segments extend beyond the path's ends
    lo_t = np.where(cand == 0, -np.inf, 0.0)
    hi_t = np.where(cand == nseg - 1, np.inf, 1.0)
    t = np.clip(t, lo_t, hi_t)
    qx = ax + t * dx - px[:, None]
    qy = ay + t * dy - py[:, None]
    dist2 = qx * qx + qy * qy
    if outside is not None:
        dist2 = np.where(outside, np.inf, dist2)
    best = np.argmin(dist2, axis=1)
    rows = np.arange(n)
    seg = cand[rows, best]
    sdx, sdy = d[seg, 0], d[seg, 1]
    norm = np.sqrt(seg_len2[seg])
    cross = (sdx * (py - a[seg, 1]) - sdy * (px - a[seg, 0])) / norm
    # the heading turns linearly along each segment, from the mean of its neighbours' at
    # one vertex to the next: a polyline's own headings step at every vertex (3.5 deg every
    # 0.3 m on the rosette's petals), a sawtooth in e_psi that the tracker steers with
    seg_heading = np.arctan2(sdy, sdx)
    tb = np.clip(t[rows, best], 0.0, 1.0)
    prev_h = np.arctan2(d[np.maximum(seg - 1, 0), 1], d[np.maximum(seg - 1, 0), 0])
    next_h = np.arctan2(d[np.minimum(seg + 1, nseg - 1), 1], d[np.minimum(seg + 1, nseg - 1), 0])
    start_h = seg_heading + 0.5 * wrap_angle(prev_h - seg_heading)
    end_h = seg_heading + 0.5 * wrap_angle(next_h - seg_heading)
    path_heading = wrap_angle(start_h + tb * (end_h - start_h))
    curv = traj.curvature[seg] if traj.curvature is not None else np.zeros(n)
    ahead = ahead_m = None
    if traj.curvature is not None and traj.arc_m is not None and traj.preview_segments > 0:
        # the curvature changes ahead, for the tracker's preview: the curvature is constant
        # along each segment (``_polyline``), so they are the next segments' starts
        nxt = np.minimum(seg[:, None] + 1 + np.arange(traj.preview_segments)[None, :], nseg - 1)
        here = traj.arc_m[seg] + tb * norm
        ahead = np.asarray(traj.curvature[nxt].reshape(*shape, -1), dtype=np.float64)
        ahead_m = np.asarray((traj.arc_m[nxt] - here[:, None]).reshape(*shape, -1), dtype=np.float64)
    yaw_flat = np.broadcast_to(np.atleast_1d(yaw).ravel(), (n,))
    return PathErrors(
        lateral_m=np.asarray(cross.reshape(shape), dtype=np.float64),
        heading_rad=wrap_angle(yaw_flat - path_heading).reshape(shape),
        curvature_1_m=np.asarray(curv.reshape(shape), dtype=np.float64),
        path_heading_rad=np.asarray(path_heading.reshape(shape), dtype=np.float64),
        index=np.asarray(seg.reshape(shape), dtype=np.int64),
        curvature_ahead_1_m=ahead,
        ahead_m=ahead_m,
    )

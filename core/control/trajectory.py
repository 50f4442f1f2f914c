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

The polyline search is one compiled function of one vehicle (``_polyline_vehicle``, numba,
no fast-math): the control loop calls it with Python floats (its case: one vehicle, a hint,
a window of ~100 segments, a few microseconds), a batch of N vehicles (sweeps' ``--ideal``,
a run's metrics) calls it per vehicle from a compiled loop. The segments' geometry (start,
direction, length, the headings at their ends) is computed once with the trajectory
(``Trajectory.segments``). The results are those of the vectorized numpy search it
replaced, bit for bit.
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
from core.estimation.kernel import compiled

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

PREVIEW_LENGTH_M = 40.0
"""How far ahead (m of arc) ``path_errors`` lists a polyline's curvature changes for the path
tracker's preview. Its kernel (``core.control.path``) is below 1 % of its peak after
2.7 s (red bike) and 5.7 s (e-scooter) at every speed: 40 m covers it at any speed of the
schedule for the red bike (34 m at 15 m/s) and to 8 m/s for the e-scooter (whose hub
motor tops out at 6 m/s); beyond, the kernel is cut at 40 m."""

BOX_SEGMENTS = 32
"""Segments per bounding box of ``Trajectory.boxes``: the search skips a box's segments when
none can be closer than the closest so far (a whole-path search looks into a few boxes)."""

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
    segments: FloatArray | None = None
    """Polylines, per segment (M - 1, 8): start x, y (m), direction dx, dy (m), squared length
    (m^2, at least 1e-18), length (m), and the path heading (rad) at its start and at its end
    (its own heading turned halfway to its neighbours'): what the closest-point search reads."""
    boxes: FloatArray | None = None
    """Polylines: x min, x max, y min, y max (m) of each run of ``BOX_SEGMENTS`` segments, over
    their ends as the search computes them (start, start + direction); unbounded for the
    runs with the first or the last segment, which extend beyond the path's ends."""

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
    # the heading turns linearly along each segment, from the mean of its neighbours' at
    # one vertex to the next: a polyline's own headings step at every vertex (3.5 deg every
    # 0.3 m on the rosette's petals), a sawtooth in e_psi that the tracker steers with
    nseg = len(d)
    idx = np.arange(nseg)
    start_h = heading + 0.5 * wrap_angle(heading[np.maximum(idx - 1, 0)] - heading)
    end_h = heading + 0.5 * wrap_angle(heading[np.minimum(idx + 1, nseg - 1)] - heading)
    len2 = np.maximum(np.einsum("ij,ij->i", d, d), 1e-18)
    segments = np.ascontiguousarray(
        np.column_stack([pts[:-1], d, len2, np.sqrt(len2), start_h, end_h]), dtype=np.float64
    )
    traj = Trajectory(
        kind=kind, points=pts, start_heading_rad=float(heading[0]), curvature=seg_k, arc_m=arc,
        hint_window=int(reach.max()), preview_segments=int(ahead.max()), segments=segments,
        boxes=_boxes(segments),
    )
    # load (or compile) the one-vehicle kernel now, where a pipeline is made, not in a control cycle
    _polyline_errors_scalar(traj, float(pts[0, 0]), float(pts[0, 1]), float(heading[0]), 0, None)
    return traj


def _boxes(segments: FloatArray) -> FloatArray:
    """``Trajectory.boxes`` of a polyline's ``segments``."""
    nseg = len(segments)
    ends_x = np.column_stack([segments[:, 0], segments[:, 0] + segments[:, 2]])
    ends_y = np.column_stack([segments[:, 1], segments[:, 1] + segments[:, 3]])
    starts = np.arange(0, nseg, BOX_SEGMENTS)
    boxes = np.column_stack([
        np.minimum.reduceat(ends_x.min(axis=1), starts), np.maximum.reduceat(ends_x.max(axis=1), starts),
        np.minimum.reduceat(ends_y.min(axis=1), starts), np.maximum.reduceat(ends_y.max(axis=1), starts),
    ])
    boxes[[0, -1]] = [-np.inf, np.inf, -np.inf, np.inf]
    return np.ascontiguousarray(boxes, dtype=np.float64)


def path_errors(
    traj: Trajectory,
    x_m: FloatArray | float,
    y_m: FloatArray | float,
    yaw_rad: FloatArray | float,
    hint_index: IntArray | int | None = None,
    window: int | None = None,
    *,
    preview: bool = True,
) -> PathErrors:
    """Closest point, lateral and heading error and curvature for vehicles at (x, y, yaw).

    ``hint_index`` (polylines): search only near it (the previous closest segment), so a
    path that crosses itself is followed in order and a long table stays cheap: segments
    within ``window`` segments of it, or by default within ``HINT_WINDOW_M`` of arc length;
    None searches every segment. ``preview=False`` leaves out the curvature ahead (arrays
    input: a whole run's errors, for its metrics). Python floats (and an int or None hint)
    are one vehicle, the loop's case: the fields come back as Python floats, 0-dimensional.
    """
    if type(x_m) is float and type(y_m) is float and type(yaw_rad) is float:
        if traj.kind in ("circle", "line"):
            return _analytic_errors_scalar(traj, x_m, y_m, yaw_rad)
        if hint_index is None or isinstance(hint_index, int | np.integer):
            return _polyline_errors_scalar(traj, x_m, y_m, yaw_rad, hint_index, window, preview)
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
    return _polyline_errors(traj, x, y, yaw, hint_index, window, preview)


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


# The polyline's closest-segment rule, compiled (numba, ``core.estimation.kernel.compiled``:
# no fast-math, so the same IEEE double operations in the same order as written, and the
# machine code cached on disk beside this file, keyed on its time stamp and size; these
# kernels call nothing outside this file). One vehicle per call of ``_polyline_vehicle``:
# the loop's case calls it directly, a batch (sweeps' ``--ideal``, a run's metrics) calls it
# per vehicle from ``_polyline_batch``. Each step is the one of the vectorized numpy search
# it replaced (clip and argmin with numpy's rules for NaN), so the results are the same bit
# for bit (tests/core/control/test_trajectory_path.py compares them).


@compiled
def _clip(t: float, lo: float, hi: float) -> float:
    """``np.clip`` of one float: NaN stays NaN, otherwise max with lo, then min with hi."""
    if t != t:
        return t
    if not t > lo:
        t = lo
    if not t < hi:
        t = hi
    return t


@compiled
def _wrap_compiled(a: float) -> float:
    """``wrap_angle`` of one float (the same formula; numba's float % is Python's and numpy's)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@compiled
def _segment_d2(segments: FloatArray, k: int, px: float, py: float) -> tuple[float, float]:
    """(squared distance, t) from (px, py) to segment k's closest point."""
    nseg = segments.shape[0]
    ax, ay, dx, dy = segments[k, 0], segments[k, 1], segments[k, 2], segments[k, 3]
    t = ((px - ax) * dx + (py - ay) * dy) / segments[k, 4]
    t = _clip(t, -math.inf if k == 0 else 0.0, math.inf if k == nseg - 1 else 1.0)
    qx = ax + t * dx - px
    qy = ay + t * dy - py
    return qx * qx + qy * qy, t


@compiled
def _polyline_vehicle(
    segments: FloatArray,
    boxes: FloatArray,
    arc: FloatArray,
    curvature: FloatArray,
    px: float,
    py: float,
    yaw: float,
    hinted: bool,
    hint: int,
    w: int,
    by_arc: bool,
    seed: int,
    ahead: FloatArray,
    ahead_m: FloatArray,
) -> tuple[int, float, float, float, float]:
    """(segment, lateral, heading error, curvature, path heading) of one vehicle at (px, py, yaw).

    The candidates: every segment, or (``hinted``) the ``2 w + 1`` segments around ``hint``
    (clamped to the path), and with ``by_arc`` only those starting within ``HINT_WINDOW_M``
    of arc of the hint's start. On each, the closest point's parameter t (clamped to the
    segment, the first and last extended beyond the path's ends); the closest candidate
    wins, the first of equals (and the first NaN: numpy's argmin). Writes the curvature of
    the ``len(ahead)`` next segments into ``ahead`` and the arc length to their starts into
    ``ahead_m`` (past the path's end, its last segment again).

    Faster, same result: the candidates of a box (``Trajectory.boxes``) whose distance from
    the point exceeds a candidate's already known (the closest so far, or candidate ``seed``
    measured first: the hint, or a batch's previous vehicle's segment) are skipped. A
    segment's closest point, as computed, lies in its box (its ends are the box's, as
    computed, and rounding is monotonic), so the box's distance, computed with the same
    operations, is no more than the segment's: a skipped candidate is farther than the
    winner, never equal to it.
    """
    nseg = segments.shape[0]
    lo, m, h_start = 0, nseg, 0.0
    if hinted:
        h = min(max(hint, 0), nseg - 1)
        lo = min(max(h - w, 0), max(nseg - 2 * w - 1, 0))
        m = min(2 * w + 1, nseg)
        h_start = arc[h]
    end = lo + m
    bound = math.inf  # a candidate's squared distance: nothing farther can win
    if lo <= seed < end and not (hinted and by_arc and abs(arc[seed] - h_start) > HINT_WINDOW_M):
        bound = _segment_d2(segments, seed, px, py)[0]
    best, best_d2, best_t = -1, 0.0, 0.0
    k = lo
    while k < end:
        if k == lo or k % BOX_SEGMENTS == 0:
            b = k // BOX_SEGMENTS
            gx, gy = 0.0, 0.0
            below, above = boxes[b, 0] - px, px - boxes[b, 1]
            if below > gx:
                gx = below
            if above > gx:
                gx = above
            below, above = boxes[b, 2] - py, py - boxes[b, 3]
            if below > gy:
                gy = below
            if above > gy:
                gy = above
            box_d2 = gx * gx + gy * gy
            if box_d2 > bound or (best >= 0 and box_d2 > best_d2):
                k = min((b + 1) * BOX_SEGMENTS, end)
                continue
        d2, t = _segment_d2(segments, k, px, py)
        if hinted and by_arc and abs(arc[k] - h_start) > HINT_WINDOW_M:
            d2 = math.inf
        if best < 0 or d2 < best_d2 or (d2 != d2 and best_d2 == best_d2):
            best, best_d2, best_t = k, d2, t
        k += 1
    k = best
    t = _clip(best_t, 0.0, 1.0)
    ax, ay, dx, dy, norm = segments[k, 0], segments[k, 1], segments[k, 2], segments[k, 3], segments[k, 5]
    lateral = (dx * (py - ay) - dy * (px - ax)) / norm
    h0, h1 = segments[k, 6], segments[k, 7]
    path_heading = _wrap_compiled(h0 + t * (h1 - h0))
    here = arc[k] + t * norm
    for j in range(ahead.shape[0]):
        nxt = min(k + 1 + j, nseg - 1)
        ahead[j] = curvature[nxt]
        ahead_m[j] = arc[nxt] - here
    return k, lateral, _wrap_compiled(yaw - path_heading), curvature[k], path_heading


@compiled
def _polyline_batch(
    segments: FloatArray,
    boxes: FloatArray,
    arc: FloatArray,
    curvature: FloatArray,
    px: FloatArray,
    py: FloatArray,
    yaw: FloatArray,
    hinted: bool,
    hints: IntArray,
    w: int,
    by_arc: bool,
    index: IntArray,
    out: FloatArray,
    ahead: FloatArray,
    ahead_m: FloatArray,
) -> None:
    """``_polyline_vehicle`` for each of N vehicles: index (N,), out (4, N) (lateral, heading
    error, curvature, path heading), ahead and ahead_m (N, M)."""
    for i in range(px.shape[0]):
        seed = hints[i] if hinted else (index[i - 1] if i > 0 else -1)
        k, lateral, heading, curv, path_heading = _polyline_vehicle(
            segments, boxes, arc, curvature, px[i], py[i], yaw[i], hinted, hints[i], w, by_arc, seed, ahead[i],
            ahead_m[i],
        )
        index[i] = k
        out[0, i] = lateral
        out[1, i] = heading
        out[2, i] = curv
        out[3, i] = path_heading


def _search_width(traj: Trajectory, window: int | None) -> tuple[int, bool]:
    """(w, by_arc): the candidates around a hint (see ``path_errors``)."""
    if window is not None and window < 0:
        raise ValueError(f"path_errors: window must be a number of segments >= 0, not {window}")
    by_arc = window is None
    return (traj.hint_window if by_arc else window) or 1, by_arc


def _polyline_errors_scalar(
    traj: Trajectory, x: float, y: float, yaw: float, hint: int | None, window: int | None, preview: bool = True
) -> PathErrors:
    """``path_errors`` of one vehicle on a polyline (the loop's case): the errors as Python floats
    (the index an int), as ``_analytic_errors_scalar``'s; the preview lists as arrays (M,)."""
    assert traj.segments is not None and traj.boxes is not None and traj.arc_m is not None
    assert traj.curvature is not None
    w, by_arc = _search_width(traj, window)
    n_ahead = traj.preview_segments if preview else 0
    ahead, ahead_m = np.empty(n_ahead), np.empty(n_ahead)
    h = -1 if hint is None else int(hint)
    k, lateral, heading, curvature, path_heading = _polyline_vehicle(
        traj.segments, traj.boxes, traj.arc_m, traj.curvature, x, y, yaw, hint is not None, h, w, by_arc, h, ahead,
        ahead_m,
    )
    return PathErrors(
        lateral,  # type: ignore[arg-type]
        heading,  # type: ignore[arg-type]
        curvature,  # type: ignore[arg-type]
        path_heading,  # type: ignore[arg-type]
        k,  # type: ignore[arg-type]
        ahead if n_ahead else None,
        ahead_m if n_ahead else None,
    )


def _polyline_errors(
    traj: Trajectory,
    x: FloatArray,
    y: FloatArray,
    yaw: FloatArray,
    hint_index: IntArray | int | None,
    window: int | None,
    preview: bool,
) -> PathErrors:
    """``path_errors`` of N vehicles (arrays of any shape) on a polyline: ``_polyline_vehicle`` each."""
    assert traj.segments is not None and traj.boxes is not None and traj.arc_m is not None
    assert traj.curvature is not None
    shape = np.shape(x)
    px = np.ascontiguousarray(np.ravel(x), dtype=np.float64)
    n = len(px)
    py = np.ascontiguousarray(np.broadcast_to(np.ravel(y), (n,)), dtype=np.float64)
    yaw_flat = np.ascontiguousarray(np.broadcast_to(np.ravel(yaw), (n,)), dtype=np.float64)
    w, by_arc = _search_width(traj, window)
    hinted = hint_index is not None
    hints = (
        np.ascontiguousarray(np.broadcast_to(np.ravel(np.asarray(hint_index, dtype=np.int64)), (n,)))
        if hinted else np.zeros(n, dtype=np.int64)
    )
    n_ahead = traj.preview_segments if preview else 0
    index = np.empty(n, dtype=np.int64)
    out = np.empty((4, n))
    ahead, ahead_m = np.empty((n, n_ahead)), np.empty((n, n_ahead))
    _polyline_batch(
        traj.segments, traj.boxes, traj.arc_m, traj.curvature, px, py, yaw_flat, hinted, hints, w, by_arc, index, out,
        ahead, ahead_m,
    )
    return PathErrors(
        lateral_m=out[0].reshape(shape),
        heading_rad=out[1].reshape(shape),
        curvature_1_m=out[2].reshape(shape),
        path_heading_rad=out[3].reshape(shape),
        index=index.reshape(shape),
        curvature_ahead_1_m=ahead.reshape(*shape, n_ahead) if n_ahead else None,
        ahead_m=ahead_m.reshape(*shape, n_ahead) if n_ahead else None,
    )

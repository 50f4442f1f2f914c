"""Trajectories (closest point, lateral/heading error, curvature) and the path tracker's LQR."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from core.config import (
    AscendingSineTrajectory,
    CircleTrajectory,
    LineTrajectory,
    PathLQR,
    TableTrajectory,
    load_config,
)
from core.control.balance import PdGains
from core.control.path import PathTracker, path_lqr_gain, path_tracking, tracking_model
from core.control.trajectory import PathErrors, Trajectory, make_trajectory, path_errors
from core.models.leansteer import LeanSteerParams

CONFIGS = Path(__file__).parents[3] / "configs"


@pytest.fixture(scope="module")
def params() -> LeanSteerParams:
    return LeanSteerParams.from_config(load_config(CONFIGS / "escooter.yaml"))


def test_circle_errors() -> None:
    traj = make_trajectory(CircleTrajectory(kind="circle", radius_m=5.0))
    assert traj.start == (pytest.approx(0.0), pytest.approx(0.0), 0.0)
    # inside the circle is left of a counter-clockwise path
    e = path_errors(traj, 0.0, 1.0, 0.0)
    assert float(e.lateral_m) == pytest.approx(1.0)
    assert float(e.curvature_1_m) == pytest.approx(0.2)
    e = path_errors(traj, 5.0, 5.0, math.pi / 2 + 0.1)  # east-most point, path heading north
    assert float(e.lateral_m) == pytest.approx(0.0, abs=1e-12)
    assert float(e.heading_rad) == pytest.approx(0.1)
    assert float(e.path_heading_rad) == pytest.approx(math.pi / 2)


def test_line_errors_and_extension() -> None:
    traj = make_trajectory(LineTrajectory(kind="line", heading_deg=90.0, length_m=10.0))
    e = path_errors(traj, np.array([-1.0, 2.0]), np.array([50.0, -3.0]), np.array([math.pi / 2, 0.0]))
    np.testing.assert_allclose(e.lateral_m, [1.0, -2.0])  # west of a north-going line is left
    np.testing.assert_allclose(e.heading_rad, [0.0, -math.pi / 2])


def test_ascending_sine_closest_point_and_curvature() -> None:
    shape = AscendingSineTrajectory(kind="ascending_sine", amplitude_m=2.0, wavelength_m=30.0, length_m=100.0)
    traj = make_trajectory(shape)
    s = 60.0
    y = 2.0 * (s / 100.0) * math.sin(2 * math.pi * s / 30.0)
    slope = 2.0 * (s / 100.0) * (2 * math.pi / 30.0) * math.cos(2 * math.pi * s / 30.0) + 0.02 * math.sin(
        2 * math.pi * s / 30.0
    )
    e = path_errors(traj, s, y + 0.5, 0.0)
    # 0.5 m straight up is 0.5 cos(atan(slope)) from the path
    assert float(e.lateral_m) == pytest.approx(0.5 / math.sqrt(1 + slope * slope), abs=0.002)
    assert float(e.path_heading_rad) == pytest.approx(math.atan(slope), abs=0.01)
    # curvature of y = A(s) sin(ks) near a crest, against the analytic second derivative
    s = 97.5
    k = 2 * math.pi / 30.0
    ypp = -2.0 * (s / 100.0) * k * k * math.sin(k * s) + 2 * (2.0 / 100.0) * k * math.cos(k * s)
    yp = 2.0 * (s / 100.0) * k * math.cos(k * s) + (2.0 / 100.0) * math.sin(k * s)
    kappa = ypp / (1 + yp * yp) ** 1.5
    y = 2.0 * (s / 100.0) * math.sin(k * s)
    assert float(path_errors(traj, s, y, 0.0).curvature_1_m) == pytest.approx(kappa, rel=0.02)


def test_table_with_window_follows_order() -> None:
    # a figure-eight-like table that passes the origin twice
    pts = tuple((10 * math.sin(t), 5 * math.sin(2 * t)) for t in np.linspace(0, 2 * math.pi, 400)[:-1])
    traj = make_trajectory(TableTrajectory(kind="table", points=pts))
    full = path_errors(traj, 0.01, 0.0, 0.0)
    late = path_errors(traj, 0.01, 0.0, 0.0, hint_index=int(0.5 * len(pts)), window=20)
    assert abs(int(late.index) - len(pts) // 2) <= 20
    assert abs(float(full.lateral_m)) < 0.05 and abs(float(late.lateral_m)) < 0.05


def test_lqr_stabilizes_the_tracking_model_at_every_speed(params: LeanSteerParams) -> None:
    w = PathLQR(q_lateral=1.0, q_heading=1.0, r=1.0)
    for inner in (PdGains(1.0, 3.0), PdGains(3.9, 3.0)):
        for v in (0.5, 1.0, 2.5, 5.0, 10.0):
            A, B = tracking_model(v, params, inner)
            K = path_lqr_gain(v, params, w, inner).reshape(1, -1)
            assert np.max(np.linalg.eigvals(A - B @ K).real) < 0
    with pytest.raises(ValueError):
        path_lqr_gain(0.0, params, w, PdGains(1.0, 3.0))


def test_gains_are_recomputed_for_the_speed(params: LeanSteerParams) -> None:
    w = PathLQR(q_lateral=1.0, q_heading=1.0, r=1.0)
    tracker = PathTracker.build(params, w, PdGains(1.0, 3.0))
    np.testing.assert_allclose(tracker.gain_at(2.5), path_lqr_gain(2.5, params, w, PdGains(1.0, 3.0)), rtol=1e-9)
    assert not np.allclose(tracker.gain_at(2.0), tracker.gain_at(4.0))


def test_feedforward_is_the_steady_turn(params: LeanSteerParams) -> None:
    """On the path, heading along it, leaning and steering as the steady turn needs: phi_ref = phi."""
    w = PathLQR(q_lateral=1.0, q_heading=1.0, r=1.0)
    tracker = PathTracker.build(params, w, PdGains(1.0, 3.0))
    traj = make_trajectory(CircleTrajectory(kind="circle", radius_m=5.0))
    e = path_errors(traj, 0.0, 0.0, 0.0)
    delta_ff, phi_ff = tracker.feedforward(e.curvature_1_m, 2.5)
    assert float(phi_ff) < 0 < float(delta_ff)  # a left turn steers left and leans left
    # a steady left turn of radius R at v needs about atan(v^2 / (g R)) of lean
    assert float(phi_ff) == pytest.approx(-math.atan(2.5**2 / (9.81 * 5.0)), rel=0.15)
    ref = path_tracking(e, phi_ff, 0.0, delta_ff, 2.5, tracker)
    assert float(ref) == pytest.approx(float(phi_ff), abs=1e-12)
    # left of the path: lean right, toward it
    e_left = path_errors(traj, 0.0, 0.5, 0.0)
    assert float(path_tracking(e_left, phi_ff, 0.0, delta_ff, 2.5, tracker)) > float(phi_ff)


def test_a_table_circle_has_a_smooth_heading() -> None:
    # on a circle sampled every 0.3 m (R 4.9 m: the rosette's petal) the segments' own
    # headings step 3.5 deg at each vertex; the path heading turns along the segment instead
    r, step = 4.9, 0.3
    th = np.arange(0.0, 2 * math.pi, step / r)
    pts = tuple((r * math.sin(a), r - r * math.cos(a)) for a in th)
    traj = make_trajectory(TableTrajectory(kind="table", points=pts))
    a = np.linspace(0.5, 5.5, 997)  # positions on the circle, heading along its tangent
    e = path_errors(traj, r * np.sin(a), r - r * np.cos(a), a)
    assert np.max(np.abs(e.heading_rad)) < math.radians(0.2)


def _straight_then_arc(
    radius_m: float = 4.9, straight_m: float = 30.0, step_m: float = 0.3
) -> tuple[tuple[float, float], ...]:
    """A table: east along the X axis for ``straight_m``, then a left arc (the rosette's petal entry)."""
    line = [(s, 0.0) for s in np.arange(0.0, straight_m, step_m)]
    th = np.arange(0.0, math.pi, step_m / radius_m)
    arc = [(straight_m + radius_m * math.sin(a), radius_m - radius_m * math.cos(a)) for a in th]
    return tuple(line + arc)


def test_the_preview_kernel_is_the_lqr_solution(params: LeanSteerParams) -> None:
    """k(tau) = R^-1 B^T exp(Ac^T tau) P G; k(0) = K G, the feedback's response once the change is here."""
    import control
    import scipy.linalg

    from core.control.path import PREVIEW_DT_S, preview_kernel, steady_roll_per_steer

    w = PathLQR(q_lateral=1.0, q_heading=1.0, r=2.0)
    inner = PdGains(1.0, 3.0)
    for v in (1.5, 2.5, 6.0):
        A, B = tracking_model(v, params, inner)
        K, P, _ = control.lqr(A, B, np.diag([1.0, 1.0, 0.0, 0.0, 0.0]), np.array([[2.0]]))
        g = np.array([0.0, 0.0, steady_roll_per_steer(v, params), 0.0, 1.0])
        k = preview_kernel(v, params, w, inner)
        assert k[0] == pytest.approx(float((K @ g)[0]), rel=1e-9)
        for tau in (0.3, 1.0, 2.5):
            want = float(B[:, 0] @ scipy.linalg.expm((A - B @ K).T * tau) @ P @ g) / 2.0
            assert k[round(tau / PREVIEW_DT_S)] == pytest.approx(want, rel=1e-6, abs=1e-9)
        # it has died out by the end of the horizon
        assert np.max(np.abs(k[-15:])) < 0.01 * np.max(np.abs(k))


def test_the_preview_leans_into_a_curve_before_it_and_hands_over_without_a_jump(params: LeanSteerParams) -> None:
    w = PathLQR(q_lateral=1.0, q_heading=1.0, r=1.0)
    tracker = PathTracker.build(params, w, PdGains(1.0, 3.0))
    traj = make_trajectory(TableTrajectory(kind="table", points=_straight_then_arc()))
    v = 2.5

    def ref_at(x: float) -> float:
        # on the straight (or the arc's start), upright, bar straight: the state of a vehicle
        # that has followed the straight
        e = path_errors(traj, x, 0.0, 0.0)
        return float(path_tracking(e, 0.0, 0.0, 0.0, v, tracker))

    far = path_errors(traj, 5.0, 0.0, 0.0)
    assert far.curvature_ahead_1_m is not None and far.ahead_m is not None
    assert np.all(far.curvature_ahead_1_m[far.ahead_m < 24.6] == 0.0)
    # 25 m (10 s) before the arc the kernel has died out: nothing to do yet
    assert abs(ref_at(5.0)) < 1e-5
    # 1-2 m before the arc the roll reference already leans left (negative), into the turn
    assert ref_at(29.0) < ref_at(28.0) < math.radians(-1.0)
    # as the curvature step passes, the preview's part hands over to the feedback on the
    # shifted states (phi - phi_ff, delta - delta_ff): no jump beyond what 0.1 m of travel
    # (40 ms) changes anyway
    before, after = ref_at(29.95), ref_at(30.05)
    delta_ff, phi_ff = tracker.feedforward(1 / 4.9, v)
    step_without_preview = abs(float(phi_ff) - float(tracker.gain_at(v) @ [0, 0, -phi_ff, 0, -delta_ff]))
    assert abs(after - before) < 0.1 * step_without_preview
    # on a circle (constant curvature ahead) the preview adds nothing
    circle = make_trajectory(TableTrajectory(kind="table", points=tuple(
        (4.9 * math.sin(a), 4.9 - 4.9 * math.cos(a)) for a in np.arange(0.0, 2 * math.pi, 0.3 / 4.9))))
    e = path_errors(circle, 4.9, 4.9, math.pi / 2)  # the east-most point, far from the table's ends
    assert e.curvature_ahead_1_m is not None
    no_preview = type(e)(e.lateral_m, e.heading_rad, e.curvature_1_m, e.path_heading_rad, e.index)  # None ahead
    assert float(path_tracking(e, -0.1, 0.0, 0.2, v, tracker)) == pytest.approx(
        float(path_tracking(no_preview, -0.1, 0.0, 0.2, v, tracker)), abs=1e-3)


def test_the_preview_is_the_same_for_one_vehicle_and_for_many(params: LeanSteerParams) -> None:
    w = PathLQR(q_lateral=1.0, q_heading=1.0, r=1.0)
    tracker = PathTracker.build(params, w, PdGains(1.0, 3.0))
    traj = make_trajectory(TableTrajectory(kind="table", points=_straight_then_arc()))
    xs, ys = np.array([26.0, 28.5, 31.0, 33.0]), np.array([0.2, -0.1, 0.4, 1.5])
    yaws, speeds = np.array([0.0, 0.05, 0.3, 0.6]), np.array([1.5, 2.5, 3.5, 6.0])
    roll, rate = np.array([0.0, -0.05, -0.1, -0.2]), np.array([0.0, 0.1, -0.1, 0.0])
    steer = np.array([0.0, 0.1, 0.2, 0.1])
    errs = path_errors(traj, xs, ys, yaws)
    many = path_tracking(errs, roll, rate, steer, speeds, tracker)
    # a subset (the sweep's groups of scenarios) keeps everything the preview needs
    some = np.array([1, 3])
    np.testing.assert_allclose(path_tracking(errs.take(some), roll[some], rate[some], steer[some], speeds[some],
                                             tracker), many[some], atol=1e-12)
    for i in range(4):
        one = path_tracking(path_errors(traj, float(xs[i]), float(ys[i]), float(yaws[i])), float(roll[i]),
                            float(rate[i]), float(steer[i]), float(speeds[i]), tracker)
        assert float(one) == pytest.approx(float(many[i]), abs=1e-12)


@pytest.mark.parametrize("config", ["escooter.yaml", "bicycle-red.yaml"])
def test_the_preview_horizon_covers_the_kernel_of_the_shipped_configs(config: str) -> None:
    """PREVIEW_HORIZON_S and PREVIEW_LENGTH_M (the constants' docstrings) against the kernels."""
    from core.control.path import PREVIEW_DT_S, PREVIEW_HORIZON_S
    from core.control.pipelines import make_pipeline
    from core.control.trajectory import PREVIEW_LENGTH_M

    cfg = load_config(CONFIGS / config)
    tracker = make_pipeline(cfg).tracker  # type: ignore[attr-defined]
    for v, row in zip(tracker.speeds_m_s, tracker.preview, strict=True):
        alive = np.nonzero(np.abs(row) > 0.01 * np.max(np.abs(row)))[0][-1] * PREVIEW_DT_S
        assert alive < PREVIEW_HORIZON_S - 0.2
        assert v > 8.0 or v * alive < PREVIEW_LENGTH_M


@pytest.mark.slow
def test_the_escooter_falls_starting_in_its_circle_but_follows_it_ramped_into(params: LeanSteerParams) -> None:
    """docs/control.md, table note (a): what throws the e-scooter on its 5 m circle at low speed is the start.

    Started upright with the bar straight on the circle, it falls at 1.75 m/s (true state,
    the pipeline's laws); after a 10 m straight lead-in, which the tracker's preview sees
    coming, it stays up and the push dies out at the same speed. Nothing else differs.
    """
    from core.closedloop import with_overrides
    from core.sweep import sweep

    cfg = load_config(CONFIGS / "escooter.yaml")
    r, step = 5.0, 0.1
    n = int(2 * math.pi * r / step)
    lead_in = [(-10.0 + i * step, 0.0) for i in range(100)]
    # three loops, each sampled a third of a step on (a table repeats no point)
    loops = [(r * math.sin(a), r - r * math.cos(a)) for k in range(3) for a in 2 * math.pi * (np.arange(n) + k / 3) / n]
    ramped = with_overrides(cfg, updates={"trajectory.shape": {"kind": "table", "points": lead_in + loops}})
    upright, ramp = (sweep(c, [1.75], ideal=True)[0] for c in (cfg, ramped))
    assert upright.fell
    assert not ramp.fell and ramp.stable


def _numpy_search(
    traj: Trajectory, x: np.ndarray, y: np.ndarray, yaw: np.ndarray, hint: np.ndarray | None, window: int | None
) -> tuple[np.ndarray, ...]:
    """The closest-segment search as it was written before it was compiled (vectorized numpy
    over a window of candidates per vehicle), kept as the compiled search's oracle: the
    same results, bit for bit, is what the golden runs hold it to."""
    from core.control.trajectory import HINT_WINDOW_M, wrap_angle

    pts = traj.points
    a, d = pts[:-1], pts[1:] - pts[:-1]
    nseg = len(d)
    seg_len2 = np.maximum(np.einsum("ij,ij->i", d, d), 1e-18)
    px, py, n = x, y, len(x)
    outside = None
    if hint is None:
        cand = np.broadcast_to(np.arange(nseg), (n, nseg))
    else:
        h = np.clip(hint, 0, nseg - 1)
        w = (traj.hint_window if window is None else window) or 1
        lo = np.clip(h - w, 0, max(nseg - 2 * w - 1, 0))
        cand = np.clip(lo[:, None] + np.arange(min(2 * w + 1, nseg))[None, :], 0, nseg - 1)
        if window is None:
            assert traj.arc_m is not None
            starts = traj.arc_m[:-1]
            outside = np.abs(starts[cand] - starts[h][:, None]) > HINT_WINDOW_M
    ax, ay, dx, dy = a[cand, 0], a[cand, 1], d[cand, 0], d[cand, 1]
    t = ((px[:, None] - ax) * dx + (py[:, None] - ay) * dy) / seg_len2[cand]
    t = np.clip(t, np.where(cand == 0, -np.inf, 0.0), np.where(cand == nseg - 1, np.inf, 1.0))
    qx, qy = ax + t * dx - px[:, None], ay + t * dy - py[:, None]
    dist2 = qx * qx + qy * qy
    if outside is not None:
        dist2 = np.where(outside, np.inf, dist2)
    best = np.argmin(dist2, axis=1)
    rows = np.arange(n)
    seg = cand[rows, best]
    sdx, sdy = d[seg, 0], d[seg, 1]
    norm = np.sqrt(seg_len2[seg])
    cross = (sdx * (py - a[seg, 1]) - sdy * (px - a[seg, 0])) / norm
    seg_heading = np.arctan2(sdy, sdx)
    tb = np.clip(t[rows, best], 0.0, 1.0)
    prev_h = np.arctan2(d[np.maximum(seg - 1, 0), 1], d[np.maximum(seg - 1, 0), 0])
    next_h = np.arctan2(d[np.minimum(seg + 1, nseg - 1), 1], d[np.minimum(seg + 1, nseg - 1), 0])
    start_h = seg_heading + 0.5 * wrap_angle(prev_h - seg_heading)
    end_h = seg_heading + 0.5 * wrap_angle(next_h - seg_heading)
    path_heading = wrap_angle(start_h + tb * (end_h - start_h))
    assert traj.curvature is not None and traj.arc_m is not None
    nxt = np.minimum(seg[:, None] + 1 + np.arange(traj.preview_segments)[None, :], nseg - 1)
    here = traj.arc_m[seg] + tb * norm
    return (seg, cross, wrap_angle(yaw - path_heading), traj.curvature[seg], path_heading, traj.curvature[nxt],
            traj.arc_m[nxt] - here[:, None])


def _fields(e: PathErrors) -> tuple[np.ndarray, ...]:
    assert e.curvature_ahead_1_m is not None and e.ahead_m is not None
    return tuple(np.asarray(f) for f in (e.index, e.lateral_m, e.heading_rad, e.curvature_1_m, e.path_heading_rad,
                                         e.curvature_ahead_1_m, e.ahead_m))


def _same_bits(got: tuple[np.ndarray, ...], want: tuple[np.ndarray, ...], what: str) -> None:
    names = ("index", "lateral", "heading", "curvature", "path heading", "curvature ahead", "ahead_m")
    for name, g, w in zip(names, got, want, strict=True):
        assert g.shape == w.shape, (what, name)
        assert g.dtype == w.dtype, (what, name)
        assert g.tobytes() == w.tobytes(), f"{what}: {name} differs at {np.flatnonzero(g.ravel() != w.ravel())[:5]}"


def _polylines(rng: np.random.Generator) -> list[tuple[str, Trajectory]]:
    """Random tables: walks, a self-crossing figure eight, a line run out and back along itself
    (every point equidistant from both passes), a V whose bisector is equidistant from its legs,
    short ones (one, two segments), the shipped ascending sine."""
    out = []
    for i in range(4):
        steps = rng.normal(size=(int(rng.integers(3, 300)), 2)) * rng.uniform(0.05, 2.0)
        out.append((f"walk {i}", np.cumsum(steps, axis=0)))
    t = np.linspace(0, 2 * math.pi, 500)[:-1]
    out.append(("figure eight", np.column_stack([10 * np.sin(t), 5 * np.sin(2 * t)])))
    out.append(("out and back", np.concatenate([np.column_stack([np.arange(0.0, 20.0, 0.5), np.zeros(40)]),
                                                np.column_stack([np.arange(19.75, -0.1, -0.5), np.zeros(40)])])))
    out.append(("V", np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 0.0]])))
    out.append(("one segment", np.array([[0.0, 0.0], [3.0, 4.0]])))
    out.append(("two segments", np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]])))
    trajs = [(name, make_trajectory(TableTrajectory(kind="table", points=tuple(map(tuple, p))))) for name, p in out]
    shape = AscendingSineTrajectory(kind="ascending_sine", amplitude_m=2.0, wavelength_m=30.0, length_m=100.0)
    return [*trajs, ("ascending sine", make_trajectory(shape))]


def test_one_vehicle_and_many_get_the_same_errors_bit_for_bit() -> None:
    """The loop's case (Python floats, one hint) and a batch (arrays) run the one compiled
    search; both equal, bit for bit, the vectorized numpy search it replaced, on random
    points, at the vertices, on ties (equidistant from two segments) and far off the path."""
    rng = np.random.default_rng(11)
    for name, traj in _polylines(rng):
        p = traj.points
        lo, hi = p.min(axis=0) - 3.0, p.max(axis=0) + 3.0
        n = 120
        xy = np.concatenate([rng.uniform(lo, hi, size=(n, 2)), p, 0.5 * (p[:-1] + p[1:]),  # vertices, midpoints
                             p[:1] + np.array([[-50.0, 20.0]]), p[-1:] + np.array([[1e4, -1e4]])])  # beyond both ends
        x, y = xy[:, 0].copy(), xy[:, 1].copy()
        yaw = rng.uniform(-4.0, 4.0, size=len(x))
        nseg = len(p) - 1
        hints = rng.integers(-3, nseg + 3, size=len(x))  # clamped to the path
        for hint, window in ((None, None), (hints, None), (hints, 3), (hints, 0)):
            want = _numpy_search(traj, x, y, yaw, hint, window)
            many = path_errors(traj, x, y, yaw, hint, window)
            _same_bits(_fields(many), want, f"{name}, hint {hint is not None}, window {window}: array")
            ones = [path_errors(traj, float(x[i]), float(y[i]), float(yaw[i]),
                                None if hint is None else int(hint[i]), window) for i in range(len(x))]
            assert all(type(e.lateral_m) is float and type(e.index) is int for e in ones)
            got = tuple(np.array([f[i] for f in map(_fields, ones)]) for i in range(7))
            _same_bits(got, want, f"{name}, hint {hint is not None}, window {window}: one at a time")
        # a (2, K) grid of vehicles keeps its shape, the preview lists a last axis
        grid = path_errors(traj, x[:40].reshape(2, 20), y[:40].reshape(2, 20), 0.3)
        assert grid.lateral_m.shape == (2, 20) and grid.index.shape == (2, 20)
        assert grid.ahead_m is not None and grid.ahead_m.shape == (2, 20, traj.preview_segments)
        flat = path_errors(traj, x[:40], y[:40], np.full(40, 0.3))
        np.testing.assert_array_equal(grid.lateral_m.ravel(), flat.lateral_m)


def test_ties_go_to_the_first_segment_and_the_hint_keeps_its_pass() -> None:
    v = make_trajectory(TableTrajectory(kind="table", points=((0.0, 0.0), (1.0, 1.0), (2.0, 0.0))))
    # (1, 0) is 0.5 m^2 from both legs of the V: the first segment
    e = path_errors(v, 1.0, 0.0, 0.0)
    assert int(e.index) == 0 and float(e.lateral_m) == pytest.approx(-math.sqrt(0.5))
    # a line run out (segments 0-9, 1 m each) and back (11-20, x from 10.5 down to 0.5): without
    # a hint the outbound pass; hinted on the way back, the way back
    points = [(float(i), 0.0) for i in range(11)] + [(10.5 - i, 0.0) for i in range(11)]
    back = make_trajectory(TableTrajectory(kind="table", points=tuple(points)))
    e = path_errors(back, 5.2, 0.1, 0.0)
    assert int(e.index) == 5 and float(e.lateral_m) == pytest.approx(0.1)
    e = path_errors(back, 5.2, 0.1, math.pi, hint_index=16, window=1)  # 16: from 5.5 to 4.5
    assert int(e.index) == 16 and float(e.lateral_m) == pytest.approx(-0.1) and abs(float(e.heading_rad)) < 1e-12
    assert int(path_errors(back, 5.2, 0.1, math.pi, hint_index=16).index) == 16  # by arc, 5 m either side


def test_a_nan_position_gives_nan_errors_the_same_way_one_or_many() -> None:
    traj = make_trajectory(TableTrajectory(kind="table", points=_straight_then_arc()))
    one = path_errors(traj, math.nan, 0.0, 0.0, 10)
    many = path_errors(traj, np.array([math.nan, 5.0]), np.array([0.0, 0.0]), np.zeros(2), np.array([10, 10]))
    assert math.isnan(float(one.lateral_m)) and int(one.index) == int(many.index[0])
    assert math.isnan(float(many.lateral_m[0])) and float(many.lateral_m[1]) == 0.0


def test_bad_window_is_refused() -> None:
    traj = make_trajectory(TableTrajectory(kind="table", points=_straight_then_arc()))
    with pytest.raises(ValueError, match="window"):
        path_errors(traj, 1.0, 0.0, 0.0, 3, -2)


def test_the_compiled_search_and_preview_never_compile_in_a_cycle(params: LeanSteerParams) -> None:
    """Making a trajectory and a tracker loads (or compiles) the one-vehicle kernels; what a
    pipeline's cycle passes (floats, an int hint or None, its speed) then takes that signature."""
    from core.control import path as path_module
    from core.control import trajectory as trajectory_module

    traj = make_trajectory(TableTrajectory(kind="table", points=_straight_then_arc()))
    tracker = PathTracker.build(params, PathLQR(q_lateral=1.0, q_heading=1.0, r=1.0), PdGains(1.0, 3.0))
    search, preview = trajectory_module._polyline_vehicle, path_module._preview_terms
    before = (list(search.signatures), list(preview.signatures))
    assert len(before[0]) >= 1 and len(before[1]) == 1
    hint: int | None = None
    for x in (0.0, 12.5, 29.9, 31.0, 33.5):
        e = path_errors(traj, x, 0.1, 0.05, hint)
        hint = int(e.index)
        path_tracking(e, 0.01, 0.0, 0.02, 2.5, tracker)
        path_tracking(e, 0.01, 0.0, 0.02, 0.0, tracker)
    e = path_errors(traj, 5.0, 0.0, 0.0, np.int64(3))
    path_tracking(e, 0.0, 0.0, 0.0, 1.0, tracker)
    assert (list(search.signatures), list(preview.signatures)) == before


def test_one_vehicles_preview_is_the_former_numpy_sum_bit_for_bit(params: LeanSteerParams) -> None:
    """The compiled terms summed by numpy's dot equal the numpy formulation they replaced, on
    random curvature lists: runs of one value (a table's arcs), zeros of both signs, every
    segment a change (a sampled curve), changes behind the vehicle and beyond the horizon.

    atan is libm's here (``math.atan``, what the kernel calls): numpy's ``arctan`` is the same
    function on x86 without AVX-512 (where the golden runs are made) but SVML's with it."""
    from core.control.path import PREVIEW_DT_S

    tracker = PathTracker.build(params, PathLQR(q_lateral=1.0, q_heading=1.0, r=1.0), PdGains(1.0, 3.0))

    def numpy_preview(curvature: float, ahead: np.ndarray, ahead_m: np.ndarray, speed: float) -> float:
        kappa = np.concatenate(([curvature], ahead))
        nz = np.flatnonzero(kappa[1:] != kappa[:-1])
        if nz.size == 0:
            return 0.0
        v = max(abs(speed), 1e-6)
        last = tracker.preview.shape[1] - 1
        pos = np.maximum(ahead_m[nz], 0.0) * (1.0 / (v * PREVIEW_DT_S))
        keep = pos < last
        pos, nz = pos[keep], nz[keep]
        scale = tracker.wheelbase_m / tracker.sin_lambda
        atan = np.vectorize(math.atan, otypes=[np.float64])
        d = atan(kappa[nz + 1] * scale) - atan(kappa[nz] * scale)
        j = pos.astype(np.int64)
        f = pos - j
        i, w = tracker._bracket(v)
        lo, hi = tracker.preview[i], tracker.preview[i + 1]
        k_lo = lo[j] + (lo[j + 1] - lo[j]) * f
        k_hi = hi[j] + (hi[j + 1] - hi[j]) * f
        return float((k_lo + (k_hi - k_lo) * w) @ d)

    rng = np.random.default_rng(5)
    for case in range(300):
        n = int(rng.integers(1, 400))
        values = rng.choice([0.0, -0.0, 0.2, -0.2, 0.05], size=n) if case % 3 == 0 else rng.normal(0, 0.1, size=n)
        if case % 3 == 1:
            values = np.repeat(values[: max(1, n // 20)], 20)[:n]
        ahead = np.ascontiguousarray(values, dtype=np.float64)
        ahead_m = np.cumsum(rng.uniform(0.0, 0.4, size=len(ahead))) - rng.uniform(0.0, 0.3)
        curvature = float(rng.choice([0.0, -0.0, float(ahead[0]), 0.1]))
        speed = float(rng.choice([0.0, 0.3, 2.6, 3.0, 7.7, 20.0, -3.0]))
        got, want = tracker._preview_scalar(curvature, ahead, ahead_m, speed), numpy_preview(
            curvature, ahead, ahead_m, speed)
        assert np.float64(got).tobytes() == np.float64(want).tobytes(), (case, got, want)

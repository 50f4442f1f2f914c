"""The red bike on Autobike's AstaZero rosette reference (Reference_trajectory.csv) in sim."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from core.autobike.trajectory_file import read_trajectory_csv
from core.closedloop import run_closed_loop, with_overrides
from core.config import TableTrajectory, load_config
from core.control.trajectory import Trajectory, make_trajectory, path_errors

ROSETTE = Path("autobike-sessions") / "astazero-2024-08-29-rosette-r10" / "Reference_trajectory.csv"
G = 9.81


def _rosette(shared_reference: Path) -> tuple[Path, Trajectory]:
    path = shared_reference / ROSETTE
    return path, make_trajectory(TableTrajectory(kind="table", file=str(path)))


def _followed(traj: Trajectory, xs: np.ndarray, ys: np.ndarray, yaws: np.ndarray, window: int | None = None):
    """Index, lateral and heading error along a trajectory of positions, each search hinted by the last."""
    hint: int | None = 0
    out = []
    for x, y, yaw in zip(xs.tolist(), ys.tolist(), yaws.tolist(), strict=True):
        e = path_errors(traj, x, y, yaw, hint, window)
        hint = int(e.index)
        out.append((hint, float(e.lateral_m), float(e.heading_rad)))
    return np.array(out)


@pytest.mark.reference
def test_the_rosette_is_searched_in_order(shared_reference: Path) -> None:
    # a vehicle 0.3 m left of the path, driven along it: the search keeps to its own pass
    _, traj = _rosette(shared_reference)
    p, d = traj.points, np.diff(traj.points, axis=0)
    h = np.arctan2(d[:, 1], d[:, 0])
    mid = p[:-1] + 0.5 * d + 0.3 * np.column_stack([-np.sin(h), np.cos(h)])
    got = _followed(traj, mid[:, 0], mid[:, 1], h)
    assert np.all(np.diff(got[:, 0]) >= 0), "the closest segment went back"
    np.testing.assert_allclose(got[:, 0], np.arange(len(h)))
    assert np.max(np.abs(got[:, 1] - 0.3)) < 1e-6
    # the old search (200 segments, 60 m here) jumps to the other passes through the centre
    old = _followed(traj, mid[:, 0], mid[:, 1], h, window=200)
    assert np.max(np.abs(old[:, 2])) > 1.0


@pytest.mark.reference
def test_a_petal_in_steady_turn_is_within_the_red_bike_limits(shared_reference: Path, configs_dir: Path) -> None:
    path, traj = _rosette(shared_reference)
    table = read_trajectory_csv(path)
    vref = min(table.vref_m_s)  # 2.6 m/s on the petals (3.0 on the lead-in)
    assert traj.curvature is not None
    petal = np.abs(traj.curvature[np.abs(traj.curvature) > 0.1])
    kappa = float(np.median(petal))
    assert kappa == pytest.approx(0.204, abs=0.002)  # radius 4.9 m
    cfg = load_config(configs_dir / "bicycle-red.yaml")
    v = cfg.vehicle
    b, lam = v.lr_m + v.lf_m, math.radians(v.lambda_deg)  # type: ignore[union-attr]
    roll = math.degrees(math.atan(vref**2 * kappa / G))
    steer = math.degrees(math.atan(b * kappa / math.sin(lam)))
    rt = cfg.control.roll_tracking
    assert rt is not None and cfg.motors.steering is not None
    print(f"petal: kappa {kappa:.4f} 1/m (R {1 / kappa:.2f} m), at Vref {vref} m/s roll {roll:.1f} deg "
          f"(limit {rt.max_roll_ref_deg}), steer {steer:.1f} deg (limit {cfg.motors.steering.max_steer_angle_deg})")
    assert roll < rt.max_roll_ref_deg and steer < cfg.motors.steering.max_steer_angle_deg
    # what is not a steady turn: the curvature steps from 0 to +-kappa where a petal starts,
    # and the heading turns by 11.4 deg at one point where a petal ends (55 times)
    d = np.diff(traj.points, axis=0)
    kinks = np.degrees(np.abs(np.angle(np.exp(1j * np.diff(np.arctan2(d[:, 1], d[:, 0]))))))
    assert np.sum(kinks > 10.0) == 55 and np.max(kinks) == pytest.approx(11.4, abs=0.05)


def _run(shared_reference: Path, configs_dir: Path, speed: float, duration_s: float):
    path, traj = _rosette(shared_reference)
    cfg = with_overrides(load_config(configs_dir / "bicycle-red.yaml"),
                         updates={"trajectory.shape": {"kind": "table", "file": str(path)}}, speed_m_s=speed)
    result = run_closed_loop(cfg, duration_s=duration_s, speed_m_s=speed)
    tr = result.trace
    followed = _followed(traj, tr.array("x_m"), tr.array("y_m"), tr.array("yaw_rad"))
    lat = followed[:, 1]
    return result, followed[:, 0].astype(int), float(np.sqrt(np.mean(lat**2)))


def _at_vref(
    shared_reference: Path, configs_dir: Path, duration_s: float | None, off_steer_limit: bool = False
) -> None:
    path, traj = _rosette(shared_reference)
    assert traj.arc_m is not None
    length = float(traj.arc_m[-1])
    speed = read_trajectory_csv(path).reference_speed_m_s  # as ``scooterdeck sim --trajectory-file``: 2.6 m/s
    duration = length / speed if duration_s is None else duration_s
    result, segment, rms = _run(shared_reference, configs_dir, speed, duration)
    m = result.metrics
    at_limit = np.asarray(result.trace.steer_limit_hit, dtype=bool)
    # the petals begin where the lead-in's straight ends: the first segment that turns
    d = np.diff(traj.points, axis=0)
    turn = np.abs(np.angle(np.exp(1j * np.diff(np.arctan2(d[:, 1], d[:, 0])))))
    first_curved = int(np.argmax(turn > 1e-6)) + 1
    on_petals = segment >= first_curved
    hits, petal_hits = int(np.sum(at_limit)), int(np.sum(at_limit & on_petals))
    print(f"rosette at {speed:.2f} m/s: {speed * m.duration_s:.0f} of {length:.0f} m in {m.duration_s:.0f} s, "
          f"fell {m.fell}, RMS lateral error {rms:.3f} m, max roll {m.max_abs_roll_deg:.1f} deg, "
          f"steer limit hit in {hits} cycles ({petal_hits} past the lead-in's "
          f"{float(traj.arc_m[first_curved]):.0f} m)")
    assert not m.fell and m.stop_reason is None
    assert m.duration_s == pytest.approx(duration, abs=0.05)
    # bound: a pass lost at the centre costs metres (3 m before the in-order search); 0.5 m
    # is a tenth of the petal's radius and leaves room for the transients at the kinks and
    # curvature steps, which no tracker follows with zero error
    assert rms < 0.5
    if off_steer_limit:
        # the preview starts each lean before its petal: a steady petal needs 13.4 of the 30 deg
        # of steer, and no entry needs the rest (without it: 966 cycles at the limit, then the fall).
        # The start on the lead-in's straight (the estimator and the balancing taking up the
        # initial roll, about a second) may touch the limit: no petal is involved there.
        assert petal_hits == 0


@pytest.mark.reference
def test_the_red_bike_follows_the_rosette_at_vref_for_120_s(shared_reference: Path, configs_dir: Path) -> None:
    # the lead-in and about 9 petals (312 m); before the two fixes in core/control/trajectory.py
    # the bike fell at 35-60 s entering a petal
    _at_vref(shared_reference, configs_dir, 120.0)


@pytest.mark.reference
@pytest.mark.slow
@pytest.mark.timeout(1800)  # 705 s simulated: about 2.5 min of one quiet core
def test_the_red_bike_follows_the_whole_rosette_at_vref(shared_reference: Path, configs_dir: Path) -> None:
    # all 55 petals (1832 m); without the tracker's curvature preview (core/control/path.py)
    # it fell at 222 s entering the 17th petal, the steering at its limit
    _at_vref(shared_reference, configs_dir, None, off_steer_limit=True)

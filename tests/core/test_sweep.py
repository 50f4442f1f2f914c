"""core.sweep: the verdicts, the grid, full cycle = sim, same results wherever the runs go (local, Dask)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from core.closedloop import run_closed_loop
from core.config import load_config
from core.sweep import (
    QUIET_DEG,
    RunRecord,
    SweepOutcome,
    SweepScenario,
    classify,
    min_stable_speed,
    run_tasks,
    scenario_config,
    sweep,
    sweep_scenarios,
)

CONFIGS = Path(__file__).parents[2] / "configs"


def record(angle_deg: np.ndarray, fell: bool = False) -> RunRecord:
    t = np.arange(len(angle_deg)) * 0.01
    return RunRecord(t_s=t, angle_rad=np.radians(angle_deg), fell=fell, fall_time_s=t[-1] if fell else None)


def test_classify_looks_at_the_push_alone() -> None:
    t = np.arange(2000) * 0.01
    forced = 10.0 * (t / t[-1]) * np.sin(1.2 * t)  # a reference response that grows along the run
    decaying = 2.0 * np.exp(-0.5 * t) * np.cos(2.0 * t)
    growing = 2.0 * np.exp(0.05 * t) * np.cos(2.0 * t)
    # the growing forced part is in both runs: only the push's own response decides
    assert classify(record(forced + decaying), record(forced)) == (True, pytest.approx(abs(decaying[-1])))
    assert classify(record(forced + growing), record(forced))[0] is False
    # a response that never leaves the noise floor has died out
    assert classify(record(forced + 0.5 * QUIET_DEG * np.cos(t)), record(forced))[0] is True
    # a fall of either run is never stable, however small the difference
    assert classify(record(forced, fell=True), record(forced))[0] is False
    assert classify(record(forced), record(forced, fell=True))[0] is False


def test_min_stable_speed_is_where_everything_faster_balances() -> None:
    def o(v: float, ok: bool) -> SweepOutcome:
        return SweepOutcome(v, 1.0, 1.0, ok, not ok, None, 0.0, 0.0)

    assert min_stable_speed([o(1.0, False), o(1.5, True), o(2.0, False), o(2.5, True), o(3.0, True)]) == 2.5
    assert min_stable_speed([o(1.0, True), o(2.0, True)]) == 1.0
    assert min_stable_speed([o(1.0, True), o(2.0, False)]) is None


def test_grid_order_and_gain_paths() -> None:
    pd = load_config(CONFIGS / "escooter.yaml")
    grid = sweep_scenarios(pd, [2.0, 3.0], [1.0, 1.3], [3.0])
    assert [(s.index, s.speed_m_s, s.kp, s.kd) for s in grid] == [
        (0, 2.0, 1.0, 3.0),
        (1, 2.0, 1.3, 3.0),
        (2, 3.0, 1.0, 3.0),
        (3, 3.0, 1.3, 3.0),
    ]
    c = scenario_config(pd, grid[1])
    assert c.control.balance is not None and (c.control.balance.kp, c.control.balance.kd) == (1.3, 3.0)
    assert c.trajectory.reference_speed_m_s == 2.0
    cascade = load_config(CONFIGS / "bicycle-red.yaml")  # kp, kd: the cascade's outer and inner P
    c = scenario_config(cascade, SweepScenario(0, 2.5, 1.1, 2.5))
    assert c.control.roll_tracking is not None
    assert (c.control.roll_tracking.outer_kp, c.control.roll_tracking.inner_kp) == (1.1, 2.5)
    with pytest.raises(ValueError, match="lean-steer"):
        sweep_scenarios(load_config(CONFIGS / "segway.yaml"), [1.0], [1.0], None)


def test_a_full_cycle_scenario_is_a_sim_run() -> None:
    """The sweep's pushed run is run_closed_loop with the same speed, push and seed: same numbers."""
    cfg = load_config(CONFIGS / "escooter.yaml")
    (o,) = sweep(cfg, [2.7], duration_s=3.0, initial_angle_deg=3.0, seed=5, workers=1)
    r = run_closed_loop(cfg, duration_s=3.0, speed_m_s=2.7, initial_roll_deg=3.0, seed=5)
    assert o.max_abs_angle_deg == pytest.approx(r.metrics.max_abs_roll_deg, abs=1e-9)
    assert o.fell == r.metrics.fell


def test_the_same_results_in_one_process_in_a_pool_and_on_dask() -> None:
    """Two workers of an in-process Dask LocalCluster, a local pool and one process agree exactly."""
    distributed = pytest.importorskip("distributed", reason="dask.distributed is a dependency: pip install -e .")
    cfg = load_config(CONFIGS / "bicycle-red.yaml")
    speeds = [1.0, 2.4, 3.1]
    serial = sweep(cfg, speeds, duration_s=2.0, workers=1)
    pool = sweep(cfg, speeds, duration_s=2.0, workers=2)
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=False, dashboard_address="127.0.0.1:0"
    ) as c:
        seen: list[tuple[float, float]] = []
        on_dask = sweep(
            cfg, speeds, duration_s=2.0, scheduler=c.scheduler_address, progress=lambda d, n: seen.append((d, n))
        )
    assert [o.speed_m_s for o in serial] == speeds
    assert serial == pool == on_dask
    assert seen[0] == (0, 6) and seen[-1] == (6, 6)  # every run reported, pushed and twin
    assert len({o.max_abs_angle_deg for o in serial}) == 3  # three different runs, not one repeated


def test_ideal_mode_runs_the_pipelines_laws_on_arrays() -> None:
    """--ideal: the same verdicts per scenario whether swept together or one by one."""
    cfg = load_config(CONFIGS / "escooter.yaml")
    for follow in (True, False):
        together = sweep(cfg, [2.5], kp=[1.0, 1.3], kd=[1.2, 3.0], duration_s=8.0, ideal=True, follow=follow)
        alone = [
            sweep(cfg, [2.5], kp=[o.kp], kd=[o.kd], duration_s=8.0, ideal=True, follow=follow)[0] for o in together
        ]
        for a, b in zip(together, alone, strict=True):
            assert a.stable == b.stable and a.max_abs_angle_deg == pytest.approx(b.max_abs_angle_deg, abs=1e-9)
    assert [(o.kp, o.kd) for o in together] == [(1.0, 1.2), (1.0, 3.0), (1.3, 1.2), (1.3, 3.0)]
    # the balancing loop alone: kd 1.2 is below the linear boundary (1.46 at kp 1.3), kd 3 above
    assert [o.stable for o in together] == [False, True, False, True]


def test_segway_speed_sweep_both_modes() -> None:
    cfg = load_config(CONFIGS / "segway.yaml")
    # the configured outer speed loop (velocity_kp 0.1 rad s/m) reaches 2 m/s in about 8 s
    for ideal in (True, False):
        out = sweep(cfg, [0.0, 1.0, 2.0], duration_s=8.0 if ideal else 4.0, ideal=ideal)
        assert [o.speed_m_s for o in out] == [0.0, 1.0, 2.0]
        assert all(o.stable and not o.fell for o in out), (ideal, out)


def test_refuses_what_it_cannot_sweep() -> None:
    with pytest.raises(ValueError, match="analysis model"):
        sweep(load_config(CONFIGS / "benchmark-bicycle.yaml"), [1.0])
    with pytest.raises(ValueError, match="positive"):
        sweep(load_config(CONFIGS / "escooter.yaml"), [1.0], duration_s=math.nan)
    with pytest.raises(ValueError, match="at least one speed"):
        sweep(load_config(CONFIGS / "escooter.yaml"), [])


_WARMED: list[str] = []


def _warm_flag() -> None:
    _WARMED.append("warm")


def _square_and_warmed(x: int) -> tuple[int, tuple[str, ...]]:
    return x * x, tuple(_WARMED)


def test_run_tasks_warms_once_hands_out_in_order_and_returns_in_task_order() -> None:
    """A pool's workers start warmed (forked after ``warm`` on Linux, else each ran it), the tasks
    go out in ``order`` and the results come back in the tasks' order."""
    _WARMED.clear()
    out = run_tasks(_square_and_warmed, [1, 2, 3, 4], workers=2, warm=_warm_flag, order=[3, 2, 1, 0])
    assert [r[0] for r in out] == [1, 4, 9, 16]
    assert all(r[1] == ("warm",) for r in out)  # every worker saw one warm-up
    serial = run_tasks(_square_and_warmed, [5, 6], workers=1, order=[1, 0])
    assert [r[0] for r in serial] == [25, 36]
    with pytest.raises(ValueError, match="permutation"):
        run_tasks(_square_and_warmed, [1, 2], workers=2, order=[0, 0])

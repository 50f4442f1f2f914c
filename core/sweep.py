"""Speed and gain sweeps (S1 sec. 4.1, appendix C): many closed-loop scenarios, one verdict each.

A sweep is a list of scenarios in grid order (every speed, then every kp, then every kd:
``sweep_scenarios``). Each is run twice, with the same seed: once pushed (the vehicle
starts leaning ``initial_angle_deg``, roll for lean-steer vehicles, pitch for the segway)
and once, its twin, without the push. Two modes run them:

- **full cycle** (default): each run is a ``core.closedloop.run_closed_loop``, exactly what
  ``scooterdeck sim --speed V --initial-roll-deg A --seed S`` runs: the simulated devices,
  the estimator in the loop, the configured controller following the configured
  trajectory, the supervisor's limits. The runs are spread over processes
  (``concurrent.futures``, one per core) or, with ``scheduler``, over a Dask cluster
  (``dask.distributed``); the results do not depend on where they ran.
- **ideal** (``ideal=True``): all scenarios at once on the vectorized true-state batch
  (``core.sim.batch``): no sensors, no estimator, no actuator lag, constant speed. The
  controller calls the same control-law functions as the pipeline (``core.control.path``
  ``path_tracking``, ``balance.balance_pd`` / ``cascade.cascade_steer_rate``,
  ``balance.limit_steer_rate``; the segway's ``core.control.segway`` laws) on arrays of
  scenarios.

One definition of the verdicts serves both (``classify``):

- ``fell``: the pushed run reached the roll (pitch) limit where the supervisor stops a run,
  ``safety.max_roll_deg`` (``max_pitch_deg``), or the simulated vehicle fell;
- ``stable``: neither the pushed run nor its twin fell, and the push died out: the largest
  |angle difference| between the two over the last quarter of the run is below
  ``DECAY_RATIO`` of the largest over the first quarter, or below ``QUIET_DEG``.

Comparing with the twin measures the response to the push alone (the motion's own
stability), so neither a reference that changes along the trajectory (the ascending sine's
growing curves), nor the estimator's start-up, nor sensor noise (the same in both runs,
same seed) reads as instability.
"""

from __future__ import annotations

import functools
import math
import multiprocessing
import os
import sys
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import numpy.typing as npt

from core.config import LEAN_STEER_KINDS, ScooterdeckConfig

FloatArray = npt.NDArray[np.float64]

INITIAL_ANGLE_DEG = 2.0
"""The push each sweep scenario starts with: roll (lean-steer) or pitch (segway), deg."""
DECAY_RATIO = 0.5
"""Stable: the push's effect over the last quarter is below this fraction of the first quarter's."""
QUIET_DEG = 0.25
"""...or below this (deg): a push response smaller than the sensors' noise has died out."""

Progress = Callable[[float, float], None]
"""``progress(done, total)``: runs finished (full cycle) or simulated seconds (ideal)."""


@dataclass(frozen=True)
class SweepScenario:
    """One point of the grid: its place in the output, speed (m/s) and balancing gains."""

    index: int
    speed_m_s: float
    kp: float
    kd: float


@dataclass(frozen=True)
class SweepOutcome:
    """One scenario of a sweep: its speed and gains, whether it balanced, and how."""

    speed_m_s: float
    kp: float
    kd: float
    stable: bool
    fell: bool
    fall_time_s: float | None
    max_abs_angle_deg: float
    final_error_deg: float

    def as_json(self) -> dict[str, Any]:
        return {
            "speed_m_s": round(self.speed_m_s, 6),
            "kp": round(self.kp, 6),
            "kd": round(self.kd, 6),
            "stable": self.stable,
            "fell": self.fell,
            "fall_time_s": None if self.fall_time_s is None else round(self.fall_time_s, 4),
            "max_abs_angle_deg": round(self.max_abs_angle_deg, 4),
        }


@dataclass(frozen=True)
class RunRecord:
    """What a sweep keeps of one run: the true angle over time (rad) and whether it fell."""

    t_s: FloatArray
    angle_rad: FloatArray
    fell: bool
    fall_time_s: float | None


# --------------------------------------------------------------------------- the verdicts


def classify(pushed: RunRecord, twin: RunRecord) -> tuple[bool, float]:
    """(stable, final |angle difference| deg) of a pushed run and its twin; see the module docstring."""
    n = min(len(pushed.angle_rad), len(twin.angle_rad))
    if n == 0:
        return False, math.inf
    d = np.degrees(np.abs(pushed.angle_rad[:n] - twin.angle_rad[:n]))
    if pushed.fell or twin.fell:
        return False, float(d[-1])
    quarter = max(1, n // 4)
    first, last = float(d[:quarter].max()), float(d[-quarter:].max())
    return bool(last < DECAY_RATIO * first or last < QUIET_DEG), float(d[-1])


def outcome(scenario: SweepScenario, pushed: RunRecord, twin: RunRecord) -> SweepOutcome:
    stable, final = classify(pushed, twin)
    return SweepOutcome(
        speed_m_s=scenario.speed_m_s,
        kp=scenario.kp,
        kd=scenario.kd,
        stable=stable,
        fell=pushed.fell,
        fall_time_s=pushed.fall_time_s,
        max_abs_angle_deg=float(np.degrees(np.max(np.abs(pushed.angle_rad)))) if len(pushed.angle_rad) else 0.0,
        final_error_deg=final,
    )


def min_stable_speed(outcomes: list[SweepOutcome]) -> float | None:
    """The lowest swept speed from which every faster speed swept was stable (None: none)."""
    by_speed = sorted(outcomes, key=lambda o: o.speed_m_s)
    best: float | None = None
    for o in reversed(by_speed):
        if not o.stable:
            break
        best = o.speed_m_s
    return best


# --------------------------------------------------------------------------- the grid


def gain_paths(config: ScooterdeckConfig) -> tuple[str, str]:
    """The config fields a sweep's kp and kd set (pd: control.balance; cascade/path: roll_tracking).

    For the cascade, kp is the outer P and kd the inner P: S1 app. C.2's "P" and "D".
    """
    if config.control.active == "pd":
        return "control.balance.kp", "control.balance.kd"
    return "control.roll_tracking.outer_kp", "control.roll_tracking.inner_kp"


def configured_gains(config: ScooterdeckConfig) -> tuple[float, float]:
    """The configured (kp, kd) of ``gain_paths`` (0, 0 for the segway: its sweeps vary speed only)."""
    if config.vehicle.kind not in LEAN_STEER_KINDS:
        return 0.0, 0.0
    if config.control.active == "pd":
        balance = config.control.balance
        if balance is None:
            raise ValueError("control.balance: required by the pd controller")
        return balance.kp, balance.kd
    rt = config.control.roll_tracking
    if rt is None:
        raise ValueError(f"control.roll_tracking: required by the {config.control.active} controller")
    return rt.outer_kp, rt.inner_kp


def sweep_scenarios(
    config: ScooterdeckConfig, speeds_m_s: Sequence[float], kp: Sequence[float] | None, kd: Sequence[float] | None
) -> list[SweepScenario]:
    """Every (speed, kp, kd), speeds outermost; kp/kd default to the configured gains."""
    if not speeds_m_s:
        raise ValueError("a sweep needs at least one speed")
    base_kp, base_kd = configured_gains(config)
    lean = config.vehicle.kind in LEAN_STEER_KINDS
    if not lean and (kp or kd):
        raise ValueError("gain sweeps are for the lean-steer balancing controllers")
    kps = list(kp) if kp else [base_kp]
    kds = list(kd) if kd else [base_kd]
    grid = [(float(v), float(a), float(b)) for v in speeds_m_s for a in kps for b in kds]
    return [SweepScenario(i, v, a, b) for i, (v, a, b) in enumerate(grid)]


def scenario_config(config: ScooterdeckConfig, scenario: SweepScenario) -> ScooterdeckConfig:
    """The config one run uses: the scenario's speed and gains set, validated.

    A scenario faster than ``safety.max_speed_m_s`` raises that limit to its own speed (the
    supervisor refuses to start a run commanded beyond it, and the pipeline clamps its
    speed reference there): a sweep studies the vehicle at the speeds asked, as S1 did to
    8 m/s. Nothing else of the safety config changes.
    """
    from core.closedloop import with_overrides

    updates: dict[str, Any] = {}
    if abs(scenario.speed_m_s) > config.safety.max_speed_m_s:
        updates["safety.max_speed_m_s"] = abs(scenario.speed_m_s)
    if config.vehicle.kind in LEAN_STEER_KINDS:
        base = configured_gains(config)
        if (scenario.kp, scenario.kd) != base:
            kp_path, kd_path = gain_paths(config)
            updates.update({kp_path: scenario.kp, kd_path: scenario.kd})
        return with_overrides(config, speed_m_s=scenario.speed_m_s, updates=updates)
    return with_overrides(config, updates=updates) if updates else config


# --------------------------------------------------------------------------- full cycle


@dataclass(frozen=True)
class FullRun:
    """One run of the full cycle: everything a worker process needs (picklable)."""

    config: ScooterdeckConfig
    scenario: SweepScenario
    pushed: bool
    initial_angle_deg: float
    duration_s: float
    seed: int | None
    follow: bool = True


def run_full(run: FullRun) -> RunRecord:
    """One full-cycle run (``core.closedloop.run_closed_loop``), as ``scooterdeck sim`` runs it."""
    from core.closedloop import run_closed_loop

    config = scenario_config(run.config, run.scenario)
    lean = config.vehicle.kind in LEAN_STEER_KINDS
    angle = run.initial_angle_deg if run.pushed else 0.0
    result = run_closed_loop(
        config,
        duration_s=run.duration_s,
        speed_m_s=run.scenario.speed_m_s,
        initial_roll_deg=angle if lean else 0.0,
        initial_pitch_deg=0.0 if lean else angle,
        seed=run.seed,
        follow_trajectory=run.follow,
    )
    m = result.metrics
    angle_rad = result.trace.array("roll_rad" if lean else "pitch_rad")
    return RunRecord(
        t_s=np.asarray(result.trace.t_s, dtype=np.float64),
        angle_rad=angle_rad,
        fell=m.fell,
        fall_time_s=m.duration_s if m.fell else None,
    )


def warm_up(run: FullRun) -> None:
    """Run the first two control cycles of ``run``: what any run of the sweep first spends.

    The imports (numpy, scipy, python-control, the pydantic models), the path tracker's LQR
    schedule (cached per process), the compiled physics (numba's cache loaded) and the
    first-call costs are paid once here instead of in every worker: a local pool forks its
    workers from a warmed process (``run_tasks``). A failure is left to the run itself to
    report (with its own message); here it only means nothing was warmed.
    """
    period = run.config.tasks.control_period_s
    try:
        run_full(replace(run, duration_s=2 * period))
    except Exception:  # the real run raises it again, where it is reported
        return


def default_workers() -> int:
    """Processes for a local sweep: the cores this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def _local_pool(count: int, warm: Callable[[], None] | None) -> ProcessPoolExecutor:
    """``count`` worker processes, warmed: forked from this process after ``warm()`` where fork is
    safe (Linux; no thread of ours runs yet, see ``run_tasks``), else each running ``warm`` first."""
    if sys.platform.startswith("linux") and "fork" in multiprocessing.get_all_start_methods():
        if warm is not None:
            warm()
        return ProcessPoolExecutor(max_workers=count, mp_context=multiprocessing.get_context("fork"))
    return ProcessPoolExecutor(max_workers=count, initializer=warm)


def run_tasks(
    fn: Callable[[Any], Any],
    tasks: Sequence[Any],
    *,
    scheduler: str | None = None,
    workers: int | None = None,
    progress: Progress | None = None,
    warm: Callable[[], None] | None = None,
    order: Sequence[int] | None = None,
) -> list[Any]:
    """``[fn(t) for t in tasks]``, in that order, run locally (processes) or on a Dask scheduler.

    ``scheduler`` is a Dask scheduler address (``tcp://host:8786``): the tasks go to that
    cluster's workers, which must be able to import ``core`` (the same scooterdeck
    installed). Otherwise ``workers`` processes (default: this machine's cores; 1 runs in
    this process), one pool for all the tasks, each process warmed once by ``warm`` (a
    picklable callable; see ``_local_pool``). ``order``: the order to hand the tasks out in
    (the longest first balances the cores best); the results come back in the order of the
    tasks whatever finished first. ``progress(done, total)`` is first called once the
    workers exist (so a progress bar's thread never runs while they are forked).
    """
    n = len(tasks)
    results: list[Any] = [None] * n
    done = 0
    sequence = list(range(n)) if order is None else list(order)
    if sorted(sequence) != list(range(n)):
        raise ValueError("order must be a permutation of the tasks' indices")
    if scheduler is not None:
        from distributed import Client
        from distributed import as_completed as dask_completed

        if progress is not None:
            progress(0, n)
        with Client(scheduler, timeout="30s") as client:  # type: ignore[no-untyped-call]
            futures = client.map(fn, [tasks[i] for i in sequence], pure=False)
            index = {f.key: i for i, f in zip(sequence, futures, strict=True)}
            for future in dask_completed(futures):  # type: ignore[no-untyped-call]
                results[index[future.key]] = future.result()
                done += 1
                if progress is not None:
                    progress(done, n)
        return results
    count = min(workers or default_workers(), n)
    if count <= 1:
        if progress is not None:
            progress(0, n)
        for i in sequence:
            results[i] = fn(tasks[i])
            done += 1
            if progress is not None:
                progress(done, n)
        return results
    with _local_pool(count, warm) as pool:
        pending = {pool.submit(fn, tasks[i]): i for i in sequence}
        if progress is not None:
            progress(0, n)
        for future in as_completed(pending):
            results[pending[future]] = future.result()
            done += 1
            if progress is not None:
                progress(done, n)
    return results


# --------------------------------------------------------------------------- ideal (batch)


def _lean_ideal_controller(
    config: ScooterdeckConfig, kp: FloatArray, kd: FloatArray, follow: bool
) -> Callable[[float, FloatArray], FloatArray]:
    """The pipeline's lean-steer control laws on the true state (N, 7) of N scenarios.

    As ``core.control.pipelines.LeanSteerPipeline`` in ``run`` with the operator's turn 0:
    the roll reference from ``path_tracking`` when following the trajectory (always for
    ``path``; one gain schedule per (kp, kd) pair: the path LQR is designed around the
    balancing loop), otherwise 0; clipped; the balancing law of the configured controller
    with the scenarios' gains; the steering limit.
    """
    from core.config import LeanSteerVehicle
    from core.control.balance import PdGains, SteerLimits, balance_pd, limit_steer_rate
    from core.control.cascade import CascadeGains, cascade_steer_rate, clip_roll_ref, equivalent_pd
    from core.control.path import PathTracker, path_tracking
    from core.control.pipelines import DEFAULT_MAX_ROLL_REF_DEG, DEFAULT_PATH_LQR
    from core.control.trajectory import make_trajectory, path_errors
    from core.models.leansteer import LeanSteerParams

    assert isinstance(config.vehicle, LeanSteerVehicle)
    params = LeanSteerParams.from_vehicle(config.vehicle)
    traj = make_trajectory(config.trajectory.shape)
    limits = SteerLimits.from_config(config)
    rt = config.control.roll_tracking
    max_ref = math.radians(rt.max_roll_ref_deg if rt is not None else DEFAULT_MAX_ROLL_REF_DEG)
    weights = config.control.path_lqr or DEFAULT_PATH_LQR
    pd = config.control.active == "pd"
    follow = follow or config.control.active == "path"
    if pd:
        law_pd = PdGains(kp_1_s=kp, kd=kd)
        law_cascade = None
    else:
        assert rt is not None
        law_pd = None
        law_cascade = CascadeGains(outer_kp_1_s=kp, inner_kp=kd, inner_kd=rt.inner_kd, max_roll_ref_rad=max_ref)
    # one path tracker per distinct gain pair, built around the balancing loop it commands
    groups: dict[tuple[float, float], list[int]] = {}
    for i, pair in enumerate(zip(kp.tolist(), kd.tolist(), strict=True)):
        groups.setdefault(pair, []).append(i)
    trackers = []
    for (a, b), members in groups.items():
        inner = PdGains(a, b) if pd else equivalent_pd(CascadeGains(a, b, rt.inner_kd if rt else 0.0, max_ref))
        trackers.append((np.asarray(members), PathTracker.build(params, weights, inner)))
    hint: list[Any] = [None]

    def controller(t: float, x: FloatArray) -> FloatArray:
        roll, roll_rate, steer, speed = x[:, 3], x[:, 4], x[:, 5], x[:, 6]
        ref = np.zeros(len(x))
        if follow:
            ref = _path_reference(x, roll, roll_rate, steer, speed)
        ref = clip_roll_ref(ref, max_ref)
        if law_pd is not None:
            rate = balance_pd(roll, roll_rate, ref, law_pd)
        else:
            assert law_cascade is not None
            rate = cascade_steer_rate(roll, roll_rate, ref, law_cascade)[0]
        limited, _ = limit_steer_rate(rate, steer, limits)
        return limited[:, None]

    def _path_reference(
        x: FloatArray, roll: FloatArray, roll_rate: FloatArray, steer: FloatArray, speed: FloatArray
    ) -> FloatArray:
        errs = path_errors(traj, x[:, 0], x[:, 1], x[:, 2], hint[0])
        hint[0] = errs.index
        ref = np.empty(len(x))
        for members, tracker in trackers:
            ref[members] = path_tracking(
                errs.take(members), roll[members], roll_rate[members], steer[members], speed[members], tracker
            )
        return ref

    return controller


def _segway_ideal_controller(
    config: ScooterdeckConfig, speeds: FloatArray
) -> Callable[[float, FloatArray], FloatArray]:
    """The pipeline's segway laws on the true S0 state (N, 4), each commanded its speed from rest."""
    from core.config import SegwayVehicle
    from core.control.pipelines import SEGWAY_SPEED_RAMP_M_S2
    from core.control.segway import (
        BacksteppingGains,
        backstepping_step,
        pitch_reference,
        pole_placement_gain,
        pole_placement_torque,
    )
    from core.control.speed import ramp_toward
    from core.models.segway import SegwayParams

    assert isinstance(config.vehicle, SegwayVehicle)
    params = SegwayParams.from_vehicle(config.vehicle)
    wheels = config.motors.wheels
    assert wheels is not None
    max_total = 2.0 * wheels.torque_constant_nm_a * wheels.max_current_a * wheels.gear_ratio
    period = config.tasks.control_period_s
    target = speeds  # each scenario's limit is raised to its speed (scenario_config)
    state = {"v_ref": np.zeros(len(speeds)), "pos_ref": np.zeros(len(speeds)), "z1": np.zeros(len(speeds))}
    pole = config.control.active == "pole-placement"
    if pole:
        assert config.control.pole_placement is not None
        K = pole_placement_gain(params, config.control.pole_placement)
    else:
        bs = config.control.backstepping
        assert bs is not None
        gains = BacksteppingGains.from_config(bs, math.radians(max(1.0, config.safety.max_pitch_deg - 5.0)))

    def controller(t: float, x: FloatArray) -> FloatArray:
        # the pipeline's speed reference: ramp toward the command, position integrates it
        state["v_ref"] = np.asarray(ramp_toward(state["v_ref"], target, SEGWAY_SPEED_RAMP_M_S2, period))
        state["pos_ref"] = state["pos_ref"] + state["v_ref"] * period
        if pole:
            ref = np.column_stack([np.zeros(len(x)), np.zeros(len(x)), state["pos_ref"], state["v_ref"]])
            torque = pole_placement_torque(x, ref, K)
        else:
            theta_ref = pitch_reference(state["pos_ref"], x[:, 2], state["v_ref"], x[:, 3], gains)
            z1, torque = backstepping_step(state["z1"], x[:, 0], x[:, 1], theta_ref, period, gains, params)
            state["z1"] = np.asarray(z1)
        return np.clip(np.asarray(torque, dtype=np.float64), -max_total, max_total)[:, None]

    return controller


def _with_progress(
    controller: Callable[[float, FloatArray], FloatArray], progress: Progress | None, total_s: float
) -> Callable[[float, FloatArray], FloatArray]:
    if progress is None:
        return controller
    hook = progress

    def wrapped(t: float, x: FloatArray) -> FloatArray:
        hook(t, total_s)
        return controller(t, x)

    return wrapped


def run_ideal(
    config: ScooterdeckConfig,
    scenarios: Sequence[SweepScenario],
    *,
    duration_s: float,
    initial_angle_deg: float,
    follow: bool = True,
    progress: Progress | None = None,
) -> list[tuple[RunRecord, RunRecord]]:
    """(pushed, twin) records of every scenario, all batch-simulated at once on the true state."""
    from core.control.trajectory import make_trajectory
    from core.models.leansteer import LeanSteerParams
    from core.models.segway import SegwayParams
    from core.sim.batch import leansteer_initial_states, simulate_batch

    lean = config.vehicle.kind in LEAN_STEER_KINDS
    period = config.tasks.control_period_s
    # RK4 at half the control period (at most the simulator's physics step x 10): the
    # fastest closed-loop poles are near -13 /s (lean-steer) and -10 /s (segway), so
    # |lambda h| < 0.07 and the integration error is far below what decides stability
    dt = min(0.5 * period, 10.0 / config.simulation.physics_rate_hz)
    n = len(scenarios)
    v = np.array([s.speed_m_s for s in scenarios] * 2, dtype=np.float64)
    push = np.concatenate([np.full(n, math.radians(initial_angle_deg)), np.zeros(n)])
    if lean:
        kp = np.array([s.kp for s in scenarios] * 2, dtype=np.float64)
        kd = np.array([s.kd for s in scenarios] * 2, dtype=np.float64)
        traj = make_trajectory(config.trajectory.shape)
        x0 = leansteer_initial_states(v, roll_rad=push)
        x0[:, 2] = traj.start_heading_rad
        x0[:, 0], x0[:, 1] = traj.start[0], traj.start[1]
        res = simulate_batch(
            "leansteer",
            LeanSteerParams.from_config(config),
            x0,
            _with_progress(_lean_ideal_controller(config, kp, kd, follow), progress, duration_s),
            duration_s=duration_s,
            dt_s=dt,
            control_period_s=period,
            fall_angle_rad=math.radians(config.safety.max_roll_deg),
        )
        angle = res.x[:, :, 3]
    else:
        x0 = np.zeros((2 * n, 4))
        x0[:, 0] = push
        res = simulate_batch(
            "segway-s0",
            SegwayParams.from_config(config),
            x0,
            _with_progress(_segway_ideal_controller(config, v), progress, duration_s),
            duration_s=duration_s,
            dt_s=dt,
            control_period_s=period,
            fall_angle_rad=math.radians(config.safety.max_pitch_deg),
        )
        angle = res.x[:, :, 0]
    if progress is not None:
        progress(duration_s, duration_s)

    def record(i: int) -> RunRecord:
        ft = float(res.fall_time_s[i])
        fell = bool(res.fallen[i])
        keep = res.t_s <= ft + 1e-9 if fell else np.ones(len(res.t_s), dtype=bool)
        return RunRecord(t_s=res.t_s[keep], angle_rad=angle[keep, i], fell=fell, fall_time_s=ft if fell else None)

    return [(record(i), record(n + i)) for i in range(n)]


# --------------------------------------------------------------------------- the sweep


def sweep(
    config: ScooterdeckConfig,
    speeds_m_s: Sequence[float],
    *,
    kp: Sequence[float] | None = None,
    kd: Sequence[float] | None = None,
    duration_s: float = 20.0,
    initial_angle_deg: float = INITIAL_ANGLE_DEG,
    ideal: bool = False,
    follow: bool = True,
    seed: int | None = None,
    scheduler: str | None = None,
    workers: int | None = None,
    progress: Progress | None = None,
) -> list[SweepOutcome]:
    """Run every (speed, kp, kd) scenario and its twin; the outcomes in grid order.

    See the module docstring for the two modes and the verdicts. ``kp``/``kd`` default to
    the configured balancing gains (``gain_paths``); the segway sweeps speed only (each
    commanded from rest). ``seed`` (default ``simulation.seed``) is every full-cycle run's
    sensor seed. ``scheduler``/``workers``: where the full-cycle runs go (``run_tasks``).
    """
    if duration_s <= 0 or not math.isfinite(duration_s):
        raise ValueError("duration_s must be positive")
    if config.vehicle.kind not in (*LEAN_STEER_KINDS, "segway"):
        raise ValueError(f"a {config.vehicle.kind} has no simulator (it is an analysis model)")
    scenarios = sweep_scenarios(config, speeds_m_s, kp, kd)
    if ideal:
        pairs = run_ideal(
            config,
            scenarios,
            duration_s=duration_s,
            initial_angle_deg=initial_angle_deg,
            follow=follow,
            progress=progress,
        )
    else:
        tasks = [
            FullRun(config, s, pushed, initial_angle_deg, duration_s, seed, follow)
            for s in scenarios
            for pushed in (True, False)
        ]
        # the fastest speeds first: a run that falls ends early, and the slowest fall first,
        # so the short runs come last and fill the cores' ends evenly
        order = sorted(range(len(tasks)), key=lambda i: -abs(tasks[i].scenario.speed_m_s))
        records = run_tasks(
            run_full, tasks, scheduler=scheduler, workers=workers, progress=progress,
            warm=functools.partial(warm_up, tasks[order[0]]), order=order,
        )
        pairs = [(records[2 * i], records[2 * i + 1]) for i in range(len(scenarios))]
    return [outcome(s, pushed, twin) for s, (pushed, twin) in zip(scenarios, pairs, strict=True)]

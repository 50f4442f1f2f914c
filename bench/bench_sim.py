"""Simulator figures: the compiled physics step, a closed-loop-ready step, real-time factors, batch runs.

Every figure is the best of a few repeats, in wall-clock time and in this process's CPU
time (the latter less disturbed by other work on a shared machine); ratios compare runs
made in this same process.
"""

from __future__ import annotations

import math
import os
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from core.config import load_config
from core.messages import DriveCommand, SteeringCommand
from core.models.leansteer import IPHI, IPHI_DOT, LeanSteerParams, leansteer_derivative
from core.sim import Scenario, SimWorld, build_sim_drivers
from core.sim.batch import leansteer_initial_states, simulate_batch
from core.sim.physics import interpreted, leansteer_rk4

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
KP, KD = 1.0, 3.0  # the e-scooter's balancing PD (S1 hardware values)
BATCH_N, BATCH_DURATION_S = 100, 20.0
BASELINE_SUBSET = 3  # python-control scenarios actually run per baseline; the rest is scaled


def _best(fn: Callable[[], object], repeat: int = 5) -> tuple[float, float]:
    """(wall s, CPU s): the smallest of ``repeat`` runs of fn."""
    walls, cpus = [], []
    for _ in range(repeat):
        w0, c0 = time.perf_counter(), time.process_time()
        fn()
        walls.append(time.perf_counter() - w0)
        cpus.append(time.process_time() - c0)
    return min(walls), min(cpus)


def bench_single_step() -> None:
    config = load_config(CONFIGS / "escooter.yaml")
    # Held upright (the support is applied after the full RK4 step), so the plant never falls here.
    world = SimWorld(config, scenario=Scenario(initial_roll_deg=1.0, initial_speed_m_s=3.0, held=True))
    plant = world.plant
    plant.set_steering(0.1, True)  # type: ignore[union-attr]
    plant.set_drive("current", 2.0)  # type: ignore[union-attr]
    period = config.tasks.control_period_s
    steps_per_cycle = round(period * config.simulation.physics_rate_hz)
    n = 500  # control periods of physics, each one advance_to (one compiled call)
    clock = {"k": 0}

    def advance() -> None:
        for _ in range(n):
            clock["k"] += 1
            world.advance_to(clock["k"] * period)

    wall, cpu = _best(advance)
    physics_us, physics_cpu_us = wall / (n * steps_per_cycle) * 1e6, cpu / (n * steps_per_cycle) * 1e6
    # the RK4 kernel alone, compiled and as the interpreter runs the same source (the baseline)
    m = 5000
    args = (*plant.x, 0.1, False, 0.5, 0.0, plant.inv_tau, world.dt_s, plant.constants)  # type: ignore[union-attr]
    _, kernel_cpu = _best(lambda: [leansteer_rk4(*args) for _ in range(m)])
    with interpreted() as python:
        _, python_cpu = _best(lambda: [python["leansteer_rk4"](*args) for _ in range(m)], repeat=3)
    print(f"RK4 step kernel (e-scooter): compiled {kernel_cpu / m * 1e6:6.2f} µs CPU, the same source interpreted "
          f"{python_cpu / m * 1e6:6.2f} µs: {python_cpu / kernel_cpu:4.1f}x")

    drivers = build_sim_drivers(config, seed=1, scenario=Scenario(initial_roll_deg=1.0, initial_speed_m_s=3.0))
    for d in drivers.all():
        d.open()
        d.activate()
    assert drivers.gnss and drivers.steering and drivers.drive and drivers.estop and drivers.truth
    state = {"k": 0, "roll": 0.0}

    def cycle() -> None:
        state["k"] += 1
        t = state["k"] * period
        imu = drivers.imu.read(t)
        drivers.gnss.read(t)
        drivers.steering.read(t)
        drivers.drive.read(t)
        drivers.estop.read(t)
        drivers.truth.truth(t)
        if imu is not None:
            state["roll"] += period * imu.gyro_rad_s[0]
            rate = -(KP * state["roll"] + KD * imu.gyro_rad_s[0])
            drivers.steering.write(SteeringCommand(t_s=t, steer_rate_rad_s=rate, enabled=True))
        drivers.drive.write(DriveCommand(t_s=t, mode="current", value=2.0))

    cycles = 300
    wall, cpu = _best(lambda: [cycle() for _ in range(cycles)])
    cycle_us, cycle_cpu_us = wall / cycles * 1e6, cpu / cycles * 1e6
    print(f"physics step (e-scooter, RK4 at {config.simulation.physics_rate_hz:.0f} Hz, advanced "
          f"{steps_per_cycle} steps a call as per control period): {physics_us:7.2f} µs wall, "
          f"{physics_cpu_us:7.2f} µs CPU")
    print(f"closed-loop-ready step = one {period * 1e3:.0f} ms control cycle: {steps_per_cycle} physics steps + imu,"
          f" gnss, steering, drive, estop reads, truth, 2 writes: {cycle_us:7.1f} µs wall, {cycle_cpu_us:7.1f} µs CPU"
          f" (devices {cycle_cpu_us - steps_per_cycle * physics_cpu_us:.1f} µs CPU)")


def bench_real_time_factor() -> None:
    config = load_config(CONFIGS / "escooter.yaml")
    period = config.tasks.control_period_s
    sim_s = 10.0

    def run() -> None:
        drivers = build_sim_drivers(config, seed=2, scenario=Scenario(initial_roll_deg=1.0, initial_speed_m_s=3.0))
        for d in drivers.all():
            d.open()
            d.activate()
        assert drivers.gnss and drivers.steering and drivers.drive and drivers.estop
        roll = 0.0
        for k in range(1, round(sim_s / period) + 1):
            t = k * period
            imu = drivers.imu.read(t)
            drivers.gnss.read(t)
            drivers.steering.read(t)
            drivers.drive.read(t)
            drivers.estop.read(t)
            if imu is not None:
                roll += period * imu.gyro_rad_s[0]
                rate = -(KP * roll + KD * imu.gyro_rad_s[0])
                drivers.steering.write(SteeringCommand(t_s=t, steer_rate_rad_s=rate, enabled=True))
            drivers.drive.write(DriveCommand(t_s=t, mode="current", value=2.0))

    wall, cpu = _best(run, repeat=3)
    print(f"e-scooter at 1 kHz physics, every device read at {1 / period:.0f} Hz, a PD on the IMU: "
          f"{sim_s / wall:5.0f}x real time by the wall clock, {sim_s / cpu:5.0f}x by CPU time (goal >= 100x)")


def bench_batch() -> None:
    import control as ct

    config = load_config(CONFIGS / "escooter.yaml")
    p = LeanSteerParams.from_config(config)
    speeds = np.linspace(2.5, 10.0, BATCH_N)  # all balanced by the PD: the same physics in both
    x0 = leansteer_initial_states(speeds, roll_rad=math.radians(2.0))

    def pd(t: float, x: np.ndarray) -> np.ndarray:
        return -(KP * x[:, IPHI:IPHI + 1] + KD * x[:, IPHI_DOT:IPHI_DOT + 1])

    result: list[object] = []

    def batch() -> None:
        result[:] = [simulate_batch("leansteer", p, x0, pd, duration_s=BATCH_DURATION_S, dt_s=1e-3,
                                    record_period_s=1e-3)]

    batch_wall, batch_cpu = _best(batch, repeat=2)
    res = result[0]

    # python-control on the same model: the plant's update function is leansteer_derivative.
    def plant_update(t: float, x: np.ndarray, u: np.ndarray, params: object) -> np.ndarray:
        return leansteer_derivative(x, [u[0], 0.0], p)

    plant = ct.nlsys(plant_update, None, inputs=["steer_rate"], outputs=[f"x{i}" for i in range(7)], states=7,
                     name="plant")
    controller = ct.nlsys(None, lambda t, x, u, params: np.array([-(KP * u[0] + KD * u[1])]),
                          inputs=["roll", "roll_rate"], outputs=["steer_rate"], name="pd")
    loop = ct.interconnect(
        [plant, controller],
        connections=[["plant.steer_rate", "pd.steer_rate"], ["pd.roll", "plant.x3"], ["pd.roll_rate", "plant.x4"]],
        inplist=[], outlist=[f"plant.x{i}" for i in range(7)], check_unused=False,
    )

    def closed_update(t: float, x: np.ndarray, u: np.ndarray, params: object) -> np.ndarray:
        return leansteer_derivative(x, [-(KP * x[IPHI] + KD * x[IPHI_DOT]), 0.0], p)

    single = ct.nlsys(closed_update, None, inputs=0, outputs=7, states=7, name="closed")
    T = np.linspace(0.0, BATCH_DURATION_S, round(BATCH_DURATION_S / 1e-3) + 1)  # 1 kHz, the batch's record grid
    picks = np.linspace(0, BATCH_N - 1, BASELINE_SUBSET).astype(int)

    def baseline(system: object) -> tuple[float, float, float]:
        walls, cpus, errors = [], [], []
        for i in picks:
            w0, c0 = time.perf_counter(), time.process_time()
            out = ct.input_output_response(system, T, 0.0, x0[i])
            walls.append(time.perf_counter() - w0)
            cpus.append(time.process_time() - c0)
            errors.append(float(np.max(np.abs(out.outputs[IPHI] - res.x[:, i, IPHI]))))  # type: ignore[attr-defined]
        return statistics.mean(walls) * BATCH_N, statistics.mean(cpus) * BATCH_N, max(errors)

    print(f"batch: {BATCH_N} scenarios x {BATCH_DURATION_S:.0f} s, RK4 at 1 kHz, PD every step, states recorded"
          f" at 1 kHz: {batch_wall:6.2f} s wall, {batch_cpu:6.2f} s CPU")
    print(f"python-control input_output_response (RK45, outputs on the same 1 kHz grid), one scenario at a time"
          f" ({BASELINE_SUBSET} of the {BATCH_N} run, their mean scaled to {BATCH_N}):")
    for name, system in (("plant + PD as two systems, ct.interconnect", loop),
                         ("PD written into one nlsys update function", single)):
        wall, cpu, err = baseline(system)
        print(f"  {name}: {wall:6.1f} s wall, {cpu:6.1f} s CPU -> batch {wall / batch_wall:5.1f}x faster"
              f" ({cpu / batch_cpu:5.1f}x in CPU time; roll agrees to {err:.1e} rad)")
    print("  goal >= 20x")


class _TimedPipeline:
    """A pipeline whose ``step`` adds its CPU time up (everything else passed through)."""

    def __init__(self, inner: Any) -> None:
        self._inner = inner
        self.cpu_s = 0.0

    def step(self, *args: Any) -> Any:
        c0 = time.process_time()
        try:
            return self._inner.step(*args)
        finally:
            self.cpu_s += time.process_time() - c0

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)


class _DeviceTimer:
    """Adds up the wall time inside the simulated drivers' ``read``/``write`` and the truth source,
    in all and per role (``time.perf_counter``: ``process_time`` is a system call of about a
    microsecond here, more than some of the reads it would time). The physics runs inside the
    first read of a cycle (the IMU's), so it counts there."""

    def __init__(self) -> None:
        self.wall_s = 0.0
        self.by_role: dict[str, float] = {}

    def _timed(self, fn: Callable[..., Any], role: str) -> Callable[..., Any]:
        by_role = self.by_role
        by_role.setdefault(role, 0.0)

        def timed(*args: Any) -> Any:
            w0 = time.perf_counter()
            try:
                return fn(*args)
            finally:
                spent = time.perf_counter() - w0
                self.wall_s += spent
                by_role[role] += spent

        return timed

    def wrap(self, drivers: Any) -> Any:
        for d in drivers.all():
            d.read = self._timed(d.read, d.role)
            if hasattr(d, "write"):
                d.write = self._timed(d.write, d.role)
        if drivers.truth is not None:
            drivers.truth.truth = self._timed(drivers.truth.truth, "truth")
        return drivers


def _physics_alone(config: Any, sim_s: float) -> None:
    world = SimWorld(config, scenario=Scenario(initial_speed_m_s=3.0, held=True))
    period = config.tasks.control_period_s
    for k in range(1, round(sim_s / period) + 1):
        world.advance_to(k * period)


def bench_full_cycle_factor() -> None:
    """``scooterdeck sim``: the simulated devices and the whole pipeline (estimator, controller) per cycle.

    Split, in CPU time of the same runs: the pipeline's ``step`` (estimator + controller,
    timed around each call), the physics (the same seconds of a world alone) and the rest
    (simulated devices, supervisor, bus and derived views, the offline runner). Then one
    more run with the simulated drivers timed (wall time inside their calls, physics
    included): their share of that run's wall time and their cost per control cycle.
    """
    import core.closedloop as closedloop

    sim_s = 10.0
    timed: list[_TimedPipeline] = []
    make = closedloop.make_pipeline

    def make_timed(config: Any) -> Any:
        timed.append(_TimedPipeline(make(config)))
        return timed[-1]

    closedloop.make_pipeline = make_timed  # type: ignore[assignment]
    try:
        for name in ("escooter", "bicycle-red", "segway"):
            config = load_config(CONFIGS / f"{name}.yaml")
            runs: list[tuple[float, float, float]] = []
            for _ in range(2):
                w0, c0 = time.perf_counter(), time.process_time()
                closedloop.run_closed_loop(config, duration_s=sim_s, seed=3)
                runs.append((time.perf_counter() - w0, time.process_time() - c0, timed[-1].cpu_s))
            wall, cpu, pipeline_cpu = min(runs, key=lambda r: r[1])
            # the same seconds of physics alone (RK4 steps, no devices, no cycle), advanced one
            # control period at a time as in the run, in the same process
            _, physics_cpu = _best(lambda c=config: _physics_alone(c, sim_s), repeat=2)
            rest = cpu - pipeline_cpu - physics_cpu
            devices = _DeviceTimer()
            build = closedloop.build_sim_drivers
            closedloop.build_sim_drivers = (  # type: ignore[assignment]
                lambda *a, _d=devices, _b=build, **k: _d.wrap(_b(*a, **k))
            )
            try:
                w0 = time.perf_counter()
                closedloop.run_closed_loop(config, duration_s=sim_s, seed=3)
                timed_wall = time.perf_counter() - w0
            finally:
                closedloop.build_sim_drivers = build
            print(f"{name}: sim (simulated devices + the pipeline, {1 / config.tasks.control_period_s:.0f} Hz "
                  f"control, {config.simulation.physics_rate_hz:.0f} Hz physics): {sim_s / wall:5.0f}x real time by "
                  f"the wall clock, {sim_s / cpu:5.0f}x by CPU time (goal >= 100x); of its CPU: pipeline.step "
                  f"{100 * pipeline_cpu / cpu:.0f} %, physics {100 * physics_cpu / cpu:.0f} % "
                  f"({sim_s / physics_cpu:.0f}x real time alone), the rest {100 * rest / cpu:.0f} % "
                  f"(devices, supervisor, bus, runner: {sim_s / max(rest, 1e-9):.0f}x real time)")
            cycles = sim_s / config.tasks.control_period_s
            split = ", ".join(f"{role} {spent / cycles * 1e6:.1f}" for role, spent in devices.by_role.items())
            print(f"  {name}: the simulated devices (reads, writes, truth; physics included) in a run of their "
                  f"own: {100 * devices.wall_s / timed_wall:.0f} % of its wall time, "
                  f"{devices.wall_s / cycles * 1e6:.1f} µs a control cycle ({split}; the physics in the imu's)")
    finally:
        closedloop.make_pipeline = make


def main() -> None:
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} when started")
    bench_single_step()
    bench_real_time_factor()
    bench_full_cycle_factor()
    bench_batch()


if __name__ == "__main__":
    main()

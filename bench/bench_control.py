"""The whole control step per vehicle against filterpy's bare KalmanFilter (sweeps: bench_sweep).

"Whole step" is what one control cycle computes besides talking to the devices: the
supervisor's checks of the readings and of the cycle, the estimator and controller
(``Pipeline.step``), the supervisor's check of the output, and publishing every message
of the cycle the way the loop's own process does it (``PipeOutbox``: each message's field
values, the cycle's batch pickled into one frame and written; here to /dev/null; the host
rebuilds and encodes them, outside the loop's cycle).
The baseline is a bare ``filterpy.kalman.KalmanFilter`` predict + update of the same size,
timed in the same run, interleaved with the step, in CPU time (best of 5), so the ratio
holds on a loaded machine. Goal: ratio <= 2.5 for both
vehicles (issue 11). The pipeline alone is printed too.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from filterpy.kalman import KalmanFilter

from core.config import ScooterdeckConfig, load_config
from core.control.pipeline import Pipeline, SensorFrame
from core.control.pipelines import make_pipeline
from core.messages import (
    DriveReading,
    EstopReading,
    GnssFix,
    ImuSample,
    OperatorCommand,
    SteeringReading,
    SupervisorState,
    WheelsReading,
    trusted,
)
from core.runtime.link import PipeOutbox
from core.runtime.supervisor import Supervisor
from core.runtime.topics import LoopCycle

CONFIGS = Path(__file__).resolve().parent.parent / "configs"
GOAL_RATIO = 2.5
REPEAT = 5


def _best_us(fn: Callable[[], object], n: int, repeat: int = REPEAT) -> float:
    """The smallest mean CPU time per call (µs) of ``repeat`` runs of n calls.

    This process's CPU time, not the wall clock: on a machine shared with other work the
    wall clock counts the time the scheduler gave to others (others' load only adds).
    """
    fn()
    best = float("inf")
    for _ in range(repeat):
        t0 = time.process_time()
        for _ in range(n):
            fn()
        best = min(best, (time.process_time() - t0) / n)
    return best * 1e6


def bare_kf_step(dim_x: int, dim_z: int) -> Callable[[], None]:
    kf = KalmanFilter(dim_x=dim_x, dim_z=dim_z)
    kf.F = np.eye(dim_x) + 0.01 * np.eye(dim_x, k=1)
    kf.H = np.eye(dim_z, dim_x)
    kf.Q = np.eye(dim_x) * 1e-3
    kf.R = np.eye(dim_z) * 1e-2
    z = np.zeros(dim_z)

    def step() -> None:
        kf.predict()
        kf.update(z)

    return step


@dataclass
class Cycle:
    """One vehicle's control cycle as the loop runs it, on canned readings."""

    config: ScooterdeckConfig
    pipeline: Pipeline
    frames: list[SensorFrame]
    command: OperatorCommand
    outbox: PipeOutbox
    supervisor: Supervisor
    k: int = 0

    @classmethod
    def build(cls, config: ScooterdeckConfig, frames: list[SensorFrame], command: OperatorCommand) -> Cycle:
        sup = Supervisor(config)
        sup.state = SupervisorState.RUNNING  # a run in progress: every monitor is active
        fd = os.open(os.devnull, os.O_WRONLY)
        return cls(config, make_pipeline(config), frames, command, PipeOutbox(fd), sup)

    def pipeline_only(self) -> None:
        frame = self.frames[self.k % len(self.frames)]
        self.k += 1
        self.pipeline.step(frame, self.command, "run", self.config.tasks.control_period_s)

    def whole(self) -> None:
        period = self.config.tasks.control_period_s
        frame = self.frames[self.k % len(self.frames)]
        self.k += 1
        t = self.k * period
        sup, out = self.supervisor, self.outbox
        readings = {"imu": frame.imu, "gnss": frame.gnss, "steering": frame.steering, "drive": frame.drive,
                    "wheels": frame.wheels, "estop": ESTOP}
        valid = sup.check_readings(t, readings, {})
        for role, reading in readings.items():
            if reading is not None:
                out.emit("/estop_input" if role == "estop" else f"/{role}", reading)
        sup.check_cycle(t, 0)
        output = self.pipeline.step(frame, self.command, sup.mode, period)
        sup.check_output(t, output)
        for role, cmd in (("steering", output.steering), ("drive", output.drive), ("wheels", output.wheels)):
            if cmd is not None:
                out.emit(f"/cmd/{role}", cmd)
        out.emit("/estimate", output.estimate)
        out.emit("/controller", output.internals)
        # as the loop builds it: its own numbers, without validation
        out.emit("/loop/cycle", trusted(LoopCycle, t_s=t, cycle=self.k, lateness_s=1e-5, compute_s=1e-4,
                                        overrun=False, missed=0))
        out.end_cycle()
        assert valid and sup.state == SupervisorState.RUNNING, sup.reason


ESTOP = EstopReading(t_s=0.0, pressed=False)


def escooter_frames() -> list[SensorFrame]:
    """100 Hz readings of a scooter riding at 2.5 m/s, a GNSS fix every 10th cycle."""
    frames = []
    for k in range(10):
        t = k * 0.01
        frames.append(
            SensorFrame(
                t_s=t,
                imu=ImuSample(t_s=t, gyro_rad_s=(0.01, 0.0, 0.2), accel_m_s2=(0.0, 0.1, 9.81)),
                gnss=GnssFix(t_s=t, fix_type=3, carr_soln=2, num_sv=18, lat_deg=57.6896, lon_deg=11.9745,
                             h_acc_m=0.02, speed_m_s=2.5, heading_deg=90.0) if k == 0 else None,
                steering=SteeringReading(t_s=t, counts=0, angle_rad=0.05),
                drive=DriveReading(t_s=t, erpm=0.0, wheel_speed_rad_s=23.0, motor_current_a=1.0,
                                   input_voltage_v=40.0),
            )
        )
    return frames


def segway_frames() -> list[SensorFrame]:
    frame = SensorFrame(
        t_s=0.0,
        imu=ImuSample(t_s=0.0, gyro_rad_s=(0.0, 0.01, 0.0), accel_m_s2=(0.1, 0.0, 9.8)),
        wheels=WheelsReading(t_s=0.0, left_speed_rad_s=1.0, right_speed_rad_s=1.0, left_angle_rad=0.0,
                             right_angle_rad=0.0),
    )
    return [frame]


def bench_steps(n: int = 2000) -> None:
    scooter = load_config(CONFIGS / "escooter.yaml")
    cases = [
        ("e-scooter: EKF (7 states, up to 8 measurements) + path tracker + PD + speed PI", 7, 7,
         Cycle.build(scooter, escooter_frames(), OperatorCommand(t_s=0.0, speed_m_s=2.5, follow_trajectory=True))),
        ("segway: pitch filter (3 states, 2 measurements) + odometry + backstepping", 3, 2,
         Cycle.build(load_config(CONFIGS / "segway.yaml"), segway_frames(), OperatorCommand(t_s=0.0))),
    ]
    for label, dim_x, dim_z, cycle in cases:
        # interleaved, so that a change of load hits the baseline and the step alike
        bare = whole = alone = float("inf")
        bare_step = bare_kf_step(dim_x, dim_z)
        for _ in range(REPEAT):
            bare = min(bare, _best_us(bare_step, n, 1))
            alone = min(alone, _best_us(cycle.pipeline_only, n, 1))
            whole = min(whole, _best_us(cycle.whole, n, 1))
        ok = "meets" if whole / bare <= GOAL_RATIO else "MISSES"
        print(f"{label}")
        print(f"   filterpy KalmanFilter predict+update, {dim_x} states x {dim_z} measurements: {bare:7.1f} µs")
        print(f"   pipeline step alone:  {alone:7.1f} µs  (ratio {alone / bare:4.2f})")
        print(f"   whole step (supervisor checks + pipeline + publish): {whole:7.1f} µs  "
              f"(ratio {whole / bare:4.2f}; goal <= {GOAL_RATIO}: {ok})", flush=True)


def main() -> None:
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} when started")
    bench_steps()


if __name__ == "__main__":
    main()

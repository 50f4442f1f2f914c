"""Estimator + controller step cost per vehicle, against filterpy's bare KalmanFilter (sweeps: bench_sweep)."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from filterpy.kalman import KalmanFilter

from core.config import load_config
from core.control.pipeline import SensorFrame
from core.control.pipelines import make_pipeline
from core.messages import DriveReading, GnssFix, ImuSample, OperatorCommand, SteeringReading, WheelsReading

CONFIGS = Path(__file__).resolve().parent.parent / "configs"


def _per_call_us(fn: object, n: int) -> float:
    assert callable(fn)
    fn()
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t0) / n * 1e6


def _bare_kf_us(dim_x: int, dim_z: int, n: int) -> float:
    kf = KalmanFilter(dim_x=dim_x, dim_z=dim_z)
    kf.F = np.eye(dim_x) + 0.01 * np.eye(dim_x, k=1)
    kf.H = np.eye(dim_z, dim_x)
    kf.Q = np.eye(dim_x) * 1e-3
    kf.R = np.eye(dim_z) * 1e-2
    z = np.zeros(dim_z)

    def step() -> None:
        kf.predict()
        kf.update(z)

    return _per_call_us(step, n)


def main() -> None:
    n = 2000
    scooter = load_config(CONFIGS / "escooter.yaml")
    lean = make_pipeline(scooter)
    frames = []
    for k in range(10):
        t = k * 0.01
        frames.append(
            SensorFrame(
                t_s=t,
                imu=ImuSample(t_s=t, gyro_rad_s=(0.01, 0.0, 0.2), accel_m_s2=(0.0, 0.1, 9.81)),
                gnss=GnssFix(
                    t_s=t,
                    fix_type=3,
                    carr_soln=2,
                    num_sv=18,
                    lat_deg=57.6896,
                    lon_deg=11.9745,
                    h_acc_m=0.02,
                    speed_m_s=2.5,
                    heading_deg=90.0,
                )
                if k == 0
                else None,
                steering=SteeringReading(t_s=t, counts=0, angle_rad=0.05),
                drive=DriveReading(t_s=t, erpm=0.0, wheel_speed_rad_s=23.0, motor_current_a=1.0, input_voltage_v=40.0),
            )
        )
    cmd = OperatorCommand(t_s=0.0, speed_m_s=2.5, follow_trajectory=True)
    i = [0]

    def lean_step() -> None:
        lean.step(frames[i[0] % 10], cmd, "run", 0.01)
        i[0] += 1

    segway = make_pipeline(load_config(CONFIGS / "segway.yaml"))
    seg_frame = SensorFrame(
        t_s=0.0,
        imu=ImuSample(t_s=0.0, gyro_rad_s=(0.0, 0.01, 0.0), accel_m_s2=(0.1, 0.0, 9.8)),
        wheels=WheelsReading(
            t_s=0.0, left_speed_rad_s=1.0, right_speed_rad_s=1.0, left_angle_rad=0.0, right_angle_rad=0.0
        ),
    )
    seg_cmd = OperatorCommand(t_s=0.0)

    def seg_step() -> None:
        segway.step(seg_frame, seg_cmd, "run", 0.005)

    us_lean = _per_call_us(lean_step, n)
    us_seg = _per_call_us(seg_step, n)
    bare7 = _bare_kf_us(7, 7, n)
    bare3 = _bare_kf_us(3, 2, n)
    print(f"e-scooter EKF (7 states, up to 8 measurements) + path/cascade/PI: {us_lean:8.1f} us per step")
    print(
        f"   filterpy KalmanFilter predict+update, 7 states x 7 measurements: {bare7:8.1f} us  "
        f"(ratio {us_lean / bare7:.1f})"
    )
    print(f"segway pitch filter (3 states, 2 measurements) + odometry + backstepping: {us_seg:8.1f} us per step")
    print(
        f"   filterpy KalmanFilter predict+update, 3 states x 2 measurements: {bare3:8.1f} us  "
        f"(ratio {us_seg / bare3:.1f})"
    )


if __name__ == "__main__":
    main()

"""CSV export of a recorded run in the thesis' log format: one row per control cycle.

The columns are those of the Autobike e-scooter logs (Chalmers 2023, test session of
1 June), in their order, with their names. Each row is one control cycle (``/loop/cycle``
closes a cycle) and holds the newest value of every source topic at that cycle. Values
are in the units the column names say; the thesis' own files wrote radians under
``Lat GPS (deg)`` and m/s^2 under ``Accelerometer Y (rad/s^2)``: here latitude and
longitude are in degrees and the acceleration in m/s^2. ``Time (ms)`` is the loop clock
in milliseconds, ``Time`` the seconds since the first row, ``flag`` the number of GNSS
fixes so far (as the thesis' counter), ``Input`` the operator's turn command,
``State Estimator Iterations`` and ``Trajectory Iterations`` the control cycle count,
``steering flag`` 1 when the controller hit its steering limit. Columns the project has
no value for (``Reset Traj``, ``Closestpoint`` and the three contribution terms) are 0.
Segway runs fill the position, heading and speed columns from the segway estimate and
append ``Pitch (rad)``, ``Pitch rate (rad/s)``, ``Torque left (N m)`` and
``Torque right (N m)``.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from mcap.reader import make_reader

THESIS_COLUMNS: tuple[str, ...] = (
    "Lat GPS (deg)",
    "Long GPS (deg)",
    "Accelerometer Y (rad/s^2)",
    "Gyroscope X (rad/s)",
    "Gyroscope Z (rad/s)",
    "Steering Angle encoder(rad)",
    "Speed VESC (rad/s)",
    "Time (ms)",
    "Time",
    "flag",
    "Input",
    "Reset Traj",
    "State Estimate X (m)",
    "State Estimate Y (m)",
    "State Estimate Psi (rad)",
    "State Estimate Roll (rad)",
    "State Estimate Rollrate (rad/s)",
    "State Estimate Delta (rad)",
    "State Estimate Velocity (m/s)",
    "Steerrate input (rad/s)",
    "Rollref",
    "Closestpoint",
    "Error1",
    "Error2",
    "Dpsiref contribution",
    "Lateral contribution",
    "Heading contribution",
    "State Estimator Iterations",
    "Trajectory Iterations",
    "steering flag",
    "GPS velocity (m/s)",
)
SEGWAY_COLUMNS: tuple[str, ...] = ("Pitch (rad)", "Pitch rate (rad/s)", "Torque left (N m)", "Torque right (N m)")
SOURCE_TOPICS = ("/gnss", "/imu", "/steering", "/drive", "/estimate", "/controller", "/operator", "/cmd/wheels")


def _g(d: dict[str, Any] | None, key: str, default: Any = 0.0) -> Any:
    if d is None:
        return default
    v = d.get(key, default)
    return default if v is None else v


def _vec(d: dict[str, Any] | None, key: str, i: int) -> float:
    if d is None:
        return 0.0
    v = d.get(key)
    if not isinstance(v, list | tuple) or len(v) <= i or v[i] is None:
        return 0.0
    return float(v[i])


def rows(messages: Iterable[tuple[str, dict[str, Any]]], segway: bool | None = None) -> Iterable[list[Any]]:
    """Rows from (topic, decoded JSON) pairs in log-time order; the header is not included."""
    latest: dict[str, dict[str, Any]] = {}
    fixes = 0
    t_first: float | None = None
    for topic, msg in messages:
        if topic == "/gnss":
            fixes += 1
        if topic != "/loop/cycle":
            latest[topic] = msg
            continue
        t_s = float(msg["t_s"])
        if t_first is None:
            t_first = t_s
        gnss, imu = latest.get("/gnss"), latest.get("/imu")
        steer, drive = latest.get("/steering"), latest.get("/drive")
        est, ctl, op = latest.get("/estimate"), latest.get("/controller"), latest.get("/operator")
        is_segway = segway if segway is not None else (est is not None and "pitch_rad" in est)
        cycle = int(msg.get("cycle", 0))
        row: list[Any] = [
            _g(gnss, "lat_deg"),
            _g(gnss, "lon_deg"),
            _vec(imu, "accel_m_s2", 1),
            _vec(imu, "gyro_rad_s", 0),
            _vec(imu, "gyro_rad_s", 2),
            _g(steer, "angle_rad"),
            _g(drive, "wheel_speed_rad_s"),
            round(t_s * 1000.0, 3),
            round(t_s - t_first, 6),
            fixes,
            _g(op, "turn"),
            0,
            _g(est, "x_m"),
            _g(est, "y_m"),
            _g(est, "yaw_rad"),
            _g(est, "roll_rad"),
            _g(est, "roll_rate_rad_s"),
            _g(est, "steer_rad"),
            _g(est, "speed_m_s"),
            _g(ctl, "steer_rate_cmd_rad_s"),
            _g(ctl, "roll_ref_rad"),
            0,
            _g(ctl, "lateral_error_m"),
            _g(ctl, "heading_error_rad"),
            0,
            0,
            0,
            cycle,
            cycle,
            1 if _g(ctl, "steer_limit_hit", False) else 0,
            _g(gnss, "speed_m_s"),
        ]
        if is_segway:
            wheels = latest.get("/cmd/wheels")
            row += [
                _g(est, "pitch_rad"),
                _g(est, "pitch_rate_rad_s"),
                _g(wheels, "left_torque_nm"),
                _g(wheels, "right_torque_nm"),
            ]
        yield row


def _mcap_messages(path: Path) -> Iterable[tuple[str, dict[str, Any]]]:
    with path.open("rb") as f:
        reader = make_reader(f)
        for _schema, channel, message in reader.iter_messages(
            topics=[*SOURCE_TOPICS, "/loop/cycle"], log_time_order=False
        ):
            yield channel.topic, json.loads(message.data)


def _is_segway(path: Path) -> bool:
    with path.open("rb") as f:
        reader = make_reader(f)
        for meta in reader.iter_metadata():
            if meta.name == "scooterdeck.run":
                return meta.metadata.get("vehicle_kind") == "segway"
    return False


def export_csv(mcap_path: Path, csv_path: Path) -> Path:
    """Write the CSV of one run (atomically: a partial file never has the final name)."""
    segway = _is_segway(mcap_path)
    header = list(THESIS_COLUMNS) + (list(SEGWAY_COLUMNS) if segway else [])
    csv_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = csv_path.with_name(csv_path.name + ".part")
    with tmp.open("w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(header)
        for row in rows(_mcap_messages(mcap_path), segway=segway):
            w.writerow(row)
    tmp.replace(csv_path)
    return csv_path

"""Autobike's LabVIEW data log (``dataN.csv``): read, check, and map onto our sensor messages.

One row per logging period (10 ms), a header naming each column. What the columns mean
(Autobike's LabVIEW logger and its public MATLAB tools; REFERENCE.md sec. 2):

- ``Lat GPS (deg)``, ``Long GPS (deg)``: the receiver's latitude and longitude, in RADIANS
  despite the header; 0 before the first fix; a new fix is a changed value (GNSS at 10 Hz).
- ``Accelerometer Y (rad/s^2)``: lateral specific force in m/s^2 (the header's unit is wrong).
- ``Gyroscope X (rad/s)``, ``Gyroscope Z (rad/s)``: roll and yaw rate.
  LabVIEW's IMU read removes the configuration's biases before it logs: standing still the
  red bike's logged yaw rate averages 0.001 and 0.009 rad/s although its configuration.xml
  lists a Z bias of -0.099 rad/s. So the IMU columns are calibrated values already, like
  our ``ImuSample``, and the importer does not remove ``calibration`` a second time.
- ``Steering Angle encoder(rad)``: the encoder angle at the steering axis, in the encoder's
  own sense (which way is positive differs between vehicles: ``sensors.steering_encoder_sign``).
- ``Speed VESC (rad/s)``: what the drive's VESC reports (``sensors.wheel_speed_scale`` turns
  it into the wheel's rad/s at ``vehicle.r_wheel_m``).
- ``Time (ms)``: the myRIO's millisecond tick; ``GPS velocity (m/s)``: the receiver's speed.
- ``State Estimate *``, ``Steerrate input``, ``Rollref``, ``Error1/2``...: the on-board
  estimator and controller, in LabVIEW's own conventions.

``read_data_log`` keeps what real logs contain and says so in ``warnings``: a truncated
last row, rows that do not parse, repeated rows, time that jumps back (a reset), gaps
(missing rows), a dead wheel-speed column. Input that is not such a log at all raises
``AutobikeFileError``. ``sensor_messages`` applies the vehicle's sensor mapping and
encoder zero (``config.sensors``, ``config.calibration.steering_encoder``) to give the messages our drivers
would have produced; the importer and the replay both use it, nothing else maps columns.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import numpy.typing as npt

from core.autobike.errors import AutobikeFileError, decode_text, read_bounded
from core.config import LeanSteerVehicle, ScooterdeckConfig
from core.messages import DriveReading, GnssFix, ImuSample, LeanSteerEstimate, SteeringReading

FloatArray = npt.NDArray[np.float64]

MAX_LOG_BYTES = 256 * 1024 * 1024
COL_TIME = "Time (ms)"
COL_LAT = "Lat GPS (deg)"
COL_LON = "Long GPS (deg)"
COL_AY = "Accelerometer Y (rad/s^2)"
COL_GX = "Gyroscope X (rad/s)"
COL_GZ = "Gyroscope Z (rad/s)"
COL_STEER = "Steering Angle encoder(rad)"
COL_SPEED = "Speed VESC (rad/s)"
COL_GPS_V = "GPS velocity (m/s)"
REQUIRED = (COL_TIME, COL_AY, COL_GX, COL_GZ, COL_STEER)
ONBOARD = {
    "x_m": "State Estimate X (m)",
    "y_m": "State Estimate Y (m)",
    "yaw_rad": "State Estimate Psi (rad)",
    "roll_rad": "State Estimate Roll (rad)",
    "roll_rate_rad_s": "State Estimate Rollrate (rad/s)",
    "steer_rad": "State Estimate Delta (rad)",
    "speed_m_s": "State Estimate Velocity (m/s)",
}
DEAD_SPEED_RAD_S = 0.1  # a wheel-speed column never above this while GNSS says > 0.5 m/s is dead
MAX_BAD_ROW_FRACTION = 0.05
STANDARD_GRAVITY = 9.80665
EARTH_RADIUS_M = 6_371_000.0
MIN_COURSE_STEP_M = 0.2


@dataclass
class DataLog:
    """The numeric columns of one log, its time base (s from the first row) and what was odd."""

    columns: dict[str, FloatArray]
    t_s: FloatArray
    source: str
    rows_in_file: int
    warnings: list[str] = field(default_factory=list)
    gnss_in_radians: bool = True
    wheel_speed_dead: bool = False

    @property
    def rows(self) -> int:
        return len(self.t_s)

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1] - self.t_s[0]) if self.rows else 0.0

    def has(self, name: str) -> bool:
        return name in self.columns

    def col(self, name: str) -> FloatArray:
        return self.columns[name]


def _number(text: str) -> float:
    t = text.strip()
    if t in ("", "-0"):
        return 0.0
    return float(t)


def parse_data_log(text: str, source: str = "<log>") -> DataLog:
    """Parse a LabVIEW data CSV; see the module docstring for what is tolerated."""
    reader = csv.reader(io.StringIO(text))
    try:
        header = [h.strip() for h in next(reader)]
    except StopIteration:
        raise AutobikeFileError(source, ["the file is empty"]) from None
    except csv.Error as exc:
        raise AutobikeFileError(source, [f"not a CSV file: {exc}"]) from None
    missing = [c for c in REQUIRED if c not in header]
    if missing:
        shown = ", ".join(header[:8]) + (", ..." if len(header) > 8 else "")
        raise AutobikeFileError(
            source, [f"not an Autobike data log: missing column(s) {', '.join(missing)} (the header has: {shown})"]
        )
    if len(set(header)) != len(header):
        raise AutobikeFileError(source, ["the header repeats a column name"])
    warnings: list[str] = []
    rows: list[list[float]] = []
    bad: list[int] = []
    try:
        raw_rows = list(reader)
    except csv.Error as exc:
        raise AutobikeFileError(source, [f"not a CSV file: {exc}"]) from None
    n_rows = len(raw_rows)
    for i, r in enumerate(raw_rows):
        line = i + 2
        if not r or all(not v.strip() for v in r):
            continue
        if len(r) != len(header):
            if i == n_rows - 1:
                warnings.append(f"row {line}: truncated ({len(r)} of {len(header)} columns), dropped")
            else:
                bad.append(line)
            continue
        try:
            rows.append([_number(v) for v in r])
        except ValueError:
            if i == n_rows - 1:
                warnings.append(f"row {line}: truncated, dropped")
            else:
                bad.append(line)
    if not rows:
        raise AutobikeFileError(source, ["no data rows"])
    if bad:
        if len(bad) > MAX_BAD_ROW_FRACTION * (len(rows) + len(bad)):
            raise AutobikeFileError(
                source, [f"{len(bad)} of {len(rows) + len(bad)} rows do not parse (first: row {bad[0]})"]
            )
        warnings.append(f"{len(bad)} row(s) did not parse and were dropped (first: row {bad[0]})")
    data = np.asarray(rows, dtype=np.float64)
    cols = {name: data[:, j] for j, name in enumerate(header)}
    # sensor values must be finite; the on-board columns may hold NaN (kept, they are its output)
    sensor_cols = [c for c in (*REQUIRED, COL_LAT, COL_LON, COL_SPEED, COL_GPS_V) if c in cols]
    finite = np.all(np.isfinite(np.column_stack([cols[c] for c in sensor_cols])), axis=1)
    if not finite.all():
        warnings.append(f"{int((~finite).sum())} row(s) with non-finite sensor values dropped")
        cols = {k: v[finite] for k, v in cols.items()}
    if len(cols[COL_TIME]) < 2:
        raise AutobikeFileError(source, ["fewer than 2 usable rows"])
    cols, t_s = _time_base(cols, warnings)
    log = DataLog(columns=cols, t_s=t_s, source=source, rows_in_file=n_rows, warnings=warnings)
    _check_gnss(log)
    _check_wheel_speed(log)
    onboard_nan = [c for c in ONBOARD.values() if c in cols and not np.isfinite(cols[c]).all()]
    if onboard_nan:
        n = int(np.max([(~np.isfinite(cols[c])).sum() for c in onboard_nan]))
        warnings.append(f"the on-board estimate is NaN on {n} row(s); those rows have no /onboard/estimate")
    return log


def _time_base(cols: dict[str, FloatArray], warnings: list[str]) -> tuple[dict[str, FloatArray], FloatArray]:
    """Seconds from the first row; repeated rows dropped, resets spliced, gaps reported."""
    ms = cols[COL_TIME]
    dt = np.diff(ms)
    positive = dt[dt > 0]
    nominal_ms = float(np.median(positive)) if len(positive) else 10.0
    keep = np.ones(len(ms), dtype=bool)
    block = np.column_stack(list(cols.values()))
    same = np.concatenate([[False], np.all(block[1:] == block[:-1], axis=1)])
    if same.any():
        warnings.append(f"{int(same.sum())} repeated row(s) dropped")
        keep &= ~same
    repeated_time = np.concatenate([[False], dt == 0]) & ~same
    if repeated_time.any():
        warnings.append(f"{int(repeated_time.sum())} row(s) repeat the previous time with other values; dropped")
        keep &= ~repeated_time
    cols = {k: v[keep] for k, v in cols.items()}
    ms = cols[COL_TIME]
    t = np.empty(len(ms))
    t[0] = 0.0
    resets = 0
    for k in range(1, len(ms)):
        step = ms[k] - ms[k - 1]
        if step < 0:
            resets += 1
            step = nominal_ms
        t[k] = t[k - 1] + step / 1000.0
    if resets:
        warnings.append(f"time went back {resets} time(s) (a clock reset); spliced at one logging period")
    gaps = np.diff(t) > 3 * nominal_ms / 1000.0
    if gaps.any():
        missing = int(np.sum(np.round(np.diff(t)[gaps] / (nominal_ms / 1000.0)) - 1))
        warnings.append(f"{int(gaps.sum())} gap(s) in time, about {missing} row(s) missing")
    return cols, t


def _check_gnss(log: DataLog) -> None:
    if not (log.has(COL_LAT) and log.has(COL_LON)):
        log.warnings.append("no GNSS columns: no /gnss")
        return
    lat, lon = log.col(COL_LAT), log.col(COL_LON)
    fixed = (lat != 0.0) | (lon != 0.0)
    if not fixed.any():
        log.warnings.append("GNSS never had a fix (latitude and longitude 0 throughout)")
        return
    if np.all(np.abs(lat[fixed]) <= math.pi / 2) and np.all(np.abs(lon[fixed]) <= math.pi):
        log.gnss_in_radians = True
        log.warnings.append(
            f"'{COL_LAT}' holds radians, not degrees (first fix {float(lat[fixed][0]):.6f} rad = "
            f"{math.degrees(float(lat[fixed][0])):.5f} deg): converted"
        )
    else:
        log.gnss_in_radians = False


def _check_wheel_speed(log: DataLog) -> None:
    if not log.has(COL_SPEED):
        log.wheel_speed_dead = True
        log.warnings.append("no wheel-speed column")
        return
    speed = log.col(COL_SPEED)
    gps_v = log.col(COL_GPS_V) if log.has(COL_GPS_V) else None
    if float(np.max(np.abs(speed))) < DEAD_SPEED_RAD_S and gps_v is not None and float(np.max(gps_v)) > 0.5:
        log.wheel_speed_dead = True
        log.warnings.append(
            f"'{COL_SPEED}' is dead (|value| < {DEAD_SPEED_RAD_S} rad/s throughout while GNSS speed reaches "
            f"{float(np.max(gps_v)):.2f} m/s): wheel speed taken from the GNSS speed instead"
        )


def read_data_log(path: str | Path) -> DataLog:
    p = Path(path)
    data = read_bounded(p, MAX_LOG_BYTES)
    return parse_data_log(decode_text(data, str(p), MAX_LOG_BYTES), str(p))


# --------------------------------------------------------------------------- mapping


@dataclass(frozen=True)
class LogSample:
    """One row as our drivers would have produced it (None: that sensor had nothing new)."""

    t_s: float
    imu: ImuSample
    gnss: GnssFix | None
    steering: SteeringReading
    drive: DriveReading | None
    onboard: LeanSteerEstimate | None


def wheel_speed_scale_from_gnss(log: DataLog) -> float | None:
    """Least-squares (GNSS speed) / (logged wheel speed) in m per rad where both move: a radius."""
    if log.wheel_speed_dead or not log.has(COL_GPS_V):
        return None
    v, w = log.col(COL_GPS_V), log.col(COL_SPEED)
    moving = (v > 1.0) & (w > 1.0)
    if moving.sum() < 50:
        return None
    return float(v[moving] @ w[moving] / (w[moving] @ w[moving]))


def sensor_messages(log: DataLog, config: ScooterdeckConfig) -> Iterator[LogSample]:
    """Every row mapped with the vehicle's sensor mapping and calibration; see the module docstring.

    IMU: the logged (a_y, omega_x, omega_z) fill the sensor's y, x and z; the missing
    channels are a level vehicle's (a_x 0, a_z g, omega_y 0). ``sensors.imu_axes`` maps
    them onto the body axes; no bias is removed (LabVIEW removed it before logging, see
    the module docstring). Steering: the
    encoder angle times ``sensors.steering_encoder_sign``, ``calibration.steering_encoder``
    zero applied in counts of ``motors.steering``. Drive: ``Speed VESC`` times
    ``sensors.wheel_speed_scale``, or GNSS speed / r_wheel when the column is dead.
    """
    vehicle = config.vehicle
    if not isinstance(vehicle, LeanSteerVehicle):
        raise ValueError(f"{config.name!r} is a {vehicle.kind}: Autobike logs are of lean-steer vehicles")
    sensors, cal = config.sensors, config.calibration
    axes = sensors.imu_axis_map()
    steer_cfg = config.motors.steering
    rad_per_count = steer_cfg.rad_per_count if steer_cfg is not None else 1e-4
    zero = cal.steering_encoder.zero_counts
    sign = sensors.steering_encoder_sign
    scale = sensors.wheel_speed_scale
    drive_cfg = config.motors.drive
    erpm_per = (drive_cfg.motor_poles / 2) * drive_cfg.gear_ratio * 60 / (2 * math.pi) if drive_cfg else 1.0
    c = log.columns
    has_gnss = log.has(COL_LAT) and log.has(COL_LON)
    lat_deg: FloatArray | None = None
    lon_deg: FloatArray | None = None
    if has_gnss:
        to_deg = 180.0 / math.pi if log.gnss_in_radians else 1.0
        lat_deg, lon_deg = c[COL_LAT] * to_deg, c[COL_LON] * to_deg
    gps_v = c.get(COL_GPS_V)
    onboard_cols = {k: c.get(v) for k, v in ONBOARD.items()}
    last_fix: tuple[float, float] | None = None
    course: float | None = None
    for k in range(log.rows):
        t = float(log.t_s[k])
        sensor_accel = (0.0, float(c[COL_AY][k]), STANDARD_GRAVITY)
        sensor_gyro = (float(c[COL_GX][k]), 0.0, float(c[COL_GZ][k]))
        accel = tuple(s * sensor_accel[i] for i, s in axes)
        gyro = tuple(s * sensor_gyro[i] for i, s in axes)
        imu = ImuSample(t_s=t, gyro_rad_s=(gyro[0], gyro[1], gyro[2]), accel_m_s2=(accel[0], accel[1], accel[2]))
        counts = round(sign * float(c[COL_STEER][k]) / rad_per_count) + zero
        steering = SteeringReading(t_s=t, counts=counts, angle_rad=sign * float(c[COL_STEER][k]))
        fix = None
        if lat_deg is not None and lon_deg is not None:
            la, lo = float(lat_deg[k]), float(lon_deg[k])
            if (la != 0.0 or lo != 0.0) and (la, lo) != last_fix:
                if last_fix is not None:
                    d_north = math.radians(la - last_fix[0]) * EARTH_RADIUS_M
                    d_east = math.radians(lo - last_fix[1]) * EARTH_RADIUS_M * math.cos(math.radians(la))
                    if math.hypot(d_north, d_east) > MIN_COURSE_STEP_M:
                        course = math.degrees(math.atan2(d_east, d_north)) % 360.0
                last_fix = (la, lo)
                # not logged: accuracy (0: the estimator's own floor applies), satellites; the
                # course comes from successive fixes, and until there is one the speed is 0 so
                # that no consumer takes the placeholder heading for a measurement
                known = course is not None and gps_v is not None
                fix = GnssFix(
                    t_s=t, fix_type=3, carr_soln=0, num_sv=0, lat_deg=la, lon_deg=lo, h_acc_m=0.0,
                    speed_m_s=float(gps_v[k]) if known and gps_v is not None else 0.0,
                    heading_deg=course if course is not None else 0.0,
                )
        if log.wheel_speed_dead:
            wheel = float(gps_v[k]) / vehicle.r_wheel_m if gps_v is not None else None
        else:
            wheel = scale * float(c[COL_SPEED][k])
        drive = None
        if wheel is not None:
            drive = DriveReading(t_s=t, erpm=wheel * erpm_per, wheel_speed_rad_s=wheel, motor_current_a=0.0,
                                 input_voltage_v=0.0)
        onboard = None
        vals = {key: (float(col[k]) if col is not None else 0.0) for key, col in onboard_cols.items()}
        if any(col is not None for col in onboard_cols.values()) and all(math.isfinite(v) for v in vals.values()):
            onboard = LeanSteerEstimate(t_s=t, covariance_diag=(), **vals)
        yield LogSample(t_s=t, imu=imu, gnss=fix, steering=steering, drive=drive, onboard=onboard)

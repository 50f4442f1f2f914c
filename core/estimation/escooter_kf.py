"""State estimator of the lean-steer vehicles (Project Autobike): an extended Kalman filter.

States (S1 / Autobike's estimator, ``core.models.leansteer`` order and units)

    x = [X, Y, psi, phi, phi_dot, delta, v]     m, m, rad, rad, rad/s, rad, m/s

X east and Y north of the first GNSS fix (the ground point under the centre of mass),
psi counter-clockwise from east, roll phi positive leaning right, steer delta positive to
the left. Input: the commanded steer rate delta_dot (rad/s; the steering motor runs in
speed mode). Measurements, each used only in the cycle it arrives:

    GNSS (10 Hz, only on a new fix)  antenna east/north = [X, Y] + R(psi) [gps_dx, gps_dy]
    IMU                              a_y, omega_x, omega_z at the IMU (height, offsets from config)
    steering encoder                 delta
    drive motor (front hub)          wheel speed * r_wheel = v cos(beta) / cos(delta_f)

Autobike's own filter (S1 sec. 2.4; its public ``KalmanFilter.m``) is a fixed-gain filter
on a model linearized at psi = 0 and one design speed, with a second gain for cycles without
a GNSS fix. This one keeps the same states, input and measurements but linearizes at
every step (EKF), so the gain follows the speed and the heading:

    predict   x- = x + dt f(x, u)                        f: leansteer_rates (S1 (1)-(8))
              P- = F P F^T + Q dt,  F = I + dt df/dx     (df/dx by central differences)
    update    z - h(x-) with H = dh/dx (forward differences; GNSS analytic), one
              stacked update of whatever arrived
              (filterpy ``update``, Joseph form), then P symmetrized.

h for the IMU is ``core.models.leansteer.leansteer_imu``: specific force and rates at the
IMU point of the rolling frame (gravity, centripetal v psi_dot, the roll and yaw
accelerations through the IMU's lever arm). With the IMU at the centre-of-mass height
(the e-scooter: 0.23 m both) gravity and the roll acceleration nearly cancel in a_y, so
roll is observed mostly through the gyro and the roll dynamics, as in Autobike's filter.

The longitudinal acceleration is not an input (unknown drive torque): v is a random walk
with density ``q_speed``. Latitude/longitude become local east/north through pymap3d's
``geodetic2enu`` with the origin at the first fix, kept in the estimate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import pymap3d
from filterpy.kalman import update

from core.config import LeanSteerVehicle, ScooterdeckConfig
from core.estimation import (
    FloatArray,
    MeasurementError,
    checked_dt,
    checked_scalar,
    checked_vector,
    symmetrized,
)
from core.models.leansteer import (
    IDELTA,
    IPHI,
    IPHI_DOT,
    IPSI,
    IV,
    IX,
    IY,
    N_STATES,
    LeanSteerParams,
    leansteer_derivative,
    leansteer_imu,
    leansteer_rates,
)

_SIGMA_GYRO_RAD_S = 0.01
_SIGMA_STEER_RAD = 0.005

STATE_NAMES: tuple[str, ...] = ("x_m", "y_m", "yaw_rad", "roll_rad", "roll_rate_rad_s", "steer_rad", "speed_m_s")


@dataclass(frozen=True, slots=True)
class EscooterKfParams:
    """Model, sensor geometry and noise of the estimator (SI units, 1-sigma noise)."""

    model: LeanSteerParams
    imu_offset_m: tuple[float, float, float]  # forward of the CoM, left, height above ground
    gps_offset_m: tuple[float, float]  # forward of the CoM, left
    r_wheel_m: float
    # measurement noise
    sigma_gnss_m: float = 0.05  # floor under the receiver's own h_acc
    sigma_accel_m_s2: float = 0.3
    sigma_gyro_rad_s: float = 0.01  # _SIGMA_GYRO_RAD_S
    sigma_steer_rad: float = 0.005  # _SIGMA_STEER_RAD
    sigma_speed_m_s: float = 0.1
    # process noise densities (units^2 / s)
    q_position: float = 1e-3
    q_yaw: float = 1e-3
    q_roll: float = 1e-5
    q_roll_rate: float = 0.05
    q_steer: float = 1e-3
    q_speed: float = 0.5
    # initial standard deviations
    initial_std: tuple[float, ...] = (10.0, 10.0, math.pi, 0.1, 0.3, 0.1, 2.0)
    fd_step: float = 1e-6

    @classmethod
    def from_config(cls, config: ScooterdeckConfig) -> EscooterKfParams:
        """Geometry from ``vehicle``, gyro noise from the calibration when it was measured."""
        v = config.vehicle
        if not isinstance(v, LeanSteerVehicle):
            raise ValueError(f"{config.name!r} is a {v.kind}, not a lean-steer vehicle")
        gyro = config.calibration.gyro
        measured = [n for n in (gyro.noise_x_rad_s, gyro.noise_z_rad_s) if n is not None and n > 0]
        sigma_gyro = max(measured) if measured else _SIGMA_GYRO_RAD_S
        steer = config.motors.steering
        sigma_steer = _SIGMA_STEER_RAD
        if steer is not None:
            # an encoder count is a uniform quantization step: sigma = step / sqrt(12)
            sigma_steer = max(sigma_steer, steer.rad_per_count / math.sqrt(12.0))
        return cls(
            model=LeanSteerParams.from_vehicle(v),
            imu_offset_m=(v.imu_offset_x_m, v.imu_offset_y_m, v.imu_height_m),
            gps_offset_m=(v.gps_offset_x_m, v.gps_offset_y_m),
            r_wheel_m=v.r_wheel_m,
            sigma_gyro_rad_s=sigma_gyro,
            sigma_steer_rad=sigma_steer,
        )


@dataclass(frozen=True, slots=True)
class EscooterKfState:
    """Estimate, covariance and the GNSS origin (lat, lon in degrees; None before the first fix)."""

    x: FloatArray
    P: FloatArray
    origin_deg: tuple[float, float] | None = None

    def value(self, name: str) -> float:
        return float(self.x[STATE_NAMES.index(name)])


@dataclass(frozen=True, slots=True)
class EscooterMeasurements:
    """What arrived this cycle (None: nothing new from that device)."""

    gnss_lat_lon_deg: tuple[float, float] | None = None
    gnss_h_acc_m: float | None = None
    gnss_speed_m_s: float | None = None
    gnss_heading_deg: float | None = None  # u-blox headMot: clockwise from north
    accel_m_s2: object | None = None  # body (x, y, z) specific force
    gyro_rad_s: object | None = None  # body (x, y, z) rates
    steer_rad: float | None = None
    wheel_speed_rad_s: float | None = None


def escooter_kf_init(params: EscooterKfParams, x0: object | None = None) -> EscooterKfState:
    """Initial estimate: x0 (or zeros) with the configured initial standard deviations."""
    x = np.zeros(N_STATES) if x0 is None else checked_vector("x0", x0, N_STATES).copy()
    P = np.diag(np.square(np.asarray(params.initial_std, dtype=np.float64)))
    return EscooterKfState(x=x, P=P)


@dataclass(frozen=True, slots=True)
class _Checked:
    gnss: tuple[float, float] | None
    h_acc: float | None
    gnss_speed: float | None
    gnss_heading: float | None
    accel: FloatArray | None
    gyro: FloatArray | None
    steer: float | None
    wheel: float | None


def _check(meas: EscooterMeasurements) -> _Checked:
    gnss = None
    if meas.gnss_lat_lon_deg is not None:
        ll = checked_vector("gnss_lat_lon_deg", meas.gnss_lat_lon_deg, 2)
        if abs(ll[0]) > 90.0 or abs(ll[1]) > 180.0:
            raise MeasurementError(f"gnss_lat_lon_deg: out of range: {ll.tolist()}")
        gnss = (float(ll[0]), float(ll[1]))

    def opt(name: str, v: object | None) -> float | None:
        return None if v is None else checked_scalar(name, v)

    accel = None if meas.accel_m_s2 is None else checked_vector("accel_m_s2", meas.accel_m_s2, 3)
    gyro = None if meas.gyro_rad_s is None else checked_vector("gyro_rad_s", meas.gyro_rad_s, 3)
    if (accel is None) != (gyro is None):
        raise MeasurementError("accel_m_s2 and gyro_rad_s come together from one IMU sample")
    return _Checked(
        gnss=gnss,
        h_acc=opt("gnss_h_acc_m", meas.gnss_h_acc_m),
        gnss_speed=opt("gnss_speed_m_s", meas.gnss_speed_m_s),
        gnss_heading=opt("gnss_heading_deg", meas.gnss_heading_deg),
        accel=accel,
        gyro=gyro,
        steer=opt("steer_rad", meas.steer_rad),
        wheel=opt("wheel_speed_rad_s", meas.wheel_speed_rad_s),
    )


_DYNAMIC = (IPSI, IPHI, IPHI_DOT, IDELTA, IV)
"""The states the model's right-hand side depends on (not X, Y)."""
_ROLLING = (IPHI, IPHI_DOT, IDELTA, IV)
"""The states the IMU and the wheel speed depend on."""


def _f(x: FloatArray, steer_rate: float, p: EscooterKfParams) -> FloatArray:
    xd, yd, psi_dot, phi_ddot, _, _ = leansteer_rates(
        float(x[IPSI]), float(x[IPHI]), float(x[IDELTA]), float(x[IV]), steer_rate, 0.0, 0.0, p.model
    )
    return np.array([xd, yd, psi_dot, float(x[IPHI_DOT]), phi_ddot, steer_rate, 0.0], dtype=np.float64)


def _jacobian_f(x: FloatArray, steer_rate: float, p: EscooterKfParams) -> FloatArray:
    """df/dx by central differences over the states f depends on, in one vectorized call."""
    idx = np.array(_DYNAMIC)
    eps = p.fd_step * np.maximum(1.0, np.abs(x[idx]))
    k = len(idx)
    pert = np.tile(x, (2 * k, 1))
    pert[np.arange(k), idx] += eps
    pert[k + np.arange(k), idx] -= eps
    u = np.tile(np.array([steer_rate, 0.0]), (2 * k, 1))
    d = leansteer_derivative(pert, u, p.model)
    J = np.zeros((N_STATES, N_STATES))
    J[:, idx] = ((d[:k] - d[k:]) / (2.0 * eps)[:, None]).T
    return J


def _h_imu(x: FloatArray, steer_rate: float, p: EscooterKfParams) -> FloatArray:
    gyro, accel = leansteer_imu(x, (steer_rate, 0.0), p.model, p.imu_offset_m)
    return np.array([accel[1], gyro[0], gyro[2]])


def _h_gnss(x: FloatArray, p: EscooterKfParams) -> FloatArray:
    dx, dy = p.gps_offset_m
    c, s = math.cos(x[IPSI]), math.sin(x[IPSI])
    return np.array([x[IX] + c * dx - s * dy, x[IY] + s * dx + c * dy])


def _H_gnss(x: FloatArray, p: EscooterKfParams) -> FloatArray:
    dx, dy = p.gps_offset_m
    c, s = math.cos(x[IPSI]), math.sin(x[IPSI])
    H = np.zeros((2, N_STATES))
    H[0, IX] = H[1, IY] = 1.0
    H[0, IPSI] = -s * dx - c * dy
    H[1, IPSI] = c * dx - s * dy
    return H


def _h_wheel(x: FloatArray, p: EscooterKfParams) -> FloatArray:
    """Front wheel ground speed (m/s): the front contact moves at v cos(beta) / cos(delta_f)."""
    m = p.model
    t = math.sin(m.lambda_rad) * math.tan(x[IDELTA])
    k = m.lr_m / m.b_m
    return np.array([x[IV] * math.sqrt((1.0 + t * t) / (1.0 + k * k * t * t))])


def _forward_jacobian(
    fun: object, x: FloatArray, h0: FloatArray, states: tuple[int, ...], eps_scale: float
) -> FloatArray:
    """dh/dx by forward differences over the states h depends on (h0 = h(x))."""
    assert callable(fun)
    H = np.zeros((len(h0), N_STATES))
    for i in states:
        eps = eps_scale * max(1.0, abs(float(x[i])))
        xp = x.copy()
        xp[i] += eps
        H[:, i] = (fun(xp) - h0) / eps
    return H


def _process_noise(dt: float, p: EscooterKfParams) -> FloatArray:
    q = np.array([p.q_position, p.q_position, p.q_yaw, p.q_roll, p.q_roll_rate, p.q_steer, p.q_speed])
    return np.diag(q * dt)


def escooter_kf_step(
    state: EscooterKfState,
    meas: EscooterMeasurements,
    steer_rate_rad_s: float,
    dt_s: float,
    params: EscooterKfParams,
) -> EscooterKfState:
    """One EKF cycle: predict over ``dt_s`` with the steer-rate input, update on what arrived.

    Raises MeasurementError (a ValueError) for any arrived measurement that is not finite
    or not of its shape, before computing anything: ``state`` stays the valid estimate.
    """
    dt = checked_dt(dt_s)
    u = checked_scalar("steer_rate_rad_s", steer_rate_rad_s)
    m = _check(meas)
    p = params

    # ---- predict
    F = np.eye(N_STATES) + dt * _jacobian_f(state.x, u, p)
    x = state.x + dt * _f(state.x, u, p)
    P = F @ state.P @ F.T + _process_noise(dt, p)

    # ---- GNSS origin and heading initialisation
    origin = state.origin_deg
    z_parts: list[FloatArray] = []
    h_parts: list[FloatArray] = []
    H_parts: list[FloatArray] = []
    r_parts: list[FloatArray] = []
    if m.gnss is not None:
        if origin is None:
            origin = m.gnss
        e, n, _ = pymap3d.geodetic2enu(m.gnss[0], m.gnss[1], 0.0, origin[0], origin[1], 0.0)
        if m.gnss_heading is not None and m.gnss_speed is not None and m.gnss_speed >= 1.0 and P[IPSI, IPSI] > 0.5**2:
            # a heading still unknown is taken from the receiver's course over ground
            x = x.copy()
            x[IPSI] = math.radians(90.0 - m.gnss_heading)
            P = P.copy()
            P[IPSI, :] = 0.0
            P[:, IPSI] = 0.0
            P[IPSI, IPSI] = math.radians(10.0) ** 2
        sigma = max(p.sigma_gnss_m, m.h_acc if m.h_acc is not None else 0.0)
        z_parts.append(np.array([e, n]))
        h_parts.append(_h_gnss(x, p))
        H_parts.append(_H_gnss(x, p))
        r_parts.append(np.full(2, sigma**2))
    if m.accel is not None and m.gyro is not None:
        z_parts.append(np.array([m.accel[1], m.gyro[0], m.gyro[2]]))
        h_imu = _h_imu(x, u, p)
        h_parts.append(h_imu)
        H_parts.append(_forward_jacobian(lambda s: _h_imu(s, u, p), x, h_imu, _ROLLING, p.fd_step))
        r_parts.append(np.array([p.sigma_accel_m_s2**2, p.sigma_gyro_rad_s**2, p.sigma_gyro_rad_s**2]))
    if m.steer is not None:
        z_parts.append(np.array([m.steer]))
        h_parts.append(np.array([x[IDELTA]]))
        H_parts.append(np.eye(1, N_STATES, IDELTA))
        r_parts.append(np.array([p.sigma_steer_rad**2]))
    if m.wheel is not None:
        z_parts.append(np.array([m.wheel * p.r_wheel_m]))
        h_wheel = _h_wheel(x, p)
        h_parts.append(h_wheel)
        H_parts.append(_forward_jacobian(lambda s: _h_wheel(s, p), x, h_wheel, (IDELTA, IV), p.fd_step))
        r_parts.append(np.array([p.sigma_speed_m_s**2]))

    if z_parts:
        z = np.concatenate(z_parts)
        hx = np.concatenate(h_parts)
        H = np.vstack(H_parts)
        R = np.diag(np.concatenate(r_parts))
        # EKF through filterpy's linear update: z - h(x) = (z - h(x) + H x) - H x
        x, P = update(x, P, z - hx + H @ x, R, H)
    x = np.asarray(x, dtype=np.float64).reshape(N_STATES)
    return EscooterKfState(x=x, P=symmetrized(np.asarray(P, dtype=np.float64)), origin_deg=origin)


def wrapped_yaw(state: EscooterKfState) -> float:
    """The yaw estimate wrapped to [-pi, pi] (the filter keeps it continuous)."""
    return math.remainder(float(state.x[IPSI]), 2.0 * math.pi)


def with_state(state: EscooterKfState, **values: float) -> EscooterKfState:
    """A copy with some states set by name (e.g. a known initial heading)."""
    x = state.x.copy()
    for k, v in values.items():
        x[STATE_NAMES.index(k)] = v
    return replace(state, x=x)


__all__ = [
    "IDELTA",
    "IPHI",
    "IPHI_DOT",
    "IPSI",
    "IV",
    "IX",
    "IY",
    "STATE_NAMES",
    "EscooterKfParams",
    "EscooterKfState",
    "EscooterMeasurements",
    "escooter_kf_init",
    "escooter_kf_step",
    "with_state",
    "wrapped_yaw",
]

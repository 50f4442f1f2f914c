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
              P- = F P F^T + Q dt,  F = I + dt df/dx
    update    y = z - h(x-), H = dh/dx, one stacked update of whatever arrived:
              S = H P- H^T + R, K = P- H^T S^-1 (Cholesky), x = x- + K y,
              P = P- - K (P- H^T)^T, then P symmetrized.

df/dx and dh/dx are analytic (``_rolling``, ``_f_and_jacobian``, ``_imu_and_jacobian``,
``_wheel_and_jacobian``: the model is), computed once per evaluation point together with
f and h; tests/core/estimation/test_escooter_kf.py checks them against central
differences of ``leansteer_rates`` / ``leansteer_imu``, and the whole step against the
filter with numerical Jacobians and filterpy's ``update`` it replaced (no numpy call on a
scalar, no array built twice: a Pi-class computer runs this at 100 Hz with room to spare).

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
from dataclasses import dataclass, field, replace

import numpy as np
import pymap3d
from scipy.linalg import lapack

from core.config import LeanSteerVehicle, ScooterdeckConfig
from core.estimation import (
    FloatArray,
    MeasurementError,
    checked_dt,
    checked_floats,
    checked_scalar,
    checked_vector,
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
    fd_step: float = 1e-6  # relative step of the numerical derivatives the analytic ones are tested on
    _q_density: FloatArray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        q = (self.q_position, self.q_position, self.q_yaw, self.q_roll, self.q_roll_rate, self.q_steer, self.q_speed)
        object.__setattr__(self, "_q_density", np.array(q, dtype=np.float64))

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


def _opt(name: str, v: object | None) -> float | None:
    return None if v is None else checked_scalar(name, v)


def _gnss_checked(meas: EscooterMeasurements) -> tuple[float, float] | None:
    if meas.gnss_lat_lon_deg is None:
        return None
    ll = checked_vector("gnss_lat_lon_deg", meas.gnss_lat_lon_deg, 2)
    if abs(ll[0]) > 90.0 or abs(ll[1]) > 180.0:
        raise MeasurementError(f"gnss_lat_lon_deg: out of range: {ll.tolist()}")
    return float(ll[0]), float(ll[1])


_DYNAMIC = (IPSI, IPHI, IPHI_DOT, IDELTA, IV)
"""The states the model's right-hand side depends on (not X, Y)."""
_ROLLING = (IPHI, IPHI_DOT, IDELTA, IV)
"""The states the IMU and the wheel speed depend on."""
_EYE = np.eye(N_STATES)
_EYE.setflags(write=False)


@dataclass(frozen=True, slots=True)
class _Rolling:
    """The lean-steer right-hand side at one state, and its partial derivatives (accel = 0).

    Derivatives ``*_d`` (by delta) and ``*_v`` (by v); the roll acceleration's by phi too.
    Everything the EKF needs of the model once per evaluation point: f, df/dx, the IMU's
    h and dh/dx share these terms.
    """

    c_phi: float
    s_phi: float
    v_r: float
    v_r_d: float
    v_r_v: float
    psi_dot: float
    psi_dot_d: float
    psi_dot_v: float
    psi_ddot: float
    psi_ddot_d: float
    psi_ddot_v: float
    phi_ddot: float
    phi_ddot_phi: float
    phi_ddot_d: float
    phi_ddot_v: float
    kt: float
    kt_d: float


def _rolling(phi: float, delta: float, v: float, steer_rate: float, m: LeanSteerParams) -> _Rolling:
    """``leansteer_rates`` (accel and side force 0) with its analytic derivatives.

    With T = tan delta, t = sin(lambda) T (tan delta_f), k = lr/b, cb = cos(beta) =
    (1 + k^2 t^2)^-1/2 (``core.models.leansteer``, steps 1-3):
    v_r = v cb, psi_dot = v_r t / b, psi_ddot = v cb^3 t_dot / b with
    t_dot = sin(lambda) u (1 + T^2), and
    phi_ddot = (g/h) sin phi + cos phi (v_r psi_dot / h + (lr/h) psi_ddot)
               + psi_dot^2 sin phi cos phi - g lr c / (h^2 b) atan(t).
    """
    tan_d = math.tan(delta)
    sec2 = 1.0 + tan_d * tan_d
    sl = m._sin_lambda
    t = sl * tan_d
    t_d = sl * sec2
    t_dot = sl * steer_rate * sec2
    t_dot_d = 2.0 * tan_d * t_dot
    k = m._k
    kt = k * t
    cb = 1.0 / math.sqrt(1.0 + kt * kt)
    cb_d = -k * kt * cb * cb * cb * t_d
    inv_b = m._inv_b
    v_r = v * cb
    v_r_d = v * cb_d
    psi_dot = v_r * t * inv_b
    psi_dot_d = (v_r_d * t + v_r * t_d) * inv_b
    psi_dot_v = cb * t * inv_b
    cb3 = cb * cb * cb
    psi_ddot = v * cb3 * t_dot * inv_b
    psi_ddot_d = v * (3.0 * cb * cb * cb_d * t_dot + cb3 * t_dot_d) * inv_b
    psi_ddot_v = cb3 * t_dot * inv_b
    inv_h, lr_h = m._inv_h, m._lr_h
    lateral = inv_h * v_r * psi_dot + lr_h * psi_ddot
    lateral_d = inv_h * (v_r_d * psi_dot + v_r * psi_dot_d) + lr_h * psi_ddot_d
    lateral_v = inv_h * (cb * psi_dot + v_r * psi_dot_v) + lr_h * psi_ddot_v
    s_phi, c_phi = math.sin(phi), math.cos(phi)
    sc = s_phi * c_phi
    pd2 = psi_dot * psi_dot
    trail = -m._trail_coeff * math.atan(t)
    trail_d = -m._trail_coeff * t_d / (1.0 + t * t)
    phi_ddot = m._g_h * s_phi + c_phi * lateral + pd2 * sc + trail
    phi_ddot_phi = m._g_h * c_phi - s_phi * lateral + pd2 * (c_phi * c_phi - s_phi * s_phi)
    phi_ddot_d = c_phi * lateral_d + 2.0 * psi_dot * psi_dot_d * sc + trail_d
    phi_ddot_v = c_phi * lateral_v + 2.0 * psi_dot * psi_dot_v * sc
    return _Rolling(
        c_phi, s_phi, v_r, v_r_d, cb, psi_dot, psi_dot_d, psi_dot_v, psi_ddot, psi_ddot_d, psi_ddot_v,
        phi_ddot, phi_ddot_phi, phi_ddot_d, phi_ddot_v, kt, k * t_d,
    )


def _f_and_jacobian(x: FloatArray, steer_rate: float, p: EscooterKfParams) -> tuple[list[float], FloatArray]:
    """f(x, u) (``leansteer_rates``, accel 0) and df/dx, analytic (tested against differences)."""
    psi, phi, phi_dot, delta, v = x[IPSI], x[IPHI], x[IPHI_DOT], x[IDELTA], x[IV]
    r = _rolling(float(phi), float(delta), float(v), steer_rate, p.model)
    c_psi, s_psi = math.cos(psi), math.sin(psi)
    ex = c_psi - r.kt * s_psi  # cos(psi + beta) / cos(beta)
    ey = s_psi + r.kt * c_psi
    xd, yd = r.v_r * ex, r.v_r * ey
    f = [xd, yd, r.psi_dot, float(phi_dot), r.phi_ddot, steer_rate, 0.0]
    J = np.zeros((N_STATES, N_STATES))
    J[IX, IPSI] = -yd
    J[IX, IDELTA] = r.v_r_d * ex - r.v_r * r.kt_d * s_psi
    J[IX, IV] = r.v_r_v * ex
    J[IY, IPSI] = xd
    J[IY, IDELTA] = r.v_r_d * ey + r.v_r * r.kt_d * c_psi
    J[IY, IV] = r.v_r_v * ey
    J[IPSI, IDELTA] = r.psi_dot_d
    J[IPSI, IV] = r.psi_dot_v
    J[IPHI, IPHI_DOT] = 1.0
    J[IPHI_DOT, IPHI] = r.phi_ddot_phi
    J[IPHI_DOT, IDELTA] = r.phi_ddot_d
    J[IPHI_DOT, IV] = r.phi_ddot_v
    return f, J


def _imu_and_jacobian(x: FloatArray, steer_rate: float, p: EscooterKfParams) -> tuple[list[float], list[float]]:
    """h_imu = (a_y, omega_x, omega_z) and its derivatives by (phi, phi_dot, delta, v).

    The terms of ``core.models.leansteer.imu_kinematics`` (a point ``lr + dx`` ahead of
    the rear contact, ``dy`` left, ``dz`` up): r2 = cos phi dy - sin phi dz and
    a_y = cos phi a2 + sin phi (r3'' + g),
    a2 = v_r psi_dot + r2'' + psi_ddot r1 - psi_dot^2 r2. Returned as (h, dh) with dh
    the 3 x 4 derivatives row by row.
    """
    m = p.model
    phi, w, delta, v = float(x[IPHI]), float(x[IPHI_DOT]), float(x[IDELTA]), float(x[IV])
    r = _rolling(phi, delta, v, steer_rate, m)
    s, c = r.s_phi, r.c_phi
    r1 = m.lr_m + p.imu_offset_m[0]
    L, Hh = p.imu_offset_m[1], p.imu_offset_m[2]
    A, A_phi, A_d, A_v = r.phi_ddot, r.phi_ddot_phi, r.phi_ddot_d, r.phi_ddot_v
    w2 = w * w
    r2 = c * L - s * Hh
    r2_phi = -s * L - c * Hh
    r2dd = -L * (c * w2 + s * A) + Hh * (s * w2 - c * A)
    r2dd_phi = -L * (-s * w2 + c * A + s * A_phi) + Hh * (c * w2 + s * A - c * A_phi)
    r2dd_w = -2.0 * L * c * w + 2.0 * Hh * s * w
    lever2 = -(L * s + Hh * c)  # d r2'' / d A
    r3dd = L * (c * A - s * w2) - Hh * (c * w2 + s * A)
    r3dd_phi = L * (-s * A + c * A_phi - c * w2) - Hh * (-s * w2 + c * A + s * A_phi)
    r3dd_w = -2.0 * L * s * w - 2.0 * Hh * c * w
    lever3 = L * c - Hh * s  # d r3'' / d A
    pd, pdd = r.psi_dot, r.psi_ddot
    a2 = r.v_r * pd + r2dd + pdd * r1 - pd * pd * r2
    a2_phi = r2dd_phi - pd * pd * r2_phi
    a2_w = r2dd_w
    a2_d = r.v_r_d * pd + r.v_r * r.psi_dot_d + lever2 * A_d + r.psi_ddot_d * r1 - 2.0 * pd * r.psi_dot_d * r2
    a2_v = r.v_r_v * pd + r.v_r * r.psi_dot_v + lever2 * A_v + r.psi_ddot_v * r1 - 2.0 * pd * r.psi_dot_v * r2
    f3 = r3dd + m.g_m_s2
    h = [c * a2 + s * f3, w, pd * c]
    dh = [
        -s * a2 + c * a2_phi + c * f3 + s * r3dd_phi, c * a2_w + s * r3dd_w,
        c * a2_d + s * lever3 * A_d, c * a2_v + s * lever3 * A_v,
        0.0, 1.0, 0.0, 0.0,
        -pd * s, 0.0, r.psi_dot_d * c, r.psi_dot_v * c,
    ]
    return h, dh


def _wheel_and_jacobian(x: FloatArray, p: EscooterKfParams) -> tuple[float, float, float]:
    """Front wheel ground speed v sqrt((1 + t^2) / (1 + k^2 t^2)) (m/s), and its d/d delta, d/d v."""
    m = p.model
    tan_d = math.tan(float(x[IDELTA]))
    sl = m._sin_lambda
    t = sl * tan_d
    t_d = sl * (1.0 + tan_d * tan_d)
    k2 = m._k2
    den = 1.0 + k2 * t * t
    root = math.sqrt((1.0 + t * t) / den)
    v = float(x[IV])
    # d root / dt = t (1 - k^2) / (den^2 root)
    return v * root, v * t * (1.0 - k2) / (den * den * root) * t_d, root


def _f(x: FloatArray, steer_rate: float, p: EscooterKfParams) -> FloatArray:
    """f(x, u) from the model itself (``leansteer_rates``): the reference the EKF's terms are tested on."""
    xd, yd, psi_dot, phi_ddot, _, _ = leansteer_rates(
        float(x[IPSI]), float(x[IPHI]), float(x[IDELTA]), float(x[IV]), steer_rate, 0.0, 0.0, p.model
    )
    return np.array([xd, yd, psi_dot, float(x[IPHI_DOT]), phi_ddot, steer_rate, 0.0], dtype=np.float64)


def _h_imu(x: FloatArray, steer_rate: float, p: EscooterKfParams) -> FloatArray:
    """h_imu from the model itself (``leansteer_imu``): the reference the EKF's terms are tested on."""
    gyro, accel = leansteer_imu(x, (steer_rate, 0.0), p.model, p.imu_offset_m)
    return np.array([accel[1], gyro[0], gyro[2]])


def _h_wheel(x: FloatArray, p: EscooterKfParams) -> FloatArray:
    """Front wheel ground speed (m/s): the front contact moves at v cos(beta) / cos(delta_f)."""
    m = p.model
    t = math.sin(m.lambda_rad) * math.tan(x[IDELTA])
    k = m.lr_m / m.b_m
    return np.array([x[IV] * math.sqrt((1.0 + t * t) / (1.0 + k * k * t * t))])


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
    gnss = _gnss_checked(meas)
    h_acc = _opt("gnss_h_acc_m", meas.gnss_h_acc_m)
    gnss_speed = _opt("gnss_speed_m_s", meas.gnss_speed_m_s)
    gnss_heading = _opt("gnss_heading_deg", meas.gnss_heading_deg)
    accel = None if meas.accel_m_s2 is None else checked_floats("accel_m_s2", meas.accel_m_s2, 3)
    gyro = None if meas.gyro_rad_s is None else checked_floats("gyro_rad_s", meas.gyro_rad_s, 3)
    if (accel is None) != (gyro is None):
        raise MeasurementError("accel_m_s2 and gyro_rad_s come together from one IMU sample")
    steer = _opt("steer_rad", meas.steer_rad)
    wheel = _opt("wheel_speed_rad_s", meas.wheel_speed_rad_s)
    p = params

    # ---- predict
    f, J = _f_and_jacobian(state.x, u, p)
    F = J
    F *= dt
    F += _EYE
    x = state.x + dt * np.array(f)
    P = F @ state.P @ F.T
    P.flat[:: N_STATES + 1] += p._q_density * dt

    # ---- GNSS origin and heading initialisation
    origin = state.origin_deg
    z: list[float] = []  # innovations z - h(x-)
    r: list[float] = []
    rows: list[tuple[int, tuple[int, ...], list[float]]] = []  # (row, states, dh/dx at those states)
    if gnss is not None:
        if origin is None:
            origin = gnss
        e, n, _ = pymap3d.geodetic2enu(gnss[0], gnss[1], 0.0, origin[0], origin[1], 0.0)
        if gnss_heading is not None and gnss_speed is not None and gnss_speed >= 1.0 and P[IPSI, IPSI] > 0.5**2:
            # a heading still unknown is taken from the receiver's course over ground
            x[IPSI] = math.radians(90.0 - gnss_heading)
            P[IPSI, :] = 0.0
            P[:, IPSI] = 0.0
            P[IPSI, IPSI] = math.radians(10.0) ** 2
        sigma = max(p.sigma_gnss_m, h_acc if h_acc is not None else 0.0)
        dx, dy = p.gps_offset_m
        c, s = math.cos(x[IPSI]), math.sin(x[IPSI])
        z += [float(e) - (x[IX] + c * dx - s * dy), float(n) - (x[IY] + s * dx + c * dy)]
        rows += [(len(r), (IX, IPSI), [1.0, -s * dx - c * dy]), (len(r) + 1, (IY, IPSI), [1.0, c * dx - s * dy])]
        r += [sigma**2, sigma**2]
    if accel is not None and gyro is not None:
        h, dh = _imu_and_jacobian(x, u, p)
        k0 = len(r)
        z += [accel[1] - h[0], gyro[0] - h[1], gyro[2] - h[2]]
        rows += [(k0 + i, _ROLLING, dh[4 * i : 4 * i + 4]) for i in range(3)]
        r += [p.sigma_accel_m_s2**2, p.sigma_gyro_rad_s**2, p.sigma_gyro_rad_s**2]
    if steer is not None:
        z.append(steer - x[IDELTA])
        rows.append((len(r), (IDELTA,), [1.0]))
        r.append(p.sigma_steer_rad**2)
    if wheel is not None:
        hw, hw_d, hw_v = _wheel_and_jacobian(x, p)
        z.append(wheel * p.r_wheel_m - hw)
        rows.append((len(r), (IDELTA, IV), [hw_d, hw_v]))
        r.append(p.sigma_speed_m_s**2)

    if r:
        # EKF update on the innovations y = z - h(x-), H = dh/dx at x-: S = H P H^T + R,
        # K = P H^T S^-1, x += K y, P -= K (P H^T)^T. filterpy's ``update`` computes the same
        # P in Joseph form, (I - KH) P (I - KH)^T + K R K^T, equal for this (optimal) K up to
        # round-off (tests: 1e-6 of P's largest entry) at a third of the matrix products.
        H = np.zeros((len(r), N_STATES))
        for row, states, values in rows:
            for i, value in zip(states, values, strict=True):
                H[row, i] = value
        PHt = P @ H.T
        S = H @ PHt
        S.flat[:: len(r) + 1] += r
        # K^T = S^-1 (P H^T)^T by Cholesky (LAPACK dposv: S is symmetric positive definite,
        # R > 0), a third of the cost of numpy's inv for a 7 x 7; then x += K y, P -= K (P H^T)^T
        _, Kt, info = lapack.dposv(S, PHt.T)
        if info != 0:  # pragma: no cover - S is positive definite unless P went bad
            Kt = np.linalg.solve(S, PHt.T)
        x += np.array(z) @ Kt
        P -= PHt @ Kt
    P += P.T
    P *= 0.5
    return EscooterKfState(x=x, P=P, origin_deg=origin)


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

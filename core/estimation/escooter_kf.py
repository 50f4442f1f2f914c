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
              P = (I - K H) P- (I - K H)^T + K R K^T (Joseph form, as filterpy's:
              ``_joseph_update``), then P symmetrized.

df/dx and dh/dx are analytic (``_rolling``, ``_f_and_jacobian``, ``_imu_and_jacobian``,
``_wheel_and_jacobian``: the model is), computed once per evaluation point together with
f and h; tests/core/estimation/test_escooter_kf.py checks them against central
differences of ``leansteer_rates`` / ``_h_imu``, and the whole step against the
filter with numerical Jacobians and filterpy's ``update`` it replaced.

The arithmetic of a step (predict, h and H of what arrived, the stacked update) is one
compiled kernel, ``_ekf_kernel`` (numba, ``core.estimation.kernel``: compiled once and
cached on disk), with the model terms above compiled beside it; ``escooter_kf_step``
checks and lays out the measurements for it and turns a GNSS fix into east/north. As
numpy calls on 7 x 7 matrices the step was ~70 µs of call overhead; compiled it is a
few microseconds. The IMU's measurement model h(x) and its Jacobian are in one place,
``_imu_and_jacobian`` (the kernel's update takes its rows from there).

h for the IMU is ``core.models.leansteer.imu_kinematics`` at the model's rates: specific
force and rates at the IMU point of the rolling frame (gravity, centripetal v psi_dot, the
yaw acceleration through the IMU's lever arm, the roll rate's centripetal terms), with the
roll acceleration taken as zero-mean noise rather than the model's free-fall value
(``_h_imu``): standing still, a_y = g sin phi at any IMU height. With the free-fall value
a_y per rad of roll would be g (1 - h_imu / h), 0 on the e-scooter (IMU at the centre of
mass) and -0.18 g on the red bike (IMU above it), and a small a_y residual became degrees
of roll, of either sign (docs/autobike.md, "Findings on the shared logs").

The longitudinal acceleration is not an input (unknown drive torque): v is a random walk
with density ``q_speed``. Latitude/longitude become local east/north through pymap3d's
``geodetic2enu`` with the origin at the first fix, kept in the estimate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache
from typing import NamedTuple

import numpy as np
import pymap3d

from core.config import LeanSteerVehicle, ScooterdeckConfig
from core.estimation import (
    FloatArray,
    MeasurementError,
    checked_dt,
    checked_floats,
    checked_scalar,
    checked_vector,
)
from core.estimation.kernel import compiled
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
    imu_kinematics,
    leansteer_rates,
    rear_contact_acceleration,
)

_SIGMA_GYRO_RAD_S = 0.01
_SIGMA_ACCEL_M_S2 = 0.3
_SIGMA_ROLL_ACCEL_RAD_S2 = 1.0
"""The roll acceleration a_y's model leaves out (``_h_imu``), as noise seen through the
IMU's height: the shared logs' moving RMS is 0.35 (red bike) to 0.93 rad/s^2 (e-scooter)."""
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
    sigma_accel_m_s2: float = 0.3  # _SIGMA_ACCEL_M_S2; from_config adds the unmodelled roll acceleration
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
    kernel: KernelParams = field(init=False, repr=False, compare=False)
    """The same figures as the compiled step takes them."""
    _packed: FloatArray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        q = (self.q_position, self.q_position, self.q_yaw, self.q_roll, self.q_roll_rate, self.q_steer, self.q_speed)
        object.__setattr__(self, "_q_density", np.array(q, dtype=np.float64))
        m = self.model
        kernel = KernelParams(
            m._sin_lambda, m._k, m._k2, m._inv_b, m._inv_h, m._lr_h, m._g_h, m._trail_coeff, m.lr_m, m.g_m_s2,
            *self.imu_offset_m, *self.gps_offset_m, self.r_wheel_m,
            self.sigma_gnss_m, self.sigma_accel_m_s2**2, self.sigma_gyro_rad_s**2, self.sigma_steer_rad**2,
            self.sigma_speed_m_s**2, *q,
        )
        object.__setattr__(self, "kernel", kernel)
        object.__setattr__(self, "_packed", np.array(kernel, dtype=np.float64))
        # compile (or load from numba's cache) now, not in the first control cycle
        _ekf_kernel(np.zeros(N_STATES), np.eye(N_STATES), 0.0, 0.01, self._packed, (0.0,) * _N_Z, 31,
                    np.empty(N_STATES), np.empty((N_STATES, N_STATES)))

    @classmethod
    def from_config(cls, config: ScooterdeckConfig) -> EscooterKfParams:
        """Geometry from ``vehicle``, gyro noise from the calibration when it was measured.

        a_y's noise: the sensor's and the unmodelled roll acceleration through the IMU
        height, sqrt(0.3^2 + (h_imu _SIGMA_ROLL_ACCEL_RAD_S2)^2) m/s^2.
        """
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
            sigma_accel_m_s2=math.hypot(_SIGMA_ACCEL_M_S2, v.imu_height_m * _SIGMA_ROLL_ACCEL_RAD_S2),
            sigma_gyro_rad_s=sigma_gyro,
            sigma_steer_rad=sigma_steer,
        )


class EscooterKfState(NamedTuple):
    """Estimate, covariance and the GNSS origin (lat, lon in degrees; None before the first fix).

    Immutable, a named tuple: one is made every cycle (as ``EscooterMeasurements``).
    """

    x: FloatArray
    P: FloatArray
    origin_deg: tuple[float, float] | None = None

    def value(self, name: str) -> float:
        return float(self.x[STATE_NAMES.index(name)])


class EscooterMeasurements(NamedTuple):
    """What arrived this cycle (None: nothing new from that device).

    Immutable, as a named tuple rather than a frozen dataclass: one is made every cycle,
    and a frozen dataclass's ``__init__`` (``object.__setattr__`` per field) costs twice a
    named tuple's.
    """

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


def _gnss_checked(meas: EscooterMeasurements) -> tuple[float, float] | None:
    if meas.gnss_lat_lon_deg is None:
        return None
    lat, lon = checked_floats("gnss_lat_lon_deg", meas.gnss_lat_lon_deg, 2)
    if abs(lat) > 90.0 or abs(lon) > 180.0:
        raise MeasurementError(f"gnss_lat_lon_deg: out of range: {[lat, lon]}")
    return lat, lon


@lru_cache(maxsize=16)
def _origin_ecef(lat0_deg: float, lon0_deg: float) -> tuple[float, float, float]:
    """The GNSS origin in ECEF (m): the half of ``pymap3d.geodetic2enu`` that is the same at every fix."""
    x, y, z = pymap3d.geodetic2ecef(lat0_deg, lon0_deg, 0.0)
    return x, y, z


def _enu_m(lat_deg: float, lon_deg: float, origin_deg: tuple[float, float]) -> tuple[float, float]:
    """East and north (m) of the origin: ``pymap3d.geodetic2enu``'s own steps, the origin's ECEF cached."""
    x1, y1, z1 = pymap3d.geodetic2ecef(lat_deg, lon_deg, 0.0)
    x2, y2, z2 = _origin_ecef(*origin_deg)
    e, n, _ = pymap3d.uvw2enu(x1 - x2, y1 - y2, z1 - z2, origin_deg[0], origin_deg[1])
    return float(e), float(n)


_DYNAMIC = (IPSI, IPHI, IPHI_DOT, IDELTA, IV)
"""The states the model's right-hand side depends on (not X, Y)."""
_ROLLING = (IPHI, IPHI_DOT, IDELTA, IV)
"""The states the IMU and the wheel speed depend on."""


class KernelParams(NamedTuple):
    """Everything the compiled step needs of ``EscooterKfParams``, as floats (SI units).

    Built once per ``EscooterKfParams`` (``EscooterKfParams.kernel``) and handed to the
    kernel as one float64 array in this order (``_unpack`` turns it back into this tuple
    inside the kernel: a tuple of 30 floats costs more to pass than one array).
    """

    # the model's derived constants (``core.models.leansteer.LeanSteerParams``)
    sin_lambda: float
    k: float  # lr / b
    k2: float
    inv_b: float
    inv_h: float
    lr_h: float  # lr / h
    g_h: float  # g / h
    trail_coeff: float
    lr_m: float
    g_m_s2: float
    # geometry
    imu_dx_m: float
    imu_dy_m: float
    imu_dz_m: float
    gps_dx_m: float
    gps_dy_m: float
    r_wheel_m: float
    # measurement noise: the GNSS floor (m), the others as variances
    sigma_gnss_m: float
    var_accel: float
    var_gyro: float
    var_steer: float
    var_speed: float
    # process noise densities, state order
    q_x: float
    q_y: float
    q_yaw: float
    q_roll: float
    q_roll_rate: float
    q_steer: float
    q_speed: float


@compiled
def _unpack(a: FloatArray) -> KernelParams:
    return KernelParams(
        a[0], a[1], a[2], a[3], a[4], a[5], a[6], a[7], a[8], a[9], a[10], a[11], a[12], a[13], a[14],
        a[15], a[16], a[17], a[18], a[19], a[20], a[21], a[22], a[23], a[24], a[25], a[26], a[27],
    )


class _Rolling(NamedTuple):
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


@compiled
def _rolling(phi: float, delta: float, v: float, steer_rate: float, m: KernelParams) -> _Rolling:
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
    sl = m.sin_lambda
    t = sl * tan_d
    t_d = sl * sec2
    t_dot = sl * steer_rate * sec2
    t_dot_d = 2.0 * tan_d * t_dot
    k = m.k
    kt = k * t
    cb = 1.0 / math.sqrt(1.0 + kt * kt)
    cb_d = -k * kt * cb * cb * cb * t_d
    inv_b = m.inv_b
    v_r = v * cb
    v_r_d = v * cb_d
    psi_dot = v_r * t * inv_b
    psi_dot_d = (v_r_d * t + v_r * t_d) * inv_b
    psi_dot_v = cb * t * inv_b
    cb3 = cb * cb * cb
    psi_ddot = v * cb3 * t_dot * inv_b
    psi_ddot_d = v * (3.0 * cb * cb * cb_d * t_dot + cb3 * t_dot_d) * inv_b
    psi_ddot_v = cb3 * t_dot * inv_b
    inv_h, lr_h = m.inv_h, m.lr_h
    lateral = inv_h * v_r * psi_dot + lr_h * psi_ddot
    lateral_d = inv_h * (v_r_d * psi_dot + v_r * psi_dot_d) + lr_h * psi_ddot_d
    lateral_v = inv_h * (cb * psi_dot + v_r * psi_dot_v) + lr_h * psi_ddot_v
    s_phi, c_phi = math.sin(phi), math.cos(phi)
    sc = s_phi * c_phi
    pd2 = psi_dot * psi_dot
    trail = -m.trail_coeff * math.atan(t)
    trail_d = -m.trail_coeff * t_d / (1.0 + t * t)
    phi_ddot = m.g_h * s_phi + c_phi * lateral + pd2 * sc + trail
    phi_ddot_phi = m.g_h * c_phi - s_phi * lateral + pd2 * (c_phi * c_phi - s_phi * s_phi)
    phi_ddot_d = c_phi * lateral_d + 2.0 * psi_dot * psi_dot_d * sc + trail_d
    phi_ddot_v = c_phi * lateral_v + 2.0 * psi_dot * psi_dot_v * sc
    return _Rolling(
        c_phi, s_phi, v_r, v_r_d, cb, psi_dot, psi_dot_d, psi_dot_v, psi_ddot, psi_ddot_d, psi_ddot_v,
        phi_ddot, phi_ddot_phi, phi_ddot_d, phi_ddot_v, kt, k * t_d,
    )


@compiled
def _f_and_jacobian(x: FloatArray, steer_rate: float, p: KernelParams) -> tuple[FloatArray, FloatArray]:
    """f(x, u) (``leansteer_rates``, accel 0) and df/dx, analytic (tested against differences)."""
    psi, phi_dot = x[IPSI], x[IPHI_DOT]
    r = _rolling(x[IPHI], x[IDELTA], x[IV], steer_rate, p)
    c_psi, s_psi = math.cos(psi), math.sin(psi)
    ex = c_psi - r.kt * s_psi  # cos(psi + beta) / cos(beta)
    ey = s_psi + r.kt * c_psi
    xd, yd = r.v_r * ex, r.v_r * ey
    f = np.empty(N_STATES)
    f[IX], f[IY], f[IPSI], f[IPHI] = xd, yd, r.psi_dot, phi_dot
    f[IPHI_DOT], f[IDELTA], f[IV] = r.phi_ddot, steer_rate, 0.0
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


@compiled
def _imu_and_jacobian(x: FloatArray, steer_rate: float, p: KernelParams) -> tuple[FloatArray, FloatArray]:
    """h_imu = (a_y, omega_x, omega_z) and its derivatives by (phi, phi_dot, delta, v): the IMU's h(x).

    The one place of the IMU's measurement model in the filter (the reference it is tested
    on is ``_h_imu``). The terms of ``core.models.leansteer.imu_kinematics`` (a point
    ``lr + dx`` ahead of the rear contact, ``dy`` left, ``dz`` up) with the roll
    acceleration taken as zero (``_h_imu`` says why): r2 = cos phi dy - sin phi dz,
    r2'' = phi_dot^2 (sin phi dz - cos phi dy), r3'' = -phi_dot^2 (sin phi dy + cos phi dz),
    a2 = v_r psi_dot + r2'' + psi_ddot r1 - psi_dot^2 r2 and
    a_y = cos phi a2 + sin phi (r3'' + g): standing still, g sin phi. Returned as (h, dh)
    with dh the 3 x 4 derivatives (rows: a_y, omega_x, omega_z; columns: ``_ROLLING``).
    """
    phi, w, delta, v = x[IPHI], x[IPHI_DOT], x[IDELTA], x[IV]
    r = _rolling(phi, delta, v, steer_rate, p)
    s, c = r.s_phi, r.c_phi
    r1 = p.lr_m + p.imu_dx_m
    L, Hh = p.imu_dy_m, p.imu_dz_m
    w2 = w * w
    r2 = c * L - s * Hh
    r2_phi = -s * L - c * Hh
    r2dd = w2 * (s * Hh - c * L)
    r2dd_phi = w2 * (c * Hh + s * L)
    r2dd_w = 2.0 * w * (s * Hh - c * L)
    r3dd = -w2 * (s * L + c * Hh)
    r3dd_phi = w2 * (s * Hh - c * L)
    r3dd_w = -2.0 * w * (s * L + c * Hh)
    pd, pdd = r.psi_dot, r.psi_ddot
    a2 = r.v_r * pd + r2dd + pdd * r1 - pd * pd * r2
    a2_phi = r2dd_phi - pd * pd * r2_phi
    a2_w = r2dd_w
    a2_d = r.v_r_d * pd + r.v_r * r.psi_dot_d + r.psi_ddot_d * r1 - 2.0 * pd * r.psi_dot_d * r2
    a2_v = r.v_r_v * pd + r.v_r * r.psi_dot_v + r.psi_ddot_v * r1 - 2.0 * pd * r.psi_dot_v * r2
    f3 = r3dd + p.g_m_s2
    h = np.empty(3)
    h[0], h[1], h[2] = c * a2 + s * f3, w, pd * c
    dh = np.empty((3, 4))
    dh[0, 0] = -s * a2 + c * a2_phi + c * f3 + s * r3dd_phi
    dh[0, 1] = c * a2_w + s * r3dd_w
    dh[0, 2] = c * a2_d
    dh[0, 3] = c * a2_v
    dh[1, 0], dh[1, 1], dh[1, 2], dh[1, 3] = 0.0, 1.0, 0.0, 0.0
    dh[2, 0], dh[2, 1], dh[2, 2], dh[2, 3] = -pd * s, 0.0, r.psi_dot_d * c, r.psi_dot_v * c
    return h, dh


@compiled
def _wheel_and_jacobian(x: FloatArray, p: KernelParams) -> tuple[float, float, float]:
    """Front wheel ground speed v sqrt((1 + t^2) / (1 + k^2 t^2)) (m/s), and its d/d delta, d/d v."""
    tan_d = math.tan(x[IDELTA])
    sl = p.sin_lambda
    t = sl * tan_d
    t_d = sl * (1.0 + tan_d * tan_d)
    k2 = p.k2
    den = 1.0 + k2 * t * t
    root = math.sqrt((1.0 + t * t) / den)
    v = x[IV]
    # d root / dt = t (1 - k^2) / (den^2 root)
    return v * root, v * t * (1.0 - k2) / (den * den * root) * t_d, root


def _f(x: FloatArray, steer_rate: float, p: EscooterKfParams) -> FloatArray:
    """f(x, u) from the model itself (``leansteer_rates``): the reference the EKF's terms are tested on."""
    xd, yd, psi_dot, phi_ddot, _, _ = leansteer_rates(
        float(x[IPSI]), float(x[IPHI]), float(x[IDELTA]), float(x[IV]), steer_rate, 0.0, 0.0, p.model
    )
    return np.array([xd, yd, psi_dot, float(x[IPHI_DOT]), phi_ddot, steer_rate, 0.0], dtype=np.float64)


def _h_imu(x: FloatArray, steer_rate: float, p: EscooterKfParams) -> FloatArray:
    """h_imu from the model itself: ``imu_kinematics`` with the model's rates, the roll acceleration 0.

    The reference the EKF's terms are tested on. The accelerometer sees the roll
    acceleration through the IMU's height, a_y = g sin phi - dz phi_ddot + ..., and phi_ddot
    is no state: the model's free-fall value (g/h) sin phi + ... would make a_y =
    g sin phi (1 - dz/h) standing still, a gain that is 0 with the IMU at the centre of mass
    and negative above it (the red bike: -0.18 g), where the real vehicle at rest (held, on
    a stand, or balanced with zero mean roll acceleration) reads g sin phi. On the shared
    logs that free-fall phi_ddot along our own estimate predicts the gyro's roll
    acceleration worse than 0 does (docs/autobike.md, "Findings"), so the unknown roll
    acceleration is taken as zero-mean measurement noise: phi_ddot = 0 here (as the
    simulator's IMU reads a held vehicle). The roll rate's centripetal terms stay.
    """
    _, _, psi_dot, _, psi_ddot, v_r = leansteer_rates(
        float(x[IPSI]), float(x[IPHI]), float(x[IDELTA]), float(x[IV]), steer_rate, 0.0, 0.0, p.model
    )
    m = p.model
    gyro, accel = imu_kinematics(
        float(x[IPHI]), float(x[IPHI_DOT]), 0.0, psi_dot, psi_ddot, v_r,
        rear_contact_acceleration(float(x[IDELTA]), float(x[IV]), steer_rate, 0.0, m),
        m.lr_m + p.imu_offset_m[0], p.imu_offset_m[1], p.imu_offset_m[2], m.g_m_s2,
    )
    return np.array([accel[1], gyro[0], gyro[2]])


def _h_wheel(x: FloatArray, p: EscooterKfParams) -> FloatArray:
    """Front wheel ground speed (m/s): the front contact moves at v cos(beta) / cos(delta_f)."""
    m = p.model
    t = math.sin(m.lambda_rad) * math.tan(x[IDELTA])
    k = m.lr_m / m.b_m
    return np.array([x[IV] * math.sqrt((1.0 + t * t) / (1.0 + k * k * t * t))])


# --------------------------------------------------------------------------- the compiled step

# what arrived (bits of ``flags``) and where its values are in the measurement vector ``z``
_HAS_GNSS, _HAS_HEADING, _HAS_IMU, _HAS_STEER, _HAS_WHEEL = 1, 2, 4, 8, 16
_Z_EAST, _Z_NORTH, _Z_H_ACC, _Z_YAW = range(4)
_Z_ACCEL, _Z_GYRO = 4, 7  # x, y, z of each
_Z_STEER, _Z_WHEEL = 10, 11
_N_Z = 12
_MAX_ROWS = 7  # GNSS 2 + IMU 3 + steer 1 + wheel 1
_HEADING_UNKNOWN_VAR = 0.5**2
_HEADING_INIT_VAR = math.radians(10.0) ** 2


@compiled
def _ekf_kernel(
    x0: FloatArray,
    P0: FloatArray,
    u: float,
    dt: float,
    packed: FloatArray,
    z: tuple[float, ...],
    flags: int,
    x: FloatArray,
    P: FloatArray,
) -> int:
    """One EKF cycle into ``x`` and ``P`` (x0, P0 untouched): 0, or 1 (x, P unset) if z is not finite.

    ``x`` (7) and ``P`` (7 x 7) are the caller's new arrays: written here, not returned, so
    the call does not box new arrays (numba's boxing of a returned array costs more than
    the caller's ``np.empty``).

    The equations of the module docstring. ``z`` holds the measurements ``flags`` says
    arrived, at the ``_Z_*`` places: east/north of the origin (m) and the receiver's
    h_acc (m), the receiver's course as a yaw (rad, used only while the yaw is unknown),
    the IMU's specific force and rates (body x, y, z), the steer angle (rad), the front
    wheel's ground speed (m/s); zeros elsewhere.
    """
    n = N_STATES
    for i in range(_N_Z):
        if not math.isfinite(z[i]):
            return 1
    p = _unpack(packed)

    # ---- predict: x- = x + dt f, P- = F P F^T + Q dt with F = I + dt df/dx
    f, F = _f_and_jacobian(x0, u, p)
    for i in range(n):
        x[i] = x0[i] + dt * f[i]
        for j in range(n):
            F[i, j] *= dt
        F[i, i] += 1.0
    FP = np.zeros((n, n))
    for i in range(n):
        for k in range(n):
            fik = F[i, k]
            if fik != 0.0:  # F is sparse: I plus the model's 12 derivatives
                for j in range(n):
                    FP[i, j] += fik * P0[k, j]
    P[:, :] = 0.0
    for i in range(n):
        for k in range(n):
            fik = F[i, k]
            if fik != 0.0:
                for j in range(n):
                    P[j, i] += FP[j, k] * fik
    q = (p.q_x, p.q_y, p.q_yaw, p.q_roll, p.q_roll_rate, p.q_steer, p.q_speed)
    for i in range(n):
        P[i, i] += q[i] * dt

    # ---- innovations y = z - h(x-), rows of H = dh/dx at x-, variances R
    H = np.zeros((_MAX_ROWS, n))
    y = np.empty(_MAX_ROWS)
    r = np.empty(_MAX_ROWS)
    m = 0
    if flags & _HAS_GNSS:
        if flags & _HAS_HEADING and P[IPSI, IPSI] > _HEADING_UNKNOWN_VAR:
            # a heading still unknown is taken from the receiver's course over ground
            x[IPSI] = z[_Z_YAW]
            for i in range(n):
                P[IPSI, i] = 0.0
                P[i, IPSI] = 0.0
            P[IPSI, IPSI] = _HEADING_INIT_VAR
        sigma = max(p.sigma_gnss_m, z[_Z_H_ACC])
        dx, dy = p.gps_dx_m, p.gps_dy_m
        c, s = math.cos(x[IPSI]), math.sin(x[IPSI])
        y[m] = z[_Z_EAST] - (x[IX] + c * dx - s * dy)
        y[m + 1] = z[_Z_NORTH] - (x[IY] + s * dx + c * dy)
        H[m, IX] = 1.0
        H[m, IPSI] = -s * dx - c * dy
        H[m + 1, IY] = 1.0
        H[m + 1, IPSI] = c * dx - s * dy
        r[m] = r[m + 1] = sigma * sigma
        m += 2
    if flags & _HAS_IMU:
        h, dh = _imu_and_jacobian(x, u, p)
        y[m] = z[_Z_ACCEL + 1] - h[0]  # a_y
        y[m + 1] = z[_Z_GYRO] - h[1]  # omega_x
        y[m + 2] = z[_Z_GYRO + 2] - h[2]  # omega_z
        for i in range(3):
            H[m + i, IPHI] = dh[i, 0]
            H[m + i, IPHI_DOT] = dh[i, 1]
            H[m + i, IDELTA] = dh[i, 2]
            H[m + i, IV] = dh[i, 3]
        r[m] = p.var_accel
        r[m + 1] = r[m + 2] = p.var_gyro
        m += 3
    if flags & _HAS_STEER:
        y[m] = z[_Z_STEER] - x[IDELTA]
        H[m, IDELTA] = 1.0
        r[m] = p.var_steer
        m += 1
    if flags & _HAS_WHEEL:
        hw, hw_d, hw_v = _wheel_and_jacobian(x, p)
        y[m] = z[_Z_WHEEL] - hw
        H[m, IDELTA] = hw_d
        H[m, IV] = hw_v
        r[m] = p.var_speed
        m += 1

    if m > 0:
        _joseph_update(x, P, H, y, r, m)
    for i in range(n):  # symmetrize: the round-off asymmetry the update leaves
        for j in range(i + 1, n):
            P[i, j] = P[j, i] = 0.5 * (P[i, j] + P[j, i])
    return 0


@compiled
def _joseph_update(x: FloatArray, P: FloatArray, H: FloatArray, y: FloatArray, r: FloatArray, m: int) -> None:
    """The stacked update of the first ``m`` rows of ``H``, in place: x += K y and P in Joseph form.

    S = H P H^T + R (R = diag r), K = P H^T S^-1 (``_solve_spd``), x += K y and
    P := (I - K H) P (I - K H)^T + K R K^T, as filterpy's ``update`` (the lower half,
    mirrored). For the optimal K that equals P - K (P H^T)^T, but the Joseph form keeps P
    positive semi-definite under round-off where the difference does not (a large H P H^T
    against R: P lost definiteness and S became singular once in the config property test;
    tests/core/estimation/test_escooter_kf.py makes the short form fail where this holds).
    H selects few states, but products over only those were no cheaper here: the whole
    update is about a microsecond of a ~75 µs step.
    """
    n = N_STATES
    PHt = np.empty((n, m))
    Kt = np.empty((m, n))  # (P H^T)^T, then solved in place for K^T = S^-1 (P H^T)^T
    for i in range(n):
        for a in range(m):
            acc = 0.0
            for j in range(n):
                acc += P[i, j] * H[a, j]
            PHt[i, a] = Kt[a, i] = acc
    S = np.empty((m, m))
    for a in range(m):
        for b in range(m):
            acc = 0.0
            for j in range(n):
                acc += H[a, j] * PHt[j, b]
            S[a, b] = acc
        S[a, a] += r[a]
    _solve_spd(S, Kt)
    A = np.empty((n, n))  # I - K H
    for i in range(n):
        acc = 0.0
        for a in range(m):
            acc += y[a] * Kt[a, i]
        x[i] += acc
        for j in range(n):
            acc = 0.0
            for a in range(m):
                acc += Kt[a, i] * H[a, j]
            A[i, j] = (1.0 if i == j else 0.0) - acc
    AP = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            acc = 0.0
            for k in range(n):
                acc += A[i, k] * P[k, j]
            AP[i, j] = acc
    for i in range(n):
        for j in range(i + 1):
            acc = 0.0
            for k in range(n):
                acc += AP[i, k] * A[j, k]
            for a in range(m):
                acc += Kt[a, i] * r[a] * Kt[a, j]
            P[i, j] = P[j, i] = acc


@compiled
def _solve_spd(S: FloatArray, B: FloatArray) -> None:
    """B := S^-1 B for a symmetric positive definite S (m x m) by Cholesky, B (m x k).

    S is positive definite while P is (R > 0); should round-off ever break that, numpy's
    LU solve (LAPACK) gives the answer instead.
    """
    m, k = B.shape
    L = np.zeros((m, m))
    for i in range(m):
        for j in range(i + 1):
            acc = S[i, j]
            for t in range(j):
                acc -= L[i, t] * L[j, t]
            if i == j:
                if acc <= 0.0:
                    B[:, :] = np.linalg.solve(S, B)
                    return
                L[i, i] = math.sqrt(acc)
            else:
                L[i, j] = acc / L[j, j]
    # L L^T X = B: forward, then back substitution, the k columns side by side (each
    # column's substitution is a chain of dependent divisions; interleaved, the chains
    # overlap: half the time of one column after the other, the same operations)
    for i in range(m):
        for c in range(k):
            acc = B[i, c]
            for t in range(i):
                acc -= L[i, t] * B[t, c]
            B[i, c] = acc / L[i, i]
    for i in range(m - 1, -1, -1):
        for c in range(k):
            acc = B[i, c]
            for t in range(i + 1, m):
                acc -= L[t, i] * B[t, c]
            B[i, c] = acc / L[i, i]


_ZERO3 = (0.0, 0.0, 0.0)


def _float(name: str, value: object) -> float:
    """A measurement as a float: a Python float passes as it is (the kernel checks it is finite)."""
    return value if type(value) is float else checked_scalar(name, value)


def _floats3(name: str, value: object) -> tuple[float, ...]:
    """A 3-vector as a tuple of floats: a tuple of three floats passes as it is (the kernel checks them)."""
    if type(value) is tuple and len(value) == 3 and type(value[0]) is float and type(value[1]) is float \
            and type(value[2]) is float:
        return value
    return checked_floats(name, value, 3)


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
    The arithmetic is ``_ekf_kernel`` (compiled); here the measurements are checked and
    laid out for it, and the GNSS fix becomes east/north of the origin.
    """
    dt = checked_dt(dt_s)
    u = checked_scalar("steer_rate_rad_s", steer_rate_rad_s)
    # the measurement vector z (``_Z_*`` order) as locals, made one tuple for the kernel
    east = north = h_acc_z = yaw_z = steer_z = wheel_z = 0.0
    accel_z: tuple[float, ...] = _ZERO3
    gyro_z: tuple[float, ...] = _ZERO3
    flags = 0
    origin = state.origin_deg
    # every field at once (a named tuple), each checked only when it arrived
    lat_lon, h_acc, speed, heading, accel, gyro, steer, wheel = meas
    gnss = None if lat_lon is None else _gnss_checked(meas)
    if h_acc is not None:
        h_acc = checked_scalar("gnss_h_acc_m", h_acc)
    if speed is not None:
        speed = checked_scalar("gnss_speed_m_s", speed)
    if heading is not None:
        heading = checked_scalar("gnss_heading_deg", heading)
    if gnss is not None:
        lat, lon = gnss
        if origin is None:
            origin = (lat, lon)
        east, north = _enu_m(lat, lon, origin)
        h_acc_z = h_acc if h_acc is not None else 0.0
        flags |= _HAS_GNSS
        if heading is not None and speed is not None and speed >= 1.0:
            yaw_z = math.radians(90.0 - heading)
            flags |= _HAS_HEADING
    if accel is not None or gyro is not None:
        if accel is None or gyro is None:
            raise MeasurementError("accel_m_s2 and gyro_rad_s come together from one IMU sample")
        accel_z = _floats3("accel_m_s2", accel)
        gyro_z = _floats3("gyro_rad_s", gyro)
        flags |= _HAS_IMU
    if steer is not None:
        steer_z = _float("steer_rad", steer)
        flags |= _HAS_STEER
    if wheel is not None:
        wheel_z = _float("wheel_speed_rad_s", wheel) * params.r_wheel_m
        flags |= _HAS_WHEEL
    z = (east, north, h_acc_z, yaw_z, *accel_z, *gyro_z, steer_z, wheel_z)
    x, P = np.empty(N_STATES), np.empty((N_STATES, N_STATES))
    if _ekf_kernel(state.x, state.P, u, dt, params._packed, z, flags, x, P):
        raise MeasurementError(f"not finite: {_not_finite(meas)}")
    return EscooterKfState(x, P, origin)


def _not_finite(meas: EscooterMeasurements) -> str:
    """The names of the measurements with a value that is not finite (for the error)."""
    names = []
    for name in ("gnss_lat_lon_deg", "gnss_h_acc_m", "gnss_speed_m_s", "gnss_heading_deg", "accel_m_s2",
                 "gyro_rad_s", "steer_rad", "wheel_speed_rad_s"):
        value = getattr(meas, name)
        values = value if isinstance(value, tuple) else (value,)
        if value is not None and not all(math.isfinite(float(v)) for v in values):
            names.append(f"{name}={value}")
    return ", ".join(names) or "wheel speed times the wheel radius"


def wrap_yaw(yaw_rad: float) -> float:
    """A yaw (rad) wrapped to [-pi, pi] (the filter keeps it continuous)."""
    return math.remainder(yaw_rad, 2.0 * math.pi)


def wrapped_yaw(state: EscooterKfState) -> float:
    """The yaw estimate wrapped to [-pi, pi] (the filter keeps it continuous)."""
    return wrap_yaw(float(state.x[IPSI]))


def with_state(state: EscooterKfState, **values: float) -> EscooterKfState:
    """A copy with some states set by name (e.g. a known initial heading)."""
    x = state.x.copy()
    for k, v in values.items():
        x[STATE_NAMES.index(k)] = v
    return state._replace(x=x)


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
    "wrap_yaw",
    "wrapped_yaw",
]

"""Pitch filter of the two-wheeled balancing scooter (S0, ASAC 2011) and its wheel odometry.

S0 (section II.B, fig. 3) fuses an accelerometer (ADXL202A) and a gyroscope (LISY300AL)
in a discrete Kalman filter (Welch and Bishop, "An Introduction to the Kalman Filter")
before the controller. Here the filter has three states

    x = [theta, theta_dot, b]      pitch (rad, positive leaning forward), pitch rate
                                   (rad/s), gyro bias about body +y (rad/s)

with a constant-rate model driven by white pitch acceleration of spectral density
``q_rate`` and a random-walk bias of density ``q_bias``:

    x_k+1 = F x_k + w,   F = [[1, dt, 0], [0, 1, 0], [0, 0, 1]]
    Q = q_rate [[dt^3/3, dt^2/2, 0], [dt^2/2, dt, 0], [0, 0, 0]] + diag(0, 0, q_bias dt)

and two measurements (body frame x forward, y left, z up; accelerometer reads specific
force, so standing still it reads +g along body z):

    accelerometer tilt  theta_acc = atan2(-a_x, a_z)      H = [1, 0, 0]
    gyro about +y       omega_y = theta_dot + b          H = [0, 1, 1]

An IMU on the axle reads (cos theta a - sin theta g, 0, sin theta a + cos theta g) while the
axle accelerates forward at a, so the plain tilt is off by atan(a / g): 18 degrees for the
3 m/s^2 of a segway released at 10 degrees. Given the axle's acceleration (from the wheel
odometry) the tilt is taken with it removed, theta_acc = atan2(-a_x + cos(theta-) a,
a_z - sin(theta-) a) at the predicted pitch theta-. What is left of the error grows the
tilt's variance with how far the compensated |a| is from g, and with the variance of the
acceleration taken away (a tilt error of about da / g for an error da):
R_tilt = r_tilt^2 + (tilt_accel_gain (|a_comp| - g))^2 + var(a) / g^2.

The axle's acceleration is the odometry's ground speed differentiated and smoothed
(``axle_accel_step``). That speed contains R theta_dot, the filter's own pitch rate, so a
difference of two speeds carries the rate's noise divided by the 5 ms between them: with
the gyro's 0.01 rad/s, about 0.6 m/s^2, a tilt error of 3.5 degrees, while the tilt alone
is good to about 1. Leaving that out of R_tilt made the filter trust a compensated tilt
that was worse than it believed: from rest, with the wheels not yet turning, the pitch
estimate was off by up to 7 of its own sigmas and the segway lurched by up to 9 degrees
(tests/core/estimation/test_segway_kf.py: a start from rest on 20 seeds). ``var(a)`` is
the difference's noise (2 R^2 P_rate / h^2, smoothed as the value is) and the lag of the
smoothed value behind the newest difference (their distance, squared): the compensation
is trusted only as far as it is known. Speeds computed before the filter has measured a
rate at all (its initial rate is a guess, 0) are not differentiated, nor speeds closer
together than ``AXLE_ACCEL_BASELINE_S`` (5 ms, the shipped period: at a 1 ms period the
difference's noise is five times as large). At such a period one acceleration serves
several cycles; the pipeline gives each cycle's tilt its variance times their number, as
their errors are one.

The prediction and the two scalar
updates are filterpy's ``predict`` and ``update`` written out for three states, compiled
(``_pitch_kernel``, numba through ``core.estimation.kernel``: one call of a few µs where
the same arithmetic in Python floats took ~14), equal up to round-off
(tests/core/estimation/test_segway_kf.py checks it against filterpy); then P is
symmetrized.

Wheel odometry integrates the Hall-sensor wheel speeds (speed and angle of each wheel
relative to the body, as a hub motor measures them) into position along the heading,
speed, yaw (from the wheel difference over the track width D, S0 fig. 5) and the planar
position x east / y north.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from core.config import ScooterdeckConfig, SegwayVehicle
from core.estimation import FloatArray, checked_dt, checked_floats, checked_scalar, checked_vector
from core.estimation.kernel import compiled

PITCH = 0
PITCH_RATE = 1
GYRO_BIAS = 2
_R_GYRO_RAD_S = 0.005


@dataclass(frozen=True, slots=True)
class PitchFilterParams:
    """Noise model of the pitch filter (SI units)."""

    q_rate: float = 50.0  # (rad/s^2)^2 s: white pitch acceleration density
    q_bias: float = 1e-6  # (rad/s)^2 / s: bias random walk density
    r_tilt_rad: float = 0.02  # accelerometer tilt noise at rest (rad, 1 sigma)
    r_gyro_rad_s: float = 0.005  # gyro noise (rad/s, 1 sigma): _R_GYRO_RAD_S
    tilt_accel_gain: float = 0.5  # rad of tilt doubt per m/s^2 of |a| - g
    g: float = 9.81  # m/s^2
    initial_pitch_std_rad: float = 0.2
    initial_rate_std_rad_s: float = 0.5
    initial_bias_std_rad_s: float = 0.02
    # what the compiled step takes: (q_rate, q_bias, r_tilt_rad, r_gyro_rad_s, tilt_accel_gain, g) as floats
    _packed: tuple[float, float, float, float, float, float] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        packed = (float(self.q_rate), float(self.q_bias), float(self.r_tilt_rad), float(self.r_gyro_rad_s),
                  float(self.tilt_accel_gain), float(self.g))
        object.__setattr__(self, "_packed", packed)
        # compile (or load from numba's cache) now, not in the first control cycle
        _pitch_kernel(np.zeros(3), np.eye(3), 0.01, packed, 0.0, 0.0, _NO_VECTOR, 0.0, _HAS_ACCEL | _HAS_GYRO,
                      np.empty(3), np.empty((3, 3)))

    @classmethod
    def from_config(cls, config: ScooterdeckConfig) -> PitchFilterParams:
        """Gravity from the vehicle, gyro noise from the calibration when it was measured."""
        g = config.vehicle.g if isinstance(config.vehicle, SegwayVehicle) else 9.81
        noise = config.calibration.gyro.noise_y_rad_s
        scale = config.simulation.noise_scale if config.drivers.imu.kind == "sim" else 1.0
        r_gyro = noise if noise is not None and noise > 0 else _R_GYRO_RAD_S * max(scale, 0.2)
        return cls(g=g, r_gyro_rad_s=r_gyro)


class PitchFilterState(NamedTuple):
    """Estimate x = [theta, theta_dot, b] and its covariance P (3 x 3).

    Immutable, a named tuple: one is made every cycle, and a frozen dataclass's
    ``__init__`` (``object.__setattr__`` per field) costs twice a named tuple's.
    """

    x: FloatArray
    P: FloatArray

    @property
    def pitch_rad(self) -> float:
        return float(self.x[PITCH])

    @property
    def pitch_rate_rad_s(self) -> float:
        return float(self.x[PITCH_RATE])

    @property
    def gyro_bias_rad_s(self) -> float:
        return float(self.x[GYRO_BIAS])


def accel_tilt_rad(accel_m_s2: FloatArray, axle_accel_m_s2: float = 0.0, pitch_rad: float = 0.0) -> float:
    """Pitch from the gravity direction (positive leaning forward), the axle's acceleration removed."""
    a = axle_accel_m_s2
    return math.atan2(-float(accel_m_s2[0]) + math.cos(pitch_rad) * a, float(accel_m_s2[2]) - math.sin(pitch_rad) * a)


def pitch_filter_init(
    params: PitchFilterParams, accel_m_s2: object | None = None, axle_accel_m_s2: float = 0.0,
    axle_accel_var: float = 0.0,
) -> PitchFilterState:
    """Initial estimate: pitch from one accelerometer sample if given (with the axle's
    acceleration removed, m/s^2, of variance ``axle_accel_var``, (m/s^2)^2, which widens
    the initial pitch's), else upright."""
    x = np.zeros(3)
    if accel_m_s2 is not None:
        accel = checked_vector("accel_m_s2", accel_m_s2, 3)
        x[PITCH] = accel_tilt_rad(accel, axle_accel_m_s2, accel_tilt_rad(accel))
    var0 = params.initial_pitch_std_rad**2 + checked_scalar("axle_accel_var", axle_accel_var) / params.g**2
    P = np.diag([var0, params.initial_rate_std_rad_s**2, params.initial_bias_std_rad_s**2])
    return PitchFilterState(x=x, P=P)


AXLE_ACCEL_SMOOTHING = 0.5
"""First-order smoothing of the axle acceleration differentiated from the odometry's speeds."""
AXLE_ACCEL_BASELINE_S = 0.005
"""The shortest time over which two speeds are differentiated (s): the shipped period.

The difference's noise grows as 1 / h: at a 1 ms period a first difference was several
m/s^2 of noise, and the first pitch, compensated by it, started the segway at 27 degrees
(past the supervisor's limit). Speeds closer together than this are not differentiated:
the anchor speed is kept until one comes at least this much later."""


class AxleAccel(NamedTuple):
    """The axle's forward acceleration from the odometry's speeds, and its variance.

    ``accel_m_s2`` is None until two speeds were differentiated. ``var`` ((m/s^2)^2) is what
    the pitch filter's tilt takes (module docstring): ``noise_var`` (the differences' noise,
    smoothed) plus the lag of the value behind the newest difference.
    """

    accel_m_s2: float | None = None
    var: float = 0.0
    noise_var: float = 0.0
    last_speed_m_s: float | None = None
    last_t_s: float | None = None


def axle_accel_step(state: AxleAccel, speed_m_s: float, t_s: float, speed_var: float) -> AxleAccel:
    """Take one ground speed (m/s, at ``t_s``, of variance ``speed_var``, (m/s)^2): the new acceleration.

    A speed at a time not after the last one only replaces it; one less than
    ``AXLE_ACCEL_BASELINE_S`` after it changes nothing. The first difference is taken as it
    is (its variance that of the difference); later ones are smoothed by
    ``AXLE_ACCEL_SMOOTHING``.
    """
    last, last_t = state.last_speed_m_s, state.last_t_s
    if last is None or last_t is None or t_s <= last_t:
        return state._replace(last_speed_m_s=speed_m_s, last_t_s=t_s)
    h = t_s - last_t
    if h < AXLE_ACCEL_BASELINE_S - 1e-9:  # (the tolerance: stamps a period apart differ in the last bits)
        return state
    raw = (speed_m_s - last) / h
    raw_var = 2.0 * speed_var / (h * h)
    prev = state.accel_m_s2
    if prev is None:
        return AxleAccel(raw, raw_var, raw_var, speed_m_s, t_s)
    g = AXLE_ACCEL_SMOOTHING
    accel = prev + (raw - prev) * g
    noise_var = (1.0 - g) ** 2 * state.noise_var + g * g * raw_var
    return AxleAccel(accel, noise_var + (raw - accel) ** 2, noise_var, speed_m_s, t_s)


def _process(dt: float, params: PitchFilterParams) -> tuple[FloatArray, FloatArray]:
    """F and Q of the constant-rate model over dt (s): the matrices of the module docstring."""
    F = np.array([[1.0, dt, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    q = params.q_rate
    Q = np.array(
        [
            [q * dt**3 / 3.0, q * dt**2 / 2.0, 0.0],
            [q * dt**2 / 2.0, q * dt, 0.0],
            [0.0, 0.0, params.q_bias * dt],
        ]
    )
    return F, Q


_HAS_ACCEL, _HAS_GYRO = 1, 2


@compiled
def _scalar_update(x: FloatArray, P: FloatArray, h0: float, h1: float, h2: float, z: float, r: float) -> None:
    """Kalman update of (x, P) in place on one scalar measurement z = h x + v, var(v) = r.

    k = P h / s, s = h P h + r; x += k (z - h x); P -= k (P h)^T. Equal to filterpy's
    ``update`` (Joseph form) for the optimal gain, written out for three states.
    """
    ph0 = P[0, 0] * h0 + P[0, 1] * h1 + P[0, 2] * h2
    ph1 = P[1, 0] * h0 + P[1, 1] * h1 + P[1, 2] * h2
    ph2 = P[2, 0] * h0 + P[2, 1] * h1 + P[2, 2] * h2
    s = h0 * ph0 + h1 * ph1 + h2 * ph2 + r
    k0, k1, k2 = ph0 / s, ph1 / s, ph2 / s
    y = z - (h0 * x[0] + h1 * x[1] + h2 * x[2])
    x[0] += k0 * y
    x[1] += k1 * y
    x[2] += k2 * y
    P[0, 0] -= k0 * ph0
    P[0, 1] -= k0 * ph1
    P[0, 2] -= k0 * ph2
    P[1, 0] -= k1 * ph0
    P[1, 1] -= k1 * ph1
    P[1, 2] -= k1 * ph2
    P[2, 0] -= k2 * ph0
    P[2, 1] -= k2 * ph1
    P[2, 2] -= k2 * ph2


@compiled
def _pitch_kernel(
    x0: FloatArray,
    P0: FloatArray,
    dt: float,
    p: tuple[float, float, float, float, float, float],
    a_axle: float,
    a_axle_var: float,
    accel: tuple[float, float, float],
    gyro_y: float,
    flags: int,
    x: FloatArray,
    P: FloatArray,
) -> None:
    """One predict over dt and the updates ``flags`` asks for, into ``x`` and ``P`` (x0, P0 untouched).

    ``p`` = (q_rate, q_bias, r_tilt_rad, r_gyro_rad_s, tilt_accel_gain, g) of
    ``PitchFilterParams``; the equations of the module docstring.
    """
    q_rate, q_bias, r_tilt, r_gyro, tilt_gain, g = p
    th, thd, b = x0[0], x0[1], x0[2]
    p00, p01, p02 = P0[0, 0], P0[0, 1], P0[0, 2]
    p10, p11, p12 = P0[1, 0], P0[1, 1], P0[1, 2]
    p20, p21, p22 = P0[2, 0], P0[2, 1], P0[2, 2]
    q = q_rate
    # predict: x = F x, P = F P F^T + Q with F = [[1, dt, 0], [0, 1, 0], [0, 0, 1]]
    x[0], x[1], x[2] = th + dt * thd, thd, b
    P[0, 0] = p00 + dt * (p10 + p01) + dt * dt * p11 + q * dt**3 / 3.0
    P[0, 1] = p01 + dt * p11 + q * dt**2 / 2.0
    P[0, 2] = p02 + dt * p12
    P[1, 0] = p10 + dt * p11 + q * dt**2 / 2.0
    P[1, 1] = p11 + q * dt
    P[1, 2] = p12
    P[2, 0] = p20 + dt * p21
    P[2, 1] = p21
    P[2, 2] = p22 + q_bias * dt
    if flags & _HAS_ACCEL:
        pitch_pred = x[PITCH]
        sp, cp = math.sin(pitch_pred), math.cos(pitch_pred)
        ax, ay, az = accel[0] - cp * a_axle, accel[1], accel[2] - sp * a_axle
        excess = math.sqrt(ax * ax + ay * ay + az * az) - g
        r = r_tilt**2 + (tilt_gain * excess) ** 2 + a_axle_var / (g * g)
        _scalar_update(x, P, 1.0, 0.0, 0.0, math.atan2(-ax, az), r)
    if flags & _HAS_GYRO:
        _scalar_update(x, P, 0.0, 1.0, 1.0, gyro_y, r_gyro**2)
    for i in range(3):  # symmetrize: the round-off asymmetry the updates leave
        for j in range(i + 1, 3):
            P[i, j] = P[j, i] = 0.5 * (P[i, j] + P[j, i])


def pitch_filter_step(
    state: PitchFilterState,
    accel_m_s2: object | None,
    gyro_rad_s: object | None,
    dt_s: float,
    params: PitchFilterParams,
    axle_accel_m_s2: float = 0.0,
    axle_accel_var: float = 0.0,
) -> PitchFilterState:
    """One predict (dt_s, s) and the updates for the IMU vectors that arrived (3-vectors, SI).

    ``axle_accel_m_s2``: the axle's forward acceleration, removed from the tilt (0 if unknown);
    ``axle_accel_var`` its variance ((m/s^2)^2), added to the tilt's (module docstring).
    Raises MeasurementError (ValueError) for a non-finite or wrongly shaped vector before
    anything changes; ``state`` itself is never modified. The predict is ``F P F^T + Q``
    written out for this F (``_process``), the updates ``_scalar_update``: the arithmetic
    is ``_pitch_kernel`` (compiled, ``core.estimation.kernel``), into new arrays.
    """
    dt = checked_dt(dt_s)
    a_axle = checked_scalar("axle_accel_m_s2", axle_accel_m_s2)
    a_var = checked_scalar("axle_accel_var", axle_accel_var)
    flags = 0
    accel = _NO_VECTOR
    gyro_y = 0.0
    if accel_m_s2 is not None:
        accel = checked_floats("accel_m_s2", accel_m_s2, 3)  # type: ignore[assignment]
        flags |= _HAS_ACCEL
    if gyro_rad_s is not None:
        gyro_y = checked_floats("gyro_rad_s", gyro_rad_s, 3)[1]
        flags |= _HAS_GYRO
    x, P = np.empty(3), np.empty((3, 3))
    _pitch_kernel(state.x, state.P, dt, params._packed, a_axle, a_var, accel, gyro_y, flags, x, P)
    return PitchFilterState(x, P)


_NO_VECTOR = (0.0, 0.0, 0.0)


# --------------------------------------------------------------------------- odometry


@dataclass(frozen=True, slots=True)
class OdometryParams:
    wheel_radius_m: float
    track_width_m: float

    @classmethod
    def from_config(cls, config: ScooterdeckConfig) -> OdometryParams:
        v = config.vehicle
        if not isinstance(v, SegwayVehicle):
            raise TypeError("wheel odometry is for the segway")
        return cls(wheel_radius_m=v.R, track_width_m=v.D)


class OdometryState(NamedTuple):
    """Dead-reckoned pose; ``last_*`` hold the previous wheel angles (None before the first).

    A named tuple, as ``PitchFilterState`` (one per wheels reading).
    """

    position_m: float = 0.0
    speed_m_s: float = 0.0
    yaw_rad: float = 0.0
    yaw_rate_rad_s: float = 0.0
    x_m: float = 0.0
    y_m: float = 0.0
    last_angles_rad: tuple[float, float] | None = None
    last_pitch_rad: float = 0.0


def odometry_step(
    state: OdometryState,
    wheel_speeds_rad_s: object | None,
    wheel_angles_rad: object | None,
    pitch_rad: float,
    pitch_rate_rad_s: float,
    params: OdometryParams,
) -> OdometryState:
    """Integrate one wheels reading (left, right) into the pose.

    The Hall sensors measure each wheel relative to the body, so the ground travel of a
    wheel is R (alpha_rel + theta) and its ground speed R (omega_rel + theta_dot). Yaw
    rate is R (omega_R - omega_L) / D (positive counter-clockwise: the right wheel,
    on -y, running faster turns left). ``None`` means no new reading: nothing changes.
    """
    if wheel_speeds_rad_s is None or wheel_angles_rad is None:
        return state
    w = checked_floats("wheel_speeds_rad_s", wheel_speeds_rad_s, 2)
    a = checked_floats("wheel_angles_rad", wheel_angles_rad, 2)
    R, D = params.wheel_radius_m, params.track_width_m
    speed = R * (0.5 * (w[0] + w[1]) + pitch_rate_rad_s)
    yaw_rate = R * (w[1] - w[0]) / D
    position, _, yaw, _, x, y, last, last_pitch = state
    angles = (a[0], a[1])
    # positional, in the field order (position, speed, yaw, yaw rate, x, y, angles, pitch)
    if last is None:
        return OdometryState(position, speed, yaw, yaw_rate, x, y, angles, pitch_rad)
    dl = a[0] - last[0]
    dr = a[1] - last[1]
    dpitch = pitch_rad - last_pitch
    ds = R * (0.5 * (dl + dr) + dpitch)
    dyaw = R * (dr - dl) / D
    mid = yaw + 0.5 * dyaw
    return OdometryState(
        position + ds, speed, math.remainder(yaw + dyaw, 2 * math.pi), yaw_rate,
        x + ds * math.cos(mid), y + ds * math.sin(mid), angles, pitch_rad,
    )

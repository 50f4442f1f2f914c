"""Lean-steer vehicle (e-scooter, bicycle): point-mass roll dynamics driven by steer angle and rate.

Sources: S1 = "The Development of a Self-Driving E-scooter" (Chalmers 2023, Project
Autobike), eq. (1)-(12); its model follows Åström, Klein, Lennartsson, "Bicycle dynamics
and control" (IEEE CSM 2005), and Project Autobike's public MATLAB/Kalman code (the
"Autobike roll row").

Frames and signs (``core.messages``): body x forward, y left, z up; world X east, Y north.
Roll φ is positive leaning RIGHT, steer δ positive to the LEFT, yaw ψ counter-clockwise
from east. With these signs S1 eq. (8) holds as printed:

    J φ̈ − m g h φ = (D v / b) δ̇ + (m v² h / b) δ.                               (S1 (8))

State x = [X, Y, ψ, φ, φ̇, δ, v] (m, m, rad, rad, rad/s, rad, m/s): the Autobike
estimator's states. X, Y is the ground point under the centre of mass (CoM) and v the
speed of that point (S1 eq. (2)). Input u = [δ̇, a]: steer rate (rad/s; the steering motor
runs in speed mode) and the longitudinal acceleration a = v̇ (m/s²) the drive gives.

Derivation (what is kept). The vehicle is one point mass m at height h, a distance lr ahead
of the rear contact point, on a rigid frame that rolls about the ground line through the
contacts. The front wheel turns about a steering axis at λ from the horizontal with trail c.

1. Effective (ground-plane) steer angle: tan δf = sin λ · tan δ. (Lean-dependence of δf,
   the 1/cos φ factor, is dropped; at λ = 90° δf = δ.)
2. Kinematics, S1 eq. (1)-(2) with δe = δf: β = atan(lr/b · tan δf) is the slip angle of the
   CoM, Ẋ = v cos(ψ + β), Ẏ = v sin(ψ + β), ψ̇ = v tan δf cos β / b. The rear contact moves
   at vr = v cos β along the frame's heading, with no side slip.
3. Roll: moments about the rear-contact line of gravity and of the point mass's inertial
   force, with the mass's acceleration taken in the frame yawing at ψ̇:
       h² φ̈ = g h sin φ + h cos φ (vr ψ̇ + lr ψ̈) + h² ψ̇² sin φ cos φ
              − g (lr c / b) δf − (h cos φ / m) Fy.
   The trail term: steering the front wheel by δf moves its contact point sideways by −c δf,
   shifting the support line under the CoM by −(lr/b) c δf; gravity acting across that
   offset gives −g lr c δf / b per unit m (kept to first order in δf). Fy is a horizontal
   side force at the CoM (N, positive to the vehicle's left): a push or a steady side load.
   J = m h² (the point mass) and D = m lr h (its product of inertia, S1 eq. (15)). S1 eq.
   (14) computes a J = 0.0178 kg m² that is the front wheel's spin inertia, not the roll
   inertia of eq. (8): with it the open-loop fall would take sqrt(J/(m g h)) ≈ 0.02 s instead
   of sqrt(h/g) ≈ 0.15 s, so it (and the config's ``inertia_front_kg_m2``) is not used here.
   Omitted: the front wheel's gyroscopic torque and the inertia of the steered assembly
   (the steering is a position-controlled input, not a free degree of freedom as in the
   Whipple model), tyre slip, and the frame's lowering when steered.

Linearised at φ = δ = 0 and constant v this gives the Autobike roll row, with v²/(b h)
where the Autobike code prints v²/h (dimensionally wrong) and with sin λ on both δ terms:

    φ̈ = (g/h) φ + sin λ/(b h) · (v² − g lr c / h) δ + (v lr sin λ / (b h)) δ̇,

which is S1 eq. (8) with J = m h², D = m lr h, λ = 90° and c = 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from types import ModuleType
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from core.config import LeanSteerVehicle, ScooterdeckConfig

FloatArray = NDArray[np.float64]

G_STANDARD_M_S2 = 9.81
"""Gravity for the lean-steer vehicles (their configs carry no g): the Autobike value."""

# State indices.
IX, IY, IPSI, IPHI, IPHI_DOT, IDELTA, IV = range(7)
STATE_NAMES: tuple[str, ...] = ("x_m", "y_m", "yaw_rad", "roll_rad", "roll_rate_rad_s", "steer_rad", "speed_m_s")
INPUT_NAMES: tuple[str, ...] = ("steer_rate_rad_s", "accel_m_s2")
N_STATES = 7
N_INPUTS = 2


@dataclass(frozen=True, slots=True)
class LeanSteerParams:
    """Parameters of the lean-steer model (S1 appendix C). SI units; λ from the horizontal."""

    m_kg: float
    h_m: float
    lr_m: float
    lf_m: float
    c_m: float
    lambda_rad: float
    r_wheel_m: float = 0.3
    inertia_front_kg_m2: float = 0.0
    g_m_s2: float = G_STANDARD_M_S2
    # Derived once (the model is evaluated thousands of times per simulated second).
    _sin_lambda: float = field(init=False, repr=False, compare=False)
    _k: float = field(init=False, repr=False, compare=False)
    _k2: float = field(init=False, repr=False, compare=False)
    _inv_b: float = field(init=False, repr=False, compare=False)
    _g_h: float = field(init=False, repr=False, compare=False)
    _inv_h: float = field(init=False, repr=False, compare=False)
    _lr_h: float = field(init=False, repr=False, compare=False)
    _inv_mh: float = field(init=False, repr=False, compare=False)
    _trail_coeff: float = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        b = self.lr_m + self.lf_m
        derived = {
            "_sin_lambda": math.sin(self.lambda_rad),
            "_k": self.lr_m / b,
            "_k2": (self.lr_m / b) ** 2,
            "_inv_b": 1.0 / b,
            "_g_h": self.g_m_s2 / self.h_m,
            "_inv_h": 1.0 / self.h_m,
            "_lr_h": self.lr_m / self.h_m,
            "_inv_mh": 1.0 / (self.m_kg * self.h_m),
            "_trail_coeff": self.g_m_s2 * self.lr_m * self.c_m / (self.h_m**2 * b),
        }
        for name, value in derived.items():
            object.__setattr__(self, name, value)

    @property
    def b_m(self) -> float:
        """Wheelbase b = lr + lf (m)."""
        return self.lr_m + self.lf_m

    @classmethod
    def from_vehicle(cls, vehicle: LeanSteerVehicle, g_m_s2: float = G_STANDARD_M_S2) -> LeanSteerParams:
        return cls(
            m_kg=vehicle.m_kg,
            h_m=vehicle.h_m,
            lr_m=vehicle.lr_m,
            lf_m=vehicle.lf_m,
            c_m=vehicle.c_m,
            lambda_rad=vehicle.lambda_rad,
            r_wheel_m=vehicle.r_wheel_m,
            inertia_front_kg_m2=vehicle.inertia_front_kg_m2,
            g_m_s2=g_m_s2,
        )

    @classmethod
    def from_config(cls, config: ScooterdeckConfig) -> LeanSteerParams:
        """Params of a lean-steer config; ValueError for another kind of vehicle."""
        if not isinstance(config.vehicle, LeanSteerVehicle):
            raise ValueError(f"{config.name!r} is a {config.vehicle.kind}, not a lean-steer vehicle")
        return cls.from_vehicle(config.vehicle)


SteerTerms = tuple[Any, Any, Any, Any, Any, Any, Any]
"""(k tan δf, vr, ψ̇, ψ̈, (vr ψ̇ + lr ψ̈)/h, ψ̇², trail term): what depends on δ, v and the inputs only."""


def leansteer_steer_terms(
    delta: Any, v: Any, steer_rate: Any, accel: Any, p: LeanSteerParams, xp: ModuleType = math
) -> SteerTerms:
    """The part of the right-hand side that depends on steer, speed and inputs, not on ψ or φ.

    Element-wise on floats (``xp=math``) or arrays (``xp=numpy``); ``accel`` given as the
    float 0.0 skips its terms. Units in the module docstring; see ``leansteer_rates``.
    """
    tan_delta = xp.tan(delta)
    t = p._sin_lambda * tan_delta  # tan δf
    t_dot = (p._sin_lambda * steer_rate) * (1.0 + tan_delta * tan_delta)
    kt = p._k * t
    c_beta = 1.0 / xp.sqrt(1.0 + kt * kt)
    v_r = v * c_beta
    psi_dot = v_r * t * p._inv_b
    if isinstance(accel, float) and accel == 0.0:
        psi_ddot = (v_r * c_beta * c_beta * p._inv_b) * t_dot
    else:
        psi_ddot = (accel * t + v * c_beta * c_beta * t_dot) * (c_beta * p._inv_b)
    lateral = p._inv_h * v_r * psi_dot + p._lr_h * psi_ddot
    return kt, v_r, psi_dot, psi_ddot, lateral, psi_dot * psi_dot, -p._trail_coeff * xp.atan(t)


def leansteer_roll_acceleration(
    phi: Any, steer: SteerTerms, side_force_n: Any, p: LeanSteerParams, xp: ModuleType = math
) -> Any:
    """φ̈ (rad/s²) from the roll and the ``leansteer_steer_terms`` at the same instant.

    ``side_force_n`` given as the float 0.0 skips its term.
    """
    _, _, _, _, lateral, psi_dot_sq, trail = steer
    s_phi = xp.sin(phi)
    c_phi = xp.cos(phi)
    phi_ddot = p._g_h * s_phi + c_phi * lateral + psi_dot_sq * s_phi * c_phi + trail
    if not (isinstance(side_force_n, float) and side_force_n == 0.0):
        phi_ddot = phi_ddot - (p._inv_mh * side_force_n) * c_phi
    return phi_ddot


def leansteer_planar_rates(psi: Any, steer: SteerTerms, xp: ModuleType = math) -> tuple[Any, Any]:
    """(Ẋ, Ẏ) (m/s) of the CoM ground point: v cos(ψ + β) = vr (cos ψ − tan β sin ψ), and v sin(ψ + β)."""
    kt, v_r = steer[0], steer[1]
    c_psi = xp.cos(psi)
    s_psi = xp.sin(psi)
    return v_r * (c_psi - kt * s_psi), v_r * (s_psi + kt * c_psi)


def leansteer_roll_terms(
    psi: Any, phi: Any, steer: SteerTerms, side_force_n: Any, p: LeanSteerParams, xp: ModuleType = math
) -> tuple[Any, Any, Any]:
    """(Ẋ, Ẏ, φ̈) from the heading, the roll and the ``leansteer_steer_terms`` at the same instant."""
    xd, yd = leansteer_planar_rates(psi, steer, xp)
    return xd, yd, leansteer_roll_acceleration(phi, steer, side_force_n, p, xp)


def leansteer_rates(
    psi: Any,
    phi: Any,
    delta: Any,
    v: Any,
    steer_rate: Any,
    accel: Any,
    side_force_n: Any,
    p: LeanSteerParams,
    xp: ModuleType = math,
) -> tuple[Any, Any, Any, Any, Any, Any]:
    """The model's right-hand side, element-wise on floats (``xp=math``) or arrays (``xp=numpy``).

    Returns (Ẋ, Ẏ, ψ̇, φ̈, ψ̈, vr): the non-trivial state derivatives (φ̇, δ̇ = steer_rate
    and v̇ = accel are the state and the inputs themselves), the yaw acceleration (rad/s²)
    and the rear-contact speed (m/s). ``accel`` or ``side_force_n`` given as the float 0.0
    skip their terms. Equations and units in the module docstring.
    """
    steer = leansteer_steer_terms(delta, v, steer_rate, accel, p, xp)
    xd, yd, phi_ddot = leansteer_roll_terms(psi, phi, steer, side_force_n, p, xp)
    return xd, yd, steer[2], phi_ddot, steer[3], steer[1]


def rear_contact_acceleration(delta: float, v: float, steer_rate: float, accel: float, p: LeanSteerParams) -> float:
    """v̇r (m/s²) of the rear contact, vr = v cos β: a cos β − v k² t ṫ cos³β, t = tan δf, k = lr/b."""
    tan_delta = math.tan(delta)
    t = p._sin_lambda * tan_delta
    t_dot = p._sin_lambda * steer_rate * (1.0 + tan_delta * tan_delta)
    c_beta = 1.0 / math.sqrt(1.0 + p._k2 * t * t)
    return accel * c_beta - v * p._k2 * t * t_dot * (c_beta * c_beta * c_beta)  # (products: see imu_kinematics)


def leansteer_derivative(
    x: ArrayLike, u: ArrayLike, params: LeanSteerParams, side_force_n: ArrayLike = 0.0
) -> FloatArray:
    """ẋ for x = [X, Y, ψ, φ, φ̇, δ, v] and u = [δ̇ (rad/s), a (m/s²)], shapes (7,)/(2,) or (N, 7)/(N, 2).

    ``side_force_n``: horizontal force at the CoM (N, positive to the vehicle's left),
    scalar or shape (N,). Returns an array of x's shape.
    """
    xa = np.asarray(x, dtype=float)
    ua = np.asarray(u, dtype=float)
    rate, accel = ua[..., 0], ua[..., 1]
    xd, yd, psi_dot, phi_ddot, _, _ = leansteer_rates(
        xa[..., IPSI], xa[..., IPHI], xa[..., IDELTA], xa[..., IV], rate, accel,
        np.asarray(side_force_n, dtype=float), params, np,
    )
    return np.stack(
        np.broadcast_arrays(xd, yd, psi_dot, xa[..., IPHI_DOT], phi_ddot, rate, accel), axis=-1
    )


def effective_steer_angle(delta_rad: float, params: LeanSteerParams) -> float:
    """δf = atan(sin λ tan δ) (rad): the front wheel's angle in the ground plane."""
    return math.atan(math.sin(params.lambda_rad) * math.tan(delta_rad))


def slip_angle(delta_rad: float, params: LeanSteerParams) -> float:
    """β = atan(lr/b · tan δf) (rad), S1 eq. (1): direction of the CoM velocity off the heading."""
    return math.atan(params.lr_m / params.b_m * math.sin(params.lambda_rad) * math.tan(delta_rad))


def roll_coefficients(v_m_s: float, params: LeanSteerParams) -> tuple[float, float, float]:
    """(a_φ, b_δ, b_δ̇) of the linear roll row φ̈ = a_φ φ + b_δ δ + b_δ̇ δ̇ at speed v (m/s).

    a_φ = g/h (1/s²), b_δ = sin λ (v² − g lr c / h) / (b h) (1/s²), b_δ̇ = v lr sin λ / (b h) (1/s).
    """
    p = params
    sl = math.sin(p.lambda_rad)
    b, h, g = p.b_m, p.h_m, p.g_m_s2
    return g / h, sl * (v_m_s**2 - g * p.lr_m * p.c_m / h) / (b * h), v_m_s * p.lr_m * sl / (b * h)


def leansteer_linearization(v_m_s: float, params: LeanSteerParams) -> tuple[FloatArray, FloatArray]:
    """(A, B) of the roll subsystem x = [φ, φ̇, δ], u = δ̇ (rad/s), about upright at speed v (m/s)."""
    a_phi, b_delta, b_rate = roll_coefficients(v_m_s, params)
    A = np.array([[0.0, 1.0, 0.0], [a_phi, 0.0, b_delta], [0.0, 0.0, 0.0]])
    B = np.array([[0.0], [b_rate], [1.0]])
    return A, B


def leansteer_closed_loop_matrix(
    v_m_s: float, params: LeanSteerParams, kp_1_s: float, kd: float
) -> FloatArray:
    """A of [φ, φ̇, δ] under the balancing PD δ̇ = −kp φ − kd φ̇ (S1 sec. 2.4, φ_ref = 0).

    kp in rad/s of steer rate per rad of roll, kd in rad/s per rad/s.
    """
    A, B = leansteer_linearization(v_m_s, params)
    K = np.array([[kp_1_s, kd, 0.0]])
    return np.asarray(A - B @ K, dtype=float)


def trail_speed(params: LeanSteerParams) -> float:
    """sqrt(g lr c / h) (m/s): below it, steering into the lean tips the vehicle further (c > 0)."""
    p = params
    return math.sqrt(max(p.g_m_s2 * p.lr_m * p.c_m / p.h_m, 0.0))


def leansteer_imu(
    x: ArrayLike,
    u: ArrayLike,
    params: LeanSteerParams,
    imu_offset_m: tuple[float, float, float],
    side_force_n: float = 0.0,
) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """(gyro (rad/s), specific force (m/s²)) in body axes of an IMU on the rolling frame.

    ``imu_offset_m`` = (forward of the CoM, left of the centre plane, height above the
    ground) in the upright frame. The body frame is the heading frame rolled by φ about x:
    ω_b = (φ̇, ψ̇ sin φ, ψ̇ cos φ); the specific force is the IMU point's acceleration
    (rear-contact acceleration plus the relative, Coriolis, Euler and centripetal terms in
    the yawing frame) plus g upward, rotated into the body. Upright at rest it reads (0, 0, g).
    """
    xa = np.asarray(x, dtype=float)
    ua = np.asarray(u, dtype=float)
    psi, phi, phi_dot, delta, v = (float(xa[i]) for i in (IPSI, IPHI, IPHI_DOT, IDELTA, IV))
    rate, accel = float(ua[0]), float(ua[1])
    _, _, psi_dot, phi_ddot, psi_ddot, v_r = leansteer_rates(
        psi, phi, delta, v, rate, accel, float(side_force_n), params
    )
    return imu_kinematics(
        phi, phi_dot, phi_ddot, psi_dot, psi_ddot, v_r,
        rear_contact_acceleration(delta, v, rate, accel, params),
        params.lr_m + imu_offset_m[0], imu_offset_m[1], imu_offset_m[2], params.g_m_s2,
    )


def imu_kinematics(
    phi: float,
    phi_dot: float,
    phi_ddot: float,
    psi_dot: float,
    psi_ddot: float,
    v_r: float,
    v_r_dot: float,
    ahead_of_rear_m: float,
    left_m: float,
    height_m: float,
    g_m_s2: float,
) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """Gyro (rad/s) and specific force (m/s²) in body axes at a point fixed on the rolling frame.

    The point sits ``ahead_of_rear_m`` ahead of the rear contact, ``left_m`` left and
    ``height_m`` up in the upright frame; see ``leansteer_imu``.
    """
    # Squares as products, not ``**``: CPython's float ``**`` calls libm's pow, which is not
    # correctly rounded, while compiled code (core.sim.physics) multiplies; written as products
    # the interpreter and the compiled IMU give the same floats.
    s, c = math.sin(phi), math.cos(phi)
    phi_dot2, psi_dot2 = phi_dot * phi_dot, psi_dot * psi_dot
    r1 = ahead_of_rear_m
    r2 = c * left_m - s * height_m
    r2_dot = -phi_dot * (s * left_m + c * height_m)
    r2_ddot = -left_m * (c * phi_dot2 + s * phi_ddot) + height_m * (s * phi_dot2 - c * phi_ddot)
    r3_ddot = left_m * (c * phi_ddot - s * phi_dot2) - height_m * (c * phi_dot2 + s * phi_ddot)
    a1 = v_r_dot - 2 * psi_dot * r2_dot - psi_ddot * r2 - psi_dot2 * r1
    a2 = v_r * psi_dot + r2_ddot + psi_ddot * r1 - psi_dot2 * r2
    f3 = r3_ddot + g_m_s2
    gyro = (phi_dot, psi_dot * s, psi_dot * c)
    accel = (a1, c * a2 + s * f3, -s * a2 + c * f3)
    return gyro, accel

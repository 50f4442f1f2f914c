"""Two-wheeled balancing scooter of S0: nonlinear pitch/position model, linearization, yaw.

Source: S0 = Mai Tuan Dat et al., "An Experiment of Two-Wheeled Self-Balancing Scooter",
ASAC 2011, eq. (1)-(4); symbols as in the paper. The print of eq. (1)-(4) is garbled, so
the model is re-derived here and compared with the paper's structure.

Signs (``core.messages``): pitch θ about +y is positive leaning FORWARD; x is the distance
travelled along the heading (m, positive forward); the wheel torques C_L, C_R (N m) act
between the body and each wheel, positive driving the vehicle forward (and, by reaction,
pitching the body backward); yaw ψ counter-clockwise (left turn positive).

Derivation (Lagrange). The body, mass M_B (plus a rider, lumped into it), has its CoM at
L above the axle and pitch inertia I_B about its CoM; S0's factors 3/4 and 4/3 are those of
a uniform rod of length 2L, I_B = M_B L²/3, the default here. Each wheel has mass M_W and
spin inertia I_W (S0 neglects it: default 0). With C = C_L + C_R, Mt = 2 M_W + M_B:

    (Mt + 2 I_W/R²) ẍ + M_B L cos θ θ̈ − M_B L sin θ θ̇² = C/R + F
    M_B L cos θ ẍ + (M_B L² + I_B) θ̈ − M_B g L sin θ    = −C + F L cos θ

F is a horizontal force at the body CoM (N, positive forward): a push. The generalized
forces follow from the torque's work C (dx/R − dθ). With I_W = 0 and I_B = M_B L²/3 this is
S0 eq. (1) term for term, except that S0 prints (M_W R + M_B L) where the derivation gives
M_B L in the coupling: the M_W R addend has no counterpart in a symmetric mass matrix, and
is left out. Linearized at θ = 0 (S0 eq. (3)):

    θ̈ = (g M_B / X) θ − (Y / X) C,
    ẍ = (g − 4 L g M_B / (3 X)) θ + (4 L Y / (3 X) − 1/(M_B L)) C,
    X = (4/3) M_B L − M_B² L / (2 M_W + M_B),    Y = M_B / ((2 M_W + M_B) R) + 1/L.

Both Y terms carry the same sign: a forward torque pitches the body back both through the
reaction on the body (1/L) and through the wheels' forward acceleration (M_B/(Mt R)).
``segway_linearization`` returns the general form (any I_W, I_B); ``s0_printed_linearization``
the paper's print as read in REFERENCE.md (M_W R in X, −1/L in Y), for comparison only.

Yaw (from the wheel-torque difference over the track width D): the wheels push on the
ground with C_i/R, so J_ψ ψ̈ = (D / (2 R)) (C_R − C_L), with J_ψ = M_B D²/12 (the body as a
slab as wide as the track; our assumption, S0 gives none) + (M_W + I_W/R²) D²/2. Pitch and
yaw are decoupled, as in S0 (the centrifugal coupling of turning is omitted). Planar
kinematics: Ẋ = ẋ cos ψ, Ẏ = ẋ sin ψ; the wheels roll at ẋ ∓ ψ̇ D/2 (left, right).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from types import ModuleType
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from core.config import ScooterdeckConfig, SegwayVehicle

FloatArray = NDArray[np.float64]

# Indices of the full state [θ, θ̇, x, ẋ, ψ, ψ̇, X, Y]; the first four are S0's x1..x4.
ITHETA, ITHETA_DOT, IPOS, IVEL, IPSI, IPSI_DOT, IX, IY = range(8)
STATE_NAMES: tuple[str, ...] = (
    "pitch_rad", "pitch_rate_rad_s", "position_m", "speed_m_s", "yaw_rad", "yaw_rate_rad_s", "x_m", "y_m",
)
INPUT_NAMES: tuple[str, ...] = ("left_torque_nm", "right_torque_nm")
N_STATES = 8
N_INPUTS = 2


@dataclass(frozen=True, slots=True)
class SegwayParams:
    """S0's parameters (SI). ``M_B`` includes any rider; ``I_B`` None means M_B L²/3 (S0's rod)."""

    M_W: float
    M_B: float
    R: float
    L: float
    D: float
    g: float = 9.8
    I_W: float = 0.0
    I_B: float | None = None
    J_yaw: float | None = None

    @property
    def body_pitch_inertia(self) -> float:
        """I_B about the body CoM (kg m²)."""
        return self.M_B * self.L**2 / 3.0 if self.I_B is None else self.I_B

    @property
    def yaw_inertia(self) -> float:
        """J_ψ about the vertical through the axle centre (kg m²)."""
        if self.J_yaw is not None:
            return self.J_yaw
        return self.M_B * self.D**2 / 12.0 + (self.M_W + self.I_W / self.R**2) * self.D**2 / 2.0

    @classmethod
    def from_vehicle(cls, vehicle: SegwayVehicle) -> SegwayParams:
        return cls(
            M_W=vehicle.M_W,
            M_B=vehicle.M_B + vehicle.rider_mass_kg,
            R=vehicle.R,
            L=vehicle.L,
            D=vehicle.D,
            g=vehicle.g,
        )

    @classmethod
    def from_config(cls, config: ScooterdeckConfig) -> SegwayParams:
        """Params of a segway config; ValueError for another kind of vehicle."""
        if not isinstance(config.vehicle, SegwayVehicle):
            raise ValueError(f"{config.name!r} is a {config.vehicle.kind}, not a segway")
        return cls.from_vehicle(config.vehicle)


def segway_terms(
    theta: Any, theta_dot: Any, torque_nm: Any, force_n: Any, p: SegwayParams, xp: ModuleType = math
) -> tuple[Any, Any]:
    """(θ̈ (rad/s²), ẍ (m/s²)) for total wheel torque C (N m) and a forward push F (N) at the CoM.

    Element-wise on floats (``xp=math``) or arrays (``xp=numpy``).
    """
    s = xp.sin(theta)
    c = xp.cos(theta)
    m11 = 2.0 * p.M_W + p.M_B + 2.0 * p.I_W / (p.R * p.R)
    m12 = p.M_B * p.L * c
    m22 = p.M_B * p.L * p.L + p.body_pitch_inertia
    r1 = torque_nm / p.R + force_n + p.M_B * p.L * s * theta_dot * theta_dot
    r2 = -torque_nm + force_n * p.L * c + p.M_B * p.g * p.L * s
    det = m11 * m22 - m12 * m12
    return (m11 * r2 - m12 * r1) / det, (m22 * r1 - m12 * r2) / det


def segway_derivative(
    x: ArrayLike, torque_nm: ArrayLike, params: SegwayParams, force_n: ArrayLike = 0.0
) -> FloatArray:
    """S0's four-state model: ẋ for x = [θ, θ̇, x, ẋ] (rad, rad/s, m, m/s), C = C_L + C_R (N m).

    Shapes (4,) with a scalar C, or (N, 4) with C of shape (N,) or (N, 1).
    """
    xa = np.asarray(x, dtype=float)
    c = np.asarray(torque_nm, dtype=float)
    if c.ndim == xa.ndim and c.ndim >= 1:
        c = c[..., 0]
    theta_ddot, x_ddot = segway_terms(
        xa[..., ITHETA], xa[..., ITHETA_DOT], c, np.asarray(force_n, dtype=float), params, np
    )
    return np.stack(np.broadcast_arrays(xa[..., ITHETA_DOT], theta_ddot, xa[..., IVEL], x_ddot), axis=-1)


def segway_full_derivative(
    x: ArrayLike, u: ArrayLike, params: SegwayParams, force_n: ArrayLike = 0.0
) -> FloatArray:
    """ẋ for x = [θ, θ̇, x, ẋ, ψ, ψ̇, X, Y] and u = [C_L, C_R] (N m), shapes (8,)/(2,) or (N, 8)/(N, 2)."""
    xa = np.asarray(x, dtype=float)
    ua = np.asarray(u, dtype=float)
    left, right = ua[..., 0], ua[..., 1]
    theta_ddot, x_ddot = segway_terms(
        xa[..., ITHETA], xa[..., ITHETA_DOT], left + right, np.asarray(force_n, dtype=float), params, np
    )
    psi_ddot = yaw_acceleration(left, right, params)
    psi = xa[..., IPSI]
    vel = xa[..., IVEL]
    return np.stack(
        np.broadcast_arrays(
            xa[..., ITHETA_DOT], theta_ddot, vel, x_ddot, xa[..., IPSI_DOT], psi_ddot,
            vel * np.cos(psi), vel * np.sin(psi),
        ),
        axis=-1,
    )


def yaw_acceleration(left_torque_nm: Any, right_torque_nm: Any, params: SegwayParams) -> Any:
    """ψ̈ = D (C_R − C_L) / (2 R J_ψ) (rad/s²): the wheel-torque difference over the track."""
    return params.D * (right_torque_nm - left_torque_nm) / (2.0 * params.R * params.yaw_inertia)


def wheel_speeds(speed_m_s: float, yaw_rate_rad_s: float, params: SegwayParams) -> tuple[float, float]:
    """Ground speeds (m/s) of the left and right wheel centres: ẋ ∓ ψ̇ D/2."""
    half = 0.5 * params.D * yaw_rate_rad_s
    return speed_m_s - half, speed_m_s + half


def yaw_rate_from_wheels(left_m_s: float, right_m_s: float, params: SegwayParams) -> float:
    """ψ̇ = (v_R − v_L) / D (rad/s): the kinematic yaw rate of rolling wheels."""
    return (right_m_s - left_m_s) / params.D


def segway_energy(x: ArrayLike, params: SegwayParams) -> Any:
    """Kinetic plus potential energy (J) of [θ, θ̇, x, ẋ, ...], zero potential at the axle height.

    T = ½ (Mt + 2 I_W/R²) ẋ² + M_B L cos θ ẋ θ̇ + ½ (M_B L² + I_B) θ̇², V = M_B g L cos θ; with
    the yaw state present, ½ J_ψ ψ̇² is added. Conserved by the unforced, undamped model.
    """
    xa = np.asarray(x, dtype=float)
    p = params
    theta, theta_dot, vel = xa[..., ITHETA], xa[..., ITHETA_DOT], xa[..., IVEL]
    m11 = 2.0 * p.M_W + p.M_B + 2.0 * p.I_W / p.R**2
    m22 = p.M_B * p.L**2 + p.body_pitch_inertia
    kinetic = 0.5 * m11 * vel**2 + p.M_B * p.L * np.cos(theta) * vel * theta_dot + 0.5 * m22 * theta_dot**2
    if xa.shape[-1] > IPSI_DOT:
        kinetic = kinetic + 0.5 * p.yaw_inertia * xa[..., IPSI_DOT] ** 2
    return kinetic + p.M_B * p.g * p.L * np.cos(theta)


def segway_linearization(params: SegwayParams) -> tuple[FloatArray, FloatArray]:
    """(A, B) of S0 eq. (4) re-derived: x = [θ, θ̇, x, ẋ], u = C = C_L + C_R (N m), about θ = 0.

    For I_W = 0 and I_B = M_B L²/3 the entries are g M_B/X, −Y/X, g − 4 L g M_B/(3X) and
    4 L Y/(3X) − 1/(M_B L) with X, Y as in the module docstring.
    """
    p = params
    m11 = 2.0 * p.M_W + p.M_B + 2.0 * p.I_W / p.R**2
    m12 = p.M_B * p.L
    m22 = p.M_B * p.L**2 + p.body_pitch_inertia
    det = m11 * m22 - m12 * m12
    mgl = p.M_B * p.g * p.L
    A = np.array(
        [
            [0.0, 1.0, 0.0, 0.0],
            [m11 * mgl / det, 0.0, 0.0, 0.0],
            [0.0, 0.0, 0.0, 1.0],
            [-m12 * mgl / det, 0.0, 0.0, 0.0],
        ]
    )
    B = np.array([[0.0], [(-m11 - m12 / p.R) / det], [0.0], [(m22 / p.R + m12) / det]])
    return A, B


def s0_x_y(params: SegwayParams) -> tuple[float, float]:
    """(X (kg m), Y (1/m)) of the re-derived linearization (S0 eq. (3) with I_W = 0, I_B = M_B L²/3)."""
    p = params
    mt = 2.0 * p.M_W + p.M_B
    return (4.0 / 3.0) * p.M_B * p.L - p.M_B**2 * p.L / mt, p.M_B / (mt * p.R) + 1.0 / p.L


def s0_printed_linearization(params: SegwayParams) -> tuple[FloatArray, FloatArray]:
    """(A, B) of S0 eq. (4) as printed, on REFERENCE.md's reading: for comparison, not for use.

    X = (4/3) M_B L − M_B (M_B L + M_W R)/(2 M_W + M_B), Y = M_B/((2 M_W + M_B) R) − 1/L,
    θ̈ = (g M_B/X) θ − (Y/X) C, ẍ = (g − 4 L g M_B/(3X)) θ + (4 L Y/(3X) − 1/(M_B L)) C.
    """
    p = params
    mt = 2.0 * p.M_W + p.M_B
    X = (4.0 / 3.0) * p.M_B * p.L - p.M_B * (p.M_B * p.L + p.M_W * p.R) / mt
    Y = p.M_B / (mt * p.R) - 1.0 / p.L
    A = np.array(
        [
            [0.0, 1.0, 0.0, 0.0],
            [p.g * p.M_B / X, 0.0, 0.0, 0.0],
            [0.0, 0.0, 0.0, 1.0],
            [p.g - 4.0 * p.L * p.g * p.M_B / (3.0 * X), 0.0, 0.0, 0.0],
        ]
    )
    B = np.array([[0.0], [-Y / X], [0.0], [4.0 * p.L * Y / (3.0 * X) - 1.0 / (p.M_B * p.L)]])
    return A, B


def segway_imu(
    x: ArrayLike, u: ArrayLike, params: SegwayParams, height_above_axle_m: float = 0.0, force_n: float = 0.0
) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """(gyro (rad/s), specific force (m/s²)) in body axes of an IMU on the body, on the pitch axis.

    x = [θ, θ̇, x, ẋ, ψ, ψ̇, X, Y], u = [C_L, C_R]. The IMU sits ``height_above_axle_m``
    above the axle along the body's z. ω_b = (−ψ̇ sin θ, θ̇, ψ̇ cos θ); upright at rest the
    accelerometer reads (0, 0, g), leaning forward by θ it reads (−g sin θ, 0, g cos θ).
    """
    xa = np.asarray(x, dtype=float)
    ua = np.asarray(u, dtype=float)
    theta, theta_dot = float(xa[ITHETA]), float(xa[ITHETA_DOT])
    vel, psi_dot = float(xa[IVEL]), float(xa[IPSI_DOT])
    left, right = float(ua[0]), float(ua[1])
    theta_ddot, x_ddot = segway_terms(theta, theta_dot, left + right, force_n, params)
    psi_ddot = float(yaw_acceleration(left, right, params))
    return body_imu_kinematics(theta, theta_dot, theta_ddot, x_ddot, vel, psi_dot, psi_ddot,
                               height_above_axle_m, params.g)


def body_imu_kinematics(
    theta: float,
    theta_dot: float,
    theta_ddot: float,
    x_ddot: float,
    vel: float,
    psi_dot: float,
    psi_ddot: float,
    height_m: float,
    g_m_s2: float,
) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """Gyro (rad/s) and specific force (m/s²) at ``height_m`` above the axle on the pitching body."""
    s, c = math.sin(theta), math.cos(theta)
    theta_dot2 = theta_dot * theta_dot  # squares as products (see leansteer.imu_kinematics)
    # Point relative to the axle centre, in the yawing frame: (h sin θ, 0, h cos θ).
    r1 = height_m * s
    r1_dot = height_m * c * theta_dot
    r1_ddot = height_m * (c * theta_ddot - s * theta_dot2)
    r3_ddot = -height_m * (s * theta_ddot + c * theta_dot2)
    a1 = x_ddot + r1_ddot - psi_dot * psi_dot * r1
    a2 = vel * psi_dot + 2.0 * psi_dot * r1_dot + psi_ddot * r1
    a3 = r3_ddot + g_m_s2
    gyro = (-psi_dot * s, theta_dot, psi_dot * c)
    accel = (c * a1 - s * a3, a2, s * a1 + c * a3)
    return gyro, accel

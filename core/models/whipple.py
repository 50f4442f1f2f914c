"""The linearized Whipple-Carvallo bicycle of Meijaard et al. 2007, built from its 25 parameters.

Source: J. P. Meijaard, J. M. Papadopoulos, A. Ruina, A. L. Schwab, "Linearized dynamics
equations for the balance and steer of a bicycle: a benchmark and review", Proc. R. Soc. A
463 (2007), eq. (A1)-(A27) of appendix A and table 1. The equations of motion are

    M q̈ + v C1 q̇ + (g K0 + v² K2) q = f,        q = [φ, δ],  f = [T_φ, T_δ],

with φ the rear-frame roll (rad) and δ the steer angle (rad) in the paper's own axes
(x forward, y right, z down: roll positive to the right, steer positive to the right),
v the forward speed (m/s), g gravity (m/s²), T_φ a roll torque (N m, an action-reaction
pair between the ground and the rear frame) and T_δ the steer torque (N m). Nothing here
is typed in from the paper's results: M, C1, K0 and K2 follow from the parameters; the
tests compare them with the paper's printed values.

Note the paper's steer is positive to the right, the console's (``core.messages``) to the
left; this module keeps the paper's convention because its eigenvalues do not depend on it.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, fields

import numpy as np
from numpy.typing import NDArray

from core.config import BenchmarkBicycleVehicle, ScooterdeckConfig

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class WhippleParams:
    """The benchmark parameter set (Meijaard et al. 2007, table 1). SI units, z down.

    w wheelbase (m), c trail (m), lam steer-axis tilt from the vertical (rad), g (m/s²);
    rear wheel R (radius r_R, mass m_R, inertias I_Rxx, I_Ryy); rear body and frame B
    (centre of mass x_B, z_B, mass m_B, inertia I_Bxx, I_Byy, I_Bzz, I_Bxz); front
    handlebar and fork H (x_H, z_H, m_H, I_Hxx, I_Hyy, I_Hzz, I_Hxz); front wheel F
    (r_F, m_F, I_Fxx, I_Fyy). Inertias in kg m² about each body's centre of mass.
    """

    w: float
    c: float
    lam: float
    g: float
    r_R: float
    m_R: float
    I_Rxx: float
    I_Ryy: float
    x_B: float
    z_B: float
    m_B: float
    I_Bxx: float
    I_Byy: float
    I_Bzz: float
    I_Bxz: float
    x_H: float
    z_H: float
    m_H: float
    I_Hxx: float
    I_Hyy: float
    I_Hzz: float
    I_Hxz: float
    r_F: float
    m_F: float
    I_Fxx: float
    I_Fyy: float

    @classmethod
    def from_vehicle(cls, vehicle: BenchmarkBicycleVehicle) -> WhippleParams:
        """Copy the parameters from the config's ``BenchmarkBicycleVehicle``."""
        return cls(**{f.name: float(getattr(vehicle, f.name)) for f in fields(cls)})

    @classmethod
    def from_config(cls, config: ScooterdeckConfig) -> WhippleParams:
        """Params of a ``kind: benchmark-bicycle`` config; ValueError for another kind of vehicle."""
        if not isinstance(config.vehicle, BenchmarkBicycleVehicle):
            raise ValueError(f"{config.name!r} is a {config.vehicle.kind}, not a benchmark bicycle")
        return cls.from_vehicle(config.vehicle)


@dataclass(frozen=True, slots=True)
class WhippleMatrices:
    """M (kg m²), C1 (kg m), K0 (kg m), K2 (kg) and gravity g (m/s²) of the benchmark equations."""

    M: FloatArray
    C1: FloatArray
    K0: FloatArray
    K2: FloatArray
    g: float

    def __iter__(self) -> Iterator[FloatArray]:
        """Unpack as ``M, C1, K0, K2 = matrices``."""
        return iter((self.M, self.C1, self.K0, self.K2))


def _params(p: WhippleParams | BenchmarkBicycleVehicle) -> WhippleParams:
    return p if isinstance(p, WhippleParams) else WhippleParams.from_vehicle(p)


def whipple_matrices(params: WhippleParams | BenchmarkBicycleVehicle) -> WhippleMatrices:
    """M, C1, K0, K2 from the 25 parameters (Meijaard et al. 2007, appendix A, eq. (A1)-(A27)).

    Unpacks as ``M, C1, K0, K2 = whipple_matrices(p)``; ``.g`` carries gravity (m/s²).
    """
    p = _params(params)
    sl, cl = math.sin(p.lam), math.cos(p.lam)
    # (A1)-(A3): total mass and centre of mass of the whole bicycle.
    m_T = p.m_R + p.m_B + p.m_H + p.m_F
    x_T = (p.x_B * p.m_B + p.x_H * p.m_H + p.w * p.m_F) / m_T
    z_T = (-p.r_R * p.m_R + p.z_B * p.m_B + p.z_H * p.m_H - p.r_F * p.m_F) / m_T
    # (A4)-(A7): inertia of the whole bicycle about the rear contact point (wheels symmetric).
    I_Rzz, I_Fzz = p.I_Rxx, p.I_Fxx
    I_Txx = (
        p.I_Rxx + p.I_Bxx + p.I_Hxx + p.I_Fxx
        + p.m_R * p.r_R**2 + p.m_B * p.z_B**2 + p.m_H * p.z_H**2 + p.m_F * p.r_F**2
    )
    I_Txz = p.I_Bxz + p.I_Hxz - p.m_B * p.x_B * p.z_B - p.m_H * p.x_H * p.z_H + p.m_F * p.w * p.r_F
    I_Tzz = I_Rzz + p.I_Bzz + p.I_Hzz + I_Fzz + p.m_B * p.x_B**2 + p.m_H * p.x_H**2 + p.m_F * p.w**2
    # (A8)-(A13): the front assembly A = handlebar H + front wheel F.
    m_A = p.m_H + p.m_F
    x_A = (p.x_H * p.m_H + p.w * p.m_F) / m_A
    z_A = (p.z_H * p.m_H - p.r_F * p.m_F) / m_A
    I_Axx = p.I_Hxx + p.I_Fxx + p.m_H * (p.z_H - z_A) ** 2 + p.m_F * (p.r_F + z_A) ** 2
    I_Axz = p.I_Hxz - p.m_H * (p.x_H - x_A) * (p.z_H - z_A) + p.m_F * (p.w - x_A) * (p.r_F + z_A)
    I_Azz = p.I_Hzz + I_Fzz + p.m_H * (p.x_H - x_A) ** 2 + p.m_F * (p.w - x_A) ** 2
    # (A14)-(A17): A's offset from the steer axis and its inertia about that axis.
    u_A = (x_A - p.w - p.c) * cl - z_A * sl
    I_All = m_A * u_A**2 + I_Axx * sl**2 + 2 * I_Axz * sl * cl + I_Azz * cl**2
    I_Alx = -m_A * u_A * z_A + I_Axx * sl + I_Axz * cl
    I_Alz = m_A * u_A * x_A + I_Axz * sl + I_Azz * cl
    # (A18)-(A21): trail ratio and gyrostatic coefficients.
    mu = p.c / p.w * cl
    S_R = p.I_Ryy / p.r_R
    S_F = p.I_Fyy / p.r_F
    S_T = S_R + S_F
    S_A = m_A * u_A + mu * m_T * x_T
    # (A22)-(A27).
    M = np.array(
        [[I_Txx, I_Alx + mu * I_Txz], [I_Alx + mu * I_Txz, I_All + 2 * mu * I_Alz + mu**2 * I_Tzz]]
    )
    K0 = np.array([[m_T * z_T, -S_A], [-S_A, -S_A * sl]])
    K2 = np.array([[0.0, (S_T - m_T * z_T) / p.w * cl], [0.0, (S_A + S_F * sl) / p.w * cl]])
    C1 = np.array(
        [
            [0.0, mu * S_T + S_F * cl + I_Txz / p.w * cl - mu * m_T * z_T],
            [-(mu * S_T + S_F * cl), I_Alz / p.w * cl + mu * (S_A + I_Tzz / p.w * cl)],
        ]
    )
    return WhippleMatrices(M=M, C1=C1, K0=K0, K2=K2, g=p.g)


def state_matrix(matrices: WhippleMatrices, v_m_s: float) -> FloatArray:
    """A of ẋ = A x + B f for x = [φ, δ, φ̇, δ̇] at forward speed v (m/s); 1/s units per row."""
    Minv = np.linalg.inv(matrices.M)
    K = matrices.g * matrices.K0 + v_m_s**2 * matrices.K2
    A = np.zeros((4, 4))
    A[0:2, 2:4] = np.eye(2)
    A[2:4, 0:2] = -Minv @ K
    A[2:4, 2:4] = -v_m_s * (Minv @ matrices.C1)
    return A


def whipple_state_matrix(
    v_m_s: float, params: WhippleParams | BenchmarkBicycleVehicle | WhippleMatrices
) -> FloatArray:
    """A (4x4) for x = [φ, δ, φ̇, δ̇] at speed v (m/s), from parameters or ready matrices."""
    m = params if isinstance(params, WhippleMatrices) else whipple_matrices(params)
    return state_matrix(m, v_m_s)


def whipple_input_matrix(params: WhippleParams | BenchmarkBicycleVehicle | WhippleMatrices) -> FloatArray:
    """B (4x2) for f = [T_φ, T_δ] in N m: the lower rows are M⁻¹."""
    m = params if isinstance(params, WhippleMatrices) else whipple_matrices(params)
    B = np.zeros((4, 2))
    B[2:4, :] = np.linalg.inv(m.M)
    return B


def whipple_characteristic_polynomial(matrices: WhippleMatrices, v_m_s: float) -> FloatArray:
    """Coefficients [a4, a3, a2, a1, a0] of det(M s² + v C1 s + g K0 + v² K2), highest first.

    Computed exactly from the 2x2 polynomial matrix (no eigenvalue round trip), so the
    critical speeds found from it (Hurwitz conditions) are accurate to machine precision.
    """
    M, C = matrices.M, v_m_s * matrices.C1
    K = matrices.g * matrices.K0 + v_m_s**2 * matrices.K2
    # det [[M00 s² + C00 s + K00, M01 s² + C01 s + K01], [M10 s² + ..., M11 s² + ...]]
    p00 = np.array([M[0, 0], C[0, 0], K[0, 0]])
    p01 = np.array([M[0, 1], C[0, 1], K[0, 1]])
    p10 = np.array([M[1, 0], C[1, 0], K[1, 0]])
    p11 = np.array([M[1, 1], C[1, 1], K[1, 1]])
    return np.asarray(np.polymul(p00, p11) - np.polymul(p01, p10), dtype=float)


def whipple_eigenvalues(
    v_m_s: float, params: WhippleParams | BenchmarkBicycleVehicle | WhippleMatrices
) -> NDArray[np.complex128]:
    """The four eigenvalues (1/s) of the benchmark's state matrix at speed v (m/s)."""
    return np.asarray(np.linalg.eigvals(whipple_state_matrix(v_m_s, params)), dtype=complex)

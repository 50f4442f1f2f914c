"""Lean-steer model: S1 eq. (1)-(8) and the Autobike roll row, its signs, linearization and IMU kinematics."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from core.config import load_config
from core.models.leansteer import (
    IDELTA,
    IPHI,
    IPHI_DOT,
    IPSI,
    IV,
    IX,
    IY,
    LeanSteerParams,
    leansteer_closed_loop_matrix,
    leansteer_derivative,
    leansteer_imu,
    leansteer_linearization,
    roll_coefficients,
    slip_angle,
    trail_speed,
)

CONFIGS = Path(__file__).resolve().parents[3] / "configs"


@pytest.fixture(scope="module")
def scooter() -> LeanSteerParams:
    return LeanSteerParams.from_config(load_config(CONFIGS / "escooter.yaml"))


@pytest.fixture(scope="module")
def bike() -> LeanSteerParams:
    return LeanSteerParams.from_config(load_config(CONFIGS / "bicycle-red.yaml"))


def _state(phi: float = 0.0, phi_dot: float = 0.0, delta: float = 0.0, v: float = 0.0, psi: float = 0.0) -> np.ndarray:
    x = np.zeros(7)
    x[IPHI], x[IPHI_DOT], x[IDELTA], x[IV], x[IPSI] = phi, phi_dot, delta, v, psi
    return x


def test_params_come_from_the_config(scooter: LeanSteerParams) -> None:
    assert scooter.b_m == pytest.approx(0.88, abs=1e-12)  # S1 table 2: b = 0.88
    assert scooter.m_kg == 18.2 and scooter.h_m == 0.23 and scooter.c_m == 0.03
    assert math.degrees(scooter.lambda_rad) == pytest.approx(78.7)
    with pytest.raises(ValueError, match="not a lean-steer"):
        LeanSteerParams.from_config(load_config(CONFIGS / "segway.yaml"))


@pytest.mark.parametrize("v", [0.0, 1.0, 2.5, 6.0])
def test_linear_roll_row_is_the_jacobian_of_the_nonlinear_model(scooter: LeanSteerParams, v: float) -> None:
    """The Autobike row (with v²/(b h)) is the linearization of the nonlinear model; 1e-6 (finite differences)."""
    a_phi, b_delta, b_rate = roll_coefficients(v, scooter)
    x0, eps = _state(v=v), 1e-6

    def phi_ddot(x: np.ndarray, rate: float = 0.0) -> float:
        return float(leansteer_derivative(x, [rate, 0.0], scooter)[IPHI_DOT])

    d_phi = (phi_ddot(_state(phi=eps, v=v)) - phi_ddot(_state(phi=-eps, v=v))) / (2 * eps)
    assert d_phi == pytest.approx(a_phi, rel=1e-6)
    assert (phi_ddot(_state(delta=eps, v=v)) - phi_ddot(_state(delta=-eps, v=v))) / (2 * eps) == pytest.approx(
        b_delta, rel=1e-6, abs=1e-6
    )
    assert (phi_ddot(x0, eps) - phi_ddot(x0, -eps)) / (2 * eps) == pytest.approx(b_rate, rel=1e-6, abs=1e-9)
    sl = math.sin(scooter.lambda_rad)
    b, h, g, lr, c = scooter.b_m, scooter.h_m, scooter.g_m_s2, scooter.lr_m, scooter.c_m
    # Autobike: φ̈ = (g/h) φ + (v²/(b h) − g lr c/(h² b)) sin λ δ + (v lr/(h b)) sin λ δ̇.
    assert a_phi == pytest.approx(g / h, rel=1e-14)
    assert b_delta == pytest.approx((v**2 / (b * h) - g * lr * c / (h**2 * b)) * sl, rel=1e-12, abs=1e-15)
    assert b_rate == pytest.approx(v * lr / (h * b) * sl, rel=1e-12, abs=1e-15)


def test_reduces_to_thesis_eq_8_with_a_vertical_fork_and_no_trail() -> None:
    """S1 eq. (8) with J = m h², D = m lr h (eq. (15)): J φ̈ − m g h φ = (D v/b) δ̇ + (m v² h/b) δ; 1e-12."""
    p = LeanSteerParams(m_kg=18.2, h_m=0.2352, lr_m=0.4401, lf_m=0.4399, c_m=0.0, lambda_rad=math.pi / 2)
    m, h, b, g = p.m_kg, p.h_m, p.b_m, p.g_m_s2
    J, D = m * h**2, m * p.lr_m * h
    for v in (0.5, 2.0, 4.0):
        a_phi, b_delta, b_rate = roll_coefficients(v, p)
        assert a_phi == pytest.approx(m * g * h / J, rel=1e-12)
        assert b_delta == pytest.approx(m * v**2 * h / (b * J), rel=1e-12)
        assert b_rate == pytest.approx(D * v / (b * J), rel=1e-12)


def test_signs_follow_the_frame_convention(scooter: LeanSteerParams) -> None:
    """Roll + leaning right, steer + to the left (core.messages): eq. (8) as printed."""
    v = 3.0
    # Leaning right with the steering straight: it falls further right.
    assert leansteer_derivative(_state(phi=0.05, v=v), [0, 0], scooter)[IPHI_DOT] > 0
    # Steering left at speed: the turn throws the vehicle to the right (φ̈ > 0) and yaws it left.
    d = leansteer_derivative(_state(delta=0.05, v=v), [0, 0], scooter)
    assert d[IPHI_DOT] > 0 and d[IPSI] > 0
    # A push to the left (side force +y) tips it to the left.
    assert leansteer_derivative(_state(v=v), [0, 0], scooter, side_force_n=10.0)[IPHI_DOT] < 0


def test_trail_reverses_the_steering_below_the_trail_speed(scooter: LeanSteerParams) -> None:
    """b_δ ∝ v² − g lr c / h: negative below sqrt(g lr c / h), zero at it, positive above."""
    vt = trail_speed(scooter)
    assert vt == pytest.approx(math.sqrt(9.81 * 0.4401 * 0.03 / 0.23), rel=1e-12)
    assert roll_coefficients(0.5 * vt, scooter)[1] < 0
    assert roll_coefficients(vt, scooter)[1] == pytest.approx(0.0, abs=1e-12)
    assert roll_coefficients(2 * vt, scooter)[1] > 0


def test_planar_kinematics_are_thesis_eq_1_and_2(scooter: LeanSteerParams) -> None:
    """β = atan(lr/b tan δe), Ẋ = v cos(ψ+β), Ẏ = v sin(ψ+β), ψ̇ = v tan δe cos β / b; 1e-12."""
    delta, v, psi = 0.2, 2.5, 0.7
    d = leansteer_derivative(_state(delta=delta, v=v, psi=psi), [0, 0], scooter)
    delta_e = math.atan(math.sin(scooter.lambda_rad) * math.tan(delta))
    beta = math.atan(scooter.lr_m / scooter.b_m * math.tan(delta_e))
    assert slip_angle(delta, scooter) == pytest.approx(beta, rel=1e-12)
    assert d[IX] == pytest.approx(v * math.cos(psi + beta), rel=1e-12)
    assert d[IY] == pytest.approx(v * math.sin(psi + beta), rel=1e-12)
    assert d[IPSI] == pytest.approx(v * math.tan(delta_e) * math.cos(beta) / scooter.b_m, rel=1e-12)


def test_vectorized_and_scalar_evaluations_agree(scooter: LeanSteerParams) -> None:
    rng = np.random.default_rng(3)
    x = rng.normal(size=(50, 7)) * [5, 5, 1, 0.3, 1, 0.3, 3]
    u = rng.normal(size=(50, 2))
    f = rng.normal(size=50) * 20
    batch = leansteer_derivative(x, u, scooter, side_force_n=f)
    for i in range(50):
        np.testing.assert_allclose(batch[i], leansteer_derivative(x[i], u[i], scooter, f[i]), rtol=1e-13, atol=1e-13)


@settings(max_examples=60, deadline=None)
@given(
    phi=st.floats(-1.0, 1.0), phi_dot=st.floats(-3.0, 3.0), delta=st.floats(-0.6, 0.6),
    v=st.floats(-8.0, 8.0), psi=st.floats(-4.0, 4.0), rate=st.floats(-3.0, 3.0),
    accel=st.floats(-3.0, 3.0), force=st.floats(-100.0, 100.0),
)
def test_mirror_symmetry(
    scooter: LeanSteerParams, phi: float, phi_dot: float, delta: float, v: float, psi: float,
    rate: float, accel: float, force: float,
) -> None:
    """Law: reflecting the world in the X axis (φ, δ, ψ, Y, δ̇, side force → their negatives) reflects ẋ."""
    x = np.array([1.0, 2.0, psi, phi, phi_dot, delta, v])
    mirror = np.array([1.0, -2.0, -psi, -phi, -phi_dot, -delta, v])
    d = leansteer_derivative(x, [rate, accel], scooter, force)
    dm = leansteer_derivative(mirror, [-rate, accel], scooter, -force)
    flip = np.array([1, -1, -1, -1, -1, -1, 1])
    np.testing.assert_allclose(dm, flip * d, rtol=1e-12, atol=1e-12)


def test_closed_loop_pd_stabilizes_above_a_speed(scooter: LeanSteerParams) -> None:
    """S1 hardware values Kp = 1, Kd = 3: unstable at walking pace, stable at the thesis' 2.5 m/s."""
    slow = np.linalg.eigvals(leansteer_closed_loop_matrix(1.0, scooter, 1.0, 3.0))
    fast = np.linalg.eigvals(leansteer_closed_loop_matrix(2.5, scooter, 1.0, 3.0))
    assert slow.real.max() > 0
    assert fast.real.max() < 0
    A, B = leansteer_linearization(2.5, scooter)
    assert A.shape == (3, 3) and B.shape == (3, 1) and B[2, 0] == 1.0


def _point_position(x: np.ndarray, p: LeanSteerParams, offset: tuple[float, float, float]) -> np.ndarray:
    """World position of a point on the rolling frame (what the IMU kinematics differentiate)."""
    X, Y, psi, phi = x[IX], x[IY], x[IPSI], x[IPHI]
    dx, dy, hz = offset
    rel = np.array([dx, math.cos(phi) * dy - math.sin(phi) * hz, math.sin(phi) * dy + math.cos(phi) * hz])
    c, s = math.cos(psi), math.sin(psi)
    return np.array([X + c * rel[0] - s * rel[1], Y + s * rel[0] + c * rel[1], rel[2]])


def _body_rotation(x: np.ndarray) -> np.ndarray:
    c, s = math.cos(x[IPSI]), math.sin(x[IPSI])
    cp, sp = math.cos(x[IPHI]), math.sin(x[IPHI])
    Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    Rx = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
    return Rz @ Rx


def test_imu_kinematics_match_finite_differences_of_a_trajectory(scooter: LeanSteerParams) -> None:
    """The IMU's specific force and rates equal the second/first derivatives of the point's motion.

    A smooth manoeuvre is integrated to 1e-13; the point's world acceleration by central
    differences (five points, h = 2.5 ms), rotated into the body frame, matches the model to 2e-5 m/s²,
    the angular rate from Rᵀ Ṙ to 1e-6 rad/s.
    """
    p = scooter
    offset = (0.1, 0.05, 0.3)

    def inputs(t: float) -> tuple[float, float]:
        return 0.6 * math.sin(3 * t), 0.5 * math.cos(2 * t)

    def rhs(t: float, x: np.ndarray) -> np.ndarray:
        return leansteer_derivative(x, inputs(t), p)

    x0 = np.array([0.0, 0.0, 0.3, 0.05, -0.1, 0.05, 3.0])
    sol = solve_ivp(rhs, (0, 1.2), x0, method="DOP853", rtol=1e-13, atol=1e-13, dense_output=True)
    h = 2.5e-3
    for t in (0.4, 0.8, 1.1):
        x = sol.sol(t)
        pos = [_point_position(sol.sol(t + k * h), p, offset) for k in (-2, -1, 0, 1, 2)]
        # Five-point stencil: truncation O(h⁴), interpolation noise / h² stays below 1e-5.
        accel_world = (-pos[4] + 16 * pos[3] - 30 * pos[2] + 16 * pos[1] - pos[0]) / (12 * h**2)
        R = _body_rotation(x)
        f_expected = R.T @ (accel_world + np.array([0, 0, p.g_m_s2]))
        rots = [_body_rotation(sol.sol(t + k * h)) for k in (-2, -1, 1, 2)]
        Rdot = (rots[0] - 8 * rots[1] + 8 * rots[2] - rots[3]) / (12 * h)
        W = R.T @ Rdot
        w_expected = np.array([W[2, 1], W[0, 2], W[1, 0]])
        gyro, accel = leansteer_imu(x, inputs(t), p, offset)
        np.testing.assert_allclose(accel, f_expected, atol=2e-5)
        np.testing.assert_allclose(gyro, w_expected, atol=1e-6)


def test_imu_reads_gravity_at_rest(scooter: LeanSteerParams) -> None:
    gyro, accel = leansteer_imu(_state(), [0, 0], scooter, (0.0, 0.0, 0.23))
    assert gyro == (0.0, 0.0, 0.0)
    assert accel == pytest.approx((0.0, 0.0, 9.81), abs=1e-12)

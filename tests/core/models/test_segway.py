"""Segway model (S0 eq. (1)-(4)): linearization, X and Y, energy, yaw, IMU kinematics."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from core.config import load_config
from core.models.segway import (
    SegwayParams,
    s0_printed_linearization,
    s0_x_y,
    segway_derivative,
    segway_energy,
    segway_full_derivative,
    segway_imu,
    segway_linearization,
    wheel_speeds,
    yaw_acceleration,
    yaw_rate_from_wheels,
)

CONFIGS = Path(__file__).resolve().parents[3] / "configs"


@pytest.fixture(scope="module")
def s0() -> SegwayParams:
    return SegwayParams.from_config(load_config(CONFIGS / "segway.yaml"))


def test_params_are_s0s(s0: SegwayParams) -> None:
    assert (s0.M_W, s0.M_B, s0.R, s0.L, s0.D, s0.g) == (7.2, 90.0, 0.2, 0.8, 0.6, 9.8)
    assert s0.body_pitch_inertia == pytest.approx(90.0 * 0.8**2 / 3)  # S0's rod: 3/4 and 4/3
    with pytest.raises(ValueError, match="not a segway"):
        SegwayParams.from_config(load_config(CONFIGS / "escooter.yaml"))


def test_linearization_is_the_jacobian_of_the_nonlinear_model(s0: SegwayParams) -> None:
    """A, B of segway_linearization equal central differences of segway_derivative at 0; 1e-6."""
    A, B = segway_linearization(s0)
    eps = 1e-6
    J = np.zeros((4, 4))
    for j in range(4):
        e = np.zeros(4)
        e[j] = eps
        J[:, j] = (segway_derivative(e, 0.0, s0) - segway_derivative(-e, 0.0, s0)) / (2 * eps)
    Bn = (segway_derivative(np.zeros(4), eps, s0) - segway_derivative(np.zeros(4), -eps, s0)) / (2 * eps)
    np.testing.assert_allclose(J, A, rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(Bn, B[:, 0], rtol=1e-6, atol=1e-10)


def test_linearization_has_s0s_structure_with_the_rederived_x_and_y(s0: SegwayParams) -> None:
    """S0 eq. (3): θ̈ = (g M_B/X) θ − (Y/X) C, ẍ = (g − 4 L g M_B/(3X)) θ + (4 L Y/(3X) − 1/(M_B L)) C."""
    x_coef, y_coef = s0_x_y(s0)
    M_B, M_W, L, R, g = s0.M_B, s0.M_W, s0.L, s0.R, s0.g
    assert x_coef == pytest.approx(4 / 3 * M_B * L - M_B * M_B * L / (2 * M_W + M_B), rel=1e-14)
    assert y_coef == pytest.approx(M_B / ((2 * M_W + M_B) * R) + 1 / L, rel=1e-14)
    X, Y = x_coef, y_coef
    A, B = segway_linearization(s0)
    assert A[1, 0] == pytest.approx(g * M_B / X, rel=1e-12)
    assert B[1, 0] == pytest.approx(-Y / X, rel=1e-12)
    assert A[3, 0] == pytest.approx(g - 4 * L * g * M_B / (3 * X), rel=1e-12)
    assert B[3, 0] == pytest.approx(4 * L * Y / (3 * X) - 1 / (M_B * L), rel=1e-12)


def test_the_printed_reading_differs_from_the_derivation(s0: SegwayParams) -> None:
    """REFERENCE.md's reading of S0's print (M_W R in X, −1/L in Y) is not the derived model.

    Its pitch row is 3.8 % stiffer and its torque gain has the wrong size: recorded here so
    a controller tuned on the print is known to differ (both unstable upright, as they must be).
    """
    A, B = segway_linearization(s0)
    Ap, Bp = s0_printed_linearization(s0)
    assert Ap[1, 0] / A[1, 0] == pytest.approx(1.038, abs=1e-3)
    assert abs(Bp[1, 0]) < abs(B[1, 0])  # −1/L partly cancels M_B/(Mt R) in the printed Y
    assert np.linalg.eigvals(A).real.max() > 0 and np.linalg.eigvals(Ap).real.max() > 0


def test_a_forward_torque_pitches_the_body_back_and_drives_forward(s0: SegwayParams) -> None:
    d = segway_derivative(np.zeros(4), 10.0, s0)
    assert d[1] < 0 and d[3] > 0
    # Leaning forward, it falls forward.
    assert segway_derivative([0.1, 0, 0, 0], 0.0, s0)[1] > 0


def test_open_loop_falls_with_its_pendulum_rate(s0: SegwayParams) -> None:
    A, _ = segway_linearization(s0)
    X, _ = s0_x_y(s0)
    assert np.linalg.eigvals(A).real.max() == pytest.approx(math.sqrt(s0.g * s0.M_B / X), rel=1e-12)


def test_energy_of_the_unforced_undamped_model_is_conserved_by_rk4(s0: SegwayParams) -> None:
    """Hanging pendulum swing (θ near π, rolling), 5 s of fixed-step RK4 at 1 kHz: drift < 1e-9 relative."""
    from core.sim.batch import simulate_batch

    x0 = np.array([[math.pi - 0.6, 0.5, 0.0, 0.3, 0.0, 0.4, 0.0, 0.0]])
    res = simulate_batch("segway", s0, x0, None, duration_s=5.0, record_period_s=0.1, fall_angle_rad=math.inf)
    energy = segway_energy(res.x[:, 0, :], s0)
    assert res.x[:, 0, 0].min() < math.pi - 0.5 and res.x[:, 0, 0].max() > math.pi + 0.5  # it swings
    assert np.max(np.abs(energy - energy[0])) < 1e-9 * abs(energy[0])


@settings(max_examples=60, deadline=None)
@given(
    theta=st.floats(-1.2, 1.2), theta_dot=st.floats(-4, 4), vel=st.floats(-5, 5), psi_dot=st.floats(-2, 2),
    left=st.floats(-150, 150), right=st.floats(-150, 150),
)
def test_energy_changes_by_the_power_of_the_motors(
    s0: SegwayParams, theta: float, theta_dot: float, vel: float, psi_dot: float, left: float, right: float
) -> None:
    """Law: dE/dt = Σ C_i (ẋ_i/R − θ̇), the torques' power on the wheels relative to the body."""
    x = np.array([theta, theta_dot, 0.0, vel, 0.3, psi_dot, 0.0, 0.0])
    xdot = segway_full_derivative(x, [left, right], s0)
    eps = 1e-6
    dE = (segway_energy(x + eps * xdot, s0) - segway_energy(x - eps * xdot, s0)) / (2 * eps)
    v_left, v_right = wheel_speeds(vel, psi_dot, s0)
    power = left * (v_left / s0.R - theta_dot) + right * (v_right / s0.R - theta_dot)
    assert dE == pytest.approx(power, rel=1e-5, abs=1e-4)


def test_yaw_comes_from_the_torque_difference_over_the_track(s0: SegwayParams) -> None:
    acc = yaw_acceleration(10.0, 30.0, s0)
    assert acc > 0  # more torque on the right wheel turns left (counter-clockwise)
    assert acc == pytest.approx(s0.D * 20.0 / (2 * s0.R * s0.yaw_inertia), rel=1e-14)
    assert yaw_acceleration(20.0, 20.0, s0) == 0.0
    left, right = wheel_speeds(2.0, 0.5, s0)
    assert yaw_rate_from_wheels(left, right, s0) == pytest.approx(0.5, rel=1e-14)


def test_imu_kinematics_match_finite_differences(s0: SegwayParams) -> None:
    """Specific force and rates at 0.3 m above the axle vs the motion's derivatives (2e-5 m/s², 1e-6 rad/s)."""
    height = 0.3

    def u(t: float) -> list[float]:
        return [20 * math.sin(2 * t) - 5, 20 * math.sin(2 * t) + 5]

    def rhs(t: float, x: np.ndarray) -> np.ndarray:
        return segway_full_derivative(x, u(t), s0)

    sol = solve_ivp(rhs, (0, 1.0), [0.05, 0.0, 0.0, 1.0, 0.0, 0.2, 0.0, 0.0], method="DOP853",
                    rtol=1e-13, atol=1e-13, dense_output=True)

    def pos(x: np.ndarray) -> np.ndarray:
        th, psi = x[0], x[4]
        rel = np.array([height * math.sin(th), 0.0, height * math.cos(th)])
        c, s = math.cos(psi), math.sin(psi)
        return np.array([x[6] + c * rel[0], x[7] + s * rel[0], rel[2]])

    def rot(x: np.ndarray) -> np.ndarray:
        c, s = math.cos(x[4]), math.sin(x[4])
        ct, st_ = math.cos(x[0]), math.sin(x[0])
        return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.array([[ct, 0, st_], [0, 1, 0], [-st_, 0, ct]])

    h = 2.5e-3
    for t in (0.3, 0.7):
        x = sol.sol(t)
        p = [pos(sol.sol(t + k * h)) for k in (-2, -1, 0, 1, 2)]
        acc = (-p[4] + 16 * p[3] - 30 * p[2] + 16 * p[1] - p[0]) / (12 * h**2)
        R = rot(x)
        f_expected = R.T @ (acc + np.array([0, 0, s0.g]))
        rs = [rot(sol.sol(t + k * h)) for k in (-2, -1, 1, 2)]
        W = R.T @ ((rs[0] - 8 * rs[1] + 8 * rs[2] - rs[3]) / (12 * h))
        gyro, accel = segway_imu(x, u(t), s0, height)
        np.testing.assert_allclose(accel, f_expected, atol=2e-5)
        np.testing.assert_allclose(gyro, [W[2, 1], W[0, 2], W[1, 0]], atol=1e-6)

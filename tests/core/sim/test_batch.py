"""Batch mode: N scenarios at once, fixed-step RK4, against a reference integrator and the linear analysis."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from core.analysis import critical_speeds, stability_model
from core.config import load_config
from core.models.leansteer import IPHI, IPHI_DOT, IV, LeanSteerParams, leansteer_derivative
from core.models.segway import SegwayParams, segway_derivative
from core.sim.batch import leansteer_initial_states, simulate_batch

CONFIGS = Path(__file__).resolve().parents[3] / "configs"
KP, KD = 1.0, 3.0  # S1 hardware values


@pytest.fixture(scope="module")
def scooter() -> LeanSteerParams:
    return LeanSteerParams.from_config(load_config(CONFIGS / "escooter.yaml"))


def pd(t: float, x: np.ndarray) -> np.ndarray:
    return -(KP * x[:, IPHI:IPHI + 1] + KD * x[:, IPHI_DOT:IPHI_DOT + 1])


def test_batch_matches_a_tight_reference_integration(scooter: LeanSteerParams) -> None:
    """PD at 100 Hz (zero-order hold) on four speeds: RK4 at 1 kHz within 1e-8 of DOP853 at 1e-12."""
    x0 = leansteer_initial_states([2.5, 4.0, 6.0, 8.0], roll_rad=math.radians(3), steer_rad=0.02)
    res = simulate_batch("leansteer", scooter, x0, pd, duration_s=2.0, control_period_s=0.01, record_period_s=0.5)
    for i in range(4):
        x = x0[i].copy()
        for k in range(200):
            u = [float(pd(0.0, x[None, :])[0, 0]), 0.0]
            x = solve_ivp(lambda t, y, u=u: leansteer_derivative(y, u, scooter), (0, 0.01), x,
                          method="DOP853", rtol=1e-12, atol=1e-13).y[:, -1]
            if k == 99:
                np.testing.assert_allclose(res.x[2, i], x, atol=1e-8)
        np.testing.assert_allclose(res.final[i], x, atol=1e-8)


def test_rk4_converges_at_fourth_order() -> None:
    """Halving the step divides the error of the segway's fall by about 2⁴ = 16 (between 12 and 20)."""
    p = SegwayParams.from_config(load_config(CONFIGS / "segway.yaml"))
    x0 = np.array([[0.2, 0.0, 0.0, 0.5]])
    exact = solve_ivp(lambda t, y: segway_derivative(y, 0.0, p), (0, 0.6), x0[0], method="DOP853",
                      rtol=1e-13, atol=1e-13).y[:, -1]
    errors = []
    for dt in (0.02, 0.01):
        res = simulate_batch(
            "segway-s0", p, x0, None, duration_s=0.6, dt_s=dt, record_period_s=math.inf, fall_angle_rad=math.inf
        )
        errors.append(np.max(np.abs(res.final[0] - exact)))
    assert 12 < errors[0] / errors[1] < 20


def test_a_speed_sweep_finds_the_linear_stability_limit(scooter: LeanSteerParams) -> None:
    """36 speeds x 10 s: the PD balances above the weave-type critical speed of the linear closed loop
    (core.analysis) and not below it (margin 0.3 m/s for the nonlinear terms and the 2° start).
    """
    config = load_config(CONFIGS / "escooter.yaml")
    v_crit = critical_speeds(stability_model(config), 0.5, 10.0).weave_speed_m_s
    assert v_crit is not None and 1.5 < v_crit < 2.2
    speeds = np.linspace(0.5, 9.25, 36)
    x0 = leansteer_initial_states(speeds, roll_rad=math.radians(2))
    res = simulate_batch("leansteer", scooter, x0, pd, duration_s=10.0, control_period_s=0.01, record_period_s=math.inf)
    final_roll = np.abs(res.final[:, IPHI])
    for v, fell, roll in zip(speeds, res.fallen, final_roll, strict=True):
        if v > v_crit + 0.3:
            assert not fell and roll < math.radians(0.2), v
        elif v < v_crit - 0.3:
            assert fell or roll > math.radians(2), v
    np.testing.assert_allclose(res.final[:, IV], speeds)  # no drive: constant speed


def test_fallen_scenarios_freeze_at_the_fall_angle(scooter: LeanSteerParams) -> None:
    x0 = leansteer_initial_states([0.0, 3.0], roll_rad=math.radians(5))
    # Steering straight on the first, the PD balancing the second.
    res = simulate_batch("leansteer", scooter, x0, lambda t, x: pd(t, x) * [[0.0], [1.0]], duration_s=3.0,
                         record_period_s=0.1)
    assert list(res.fallen) == [True, False]
    t_fall = res.fall_time_s[0]
    # From 5° with straight steering at rest: φ = φ0 cosh(t/τ) reaches 70° near τ acosh(70/5) (sin φ slows it).
    tau = math.sqrt(scooter.h_m / scooter.g_m_s2)
    assert tau * math.acosh(70 / 5) < t_fall < 1.3 * tau * math.acosh(70 / 5)
    after = res.t_s > t_fall + 0.01
    np.testing.assert_array_equal(res.state("roll_rad")[after, 0], math.radians(70))
    assert math.isnan(res.fall_time_s[1])
    assert res.max_abs[0, IPHI] == pytest.approx(math.radians(70))


def test_shapes_recording_and_input_widths(scooter: LeanSteerParams) -> None:
    x0 = leansteer_initial_states(np.linspace(2, 5, 7))
    res = simulate_batch("leansteer", scooter, x0, lambda t, x: np.full(7, 0.1), duration_s=0.5,
                         control_period_s=0.01, record_period_s=0.1)
    assert res.t_s.shape == (6,) and res.x.shape == (6, 7, 7) and res.u.shape == (6, 7, 2)
    np.testing.assert_allclose(res.t_s, [0, 0.1, 0.2, 0.3, 0.4, 0.5])
    assert np.all(res.u[:, :, 0] == 0.1) and np.all(res.u[:, :, 1] == 0.0)  # δ̇ given, a padded with 0
    np.testing.assert_allclose(res.final[:, 5], 0.05, atol=1e-12)  # δ = 0.1 rad/s x 0.5 s
    both = simulate_batch("leansteer", scooter, x0, lambda t, x: np.tile([0.0, 1.0], (7, 1)), duration_s=0.5)
    np.testing.assert_allclose(both.final[:, IV], np.linspace(2, 5, 7) + 0.5, atol=1e-12)
    with pytest.raises(ValueError, match="7 states"):
        simulate_batch("leansteer", scooter, np.zeros((2, 4)), None, duration_s=0.1)
    with pytest.raises(ValueError, match="inputs"):
        simulate_batch("leansteer", scooter, x0, lambda t, x: np.zeros((7, 3)), duration_s=0.1)


def test_side_force_per_scenario(scooter: LeanSteerParams) -> None:
    """A leftward push tips to the left, a rightward one to the right; the no-force one stays upright."""
    x0 = leansteer_initial_states([3.0, 3.0, 3.0])
    res = simulate_batch("leansteer", scooter, x0, None, duration_s=0.2, force_n=np.array([10.0, 0.0, -10.0]))
    roll = res.final[:, IPHI]
    assert roll[0] < 0 and roll[1] == 0.0 and roll[2] > 0
    assert roll[0] == pytest.approx(-roll[2], rel=1e-12)
    timed = simulate_batch(
        "leansteer", scooter, x0, None, duration_s=0.2, force_n=lambda t: np.full(3, 10.0 * (t < 0.1))
    )
    assert np.all(timed.final[:, IPHI] < 0)


def test_segway_batch_turns_with_a_torque_difference() -> None:
    p = SegwayParams.from_config(load_config(CONFIGS / "segway.yaml"))
    x0 = np.zeros((2, 8))
    res = simulate_batch("segway", p, x0, lambda t, x: np.array([[-2.0, 2.0], [2.0, -2.0]]), duration_s=0.5,
                         fall_angle_rad=math.inf)
    yaw = res.final[:, 4]
    assert yaw[0] > 0 and yaw[0] == pytest.approx(-yaw[1], rel=1e-12)
    # ψ = ½ ψ̈ t², exact for RK4 (ψ̈ constant).
    assert yaw[0] == pytest.approx(0.5 * p.D * 4.0 / (2 * p.R * p.yaw_inertia) * 0.25, rel=1e-12)

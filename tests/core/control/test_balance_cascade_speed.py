"""Balancing PD, steering limit, cascade and speed PI: the laws, their signs, their equivalences."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.config import load_config
from core.control.balance import (
    PdGains,
    SteerLimits,
    balance_pd,
    hurwitz_third_order,
    limit_steer_rate,
    pd_closed_loop_polynomial,
)
from core.control.cascade import CascadeGains, cascade_steer_rate, equivalent_pd
from core.control.speed import SpeedPiGains, ramp_toward, speed_pi_step
from core.models.leansteer import LeanSteerParams, leansteer_closed_loop_matrix, roll_coefficients

LIMITS = SteerLimits(max_angle_rad=math.radians(30), max_rate_rad_s=3.0)


def test_pd_steers_into_the_lean() -> None:
    g = PdGains(kp_1_s=1.0, kd=3.0)
    # leaning right (phi > 0) steers right (delta_dot < 0), S1 sec. 2.4 with core.messages' signs
    assert float(balance_pd(0.1, 0.0, 0.0, g)) == pytest.approx(-0.1)
    assert float(balance_pd(0.0, 0.2, 0.0, g)) == pytest.approx(-0.6)
    assert float(balance_pd(0.0, 0.0, 0.05, g)) == pytest.approx(0.05)
    np.testing.assert_allclose(balance_pd(np.array([0.1, -0.1]), np.zeros(2), 0.0, g), [-0.1, 0.1])


def test_steering_limit_stops_outward_and_lets_back() -> None:
    lim = LIMITS.max_angle_rad
    rate, hit = limit_steer_rate(np.array([1.0, -1.0, -1.0, 1.0, 0.5]), np.array([lim, lim, -lim, -lim, 0.0]), LIMITS)
    np.testing.assert_array_equal(rate, [0.0, -1.0, 0.0, 1.0, 0.5])
    np.testing.assert_array_equal(hit, [True, False, True, False, False])
    rate2, hit2 = limit_steer_rate(10.0, 0.0, LIMITS)
    assert float(rate2) == 3.0 and not bool(hit2)


def test_cascade_is_the_pd_it_claims() -> None:
    g = CascadeGains(outer_kp_1_s=1.3, inner_kp=3.0, inner_kd=0.5, max_roll_ref_rad=math.radians(15))
    pd = equivalent_pd(g)
    assert (pd.kp_1_s, pd.kd) == pytest.approx((3.9, 3.5))
    rng = np.random.default_rng(0)
    roll, rate, ref = rng.normal(0, 0.1, 50), rng.normal(0, 0.3, 50), rng.normal(0, 0.1, 50)
    ref = np.clip(ref, -g.max_roll_ref_rad, g.max_roll_ref_rad)
    steer, rate_ref = cascade_steer_rate(roll, rate, ref, g)
    np.testing.assert_allclose(steer, balance_pd(roll, rate, ref, pd), atol=1e-12)
    np.testing.assert_allclose(rate_ref, 1.3 * (ref - roll))
    # the reference is clipped to +-max_roll_ref
    s_big, _ = cascade_steer_rate(0.0, 0.0, 1.0, g)
    s_max, _ = cascade_steer_rate(0.0, 0.0, g.max_roll_ref_rad, g)
    assert float(s_big) == pytest.approx(float(s_max))


@settings(max_examples=60, deadline=None)
@given(kp=st.floats(0.05, 20), kd=st.floats(0.05, 10), v=st.floats(0.3, 9.0))
def test_routh_hurwitz_agrees_with_the_eigenvalues(kp: float, kd: float, v: float) -> None:
    p = LeanSteerParams.from_config(load_config(Path(__file__).parents[3] / "configs" / "escooter.yaml"))
    a_phi, b_delta, b_rate = roll_coefficients(v, p)
    coeffs = pd_closed_loop_polynomial(kp, kd, a_phi, b_delta, b_rate)
    eig = np.linalg.eigvals(leansteer_closed_loop_matrix(v, p, kp, kd))
    np.testing.assert_allclose(
        np.sort_complex(np.roots(coeffs)), np.sort_complex(eig), atol=1e-6 * max(1.0, np.max(np.abs(eig)))
    )
    margin = float(np.max(eig.real))
    if abs(margin) > 1e-6:
        assert hurwitz_third_order(coeffs) == (margin < 0)


def test_speed_pi_tracks_and_does_not_wind_up() -> None:
    g = SpeedPiGains(kp_a_s_m=8.0, ki_a_m=2.0, integral_limit_a=15.0, max_current_a=60.0)
    # first-order vehicle: m v_dot = k I - c v (our test plant)
    m, k, c, dt = 20.0, 3.0, 5.0, 0.01
    v, integral = 0.0, 0.0
    for _ in range(3000):
        integral, current = speed_pi_step(integral, 2.5, v, dt, g)
        v += dt * (k * float(current) - c * v) / m
    assert v == pytest.approx(2.5, abs=0.01)
    assert abs(float(integral)) <= g.integral_limit_a
    # saturated toward the error: the integral holds still
    i0 = 5.0
    i1, cur = speed_pi_step(i0, 100.0, 0.0, 0.01, g)
    assert float(cur) == g.max_current_a and float(i1) == i0


def test_ramp_toward_is_rate_limited() -> None:
    assert float(ramp_toward(3.0, 0.0, 0.8, 0.01)) == pytest.approx(2.992)
    assert float(ramp_toward(0.005, 0.0, 0.8, 0.01)) == 0.0
    np.testing.assert_allclose(ramp_toward(np.array([1.0, -1.0]), 0.0, 1.0, 0.5), [0.5, -0.5])

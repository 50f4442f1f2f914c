"""Segway controllers (S0): Ackermann gain, the printed Kopt, backstepping's Lyapunov law, turning."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from core.config import load_config
from core.control.segway import (
    S0_PRINTED_KOPT,
    BacksteppingGains,
    TurnParams,
    ackermann_gain,
    backstepping_step,
    configured_poles,
    pitch_dynamics_affine,
    pole_placement_gain,
    printed_kopt_readings,
    wheel_torques,
)
from core.models.segway import SegwayParams, s0_printed_linearization, segway_derivative, segway_linearization

CONFIG = load_config(Path(__file__).parents[3] / "configs" / "segway.yaml")
PARAMS = SegwayParams.from_config(CONFIG)


def test_ackermann_places_the_configured_poles() -> None:
    pp = CONFIG.control.pole_placement
    assert pp is not None
    K = pole_placement_gain(PARAMS, pp)
    A, B = segway_linearization(PARAMS)
    got = np.sort_complex(np.linalg.eigvals(A - B @ K))
    want = np.sort_complex(np.array(configured_poles(pp)))
    np.testing.assert_allclose(got, want, atol=1e-8)
    # python-control's acker on another pole set too (not a hard-coded K)
    K2 = ackermann_gain(A, B, [-1.0, -2.0, -3.0, -4.0])
    np.testing.assert_allclose(np.sort(np.linalg.eigvals(A - B @ K2).real), [-4, -3, -2, -1], atol=1e-8)


def test_what_the_printed_kopt_does() -> None:
    """S0 table I's Kopt against the linear model, in every state order and sign (24 x 16 readings).

    Found (see docs/control.md): on the paper's printed linear model (REFERENCE.md's
    reading) no reading is stable; on the re-derived model only orderings that put the
    printed gains' position entries first are, and none gives the poles S0 designed for.
    In the printed order it is unstable on both.
    """
    pp = CONFIG.control.pole_placement
    assert pp is not None
    design = np.array(configured_poles(pp))
    printed = printed_kopt_readings(*s0_printed_linearization(PARAMS))
    derived = printed_kopt_readings(*segway_linearization(PARAMS))
    assert len(printed) == len(derived) == 24 * 16
    as_printed = next(r for r in derived if r.order == (0, 1, 2, 3) and r.signs == (1, 1, 1, 1))
    as_printed_p = next(r for r in printed if r.order == (0, 1, 2, 3) and r.signs == (1, 1, 1, 1))
    assert not as_printed.stable and not as_printed_p.stable
    assert [r for r in printed if r.stable] == []
    stable = [r for r in derived if r.stable]
    for r in stable:
        poles = np.array(r.poles)
        # distance from every design pole to the nearest pole this reading gives
        gap = max(min(abs(p - q) for q in poles) for p in design)
        assert gap > 1.0
    print(
        f"\nprinted Kopt {S0_PRINTED_KOPT}: stable readings on the printed model {sum(r.stable for r in printed)}, "
        f"on the re-derived model {len(stable)}: "
        + "; ".join(f"order {r.order} signs {r.signs} poles {np.round(r.poles, 2).tolist()}" for r in stable)
    )
    K = pole_placement_gain(PARAMS, pp).ravel()
    print(f"Ackermann K on the re-derived model: {np.round(K, 3).tolist()}")
    assert not np.allclose(np.abs(K), np.sort(np.abs(S0_PRINTED_KOPT)), rtol=0.1)


def test_backstepping_gives_the_lyapunov_error_dynamics() -> None:
    """With the exact model, e1_dot = -k1 e1 - c1 z1 + e2 and e2_dot = -k2 e2 - e1 (S0 (9), (14))."""
    gains = BacksteppingGains(
        k1=20.0, k2=5.0, c1=0.2, position_kp=0.0, velocity_kp=0.0, max_pitch_ref_rad=0.5, z1_limit=10.0
    )
    theta_ref = math.radians(5.0)
    x = np.array([math.radians(15.0), 0.3, 0.0, 0.0])
    z1 = 0.0
    dt = 1e-4
    v_prev = math.inf
    v_first = None
    for _ in range(3000):
        new_z1, torque = backstepping_step(z1, x[0], x[1], theta_ref, dt, gains, PARAMS)
        e1 = theta_ref - x[0]
        e2 = gains.k1 * e1 + gains.c1 * z1 - x[1]
        xd = segway_derivative(x, float(torque), PARAMS)
        e1_dot = -xd[0]
        e2_dot = gains.k1 * e1_dot + gains.c1 * e1 - xd[1]
        assert e1_dot == pytest.approx(-gains.k1 * e1 - gains.c1 * z1 + e2, abs=1e-9)
        assert e2_dot == pytest.approx(-gains.k2 * e2 - e1, abs=1e-7)
        v2 = 0.5 * gains.c1 * z1**2 + 0.5 * e1**2 + 0.5 * e2**2
        assert v2 <= v_prev + 1e-12  # S0 (15): V2 never grows
        v_prev = v2
        v_first = v2 if v_first is None else v_first
        x = x + dt * xd
        z1 = float(new_z1)
    assert v_first is not None and v_prev < 0.1 * v_first  # 0.3 s: the e2 mode (k2 = 5) has decayed


def test_pitch_dynamics_is_affine_in_the_torque() -> None:
    f, g1 = pitch_dynamics_affine(0.2, -0.5, PARAMS)
    for c in (-100.0, 0.0, 37.0):
        assert segway_derivative([0.2, -0.5, 0.0, 0.0], c, PARAMS)[1] == pytest.approx(float(f + g1 * c), rel=1e-12)
    assert float(g1) < 0  # a forward torque pitches the body back


def test_turning_by_the_torque_difference() -> None:
    tp = TurnParams.build(PARAMS, max_wheel_torque_nm=150.0)
    left, right, diff = wheel_torques(40.0, 1.0, 0.0, tp)  # full right, not turning yet
    assert float(left) > float(right) and float(diff) < 0
    assert float(left + right) == pytest.approx(40.0)
    left, right, diff = wheel_torques(40.0, 0.0, 0.5, tp)  # turning left unasked: brake the turn
    assert float(diff) < 0
    left, right, _ = wheel_torques(290.0, -1.0, 0.0, tp)  # the balance needs nearly all torque
    assert max(abs(float(left)), abs(float(right))) <= 150.0 and float(left + right) == pytest.approx(290.0)

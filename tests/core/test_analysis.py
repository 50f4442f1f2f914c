"""Analysis: the thesis' CoM, J and v_min, the benchmark's weave and capsize speeds, eigenvalues vs speed."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.analysis import (
    AnalysisError,
    MassPoint,
    centre_of_mass,
    config_centre_of_mass,
    config_min_stable_speed,
    critical_speeds,
    eigenvalues_vs_speed,
    front_wheel_inertia,
    hurwitz_determinant,
    min_stable_speed,
    parse_speed_range,
    stability_model,
)
from core.config import load_config
from core.models.leansteer import LeanSteerParams, trail_speed

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
SCOOTER = LeanSteerParams.from_config(load_config(CONFIGS / "escooter.yaml"))


def test_thesis_centre_of_mass_from_the_parts() -> None:
    """S1 eq. (13) over configs/escooter.yaml com_parts: (0.4401, 0.2352), the thesis' 4 decimals (5e-5)."""
    com = config_centre_of_mass(load_config(CONFIGS / "escooter.yaml"))
    assert com.mass_kg == pytest.approx(17.8, abs=1e-12)
    assert com.a_m == pytest.approx(0.4401, abs=5e-5)
    assert com.h_m == pytest.approx(0.2352, abs=5e-5)


def test_thesis_alteration_with_10_kg_at_044_045() -> None:
    """S1 sec. 2.2.1: 10 kg suspended at (0.44, 0.45) moves the CoM to (0.44, 0.31) (2 decimals: 5e-3)."""
    com = config_centre_of_mass(load_config(CONFIGS / "escooter.yaml"), [MassPoint(10.0, 0.44, 0.45)])
    assert com.mass_kg == pytest.approx(27.8, abs=1e-12)
    assert com.a_m == pytest.approx(0.44, abs=5e-3)
    assert com.h_m == pytest.approx(0.31, abs=5e-3)


def test_benchmark_bicycle_centre_of_mass_is_meijaards_total() -> None:
    """Meijaard et al. 2007 (A1)-(A3): m_T = 94 kg, x_T = 0.3421 m, z_T = −0.8612 m (height 0.8612)."""
    com = config_centre_of_mass(load_config(CONFIGS / "benchmark-bicycle.yaml"))
    assert com.mass_kg == pytest.approx(94.0, abs=1e-12)
    assert com.a_m == pytest.approx((0.3 * 85 + 0.9 * 4 + 1.02 * 3) / 94, rel=1e-12)
    assert com.h_m == pytest.approx((0.3 * 2 + 0.9 * 85 + 0.7 * 4 + 0.35 * 3) / 94, rel=1e-12)


def test_centre_of_mass_errors() -> None:
    with pytest.raises(AnalysisError, match="com_parts"):
        config_centre_of_mass(load_config(CONFIGS / "bicycle-red.yaml"))
    with pytest.raises(AnalysisError, match="segway"):
        config_centre_of_mass(load_config(CONFIGS / "segway.yaml"))
    with pytest.raises(AnalysisError, match="positive"):
        centre_of_mass([MassPoint(-1.0, 0.0, 0.0)])


@settings(max_examples=50, deadline=None)
@given(
    st.lists(
        st.tuples(st.floats(0.1, 50), st.floats(-2, 2), st.floats(0, 2)), min_size=1, max_size=8
    ),
    st.floats(-3, 3),
)
def test_centre_of_mass_moves_with_the_parts(parts: list[tuple[float, float, float]], shift: float) -> None:
    """Law: shifting every part by d shifts the CoM by d, and the CoM lies within the parts' span."""
    com = centre_of_mass([MassPoint(*p) for p in parts])
    moved = centre_of_mass([MassPoint(m, x + shift, z) for m, x, z in parts])
    assert moved.a_m == pytest.approx(com.a_m + shift, abs=1e-9)
    assert min(p[1] for p in parts) - 1e-12 <= com.a_m <= max(p[1] for p in parts) + 1e-12
    assert com.mass_kg == pytest.approx(sum(p[0] for p in parts))


def test_thesis_front_wheel_inertia() -> None:
    """S1 eq. (14): J = ½ m r² = 0.0178 kg m² with m_fw 3.06 kg and the config's wheel radius (5e-5)."""
    r = load_config(CONFIGS / "escooter.yaml").vehicle.r_wheel_m  # type: ignore[union-attr]
    assert front_wheel_inertia(3.06, r) == pytest.approx(0.0178, abs=5e-5)


@pytest.mark.parametrize(("config", "expected"), [("escooter.yaml", 1.70), ("bicycle-red.yaml", 1.89)])
def test_thesis_minimum_stable_speed_at_k2_3(config: str, expected: float) -> None:
    """S1 eq. (12): v_min = sqrt(b g / k2) at k2 = 3: 1.70 m/s (b 0.88) and 1.89 m/s (b 1.095), to 5e-3."""
    assert config_min_stable_speed(load_config(CONFIGS / config), 3.0) == pytest.approx(expected, abs=5e-3)


def test_minimum_stable_speed_refuses_a_segway_and_bad_gains() -> None:
    with pytest.raises(AnalysisError, match="lean-steer"):
        config_min_stable_speed(load_config(CONFIGS / "segway.yaml"), 3.0)
    with pytest.raises(AnalysisError, match="positive"):
        min_stable_speed(0.88, 0.0)


@settings(max_examples=80, deadline=None)
@given(k2=st.floats(0.2, 20.0), v=st.floats(0.05, 15.0))
def test_eq_12_is_the_stability_condition_of_eq_11(k2: float, v: float) -> None:
    """Law: J φ̈ + (D v k2 / b) φ̇ + (m v² h k2 / b − m g h) φ = 0 (S1 eq. (11)) is stable iff v > v_min."""
    p = SCOOTER
    m, h, b, g = p.m_kg, p.h_m, p.b_m, p.g_m_s2
    J, D = m * h**2, m * p.lr_m * h
    v_min = min_stable_speed(b, k2, g)
    if abs(v - v_min) < 1e-6:
        return
    roots = np.roots([J, D * v * k2 / b, m * v**2 * h * k2 / b - m * g * h])
    assert (roots.real.max() < 0) == (v > v_min)


def test_benchmark_weave_and_capsize_speeds() -> None:
    """Meijaard et al. 2007: weave 4.292382536341 m/s, capsize 6.024262015388 m/s, to 1e-8 (issue)."""
    model = stability_model(load_config(CONFIGS / "benchmark-bicycle.yaml"))
    cs = critical_speeds(model, 0.0, 10.0)
    assert cs.weave_speed_m_s == pytest.approx(4.292382536341, abs=1e-8)
    assert cs.capsize_speed_m_s == pytest.approx(6.024262015388, abs=1e-8)
    # REFERENCE.md gives two more digits: the roots are good to 1e-12.
    assert cs.weave_speed_m_s == pytest.approx(4.29238253634111, abs=1e-12)
    assert cs.capsize_speed_m_s == pytest.approx(6.02426201538837, abs=1e-12)
    assert critical_speeds(model, 0.0, 4.0) == type(cs)(None, None)  # none below 4 m/s


def test_benchmark_eigenvalues_against_speed_are_sorted_and_match_table_2_at_5_m_s() -> None:
    rows = eigenvalues_vs_speed(stability_model(load_config(CONFIGS / "benchmark-bicycle.yaml")), [5.0])
    v, ev = rows[0]
    assert v == 5.0
    expected = [-0.32286642900409, complex(-0.77534188219585, 4.46486771378823),
                complex(-0.77534188219585, -4.46486771378823), -14.07838969279822]
    np.testing.assert_allclose(ev, expected, atol=1e-10)


def test_lean_steer_closed_loop_critical_speeds() -> None:
    """The e-scooter's PD loop: the real crossing is the trail speed sqrt(g lr c/h); above the complex
    crossing every eigenvalue has a negative real part, just below it a pair has a positive one.
    """
    config = load_config(CONFIGS / "escooter.yaml")
    model = stability_model(config)
    cs = critical_speeds(model, 0.0, 10.0)
    assert cs.capsize_speed_m_s == pytest.approx(trail_speed(LeanSteerParams.from_config(config)), abs=1e-10)
    assert cs.weave_speed_m_s is not None
    assert model.eigenvalues(cs.weave_speed_m_s + 0.01).real.max() < 0
    assert model.eigenvalues(cs.weave_speed_m_s - 0.01).real.max() > 0
    open_loop = stability_model(config, open_loop=True)
    np.testing.assert_allclose(  # open loop: ±sqrt(g/h) and 0 whatever the speed
        np.sort(open_loop.eigenvalues(3.0).real), [-math.sqrt(9.81 / 0.23), 0.0, math.sqrt(9.81 / 0.23)], atol=1e-9
    )


def test_segway_has_no_speed_dependent_stability() -> None:
    with pytest.raises(AnalysisError, match="segway"):
        stability_model(load_config(CONFIGS / "segway.yaml"))


def test_hurwitz_determinant_of_a_known_polynomial() -> None:
    """(s + 1)(s² + 4): Δ2 = a1 a2 − a0 a3 = 1·4 − 1·4 = 0 (roots on the imaginary axis)."""
    coeffs = np.polymul([1, 1], [1, 0, 4])
    assert hurwitz_determinant(coeffs, 2) == pytest.approx(0.0, abs=1e-12)
    assert hurwitz_determinant(np.polymul([1, 1], [1, 1, 4]), 2) > 0


@pytest.mark.parametrize(
    ("text", "speeds"),
    [
        ("0:10:1", [float(v) for v in range(11)]),
        ("0:1:0.1", [round(0.1 * i, 12) for i in range(11)]),
        ("0:0.95:0.1", [round(0.1 * i, 12) for i in range(10)]),
        ("2.5", [2.5]),
        ("3:3:1", [3.0]),
    ],
)
def test_speed_ranges_include_stop_when_it_falls_on_a_step(text: str, speeds: list[float]) -> None:
    assert parse_speed_range(text) == speeds


@pytest.mark.parametrize(
    ("text", "message"),
    [("a:b:c", "expected START:STOP:STEP"), ("0:10:-1", "STEP must be positive"), ("0:10:0", "positive"),
     ("5:1:1", "below START"), ("0:1", "expected"), ("0:1e9:1e-3", "too many"), ("nan:1:1", "finite")],
)
def test_speed_range_errors(text: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        parse_speed_range(text)

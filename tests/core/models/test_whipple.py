"""The Whipple-Carvallo benchmark built from configs/benchmark-bicycle.yaml against Meijaard et al. 2007."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.config import load_config
from core.models.whipple import (
    WhippleParams,
    whipple_characteristic_polynomial,
    whipple_eigenvalues,
    whipple_input_matrix,
    whipple_matrices,
    whipple_state_matrix,
)

CONFIG = Path(__file__).resolve().parents[3] / "configs" / "benchmark-bicycle.yaml"

# REFERENCE.md section 3 (Meijaard et al. 2007, eq. (6.1)-(6.4)).
M_REF = [[80.81722, 2.31941332208709], [2.31941332208709, 0.29784188199686]]
C1_REF = [[0.0, 33.86641391492494], [-0.85035641456978, 1.68540397397560]]
K0_REF = [[-80.95, -2.59951685249872], [-2.59951685249872, -0.80329488458618]]
K2_REF = [[0.0, 76.59734589573222], [0.0, 2.65431523794604]]

# Meijaard et al. 2007, table 2: weave pair (re, im), capsize, castering at 1..10 m/s
# (v = 1, 3, 5, 7 as in REFERENCE.md section 3).
WEAVE = {
    1: (3.52696170990070, 0.80774027519930), 2: (2.68234517512745, 1.68066296590675),
    3: (1.70675605663975, 2.31582447384325), 4: (0.41325331521125, 3.07910818603206),
    5: (-0.77534188219585, 4.46486771378823), 6: (-1.52644486584142, 5.87673060598709),
    7: (-2.13875644258362, 7.19525913329805), 8: (-2.69348683581097, 8.46037971396931),
    9: (-3.21675402252485, 9.69377351531791), 10: (-3.72016840437287, 10.90681139476287),
}
REAL = {
    1: (-3.13423125066578, -7.11008014637442), 2: (-3.07158645641514, -8.67387984831735),
    3: (-2.63366137253667, -10.35101467245920), 4: (-1.42944427361326, -12.15861426576447),
    5: (-0.32286642900409, -14.07838969279822), 6: (-0.00406690076970, -16.08537123098026),
    7: (0.10268170574766, -18.15788466125262), 8: (0.14327879765713, -20.27940894394569),
    9: (0.15790184030917, -22.43788559040858), 10: (0.16105338653172, -24.62459635017404),
}
AT_REST = (5.53094371765393, 3.13164324790656)  # v = 0: ±5.53, ±3.13 (two inverted pendulums)

EIG_TOL = 1e-10  # the table prints 14 decimals; 1e-10 is ten times better than the 1e-9


@pytest.fixture(scope="module")
def params() -> WhippleParams:
    config = load_config(CONFIG)
    return WhippleParams.from_vehicle(config.vehicle)  # type: ignore[arg-type]


def test_matrices_built_from_the_25_parameters_match_the_paper(params: WhippleParams) -> None:
    M, C1, K0, K2 = whipple_matrices(params)
    # Tolerance 1e-12: the paper prints 14 decimals.
    np.testing.assert_allclose(M, M_REF, atol=1e-12, rtol=0)
    np.testing.assert_allclose(C1, C1_REF, atol=1e-12, rtol=0)
    np.testing.assert_allclose(K0, K0_REF, atol=1e-12, rtol=0)
    np.testing.assert_allclose(K2, K2_REF, atol=1e-12, rtol=0)


def test_the_config_vehicle_itself_is_accepted(params: WhippleParams) -> None:
    config = load_config(CONFIG)
    assert WhippleParams.from_config(config) == params
    with pytest.raises(ValueError, match="not a benchmark"):
        WhippleParams.from_config(load_config(CONFIG.parent / "segway.yaml"))
    a = whipple_matrices(config.vehicle)  # type: ignore[arg-type]
    b = whipple_matrices(params)
    assert a.g == 9.81
    np.testing.assert_array_equal(a.M, b.M)


@pytest.mark.parametrize("v", sorted(WEAVE))
def test_eigenvalues_match_table_2(params: WhippleParams, v: int) -> None:
    ev = whipple_eigenvalues(float(v), params)
    complex_pair = sorted((z for z in ev if abs(z.imag) > 1e-9), key=lambda z: z.imag)
    real = sorted(z.real for z in ev if abs(z.imag) <= 1e-9)
    assert len(complex_pair) == 2 and len(real) == 2
    re, im = WEAVE[v]
    assert complex_pair[1].real == pytest.approx(re, abs=EIG_TOL)
    assert complex_pair[1].imag == pytest.approx(im, abs=EIG_TOL)
    assert complex_pair[0] == pytest.approx(complex(re, -im), abs=EIG_TOL)
    capsize, castering = REAL[v]
    assert real[1] == pytest.approx(capsize, abs=EIG_TOL)
    assert real[0] == pytest.approx(castering, abs=EIG_TOL)


def test_at_rest_the_bicycle_falls_like_two_inverted_pendulums(params: WhippleParams) -> None:
    ev = np.sort(whipple_eigenvalues(0.0, params).real)
    expected = [-AT_REST[0], -AT_REST[1], AT_REST[1], AT_REST[0]]
    np.testing.assert_allclose(ev, expected, atol=EIG_TOL, rtol=0)


def test_weave_eigenvalues_sit_on_the_imaginary_axis_at_the_weave_speed(params: WhippleParams) -> None:
    ev = whipple_eigenvalues(4.29238253634111, params)
    weave = max(ev, key=lambda z: z.imag)
    # Meijaard table 2(a): the weave frequency at the weave speed is 3.43503384866144 rad/s.
    assert weave.real == pytest.approx(0.0, abs=1e-10)
    assert weave.imag == pytest.approx(3.43503384866144, abs=1e-9)


def test_input_matrix_is_the_inverse_mass_matrix(params: WhippleParams) -> None:
    B = whipple_input_matrix(params)
    M = whipple_matrices(params).M
    np.testing.assert_allclose(M @ B[2:], np.eye(2), atol=1e-12)
    np.testing.assert_array_equal(B[:2], np.zeros((2, 2)))


@settings(max_examples=40, deadline=None)
@given(v=st.floats(min_value=-15.0, max_value=15.0, allow_nan=False))
def test_eigenvalues_are_the_roots_of_the_characteristic_polynomial(params: WhippleParams, v: float) -> None:
    """Law: det(M s² + v C1 s + g K0 + v² K2) = 0 at every eigenvalue of A(v), for any speed."""
    m = whipple_matrices(params)
    coeffs = whipple_characteristic_polynomial(m, v)
    for s in np.linalg.eigvals(whipple_state_matrix(v, m)):
        value = abs(np.polyval(coeffs, s))
        scale = sum(abs(c) * abs(s) ** (4 - i) for i, c in enumerate(coeffs))
        assert value <= 1e-9 * scale


@settings(max_examples=30, deadline=None)
@given(v=st.floats(min_value=0.1, max_value=12.0, allow_nan=False))
def test_eigenvalues_do_not_depend_on_the_direction_of_travel(params: WhippleParams, v: float) -> None:
    """Law: the spectrum at −v is the spectrum at v reflected through the imaginary axis.

    C1 enters with v and K2 with v², so det(M s² − v C1 s + K) = det(M (−s)² + v C1 (−s) + K).
    """
    fwd = np.sort_complex(whipple_eigenvalues(v, params))
    back = np.sort_complex(-whipple_eigenvalues(-v, params))
    np.testing.assert_allclose(fwd, back, atol=1e-8)

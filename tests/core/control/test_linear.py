"""core.control.linear gives python-control's lqr and acker on the vehicles' own systems."""

from __future__ import annotations

from pathlib import Path

import control as ct
import numpy as np
import pytest

from core.config import LeanSteerVehicle, PathLQR, SegwayVehicle, load_config
from core.control.balance import PdGains
from core.control.linear import acker, lqr
from core.control.path import tracking_model
from core.control.segway import configured_poles
from core.models.leansteer import LeanSteerParams
from core.models.segway import SegwayParams, segway_linearization

REPO = Path(__file__).resolve().parents[3]


def _escooter() -> tuple[LeanSteerParams, PdGains]:
    config = load_config(REPO / "configs" / "escooter.yaml")
    assert isinstance(config.vehicle, LeanSteerVehicle) and config.control.balance is not None
    return LeanSteerParams.from_vehicle(config.vehicle), PdGains.from_config(config.control.balance)


@pytest.mark.parametrize("speed_m_s", [0.5, 1.8, 4.0, 8.0, 15.0])
@pytest.mark.parametrize(
    "weights", [PathLQR(q_lateral=1.0, q_heading=1.0, r=1.0), PathLQR(q_lateral=5.0, q_heading=0.5, r=0.2)]
)
def test_lqr_is_python_controls_on_the_tracking_model(speed_m_s: float, weights: PathLQR) -> None:
    params, inner = _escooter()
    A, B = tracking_model(speed_m_s, params, inner)
    Q = np.diag([weights.q_lateral, weights.q_heading, 0.0, 0.0, 0.0])
    R = np.array([[weights.r]])
    K, X, E = lqr(A, B, Q, R)
    K_ct, X_ct, E_ct = ct.lqr(A, B, Q, R)
    np.testing.assert_allclose(K, K_ct, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(X, X_ct, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(np.sort_complex(E), np.sort_complex(E_ct), rtol=1e-9, atol=1e-12)
    assert np.all(E.real < 0)  # the closed loop is stable


def test_lqr_refuses_shapes_that_do_not_fit_and_unsymmetric_weights() -> None:
    A, B = np.eye(2), np.ones((2, 1))
    with pytest.raises(ValueError, match="Q is"):
        lqr(A, B, np.eye(3), np.eye(1))
    with pytest.raises(ValueError, match="R is not symmetric"):
        lqr(A, np.ones((2, 2)), np.eye(2), np.array([[1.0, 1.0], [0.0, 1.0]]))


def test_acker_is_python_controls_on_the_segway() -> None:
    config = load_config(REPO / "configs" / "segway.yaml")
    assert isinstance(config.vehicle, SegwayVehicle) and config.control.pole_placement is not None
    A, B = segway_linearization(SegwayParams.from_vehicle(config.vehicle))
    poles = configured_poles(config.control.pole_placement)
    K = acker(A, B, poles)
    np.testing.assert_allclose(K, np.asarray(ct.acker(A, B, poles)).ravel(), rtol=1e-9, atol=1e-9)
    placed = np.linalg.eigvals(A - B @ K[None, :])
    np.testing.assert_allclose(np.sort_complex(placed), np.sort_complex(poles), rtol=1e-6)


@pytest.mark.parametrize("seed", range(5))
def test_acker_is_python_controls_on_random_systems(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = 2 + seed % 3
    A, B = rng.normal(size=(n, n)), rng.normal(size=(n, 1))
    poles = list(-1.0 - rng.uniform(0.0, 3.0, size=n))
    np.testing.assert_allclose(acker(A, B, poles), np.asarray(ct.acker(A, B, poles)).ravel(), rtol=1e-7, atol=1e-9)


def test_acker_refuses_an_uncontrollable_system() -> None:
    with pytest.raises(ValueError, match="not reachable"):
        acker(np.diag([1.0, 2.0]), np.array([[1.0], [0.0]]), [-1.0, -2.0])

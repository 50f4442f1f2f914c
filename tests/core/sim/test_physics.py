"""The compiled physics step (core.sim.physics) against the same code run by the Python interpreter."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from core.config import load_config
from core.models import leansteer as ls
from core.models import segway as sg
from core.models.leansteer import LeanSteerParams
from core.models.segway import SegwayParams
from core.sim import physics

CONFIGS = Path(__file__).resolve().parents[3] / "configs"
N = 400


def _python(monkeypatch: pytest.MonkeyPatch) -> None:
    """Make the kernels' Python source call the model's Python functions (the compiled ones are
    already compiled: numba froze its callees then)."""
    monkeypatch.setattr(physics, "_steer", ls.leansteer_steer_terms)
    monkeypatch.setattr(physics, "_roll", ls.leansteer_roll_acceleration)
    monkeypatch.setattr(physics, "_planar", ls.leansteer_planar_rates)
    monkeypatch.setattr(physics, "_segway_terms", sg.segway_terms)
    monkeypatch.setattr(physics, "_segway_accelerations", physics._segway_accelerations.py_func)
    monkeypatch.setattr(physics, "_segway_rhs", physics._segway_rhs.py_func)


@pytest.mark.parametrize("config_name", ["escooter", "bicycle-red"])
def test_leansteer_step_is_bit_identical_to_python(config_name: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """Random states and inputs (zero and non-zero acceleration and side force, jammed or not):
    the compiled RK4 step gives exactly the floats the interpreter computes from the same source."""
    params = LeanSteerParams.from_config(load_config(CONFIGS / f"{config_name}.yaml"))
    constants = physics.leansteer_constants(params)
    rng = np.random.default_rng(5)
    cases = []
    for k in range(N):
        x = [float(v) for v in rng.uniform(-1, 1, 8) * (50, 50, 3, 1, 3, 0.6, 8, 3)]
        accel = 0.0 if k % 3 == 0 else float(rng.normal())
        side = 0.0 if k % 2 == 0 else float(rng.normal() * 50)
        cases.append((*x, float(rng.normal()), k % 5 == 0, accel, side, 50.0, 1e-3, constants))
    compiled = [physics.leansteer_rk4(*c) for c in cases]
    _python(monkeypatch)
    interpreted = [physics.leansteer_rk4.py_func(*c) for c in cases]
    assert compiled == interpreted
    assert len({c[3] for c in compiled}) == N  # the states moved, each differently


def test_segway_step_is_bit_identical_to_python(monkeypatch: pytest.MonkeyPatch) -> None:
    params = SegwayParams.from_config(load_config(CONFIGS / "segway.yaml"))
    constants = physics.segway_constants(params)
    m_x = 2.0 * params.M_W + params.M_B + 2.0 * params.I_W / params.R**2
    rng = np.random.default_rng(6)
    cases = []
    for k in range(N):
        x = [float(v) for v in rng.uniform(-1, 1, 8) * (0.8, 3, 10, 3, 3, 2, 10, 10)]
        c, yaw_acc, f = (float(v) for v in rng.normal(size=3) * (20, 5, 30))
        cases.append((*x, c, yaw_acc, f, k % 4 == 0, 1e-3, constants, m_x))
    compiled = [physics.segway_rk4(*c) for c in cases]
    accelerations = [physics.segway_accelerations(c[0], c[1], c[8], c[10], c[11], constants, m_x) for c in cases]
    _python(monkeypatch)
    assert compiled == [physics.segway_rk4.py_func(*c) for c in cases]
    assert accelerations == [
        physics.segway_accelerations.py_func(c[0], c[1], c[8], c[10], c[11], constants, m_x) for c in cases
    ]
    assert accelerations[1] == sg.segway_terms(cases[1][0], cases[1][1], cases[1][8], cases[1][10], params)


def test_constants_carry_the_model_parameters() -> None:
    params = LeanSteerParams.from_config(load_config(CONFIGS / "escooter.yaml"))
    named = physics.LeanSteerConstants(*physics.leansteer_constants(params))
    assert named._k == params._k and named.h_m == params.h_m and named._trail_coeff == params._trail_coeff
    assert named._asdict()["_sin_lambda"] == params._sin_lambda

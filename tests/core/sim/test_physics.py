"""The compiled physics step (core.sim.physics) against the same code run by the Python interpreter."""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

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


@pytest.mark.parametrize("config_name", ["escooter", "bicycle-red"])
def test_leansteer_step_is_bit_identical_to_python(config_name: str) -> None:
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
    with physics.interpreted() as python:
        interpreted = [python["leansteer_rk4"](*c) for c in cases]
        assert physics._steer is ls.leansteer_steer_terms  # really the interpreter's model
    assert physics._steer is not ls.leansteer_steer_terms
    assert compiled == interpreted
    assert len({c[3] for c in compiled}) == N  # the states moved, each differently


def test_segway_step_is_bit_identical_to_python() -> None:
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
    with physics.interpreted() as python:
        assert compiled == [python["segway_rk4"](*c) for c in cases]
        assert accelerations == [
            python["segway_accelerations"](c[0], c[1], c[8], c[10], c[11], constants, m_x) for c in cases
        ]
    assert accelerations[1] == sg.segway_terms(cases[1][0], cases[1][1], cases[1][8], cases[1][10], params)


def test_constants_carry_the_model_parameters() -> None:
    params = LeanSteerParams.from_config(load_config(CONFIGS / "escooter.yaml"))
    named = physics.LeanSteerConstants(*physics.leansteer_constants(params))
    assert named._k == params._k and named.h_m == params.h_m and named._trail_coeff == params._trail_coeff
    assert named._asdict()["_sin_lambda"] == params._sin_lambda


def test_the_disk_cache_is_keyed_on_the_model_sources() -> None:
    """numba alone re-compiles a cached kernel only when the kernel's own file changes; the key
    also carries a hash of the model files, so an edit of the model is never run from a stale cache."""
    params = LeanSteerParams.from_config(load_config(CONFIGS / "escooter.yaml"))
    physics.leansteer_rk4(*([0.0] * 8), 0.0, False, 0.0, 0.0, 50.0, 1e-3, physics.leansteer_constants(params))
    kernel: Any = physics.leansteer_rk4
    sig = kernel.signatures[0]
    key = kernel._cache._index_key(sig, kernel.targetctx.codegen())
    assert key[-1] == physics.MODEL_STAMP
    digest = hashlib.sha256()
    for module in (ls, sg, physics):
        digest.update(Path(str(module.__file__)).read_bytes())
    assert digest.hexdigest() == physics.MODEL_STAMP

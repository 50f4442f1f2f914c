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
from core.sim import Scenario, physics
from core.sim.world import LeanSteerPlant, SegwayPlant, Snapshot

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


@pytest.mark.parametrize("config_name", ["escooter", "bicycle-red"])
def test_leansteer_advance_is_bit_identical_to_python(config_name: str) -> None:
    """Many steps in one compiled call (drive laws, the fallen slide, end stop, support, the
    ring rows) give exactly what the interpreter computes from the same source; random states,
    commands and support flags, with and without the scenario's release and catch speeds."""
    config = load_config(CONFIGS / f"{config_name}.yaml")
    plants = [
        LeanSteerPlant(config, Scenario(release_speed_m_s=2.0, catch_below_speed_m_s=1.0)),
        LeanSteerPlant(config, Scenario()),  # None: NaN in the actuators, no comparison holds
    ]
    assert np.isnan(plants[1].actuators[-2:]).all()
    rng = np.random.default_rng(7)
    cases = []
    for k in range(N):
        plant = plants[k % 2]
        x = [float(v) for v in rng.uniform(-1, 1, 8) * (50, 50, 3, 1.3, 3, 0.7, 8, 3)]
        n0 = int(rng.integers(0, 1000))
        flags = [bool(b) for b in rng.integers(0, 2, 5)]  # release_due, held, caught, released_once, fallen
        cases.append((
            *x, n0, n0 + int(rng.integers(1, 16)), 1e-3, float(rng.normal() * 3), k % 7 == 0, k % 5,
            float(rng.normal() * (300.0 if k % 5 == physics.DRIVE_RPM else 10.0)),
            0.0 if k % 2 == 0 else float(rng.normal() * 50), *flags, float(rng.normal() * 0.1),
            np.zeros((7, 8)), np.zeros((7, 4)), physics.leansteer_advance_constants(plant.constants, plant.actuators),
        ))

    def run(kernel: Any) -> list[tuple[Any, ...]]:
        out = []
        for c in cases:
            states, inputs = c[22].copy(), c[23].copy()
            out.append((kernel(*c[:22], states, inputs, *c[24:]), states.tolist(), inputs.tolist()))
        return out

    compiled = run(physics.leansteer_advance)
    with physics.interpreted() as python:
        interpreted = run(python["leansteer_advance"])
    assert compiled == interpreted
    results = [r[0] for r in compiled]
    assert {r[11] for r in results} == {True, False}  # some fell, some did not
    assert len({(c[17], r[8]) for c, r in zip(cases, results, strict=True)}) == 4  # held: kept, let go, caught
    assert len({r[13] for r in results}) > N // 2  # motor currents from every law


def test_segway_advance_is_bit_identical_to_python() -> None:
    params = SegwayParams.from_config(load_config(CONFIGS / "segway.yaml"))
    constants = physics.segway_constants(params)
    m_x = 2.0 * params.M_W + params.M_B + 2.0 * params.I_W / params.R**2
    rng = np.random.default_rng(8)
    cases = []
    for _ in range(N):
        x = [float(v) for v in rng.uniform(-1, 1, 8) * (0.9, 3, 10, 3, 3, 2, 10, 10)]
        n0 = int(rng.integers(0, 1000))
        left, right, f, yaw_acc = (float(v) for v in rng.normal(size=4) * (10, 10, 30, 5))
        flags = [bool(b) for b in rng.integers(0, 2, 3)]  # release_due, held, fallen
        cases.append((*x, n0, n0 + int(rng.integers(1, 12)), 1e-3, left, right, f, yaw_acc, *flags,
                      float(rng.normal() * 0.1), np.zeros((5, 8)), np.zeros((5, 3)),
                      physics.segway_advance_constants(constants, m_x)))

    def run(kernel: Any) -> list[tuple[Any, ...]]:
        out = []
        for c in cases:
            states, inputs = c[19].copy(), c[20].copy()
            out.append((kernel(*c[:19], states, inputs, *c[21:]), states.tolist(), inputs.tolist()))
        return out

    compiled = run(physics.segway_advance)
    with physics.interpreted() as python:
        assert compiled == run(python["segway_advance"])
    assert {r[0][9] for r in compiled} == {True, False}


def test_imu_measure_is_bit_identical_to_python() -> None:
    """The IMU's noise, bias walk, int16 quantization (halves to even, the register's clip) and
    calibration, compiled, give the interpreter's floats; a truth that is not finite gives NaN."""
    rng = np.random.default_rng(9)
    lsb_g, lsb_a = 17.5e-3 * np.pi / 180.0, 0.122e-3 * 9.80665
    c = np.array([lsb_g, lsb_a, 0.01, 0.04, 0.05, -0.03, 0.02, 0.001, -0.002, 0.003, 0.01, 0.02, -0.01])
    z = rng.standard_normal((16, 9))
    cases = []
    for k in range(N):
        scale = (10.0, 10.0, 10.0, 40.0, 40.0, 40.0) if k % 4 else (600.0, 600.0, 600.0, 2000.0, 2000.0, 2000.0)
        truth = [float(v) for v in rng.normal(size=6) * scale]  # some past the registers' range
        if k % 50 == 1:
            truth[k % 6] = [np.inf, -np.inf, np.nan][k % 3]
        if k % 7 == 2:  # exactly half a count off the grid: ties go to even counts
            truth[0] = (round(truth[0] / lsb_g) + 0.5) * lsb_g
        cases.append((*truth, k % 16, float(rng.uniform(0, 1e-3))))

    def run(kernel: Any) -> list[tuple[list[float], list[float]]]:
        bias = np.array([0.01, -0.02, 0.005])
        out = []
        for case in cases:
            r = kernel(*case[:6], z, case[6], case[7], bias, c)
            out.append(([float(v) for v in r], bias.tolist()))
        return out

    compiled = run(physics.imu_measure)
    with physics.interpreted() as python:
        interpreted = run(python["imu_measure"])
    assert repr(compiled) == repr(interpreted)  # repr: NaN equal to NaN, -0.0 apart from 0.0
    assert any(np.isnan(r[0]).any() for r in compiled) and not np.isnan(compiled[0][0]).any()
    assert max(r[0][0] for r in compiled if not np.isnan(r[0][0])) == pytest.approx(32767 * lsb_g - 0.001)
    # the definition: round() to counts (halves to even), clipped to int16; the clip is decided
    # on the quotient first so that no count beyond int64 is ever formed
    values = [*(rng.normal(size=2000) * 40000.0 * lsb_g), 2.5 * lsb_g, 32766.5 * lsb_g, 32767.5 * lsb_g,
              -32768.5 * lsb_g, -32767.5 * lsb_g, 1e300, -1e300]
    for v in values:
        assert physics.quantize_int16(float(v), lsb_g) == max(-32768, min(32767, round(v / lsb_g))) * lsb_g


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


def _floats(results: list[Any]) -> str:
    """repr of nested results as Python floats (the interpreter's may be numpy floats, the same values)."""
    return repr([tuple(tuple(float(v) for v in part) for part in r) for r in results])


def _former_leansteer_imu_truth(
    x: list[float], inputs: list[float], still: bool, offset: tuple[float, float, float], plant: LeanSteerPlant
) -> tuple[Any, ...]:
    """The interpreted composition ``LeanSteerPlant.imu_truth`` was before it was compiled (the oracle)."""
    p = plant.params
    _, jam, f_drive, f_side = inputs
    v = x[6]
    accel = physics.leansteer_accel(f_drive, v, plant._named)
    rate = 0.0 if jam else x[7]
    steer = ls.leansteer_steer_terms(x[5], v, rate, accel, p)
    phi_ddot = 0.0 if still else ls.leansteer_roll_acceleration(x[3], steer, f_side, p)
    return ls.imu_kinematics(
        x[3], x[4], phi_ddot, steer[2], steer[3], steer[1], ls.rear_contact_acceleration(x[5], v, rate, accel, p),
        p.lr_m + offset[0], offset[1], offset[2], p.g_m_s2,
    )


def _fused_read_inputs(rng: np.random.Generator, cases: list[Any]) -> tuple[np.ndarray, ...]:
    """What the fused IMU reads take besides the case: the IMU's constants (the LSM9DS1's LSBs,
    noise, offsets, calibration), a block of normals, the first 64 cases as the world's ring
    (states, inputs), and two equal bias vectors, one walked by the fused read, one apart."""
    lsb_g, lsb_a = 17.5e-3 * np.pi / 180.0, 0.122e-3 * 9.80665
    c_imu = np.array([lsb_g, lsb_a, 0.01, 0.04, 0.05, -0.03, 0.02, 0.001, -0.002, 0.003, 0.01, 0.02, -0.01])
    z = rng.standard_normal((16, 9))
    states, inputs_ring = np.array([case[0] for case in cases[:64]]), np.array([case[1] for case in cases[:64]])
    return c_imu, z, states, inputs_ring, np.array([0.01, -0.02, 0.005]), np.array([0.01, -0.02, 0.005])


@pytest.mark.parametrize("config_name", ["escooter", "bicycle-red"])
def test_leansteer_imu_truth_is_bit_identical_to_python(config_name: str) -> None:
    """The compiled IMU truth gives exactly the floats of the interpreted model functions (which
    square as products: the interpreter's x ** 2 calls libm's pow, numba multiplies, and the two
    differ in the last bit on some of these cases, so a ``**`` back in the model fails this); and
    the fused read (truth, then the measurement) is ``imu_measure`` of that truth, the bias walked alike."""
    config = load_config(CONFIGS / f"{config_name}.yaml")
    plant = LeanSteerPlant(config, Scenario())
    c = physics.leansteer_advance_constants(plant.constants, plant.actuators)
    rng = np.random.default_rng(11)
    cases = []
    for k in range(4000):
        x = [float(v) for v in rng.uniform(-1, 1, 8) * (50, 50, 3, 1.3, 4, 0.7, 8, 3)]
        if k % 9 == 0:
            x[6] = 0.0  # at rest: the drive's zero force gives an acceleration of exactly 0.0
        inputs = [0.0, float(k % 5 == 0), 0.0 if k % 3 == 0 else float(rng.normal() * 100),
                  0.0 if k % 2 == 0 else float(rng.normal() * 50)]
        offset = (float(rng.normal() * 0.3), float(rng.normal() * 0.1), float(rng.uniform(0.1, 1.2)))
        cases.append((x, inputs, k % 11 == 0, offset))
    oracle = [_former_leansteer_imu_truth(x, i, still, off, plant) for x, i, still, off in cases]
    compiled = [physics.leansteer_imu_truth(x[3], x[4], x[5], x[6], x[7], i[1], i[2], i[3], still, *off, c)
                for x, i, still, off in cases]
    with physics.interpreted() as python:
        interpreted = [python["leansteer_imu_truth"](x[3], x[4], x[5], x[6], x[7], i[1], i[2], i[3], still, *off, c)
                       for x, i, still, off in cases]
    assert _floats(compiled) == _floats(interpreted) == _floats(oracle)
    assert any(x[4] * x[4] != x[4] ** 2 for x, _, _, _ in cases)  # the cases reach pow's last-bit differences
    # the plant's own method: the state and inputs of a snapshot, held or fallen as the plant is now
    x, i, _, off = cases[1]
    assert repr(plant.imu_truth(Snapshot(0, 0.0, x, i), off)) == repr(oracle[1])

    c_imu, z, states, inputs_ring, bias_fused, bias_apart = _fused_read_inputs(rng, cases)
    for row in range(64):
        _, _, still, off = cases[row]
        fused = physics.leansteer_imu_read(states, inputs_ring, row, still, *off, z, row % 16, 1e-4, bias_fused,
                                           c_imu, c)
        g, f = oracle[row]
        apart = physics.imu_measure(*g, *f, z, row % 16, 1e-4, bias_apart, c_imu)
        assert repr(fused) == repr(apart)
        assert bias_fused.tolist() == bias_apart.tolist()


def test_segway_imu_truth_is_bit_identical_to_python() -> None:
    config = load_config(CONFIGS / "segway.yaml")
    plant = SegwayPlant(config, Scenario())
    params = plant.params
    c = physics.segway_advance_constants(plant.constants, plant.m_x)
    rng = np.random.default_rng(12)
    cases = []
    for k in range(4000):
        x = [float(v) for v in rng.uniform(-1, 1, 8) * (0.9, 4, 10, 3, 3, 3, 10, 10)]
        left, right, f = (float(v) for v in rng.normal(size=3) * (10, 10, 30))
        cases.append((x, [left, right, f], k % 4 == 0, k % 7 == 0, float(rng.uniform(0.0, 0.8))))

    def former(x: list[float], i: list[float], held: bool, fallen: bool, height: float) -> tuple[Any, ...]:
        """``SegwayPlant.imu_truth`` as it was interpreted (the oracle)."""
        theta_ddot, x_ddot = physics.segway_accelerations(x[0], x[1], i[0] + i[1], i[2], held, plant.constants,
                                                          plant.m_x)
        if fallen:
            theta_ddot = 0.0
        psi_ddot = float(sg.yaw_acceleration(i[0], i[1], params))
        return sg.body_imu_kinematics(x[0], x[1], theta_ddot, x_ddot, x[3], x[5], psi_ddot, height, params.g)

    oracle = [former(*case) for case in cases]
    compiled = [physics.segway_imu_truth(x[0], x[1], x[3], x[5], *i, held, fallen, h, c)
                for x, i, held, fallen, h in cases]
    with physics.interpreted() as python:
        interpreted = [python["segway_imu_truth"](x[0], x[1], x[3], x[5], *i, held, fallen, h, c)
                       for x, i, held, fallen, h in cases]
    assert _floats(compiled) == _floats(interpreted) == _floats(oracle)
    assert any(x[1] * x[1] != x[1] ** 2 for x, _, _, _, _ in cases)  # (as for the lean-steer truth)
    plant.held, plant.fallen = cases[4][2], cases[4][3]
    assert repr(plant.imu_truth(Snapshot(0, 0.0, cases[4][0], cases[4][1]), cases[4][4])) == repr(oracle[4])

    c_imu, z, states, inputs_ring, bias_fused, bias_apart = _fused_read_inputs(rng, cases)
    for row in range(64):
        _, _, held, fallen, h = cases[row]
        fused = physics.segway_imu_read(states, inputs_ring, row, held, fallen, h, z, row % 16, 1e-4, bias_fused,
                                        c_imu, c)
        g, f = oracle[row]
        assert repr(fused) == repr(physics.imu_measure(*g, *f, z, row % 16, 1e-4, bias_apart, c_imu))
        assert bias_fused.tolist() == bias_apart.tolist()

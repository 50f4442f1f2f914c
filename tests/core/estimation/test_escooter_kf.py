"""The lean-steer EKF (Autobike states): on the simulator, GNSS origin, refusals, covariance law."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pymap3d
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.closedloop import run_closed_loop, with_overrides
from core.config import ScooterdeckConfig, load_config
from core.estimation import MeasurementError
from core.estimation.escooter_kf import (
    IDELTA,
    IPHI,
    IPHI_DOT,
    IPSI,
    IV,
    IX,
    IY,
    EscooterKfParams,
    EscooterMeasurements,
    escooter_kf_init,
    escooter_kf_step,
)


@pytest.fixture(scope="module")
def scooter(configs_dir: Path) -> ScooterdeckConfig:
    return load_config(configs_dir / "escooter.yaml")


@pytest.fixture(scope="module")
def params(scooter: ScooterdeckConfig) -> EscooterKfParams:
    return EscooterKfParams.from_config(scooter)


def test_geometry_comes_from_the_config(scooter: ScooterdeckConfig) -> None:
    changed = with_overrides(
        scooter,
        updates={"vehicle.imu_height_m": 0.5, "vehicle.imu_offset_x_m": 0.1, "vehicle.gps_offset_y_m": -0.2},
    )
    p = EscooterKfParams.from_config(changed)
    assert p.imu_offset_m == (0.1, 0.0, 0.5)
    assert p.gps_offset_m == (0.0, -0.2)
    assert p.r_wheel_m == scooter.vehicle.r_wheel_m  # type: ignore[union-attr]
    assert p.model.h_m == scooter.vehicle.h_m  # type: ignore[union-attr]


def test_estimates_the_simulated_scooter_on_the_circle(scooter: ScooterdeckConfig) -> None:
    """Closed loop on the simulator with its noise, gyro bias and GNSS at 10 Hz (12 s).

    Tolerances: roll 0.6 deg RMS (the roll the balancing loop acts on; a gyro bias of
    0.01 rad/s uncorrected would drift 7 deg in 12 s), position 0.1 m (GNSS RTK sigma 2 cm),
    speed 0.1 m/s (the wheel speed's erpm quantization and the unknown drive force).
    """
    cfg = with_overrides(scooter, controller="cascade")
    res = run_closed_loop(cfg, duration_s=12.0, initial_roll_deg=2.0, seed=3)
    tr = res.trace
    assert not res.metrics.fell
    t = np.asarray(tr.t_s)
    late = t > 2.0
    roll_err = (tr.array("roll_rad") - np.asarray(tr.estimate_angle_rad))[late]
    assert math.degrees(float(np.sqrt(np.mean(roll_err**2)))) < 0.6


def test_position_speed_and_yaw_on_the_simulator(scooter: ScooterdeckConfig) -> None:
    from core.control.pipeline import SensorFrame
    from core.control.pipelines import make_pipeline
    from core.messages import OperatorCommand
    from core.sim import Scenario, build_sim_drivers

    d = build_sim_drivers(scooter, seed=5, scenario=Scenario(initial_speed_m_s=3.0, initial_roll_deg=1.0))
    pipe = make_pipeline(scooter)
    for drv in d.all():
        drv.open()
        drv.activate()
    assert d.truth is not None and d.gnss is not None and d.steering is not None and d.drive is not None
    errs = []
    for k in range(801):
        t = k * 0.01
        frame = SensorFrame(
            t_s=t, imu=d.imu.read(t), gnss=d.gnss.read(t), steering=d.steering.read(t), drive=d.drive.read(t)
        )
        out = pipe.step(frame, OperatorCommand(t_s=t, speed_m_s=3.0, follow_trajectory=True), "run", 0.01)
        truth = d.truth.truth(t)
        e = out.estimate
        if t > 2.0:
            errs.append(
                (
                    e.x_m - truth.x_m,
                    e.y_m - truth.y_m,
                    math.remainder(e.yaw_rad - truth.yaw_rad, 2 * math.pi),
                    e.speed_m_s - truth.speed_m_s,
                    e.steer_rad - truth.steer_rad,
                )
            )
        assert out.steering is not None and out.drive is not None
        d.steering.write(out.steering)
        d.drive.write(out.drive)
    rms = np.sqrt(np.mean(np.square(errs), axis=0))
    assert rms[0] < 0.1 and rms[1] < 0.1  # m
    assert rms[2] < math.radians(2.0)  # yaw, initialised from the receiver's course
    assert rms[3] < 0.1  # m/s
    assert rms[4] < math.radians(0.5)  # encoder: 14 x 100 counts per turn, 0.26 deg steps


def test_gnss_origin_is_the_first_fix(params: EscooterKfParams) -> None:
    lat0, lon0 = 57.6896, 11.9745
    st_ = escooter_kf_init(params)
    st_ = escooter_kf_step(
        st_, EscooterMeasurements(gnss_lat_lon_deg=(lat0, lon0), gnss_h_acc_m=0.02), 0.0, 0.01, params
    )
    assert st_.origin_deg == (lat0, lon0)
    assert abs(st_.x[IX]) < 0.05 and abs(st_.x[IY]) < 0.05
    # a fix 10 m north and 5 m east of the origin, held: the estimate moves there
    lat1, lon1, _ = pymap3d.enu2geodetic(5.0, 10.0, 0.0, lat0, lon0, 0.0)
    for _ in range(50):
        st_ = escooter_kf_step(
            st_, EscooterMeasurements(gnss_lat_lon_deg=(lat1, lon1), gnss_h_acc_m=0.02), 0.0, 0.01, params
        )
    assert st_.origin_deg == (lat0, lon0)
    assert st_.x[IX] == pytest.approx(5.0, abs=0.05)
    assert st_.x[IY] == pytest.approx(10.0, abs=0.05)


BAD = [
    EscooterMeasurements(gnss_lat_lon_deg=(math.nan, 11.0)),
    EscooterMeasurements(gnss_lat_lon_deg=(95.0, 11.0)),
    EscooterMeasurements(gnss_lat_lon_deg=(57.0,)),  # type: ignore[arg-type]
    EscooterMeasurements(accel_m_s2=(0.0, math.inf, 9.8), gyro_rad_s=(0.0, 0.0, 0.0)),
    EscooterMeasurements(accel_m_s2=(0.0, 9.8), gyro_rad_s=(0.0, 0.0, 0.0)),
    EscooterMeasurements(accel_m_s2=(0.0, 0.0, 9.8)),  # a gyro missing from the same sample
    EscooterMeasurements(steer_rad=math.nan),
    EscooterMeasurements(steer_rad=[0.1, 0.2]),  # type: ignore[arg-type]
    EscooterMeasurements(wheel_speed_rad_s=math.inf),
    EscooterMeasurements(wheel_speed_rad_s="fast"),  # type: ignore[arg-type]
]


@pytest.mark.parametrize("meas", BAD)
def test_refuses_bad_measurements_and_keeps_the_state(params: EscooterKfParams, meas: EscooterMeasurements) -> None:
    st_ = escooter_kf_init(params)
    st_ = escooter_kf_step(st_, EscooterMeasurements(steer_rad=0.01, wheel_speed_rad_s=20.0), 0.0, 0.01, params)
    x, P = st_.x.copy(), st_.P.copy()
    with pytest.raises(MeasurementError):
        escooter_kf_step(st_, meas, 0.0, 0.01, params)
    np.testing.assert_array_equal(st_.x, x)
    np.testing.assert_array_equal(st_.P, P)
    with pytest.raises(ValueError):
        escooter_kf_step(st_, EscooterMeasurements(), math.nan, 0.01, params)


small = st.floats(-0.3, 0.3)


@settings(max_examples=40, deadline=None)
@given(
    steps=st.lists(
        st.tuples(
            st.booleans(),
            st.booleans(),
            st.booleans(),
            st.booleans(),
            st.tuples(st.floats(-3, 3), st.floats(-3, 3), st.floats(8, 11)),
            st.tuples(small, small, small),
            small,
            st.floats(0, 40),
            st.floats(-2, 2),
            st.floats(0.001, 0.05),
        ),
        min_size=1,
        max_size=25,
    )
)
def test_covariance_stays_symmetric_positive_semidefinite(params: EscooterKfParams, steps: list[tuple]) -> None:
    st_ = escooter_kf_init(params)
    for has_g, has_imu, has_s, has_w, accel, gyro, steer, wheel, rate, dt in steps:
        meas = EscooterMeasurements(
            gnss_lat_lon_deg=(57.6896, 11.9745) if has_g else None,
            accel_m_s2=accel if has_imu else None,
            gyro_rad_s=gyro if has_imu else None,
            steer_rad=steer if has_s else None,
            wheel_speed_rad_s=wheel if has_w else None,
        )
        st_ = escooter_kf_step(st_, meas, rate, dt, params)
        np.testing.assert_allclose(st_.P, st_.P.T, rtol=0, atol=1e-9)
        assert np.min(np.linalg.eigvalsh(st_.P)) >= -1e-9 * max(1.0, float(np.max(np.abs(st_.P))))
        assert np.all(np.isfinite(st_.x))
        assert abs(st_.x[IPHI]) < 10.0


# --------------------------------------------------------------------------- analytic Jacobians


def _central(fun: object, x: np.ndarray, states: tuple[int, ...] | range, rel: float = 1e-6) -> np.ndarray:
    """d fun / dx by central differences (step rel * max(1, |x_i|)) over ``states``."""
    assert callable(fun)
    cols = []
    for i in states:
        eps = rel * max(1.0, abs(float(x[i])))
        xp, xm = x.copy(), x.copy()
        xp[i] += eps
        xm[i] -= eps
        cols.append((np.asarray(fun(xp)) - np.asarray(fun(xm))) / (2.0 * eps))
    return np.column_stack(cols)


states_7 = st.tuples(
    st.floats(-50, 50), st.floats(-50, 50), st.floats(-4, 4), st.floats(-0.6, 0.6),
    st.floats(-2, 2), st.floats(-0.6, 0.6), st.floats(-2, 9),
)


@settings(max_examples=150, deadline=None)
@given(x=states_7, rate=st.floats(-3, 3))
def test_analytic_jacobians_match_differences_of_the_model(
    params: EscooterKfParams, x: tuple[float, ...], rate: float
) -> None:
    """f, h_imu and h_wheel and their Jacobians (written out in escooter_kf) against the model
    itself (``leansteer_rates`` / ``leansteer_imu``) and its central differences.

    Tolerance: 1e-6 (central differences at a relative step of 1e-6 err by ~1e-9 here; an
    error in a term of the derivation shows as 1e-2 or more).
    """
    from core.estimation import escooter_kf as kf

    xa = np.array(x)
    f, J = kf._f_and_jacobian(xa, rate, params.kernel)
    np.testing.assert_allclose(f, kf._f(xa, rate, params), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(J, _central(lambda s: kf._f(s, rate, params), xa, range(7)), rtol=1e-6, atol=1e-6)
    h, dh = kf._imu_and_jacobian(xa, rate, params.kernel)
    np.testing.assert_allclose(h, kf._h_imu(xa, rate, params), rtol=1e-12, atol=1e-12)
    numeric = _central(lambda s: kf._h_imu(s, rate, params), xa, kf._ROLLING)
    np.testing.assert_allclose(np.reshape(dh, (3, 4)), numeric, rtol=1e-6, atol=1e-6)
    hw, hw_d, hw_v = kf._wheel_and_jacobian(xa, params.kernel)
    assert hw == pytest.approx(float(kf._h_wheel(xa, params)[0]), rel=1e-12, abs=1e-12)
    numeric_w = _central(lambda s: kf._h_wheel(s, params), xa, (IDELTA, IV))
    np.testing.assert_allclose([hw_d, hw_v], numeric_w[0], rtol=1e-6, atol=1e-6)


def _numeric_ekf_step(
    state: object, meas: EscooterMeasurements, u: float, dt: float, p: EscooterKfParams
) -> tuple[np.ndarray, np.ndarray]:
    """The EKF as it was before the analytic Jacobians: numerical df/dx and dh/dx, filterpy's update."""
    from filterpy.kalman import update

    from core.estimation import escooter_kf as kf

    x0, P0 = state.x, state.P  # type: ignore[attr-defined]
    F = np.eye(7) + dt * _central(lambda s: kf._f(s, u, p), x0, range(7))
    x = x0 + dt * kf._f(x0, u, p)
    P = F @ P0 @ F.T + np.diag(p._q_density * dt)
    z, hx, H, r = [], [], [], []
    if meas.accel_m_s2 is not None and meas.gyro_rad_s is not None:
        z += [meas.accel_m_s2[1], meas.gyro_rad_s[0], meas.gyro_rad_s[2]]  # type: ignore[index]
        hx += list(kf._h_imu(x, u, p))
        H.append(_central(lambda s: kf._h_imu(s, u, p), x, range(7)))
        r += [p.sigma_accel_m_s2**2, p.sigma_gyro_rad_s**2, p.sigma_gyro_rad_s**2]
    if meas.steer_rad is not None:
        z.append(meas.steer_rad)
        hx.append(x[5])
        H.append(np.eye(1, 7, 5))
        r.append(p.sigma_steer_rad**2)
    if meas.wheel_speed_rad_s is not None:
        z.append(meas.wheel_speed_rad_s * p.r_wheel_m)
        hx += list(kf._h_wheel(x, p))
        H.append(_central(lambda s: kf._h_wheel(s, p), x, range(7)))
        r.append(p.sigma_speed_m_s**2)
    Hm = np.vstack(H)
    x, P = update(x, P, np.array(z) - np.array(hx) + Hm @ x, np.diag(r), Hm)
    return np.asarray(x).ravel(), 0.5 * (P + P.T)


def test_estimates_equal_the_numerical_jacobian_filter(scooter: ScooterdeckConfig, params: EscooterKfParams) -> None:
    """Old against new: one step from the same estimate, over 300 cycles of simulated readings.

    Each cycle starts both filters from the analytic filter's estimate and compares the
    next: x within 1e-8 and P within 1e-6 of its largest entry (the numerical filter's own
    difference error), so a wrong term cannot hide behind the filter's convergence.
    """
    from core.control.pipeline import SensorFrame
    from core.control.pipelines import make_pipeline
    from core.messages import OperatorCommand
    from core.sim import Scenario, build_sim_drivers

    drivers = build_sim_drivers(scooter, seed=5, scenario=Scenario(initial_roll_deg=2.0, initial_speed_m_s=2.5))
    for d in drivers.all():
        d.open()
        d.activate()
    assert drivers.steering is not None and drivers.drive is not None
    pipeline = make_pipeline(scooter)
    state = escooter_kf_init(params)
    period = scooter.tasks.control_period_s
    for k in range(300):
        t = k * period
        steer, drive = drivers.steering.read(t), drivers.drive.read(t)
        imu = drivers.imu.read(t)
        out = pipeline.step(SensorFrame(t_s=t, imu=imu, steering=steer, drive=drive),
                            OperatorCommand(t_s=t, speed_m_s=2.5), "run", period)
        assert out.steering is not None and out.drive is not None
        drivers.steering.write(out.steering)
        drivers.drive.write(out.drive)
        meas = EscooterMeasurements(
            accel_m_s2=imu.accel_m_s2 if imu else None, gyro_rad_s=imu.gyro_rad_s if imu else None,
            steer_rad=steer.angle_rad if steer else None, wheel_speed_rad_s=drive.wheel_speed_rad_s if drive else None,
        )
        u = out.internals.steer_rate_cmd_rad_s
        new = escooter_kf_step(state, meas, u, period, params)
        x_old, P_old = _numeric_ekf_step(state, meas, u, period, params)
        np.testing.assert_allclose(new.x, x_old, rtol=0, atol=1e-8)
        np.testing.assert_allclose(new.P, P_old, rtol=0, atol=1e-6 * float(np.max(np.abs(P_old))))
        state = new


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), m=st.integers(1, 7), k=st.integers(1, 7), indefinite=st.booleans())
def test_the_kernels_solve_is_numpys(seed: int, m: int, k: int, indefinite: bool) -> None:
    """``_solve_spd`` (Cholesky, in place) against numpy's solve; a matrix that is not
    positive definite (round-off gone wrong) takes the LU solve instead of failing."""
    from core.estimation import escooter_kf as kf

    rng = np.random.default_rng(seed)
    A = rng.normal(size=(m, m))
    S = A @ A.T + 0.1 * np.eye(m)
    if indefinite:
        S -= (np.max(np.linalg.eigvalsh(S)) + 1.0) * np.eye(m) * (m > 1) + 2.0 * (m == 1)
    B = rng.normal(size=(m, k))
    X = B.copy()
    kf._solve_spd(S, X)
    np.testing.assert_allclose(S @ X, B, rtol=1e-9, atol=1e-9)


# --------------------------------------------------------------------------- the Joseph update

# the columns each measurement's rows of H touch (``_ekf_kernel``): the shapes the update sees
_H_PATTERN = {
    "gnss": ((IX, IPSI), (IY, IPSI)),
    "imu": ((IPHI, IPHI_DOT, IDELTA, IV),) * 3,
    "steer": ((IDELTA,),),
    "wheel": ((IDELTA, IV),),
}


def _random_h(rng: np.random.Generator, sets: tuple[str, ...], scale: tuple[float, float] = (-1.0, 1.0)) -> np.ndarray:
    """Rows of H in the kernel's order for the measurement sets, random values where each can be non-zero."""
    rows = []
    for name in ("gnss", "imu", "steer", "wheel"):
        if name in sets:
            for cols in _H_PATTERN[name]:
                h = np.zeros(7)
                h[list(cols)] = rng.normal(size=len(cols)) * 10.0 ** rng.uniform(*scale, size=len(cols))
                rows.append(h)
    return np.array(rows)


def _kernel_update(x: np.ndarray, P: np.ndarray, H: np.ndarray, y: np.ndarray, r: np.ndarray) -> None:
    """``_joseph_update`` as the kernel calls it: H, y, r laid out in ``_MAX_ROWS`` rows, the first m used."""
    from core.estimation import escooter_kf as kf

    m = len(H)
    pad = kf._MAX_ROWS - m
    kf._joseph_update(x, P, np.vstack([H, np.zeros((pad, 7))]), np.concatenate([y, np.zeros(pad)]),
                      np.concatenate([r, np.ones(pad)]), m)


def _dense_joseph(x: np.ndarray, P: np.ndarray, H: np.ndarray, y: np.ndarray, r: np.ndarray) -> tuple:
    """The plain dense Joseph form (filterpy's ``update``), numpy on the whole matrices.

    K from the kernel's own solve (``_solve_spd``, tested against numpy's above), so that
    what is compared is the update's products, not two solves' round-off (cond(S) eps)."""
    from core.estimation import escooter_kf as kf

    R = np.diag(r)
    Kt = np.ascontiguousarray(H @ P)
    kf._solve_spd(H @ P @ H.T + R, Kt)
    K = Kt.T
    A = np.eye(7) - K @ H
    return x + K @ y, A @ P @ A.T + K @ R @ K.T


_SETS = st.lists(st.sampled_from(("gnss", "imu", "steer", "wheel")), min_size=1, max_size=4, unique=True)


@settings(max_examples=300, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), sets=_SETS, zeros=st.booleans())
def test_the_kernels_update_is_the_dense_joseph_form(seed: int, sets: list[str], zeros: bool) -> None:
    """``_joseph_update`` (the kernel's loops) equals the dense Joseph form in numpy
    on random covariances, H of every measurement set's shape (some of its entries zero by
    value when ``zeros``, as the IMU's omega_x row is) and noise: P to 1e-12 of its scale and
    exactly symmetric. x = x + K y to 1e-12, or cond(S) 1e-14 where S is ill-conditioned:
    S's sums in another order differ by eps, K by cond(S) eps, and x is first order in K's
    error where the Joseph form's P is second order (seen: P within 5e-15, x within
    cond(S) 1e-15, over 3000 draws)."""
    rng = np.random.default_rng(seed)
    B = rng.normal(size=(7, 7)) * 10.0 ** rng.uniform(-1.0, 1.0, size=7)
    P = B @ B.T + np.diag(10.0 ** rng.uniform(-3.0, 0.0, size=7))
    H = _random_h(rng, tuple(sets))
    if zeros:
        H[rng.random(H.shape) < 0.3] = 0.0
    r = 10.0 ** rng.uniform(-3.0, 0.0, size=len(H))
    x, y = rng.normal(size=7), rng.normal(size=len(H))
    x_ref, P_ref = _dense_joseph(x, P, H, y, r)
    x_new, P_new = x.copy(), P.copy()
    _kernel_update(x_new, P_new, H, y, r)
    scale = float(np.max(np.abs(P)))
    np.testing.assert_allclose(P_new, P_ref, rtol=0, atol=1e-12 * scale)
    cond = float(np.linalg.cond(H @ P @ H.T + np.diag(r)))
    x_tol = max(1e-12, 1e-14 * cond) * max(1.0, float(np.max(np.abs(x_ref))))
    np.testing.assert_allclose(x_new, x_ref, rtol=0, atol=x_tol)
    assert np.array_equal(P_new, P_new.T)


def _short_form(P: np.ndarray, H: np.ndarray, r: np.ndarray) -> np.ndarray:
    """P - K (P H^T)^T, symmetrized: equal to the Joseph form for the optimal K in exact arithmetic."""
    K = np.linalg.solve(H @ P @ H.T + np.diag(r), H @ P).T
    P = P - K @ (P @ H.T).T
    return 0.5 * (P + P.T)


def _psd_failure(P: np.ndarray) -> str | None:
    """Why P is no longer a covariance (an eigenvalue below -1e-9 of the largest), or None."""
    e = np.linalg.eigvalsh(P)
    if not np.all(np.isfinite(e)) or e[0] < -1e-9 * max(float(e[-1]), 1e-300):
        return f"eigenvalue {e[0]:.3g} of at most {e[-1]:.3g}"
    return None


@pytest.mark.parametrize("seed", range(4))
def test_the_update_keeps_p_a_covariance_where_the_short_form_loses_it(seed: int) -> None:
    """A long random run of predicts and stacked updates (H of the shapes used, measurement
    variances 1e-14..1e-10 against P up to 1e4: H P H^T / R up to ~1e16): the Joseph form of
    ``_joseph_update`` keeps P symmetric and positive semi-definite (S positive definite every
    time), the short form ``P - K (P H^T)^T`` on the same sequence loses definiteness. The
    variances are far below any sensor's; that is what it takes for round-off to show in 7
    states (the short form holds at 1e-10..1e-6, which is why the failure once seen in the
    config property test could not be made to come again with the filter's own noise)."""
    rng = np.random.default_rng(seed)
    sets = (("imu",), ("imu", "steer"), ("imu", "steer", "wheel"), ("gnss", "imu", "steer", "wheel"))
    P_short = P_joseph = np.diag(10.0 ** rng.uniform(-2.0, 4.0, size=7))
    short_failed = None
    for k in range(1000):
        F = np.eye(7) + 0.01 * rng.normal(size=(7, 7)) * (rng.random((7, 7)) < 0.3)
        Q = np.diag(10.0 ** rng.uniform(-8.0, 2.0, size=7))
        H = _random_h(rng, sets[rng.integers(len(sets))])
        r = 10.0 ** rng.uniform(-14.0, -10.0, size=len(H))
        P_joseph = F @ P_joseph @ F.T + Q
        P_joseph = 0.5 * (P_joseph + P_joseph.T)
        np.linalg.cholesky(H @ P_joseph @ H.T + np.diag(r))  # S positive definite: LinAlgError if not
        x = np.zeros(7)
        _kernel_update(x, P_joseph, H, np.zeros(len(H)), r)
        assert np.array_equal(P_joseph, P_joseph.T)
        assert _psd_failure(P_joseph) is None, f"Joseph form, step {k}: {_psd_failure(P_joseph)}"
        if short_failed is None:
            P_short = F @ P_short @ F.T + Q
            P_short = _short_form(0.5 * (P_short + P_short.T), H, r)
            short_failed = _psd_failure(P_short)
    assert short_failed is not None, "the short form kept P a covariance: the run does not tell the forms apart"


@settings(max_examples=200, deadline=None)
@given(lat0=st.floats(-89.0, 89.0), lon0=st.floats(-179.0, 179.0), dlat=st.floats(-0.05, 0.05),
       dlon=st.floats(-0.05, 0.05))
def test_the_fix_to_east_north_is_pymap3ds_bit_for_bit(lat0: float, lon0: float, dlat: float, dlon: float) -> None:
    """``_enu_m`` (the origin's ECEF cached) is ``pymap3d.geodetic2enu`` step for step: the same floats."""
    from core.estimation import escooter_kf as kf

    e, n, _ = pymap3d.geodetic2enu(lat0 + dlat, lon0 + dlon, 0.0, lat0, lon0, 0.0)
    assert kf._enu_m(lat0 + dlat, lon0 + dlon, (lat0, lon0)) == (float(e), float(n))


def test_the_compiled_step_never_compiles_in_a_cycle(params: EscooterKfParams) -> None:
    """Made params compile (or load) the kernel; every measurement a cycle can give then takes
    that one machine-code signature: tuples, arrays and lists of floats or ints, GNSS or not."""
    from core.estimation import escooter_kf as kf

    before = list(kf._ekf_kernel.signatures)
    assert len(before) == 1
    state = escooter_kf_init(params)
    for meas in (
        EscooterMeasurements(gnss_lat_lon_deg=(57.0, 12.0), gnss_h_acc_m=1, gnss_speed_m_s=2, gnss_heading_deg=90,
                             accel_m_s2=(0, 0, 10), gyro_rad_s=[0, 0, 0], steer_rad=0, wheel_speed_rad_s=10),
        EscooterMeasurements(accel_m_s2=np.array([0.0, 0.1, 9.8]), gyro_rad_s=(0.0, 0.0, 0.1), steer_rad=0.01),
        EscooterMeasurements(gnss_lat_lon_deg=np.array([57.00001, 12.00001]), wheel_speed_rad_s=10.5),
        EscooterMeasurements(),
    ):
        state = escooter_kf_step(state, meas, 0.1, 0.01, params)
        state = escooter_kf_step(state, meas, 0, 1, params)
    assert list(kf._ekf_kernel.signatures) == before
    assert np.all(np.isfinite(state.x)) and np.all(np.isfinite(state.P))

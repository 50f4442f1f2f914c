"""The segway pitch filter (S0 sec. II.B) and wheel odometry: convergence, refusals, covariance law."""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.estimation import MeasurementError
from core.estimation.segway_kf import (
    AXLE_ACCEL_BASELINE_S,
    AXLE_ACCEL_SMOOTHING,
    AxleAccel,
    OdometryParams,
    OdometryState,
    PitchFilterParams,
    accel_tilt_rad,
    axle_accel_step,
    odometry_step,
    pitch_filter_init,
    pitch_filter_step,
)

G = 9.81
PARAMS = PitchFilterParams(g=G)


def imu_at(theta: float, theta_dot: float, bias: float, axle_accel: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """What an axle-mounted IMU reads (body x forward, z up, specific force)."""
    s, c = math.sin(theta), math.cos(theta)
    accel = np.array([c * axle_accel - s * G, 0.0, s * axle_accel + c * G])
    gyro = np.array([0.0, theta_dot + bias, 0.0])
    return accel, gyro


def test_tilt_sign_leaning_forward_is_positive() -> None:
    accel, _ = imu_at(0.2, 0.0, 0.0)
    assert accel_tilt_rad(accel) == pytest.approx(0.2, abs=1e-12)


def test_tilt_with_axle_acceleration_removed() -> None:
    accel, _ = imu_at(0.15, 0.0, 0.0, axle_accel=3.0)
    # the plain tilt is off by atan(a / g) ...
    assert abs(accel_tilt_rad(accel) - 0.15) > math.radians(10)
    # ... and exact once the acceleration is removed at the right pitch
    assert accel_tilt_rad(accel, 3.0, 0.15) == pytest.approx(0.15, abs=1e-12)


def test_converges_to_pitch_and_gyro_bias() -> None:
    rng = np.random.default_rng(1)
    theta, bias, dt = 0.1, 0.02, 0.005
    st_ = pitch_filter_init(PARAMS)
    for _ in range(4000):  # 20 s
        accel, gyro = imu_at(theta, 0.0, bias)
        st_ = pitch_filter_step(st_, accel + rng.normal(0, 0.05, 3), gyro + rng.normal(0, 0.005, 3), dt, PARAMS)
    # tolerances: a few standard deviations of the filter's own covariance
    assert st_.pitch_rad == pytest.approx(theta, abs=0.01)
    assert st_.gyro_bias_rad_s == pytest.approx(bias, abs=0.005)
    assert st_.pitch_rate_rad_s == pytest.approx(0.0, abs=0.01)
    assert np.sqrt(st_.P[2, 2]) < 0.01


def test_tracks_a_swinging_pitch_with_the_gyro() -> None:
    dt, bias = 0.005, -0.01
    st_ = pitch_filter_init(PARAMS, imu_at(0.0, 0.0, bias)[0])
    errs = []
    for k in range(2000):
        t = k * dt
        theta = 0.2 * math.sin(2 * math.pi * 0.5 * t)
        rate = 0.2 * 2 * math.pi * 0.5 * math.cos(2 * math.pi * 0.5 * t)
        accel, gyro = imu_at(theta, rate, bias)
        st_ = pitch_filter_step(st_, accel, gyro, dt, PARAMS)
        if t > 5:
            errs.append(st_.pitch_rad - theta)
    assert math.degrees(float(np.sqrt(np.mean(np.square(errs))))) < 0.5


@pytest.mark.parametrize(
    ("accel", "gyro"),
    [
        ([0.0, math.nan, 9.8], [0.0, 0.0, 0.0]),
        ([0.0, 0.0, 9.8], [0.0, math.inf, 0.0]),
        ([0.0, 9.8], [0.0, 0.0, 0.0]),
        ([0.0, 0.0, 9.8], [[0.0, 0.0, 0.0]]),
        ("abc", [0.0, 0.0, 0.0]),
    ],
)
def test_refuses_bad_measurements_and_keeps_the_state(accel: object, gyro: object) -> None:
    st_ = pitch_filter_init(PARAMS)
    x_before, p_before = st_.x.copy(), st_.P.copy()
    with pytest.raises(MeasurementError):
        pitch_filter_step(st_, accel, gyro, 0.005, PARAMS)
    assert isinstance(MeasurementError("x"), ValueError)
    np.testing.assert_array_equal(st_.x, x_before)
    np.testing.assert_array_equal(st_.P, p_before)


def test_refuses_a_bad_time_step() -> None:
    with pytest.raises(ValueError):
        pitch_filter_step(pitch_filter_init(PARAMS), None, None, 0.0, PARAMS)


finite = st.floats(min_value=-30.0, max_value=30.0, allow_nan=False)


@settings(max_examples=60, deadline=None)
@given(
    steps=st.lists(
        st.tuples(
            st.booleans(),
            st.booleans(),
            st.lists(finite, min_size=3, max_size=3),
            st.lists(st.floats(-5, 5), min_size=3, max_size=3),
            st.floats(1e-4, 0.1),
        ),
        min_size=1,
        max_size=40,
    )
)
def test_covariance_stays_symmetric_positive_semidefinite(steps: list[tuple]) -> None:
    st_ = pitch_filter_init(PARAMS)
    for has_a, has_g, accel, gyro, dt in steps:
        st_ = pitch_filter_step(st_, accel if has_a else None, gyro if has_g else None, dt, PARAMS)
        np.testing.assert_allclose(st_.P, st_.P.T, rtol=0, atol=1e-12)
        assert np.min(np.linalg.eigvalsh(st_.P)) >= -1e-12
        assert np.all(np.isfinite(st_.x))


def test_odometry_straight_and_turning() -> None:
    p = OdometryParams(wheel_radius_m=0.2, track_width_m=0.6)
    st_ = OdometryState()
    dt, v, yaw_rate = 0.01, 1.0, 0.5
    for k in range(101):
        t = k * dt
        # wheels relative to the body (pitch 0): ground speed of each wheel v -+ yaw_rate D / 2
        wl, wr = (v - yaw_rate * 0.3) / 0.2, (v + yaw_rate * 0.3) / 0.2
        st_ = odometry_step(st_, (wl, wr), (wl * t, wr * t), 0.0, 0.0, p)
    assert st_.speed_m_s == pytest.approx(v)
    assert st_.yaw_rate_rad_s == pytest.approx(yaw_rate)
    assert st_.position_m == pytest.approx(1.0, rel=1e-9)
    assert st_.yaw_rad == pytest.approx(0.5, rel=1e-9)
    # an arc of radius 2 m through 0.5 rad
    assert st_.x_m == pytest.approx(2 * math.sin(0.5), abs=1e-4)
    assert st_.y_m == pytest.approx(2 * (1 - math.cos(0.5)), abs=1e-4)


def test_odometry_adds_the_pitch_to_hall_angles() -> None:
    p = OdometryParams(wheel_radius_m=0.2, track_width_m=0.6)
    st_ = odometry_step(OdometryState(), (0.0, 0.0), (0.0, 0.0), 0.0, 0.0, p)
    # the body pitched forward by 0.1 rad over a wheel that did not turn on the ground:
    # the Hall sensors see -0.1 rad, the ground travel is 0
    st_ = odometry_step(st_, (-1.0, -1.0), (-0.1, -0.1), 0.1, 1.0, p)
    assert st_.position_m == pytest.approx(0.0, abs=1e-12)
    assert st_.speed_m_s == pytest.approx(0.0, abs=1e-12)
    with pytest.raises(MeasurementError):
        odometry_step(st_, (math.nan, 0.0), (0.0, 0.0), 0.0, 0.0, p)


@settings(max_examples=60, deadline=None)
@given(
    steps=st.lists(
        st.tuples(st.booleans(), st.booleans(), st.floats(-0.4, 0.4), st.floats(-2, 2), st.floats(-3, 3),
                  st.floats(0.001, 0.02)),
        min_size=1, max_size=30,
    )
)
def test_equals_filterpy_predict_and_update(steps: list[tuple]) -> None:
    """The filter written out in floats against filterpy's predict/update on the same matrices.

    Tolerance 1e-9 on x and P (round-off of two ways of summing; the Joseph form and
    P - k (P h)^T are the same for the optimal gain).
    """
    from filterpy.kalman import predict, update

    from core.estimation.segway_kf import _process, accel_tilt_rad

    state = pitch_filter_init(PARAMS)
    x, P = state.x.copy(), state.P.copy()
    for has_a, has_g, theta, rate, axle, dt in steps:
        accel, gyro = imu_at(theta, rate, 0.01, axle)
        state = pitch_filter_step(state, accel if has_a else None, gyro if has_g else None, dt, PARAMS, axle)
        F, Q = _process(dt, PARAMS)
        x, P = predict(x, P, F=F, Q=Q)
        if has_a:
            pitch = float(np.asarray(x).ravel()[0])
            comp = np.array([accel[0] - math.cos(pitch) * axle, accel[1], accel[2] - math.sin(pitch) * axle])
            r = PARAMS.r_tilt_rad**2 + (PARAMS.tilt_accel_gain * (np.linalg.norm(comp) - G)) ** 2
            tilt = np.array([accel_tilt_rad(accel, axle, pitch)])
            x, P = update(x, P, tilt, np.array([[r]]), np.array([[1.0, 0, 0]]))
        if has_g:
            x, P = update(x, P, np.array([gyro[1]]), np.array([[PARAMS.r_gyro_rad_s**2]]), np.array([[0.0, 1, 1]]))
        P = 0.5 * (P + P.T)
        x = np.asarray(x).ravel()
        np.testing.assert_allclose(state.x, x, rtol=0, atol=1e-9)
        np.testing.assert_allclose(state.P, P, rtol=0, atol=1e-9)


def test_the_compiled_step_never_compiles_in_a_cycle() -> None:
    """Made params compile (or load) the kernel; every input a cycle can give then takes that
    one machine-code signature: tuples, arrays and lists of floats or ints, None, an int dt."""
    from core.estimation import segway_kf

    state = pitch_filter_init(PitchFilterParams(g=9.8, r_gyro_rad_s=0.004))
    before = list(segway_kf._pitch_kernel.signatures)
    assert len(before) == 1
    inputs = [((0.1, 0.0, 9.8), (0.0, 0.01, 0.0)), (np.array([0.1, 0.0, 9.8]), np.array([0.0, 0.01, 0.0])),
              ([0, 0, 10], [0, 1, 0]), (None, (0.0, 0.01, 0.0)), ((0.1, 0.0, 9.8), None), (None, None)]
    for accel, gyro in inputs:
        state = pitch_filter_step(state, accel, gyro, 0.001, PARAMS, 0.5)
        state = pitch_filter_step(state, accel, gyro, 1, PARAMS, 1)
    assert list(segway_kf._pitch_kernel.signatures) == before
    assert np.all(np.isfinite(state.x)) and np.all(np.isfinite(state.P))


# --------------------------------------------------------------------------- the axle's acceleration


def test_axle_acceleration_from_speeds_with_its_variance() -> None:
    a = AxleAccel()
    a = axle_accel_step(a, 0.0, 0.0, 1e-6)
    assert a.accel_m_s2 is None  # one speed: nothing to differentiate yet
    a = axle_accel_step(a, 0.01, 0.005, 1e-6)
    assert a.accel_m_s2 == pytest.approx(2.0)  # the first difference as it is
    assert a.var == pytest.approx(2 * 1e-6 / 0.005**2)  # and its noise: two speeds over h^2
    same = axle_accel_step(a, 5.0, 0.005, 1e-6)  # no time between: no difference taken
    assert same.accel_m_s2 == a.accel_m_s2 and same.last_speed_m_s == 5.0
    # a steady 1 m/s^2 after the 2: the value approaches it, the lag term shrinks with it
    lags = []
    for k in range(2, 40):
        a = axle_accel_step(a, 0.01 + 1.0 * 0.005 * (k - 1), 0.005 * k, 0.0)
        assert a.accel_m_s2 is not None
        lags.append(a.var - a.noise_var)
    assert a.accel_m_s2 == pytest.approx(1.0, abs=1e-9)
    g = AXLE_ACCEL_SMOOTHING
    assert lags[0] == pytest.approx((1.0 - (2.0 + (1.0 - 2.0) * g)) ** 2)  # (raw - smoothed)^2
    assert all(b <= a_ for a_, b in itertools.pairwise(lags)) and lags[-1] < 1e-12
    assert a.noise_var < 1e-12  # noise-free speeds: the differences' noise smoothed away


def test_speeds_closer_than_the_baseline_are_not_differentiated() -> None:
    a = axle_accel_step(AxleAccel(), 0.0, 0.0, 0.0)
    for k in range(1, 5):  # 1 ms apart: the anchor (0 m/s at 0 s) is kept
        a = axle_accel_step(a, 0.002 * k, 0.001 * k, 0.0)
        assert a.accel_m_s2 is None and a.last_t_s == 0.0
    a = axle_accel_step(a, 0.01, AXLE_ACCEL_BASELINE_S, 0.0)
    assert a.accel_m_s2 == pytest.approx(2.0) and a.last_t_s == AXLE_ACCEL_BASELINE_S


def test_the_compensations_variance_widens_the_tilt_and_the_initial_pitch() -> None:
    accel, gyro = imu_at(0.0, 0.0, 0.0, axle_accel=1.0)
    base = pitch_filter_init(PARAMS)
    sure = pitch_filter_step(base, accel, None, 0.005, PARAMS, axle_accel_m_s2=0.5)
    doubt = pitch_filter_step(base, accel, None, 0.005, PARAMS, axle_accel_m_s2=0.5, axle_accel_var=1.0)
    # the same wrong compensation (0.5 of the 1.0 m/s^2) moves the pitch less when it is doubted
    assert abs(doubt.pitch_rad) < abs(sure.pitch_rad)
    assert doubt.P[0, 0] > sure.P[0, 0]
    wide = pitch_filter_init(PARAMS, accel, 1.0, axle_accel_var=0.81)
    assert wide.P[0, 0] == pytest.approx(PARAMS.initial_pitch_std_rad**2 + 0.81 / G**2)
    with pytest.raises(MeasurementError):
        pitch_filter_step(base, accel, gyro, 0.005, PARAMS, axle_accel_var=math.nan)


@pytest.mark.parametrize(("period_s", "seeds", "duration_s"), [(0.005, 20, 2.0), (0.001, 8, 1.0)])
def test_a_start_from_rest_keeps_the_pitch_error_within_its_sigma(
    tmp_path: Path, configs_dir: Path, period_s: float, seeds: int, duration_s: float
) -> None:
    """The segway standing still: the estimate's pitch error stays within 4 of its own sigmas.

    A consistent filter's error passes 4 sigma with a probability of 6e-5 a sample. Before the
    compensation's variance was in the tilt's, a start from rest at the shipped 5 ms period
    reached 7 sigma (a tilt trusted while the axle's acceleration came from the pitch rate's
    noise) and lurched by up to 9 degrees; at a 1 ms period (the bench's 1 kHz loop), with the
    variance but differences taken 1 ms apart, a first pitch compensated by a first difference
    of noise started seed 3 at 27 degrees; with differences over 5 ms but each cycle's tilt
    taking the shared acceleration's variance as its own, the error reached 5.3 sigma.
    """
    from mcap.reader import make_reader

    from core.closedloop import run_closed_loop
    from core.config import load_config

    config = load_config(configs_dir / "segway.yaml")
    config = config.model_copy(update={"tasks": config.tasks.model_copy(
        update={"imu_period_s": min(period_s, config.tasks.imu_period_s), "control_period_s": period_s})})
    worst: list[tuple[float, int]] = []
    pitches = []
    for seed in range(1, seeds + 1):
        path = tmp_path / f"start-{seed}.mcap"
        res = run_closed_loop(config, duration_s=duration_s, seed=seed, record=path)
        assert not res.metrics.fell
        pitches.append(res.metrics.max_abs_pitch_deg)
        estimates: dict[float, dict] = {}
        truth: dict[float, float] = {}
        with path.open("rb") as f:
            for _, channel, message in make_reader(f).iter_messages(topics=["/estimate", "/sim/truth"]):
                data = json.loads(message.data)
                if channel.topic == "/estimate":
                    estimates[round(data["t_s"], 6)] = data  # (the two stamps may differ in the last bit)
                else:
                    truth[round(data["t_s"], 6)] = data["pitch_rad"]
        common = estimates.keys() & truth.keys()
        assert len(common) > 0.9 * duration_s / period_s  # (nearly) every control cycle has both
        z = max(abs(estimates[t]["pitch_rad"] - truth[t]) / math.sqrt(estimates[t]["covariance_diag"][0])
                for t in common)
        worst.append((z, seed))
    print(f"\n[segway start, {period_s * 1e3:g} ms] largest |pitch error| / sigma {max(worst)[0]:.1f} "
          f"(seed {max(worst)[1]}); largest pitch {max(pitches):.2f} deg")
    assert max(worst)[0] < 4.0, worst

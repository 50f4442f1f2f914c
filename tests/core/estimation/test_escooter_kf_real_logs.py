"""The lean-steer EKF on the real e-scooter logs (Autobike test session of 1 June), via ``shared_reference``.

Each log's raw sensor columns are replayed through ``escooter_kf_step`` and the roll is
compared with the on-board ``State Estimate Roll``. Column units (REFERENCE.md sec. 2):
``Lat/Long GPS (deg)`` hold radians (0 before the first fix; a new fix is a changed value),
``Speed VESC (rad/s)`` is the front wheel in rad/s, ``Accelerometer Y`` is m/s^2. The
Steerrate column is zero in these runs, so the steer-rate input is the encoder's difference.

Axes, from the data itself (asserted below, not assumed): the gyro's z rate follows
-v_gps delta_log / b (correlation < -0.5, matching magnitude), so the encoder counts
positive to the RIGHT of the IMU's z; and a_y holds -h phi_ddot (from gyro x) and +v psi_dot
(from gyro z) with the signs of an x-forward, y-left, z-up IMU. So our delta = -delta_log
and the IMU columns are taken as they are (the mirror image of this choice gives the same
roll comparison).

Why the two filters differ: the on-board filter is a fixed-gain filter linearized at one
design speed (the reference ``autobike-kalman`` matrices: A_d, C, K). Wherever the bar is
held turned it settles, even standing still, at the steady-turn roll of that design speed,
phi = -(A_d[4,5] / A_d[4,3]) delta_log, with its slow roll mode (the eigenvalue of
(I - K C) A_d near 1). That artifact, computed from the reference matrices with nothing
fitted to the logs, explains the difference: what is left is about 1 deg. The bounds:

- the band above 0.3 Hz, where both filters follow the same gyro: < 1 deg RMS;
- the difference minus the artifact: < 2 deg RMS (the real vehicle's roll inertia is about
  twice the point mass's, so neither model is exact in the slow band);
- the raw difference: below the artifact's own RMS plus 2 deg.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.signal import butter, filtfilt

from core.config import load_config
from core.estimation.escooter_kf import (
    IPHI,
    EscooterKfParams,
    EscooterMeasurements,
    escooter_kf_init,
    escooter_kf_step,
)

LOGS = [f"escooter-test-session-01-06-data{i}.csv" for i in (2, 3, 4, 5)]
MOVING = LOGS[:3]  # data5 stands on a support with the wheel spinning


def _read(path: Path) -> dict[str, np.ndarray]:
    with path.open(newline="") as f:
        rows = list(csv.reader(f))
    head = rows[0]
    data = np.array([[float(v) if v not in ("", "-0") else 0.0 for v in r] for r in rows[1:]])
    return {name: data[:, i] for i, name in enumerate(head)}


def _matrices(ref: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rows = [
        [float(v) for v in line.split(",")]
        for line in (ref / "autobike-kalman" / "scooter-with-K_noGPS-matrixmat_default.csv").read_text().splitlines()
        if line.strip()
    ]
    return np.array(rows[0:7]), np.array(rows[8:15]), np.array(rows[23:30])


def replay(log: dict[str, np.ndarray], params: EscooterKfParams) -> np.ndarray:
    """Our roll (rad) for every row of a log."""
    t = log["Time (ms)"] / 1000.0
    st = escooter_kf_init(params)
    out = np.empty(len(t))
    last_fix: tuple[float, float] | None = None
    prev_delta: float | None = None
    for k in range(len(t)):
        dt = 0.01 if k == 0 else max(1e-3, float(t[k] - t[k - 1]))
        delta = -float(log["Steering Angle encoder(rad)"][k])
        rate = 0.0 if prev_delta is None else (delta - prev_delta) / dt
        prev_delta = delta
        lat, lon = float(log["Lat GPS (deg)"][k]), float(log["Long GPS (deg)"][k])
        fix = None
        if lat != 0.0 and (lat, lon) != last_fix:
            last_fix = (lat, lon)
            fix = (math.degrees(lat), math.degrees(lon))
        meas = EscooterMeasurements(
            gnss_lat_lon_deg=fix,
            accel_m_s2=(0.0, float(log["Accelerometer Y (rad/s^2)"][k]), 9.81),
            gyro_rad_s=(float(log["Gyroscope X (rad/s)"][k]), 0.0, float(log["Gyroscope Z (rad/s)"][k])),
            steer_rad=delta,
            wheel_speed_rad_s=float(log["Speed VESC (rad/s)"][k]),
        )
        st = escooter_kf_step(st, meas, rate, dt, params)
        out[k] = st.x[IPHI]
    return out


@pytest.fixture(scope="module")
def params(configs_dir: Path) -> EscooterKfParams:
    return EscooterKfParams.from_config(load_config(configs_dir / "escooter.yaml"))


@pytest.mark.reference
@pytest.mark.parametrize("name", MOVING)
def test_axes_from_the_kinematics(shared_reference: Path, name: str) -> None:
    log = _read(shared_reference / "autobike-logs" / name)
    v = log["GPS velocity (m/s)"]
    moving = v > 0.5
    gz = log["Gyroscope Z (rad/s)"][moving]
    kin = (v * log["Steering Angle encoder(rad)"])[moving] / 0.88
    assert np.corrcoef(gz, kin)[0, 1] < -0.5
    assert 0.5 < np.std(gz) / np.std(kin) < 2.0


@pytest.mark.reference
@pytest.mark.parametrize("name", LOGS)
def test_roll_against_the_onboard_estimate(shared_reference: Path, params: EscooterKfParams, name: str) -> None:
    log = _read(shared_reference / "autobike-logs" / name)
    ours = replay(log, params)
    onboard = log["State Estimate Roll (rad)"]
    diff = ours - onboard
    # the on-board filter's steady-turn artifact, from the reference matrices only
    A, C, K = _matrices(shared_reference)
    k_turn = A[4, 5] / A[4, 3]
    eig = np.linalg.eigvals((np.eye(7) - K @ C) @ A).real
    lam = float(max(e for e in eig if e < 0.999))
    art = np.empty(len(diff))
    a = 0.0
    for i, d in enumerate(log["Steering Angle encoder(rad)"]):
        a = lam * a + (1.0 - lam) * (-k_turn * d)
        art[i] = a
    b, a_ = butter(2, 0.3 / 50.0, "high")
    band = filtfilt(b, a_, diff)
    rms = lambda s: math.degrees(float(np.sqrt(np.mean(np.square(s)))))  # noqa: E731
    print(
        f"\n{name}: RMS(ours - on-board roll) = {rms(diff):.2f} deg; above 0.3 Hz {rms(band):.2f} deg; "
        f"minus the on-board steady-turn artifact {rms(diff + art):.2f} deg (artifact RMS {rms(art):.2f} deg, "
        f"on-board roll RMS {rms(onboard):.2f} deg)"
    )
    assert rms(band) < 1.0
    assert rms(diff + art) < 2.0
    assert rms(diff) < rms(art) + 2.0

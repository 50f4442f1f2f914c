"""The lean-steer EKF on the real e-scooter logs (Autobike test session of 1 June), via ``shared_reference``.

Each log is imported by the product (``core.autobike.log_import``: its reader and the
scooter's sensor mapping in ``configs/escooter.yaml``) and replayed through the control
cycle (``core.autobike.replay``); our roll is compared with the on-board ``State Estimate
Roll``. Column units (REFERENCE.md sec. 2): ``Lat/Long GPS (deg)`` hold radians,
``Speed VESC (rad/s)`` is the front wheel in rad/s (dead in data2: the importer falls back
to GNSS speed), ``Accelerometer Y`` is m/s^2.

Axes, from the data itself (asserted below, not assumed): the gyro's z rate follows
-v_gps delta_log / b (correlation < -0.5, matching magnitude), so the scooter's encoder
counts positive to the RIGHT of the IMU's z: ``sensors.steering_encoder_sign: -1``; and
a_y holds -h phi_ddot (from gyro x) and +v psi_dot (from gyro z) with the signs of an
x-forward, y-left, z-up IMU, so ``imu_axes`` is the identity.

Why the two filters differ: the on-board filter is a fixed-gain filter linearized at one
design speed (the reference ``autobike-kalman`` matrices: A_d, C, K). Wherever the bar is
held turned it settles, even standing still, at the steady-turn roll of that design speed,
phi = -(A_d[4,5] / A_d[4,3]) delta_log, with its slow roll mode (the eigenvalue of
(I - K C) A_d near 1). That artifact, computed from the reference matrices with nothing
fitted to the logs, explains the difference: what is left is 1.3-1.5 deg. The bounds:

- the band above 0.3 Hz, where both filters follow the same gyro: < 1 deg RMS;
- the difference minus the artifact: < 2 deg RMS (the real vehicle's roll inertia is about
  twice the point mass's, so neither model is exact in the slow band);
- the raw difference: below the artifact's own RMS plus 2 deg.

data5 stands on a support, wheel spinning, bar turned 12 deg, with a_y = -1.355 m/s^2
and no roll rate for 21 s: it stands tilted asin(a_y / g) = -7.9 deg (standing, the other
logs' a_y is within 0.4 m/s^2 of 0, so this is no bias). The on-board filter shows its
steady-turn artifact there (+6.4 deg), not the tilt; our a_y model reads a static tilt
with g (``escooter_kf._h_imu``), so data5 is checked against the tilt instead: our roll
on the tilt's side and more than half of it (measured -5.1 deg: the filter's model has
no support and balances the tilt a_y shows against the fall its dynamics predict; the
model with the free-fall roll acceleration in a_y, blind to a static tilt at the
e-scooter's IMU height, gave +0.5 deg).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.signal import butter, filtfilt

from core.autobike.data_log import COL_AY, COL_GPS_V, COL_GZ, COL_STEER, read_data_log
from core.autobike.log_import import import_autobike
from core.autobike.mcap_io import read_run
from core.autobike.replay import replay_run
from core.config import ScooterdeckConfig, load_config
from core.messages import LeanSteerEstimate

LOGS = [f"escooter-test-session-01-06-data{i}.csv" for i in (2, 3, 4, 5)]
MOVING = LOGS[:3]  # data5 stands on a support with the wheel spinning


def _matrices(ref: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rows = [
        [float(v) for v in line.split(",")]
        for line in (ref / "autobike-kalman" / "scooter-with-K_noGPS-matrixmat_default.csv").read_text().splitlines()
        if line.strip()
    ]
    return np.array(rows[0:7]), np.array(rows[8:15]), np.array(rows[23:30])


@pytest.fixture(scope="module")
def config(configs_dir: Path) -> ScooterdeckConfig:
    return load_config(configs_dir / "escooter.yaml")


@pytest.mark.reference
@pytest.mark.parametrize("name", MOVING)
def test_axes_from_the_kinematics(shared_reference: Path, name: str) -> None:
    log = read_data_log(shared_reference / "autobike-logs" / name)
    v = log.col(COL_GPS_V)
    moving = v > 0.5
    gz = log.col(COL_GZ)[moving]
    kin = (v * log.col(COL_STEER))[moving] / 0.88
    assert np.corrcoef(gz, kin)[0, 1] < -0.5
    assert 0.5 < np.std(gz) / np.std(kin) < 2.0


@pytest.mark.reference
@pytest.mark.parametrize("name", LOGS)
def test_roll_against_the_onboard_estimate(
    shared_reference: Path, config: ScooterdeckConfig, name: str, tmp_path: Path
) -> None:
    imported = import_autobike(shared_reference / "autobike-logs" / name, config, tmp_path / "run.mcap")
    run = read_run(tmp_path / "run.mcap")
    result = replay_run(run, config)
    # our estimate (one per control cycle) at the time of every row with an on-board estimate
    mine = [m for m in result.estimates if isinstance(m, LeanSteerEstimate)]
    onboard = [m for m in run.topic("/onboard/estimate") if isinstance(m, LeanSteerEstimate)]
    assert len(onboard) == imported.rows  # the on-board estimate is finite on every row of these logs
    t_on = np.array([m.t_s for m in onboard])
    ours = np.interp(t_on, [m.t_s for m in mine], [m.roll_rad for m in mine])
    diff = ours - np.array([m.roll_rad for m in onboard])
    steer_log = read_data_log(shared_reference / "autobike-logs" / name).col(COL_STEER)
    # the on-board filter's steady-turn artifact, from the reference matrices only
    A, C, K = _matrices(shared_reference)
    k_turn = A[4, 5] / A[4, 3]
    eig = np.linalg.eigvals((np.eye(7) - K @ C) @ A).real
    lam = float(max(e for e in eig if e < 0.999))
    art = np.empty(len(diff))
    acc = 0.0
    for i, d in enumerate(steer_log):
        acc = lam * acc + (1.0 - lam) * (-k_turn * d)
        art[i] = acc
    b, a_ = butter(2, 0.3 / 50.0, "high")
    band = filtfilt(b, a_, diff)
    rms = lambda s: math.degrees(float(np.sqrt(np.mean(np.square(s)))))  # noqa: E731
    print(
        f"\n{name}: RMS(ours - on-board roll) = {rms(diff):.2f} deg; above 0.3 Hz {rms(band):.2f} deg; "
        f"minus the on-board steady-turn artifact {rms(diff + art):.2f} deg (artifact RMS {rms(art):.2f} deg); "
        f"replay: {result.metrics.as_json()}"
    )
    assert rms(band) < 1.0
    if name in MOVING:
        assert rms(diff + art) < 2.0
        assert rms(diff) < rms(art) + 2.0
    else:  # on the stand: the static tilt, see the module docstring
        tilt = math.asin(float(np.mean(read_data_log(shared_reference / "autobike-logs" / name).col(COL_AY))) / 9.81)
        mean = float(np.mean(ours))
        print(f"on the stand: our roll {math.degrees(mean):+.2f} deg, tilt {math.degrees(tilt):+.2f} deg")
        assert mean * tilt > 0.0 and abs(mean) > 0.5 * abs(tilt)
    # the replay's own figure is the same comparison
    assert result.metrics.roll_rms_deg == pytest.approx(rms(diff), abs=0.3)

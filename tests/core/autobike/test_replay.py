"""Replay through the one cycle: our own recording reproduced exactly; the red bike's logs once mapped."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from core.autobike.labview_config import parse_labview_xml
from core.autobike.log_import import import_autobike
from core.autobike.mcap_io import RunFile, read_run
from core.autobike.replay import replay_file, replay_run
from core.closedloop import run_closed_loop
from core.config import config_to_data, load_config, parse_config
from core.messages import ImuSample, LeanSteerEstimate
from core.models.leansteer import G_STANDARD_M_S2
from scooterdeck.cli import main

BIKE = ["red-bike-2023-06-02-105059", "red-bike-2023-06-02-115810"]


def test_replaying_our_own_recording_reproduces_its_estimate(configs_dir: Path, tmp_path: Path) -> None:
    config = load_config(configs_dir / "escooter.yaml")
    rec = tmp_path / "sim.mcap"
    run_closed_loop(config, duration_s=4.0, record=rec)
    original = read_run(rec)
    recorded = [m for m in original.topic("/estimate") if isinstance(m, LeanSteerEstimate)]
    assert len(recorded) > 300
    result = replay_file(rec, None, tmp_path / "replay.mcap")
    ours = [m for m in result.estimates if isinstance(m, LeanSteerEstimate)]
    by_t = {m.t_s: m for m in ours}
    compared = 0
    for m in recorded:
        mine = by_t[m.t_s]  # the same cycle times
        a, b = mine.model_dump(), m.model_dump()
        assert np.allclose(a.pop("covariance_diag"), b.pop("covariance_diag"), rtol=1e-9, atol=1e-12)
        assert a == pytest.approx(b, abs=1e-9, rel=1e-9)
        compared += 1
    assert compared == len(recorded)
    assert result.metrics.roll_rms_deg is not None and result.metrics.roll_rms_deg < 1e-7
    replayed = read_run(tmp_path / "replay.mcap")
    assert replayed.topic("/recorded/estimate") and replayed.topic("/estimate") and replayed.topic("/cmd/steering")
    assert replayed.metadata["scooterdeck.run"]["source"] == "replay"


@pytest.mark.reference
@pytest.mark.parametrize("session", BIKE)
def test_the_red_bike_replayed_once_mapped(shared_reference: Path, configs_dir: Path, tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str], session: str) -> None:
    """Bounds: above 0.3 Hz both filters follow the same gyro (< 0.5 deg RMS; measured 0.14-0.16);
    the steering correlates with the on-board estimate (> 0.9) once the encoder sign is the
    bike's (+1), and turns negative with the e-scooter's sign (-1): the mapping decides it.
    The whole-band RMS is printed and only bounded loosely (10 deg; measured 1.88 and 4.53):
    it holds the roll offset of our a_y model, ``test_the_red_bike_roll_offset_is_gone``."""
    config = load_config(configs_dir / "bicycle-red.yaml")
    imported = tmp_path / "bike.mcap"
    import_autobike(shared_reference / "autobike-sessions" / session, config, imported)
    out = tmp_path / "replay.mcap"
    assert main(["replay", str(imported), "--config", str(configs_dir / "bicycle-red.yaml"), "--out", str(out),
                 "--json"]) == 0
    m = json.loads(capsys.readouterr().out)
    print(f"\n{session}: {m}")
    assert m["samples"] > 1000 and m["compared_with"] == "/onboard/estimate"
    assert m["roll_rms_above_0_3_hz_deg"] < 0.5
    assert m["steer_angle_correlation"] > 0.9
    assert m["roll_rms_deg"] < 10.0
    # with the scooter's encoder sign the same log correlates negatively
    data = config_to_data(config)
    data["sensors"]["steering_encoder_sign"] = -1
    flipped = parse_config(data)
    import_autobike(shared_reference / "autobike-sessions" / session, flipped, tmp_path / "flipped.mcap")
    wrong = replay_run(read_run(tmp_path / "flipped.mcap"), flipped)
    # (not a clean mirror: with the wrong sign the estimate fights the gyro's yaw rate)
    assert wrong.metrics.steer_angle_correlation is not None and wrong.metrics.steer_angle_correlation < 0.0


@pytest.mark.reference
def test_replay_of_a_file_that_is_not_a_run(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"not an mcap at all")
    out = tmp_path / "r.mcap"
    assert main(["replay", str(bad), "--out", str(out)]) == 2
    assert "not a readable run file" in capsys.readouterr().err
    assert not out.exists()
    assert math.isfinite(float(np.float64(1.0)))


def _mean_roll_offset_deg(run: RunFile, ours: list[LeanSteerEstimate]) -> float:
    """Mean of our roll minus the on-board roll (deg), on the on-board rows (finite ones)."""
    onboard = [m for m in run.topic("/onboard/estimate")
               if isinstance(m, LeanSteerEstimate) and math.isfinite(m.roll_rad)]
    t_on = np.array([m.t_s for m in onboard])
    mine = np.interp(t_on, [m.t_s for m in ours], [m.roll_rad for m in ours])
    return math.degrees(float(np.mean(mine - np.array([m.roll_rad for m in onboard]))))


@pytest.mark.reference
@pytest.mark.parametrize("session", BIKE)
def test_the_red_bike_roll_offset_is_gone(shared_reference: Path, configs_dir: Path, tmp_path: Path,
                                          session: str) -> None:
    """Our roll minus the on-board roll on the red bike's logs: mean within 1 deg.

    The offset (+1.6 and +4.0 deg, following the IMU height) came from our a_y
    model, which read a static tilt through g (1 - h_imu / h), -0.18 g at the bike's
    0.615 m (docs/autobike.md, "Findings"); a_y now takes the roll acceleration as
    zero-mean noise and reads a static tilt through g. Bound: 1 deg, the on-board filter's own
    departure from the static tilt asin(a_y / g) standing still (1 s means up to 1.0 and
    1.3 deg; on average +0.43 and +0.16 deg): agreement within the reference's own error.
    Measured -0.21 and -0.11 deg; with the old a_y model +1.57 and +4.04 deg.

    The logged a_y is already free of the configuration's accelerometer bias (LabVIEW
    removes it before logging; ``configs/bicycle-red.yaml``): removing its 0.5797 m/s^2
    once more must move our mean roll down, towards asin(0.5797 / g) = 3.39 deg; the old
    model moved it UP by 6.2 deg (the gain's sign flips above the centre of mass and
    1 / 0.18 amplifies it). Bound: between half and all of 3.39 deg. Not all of it: the
    filter's model has no support, and standing still it balances the tilt a_y shows against
    the fall its dynamics predict (measured 2.52 and 2.47 deg with the fix).
    """
    config = load_config(configs_dir / "bicycle-red.yaml")
    folder = shared_reference / "autobike-sessions" / session
    import_autobike(folder, config, tmp_path / "bike.mcap")
    run = read_run(tmp_path / "bike.mcap")
    result = replay_run(run, config)
    ours = [m for m in result.estimates if isinstance(m, LeanSteerEstimate)]
    offset = _mean_roll_offset_deg(run, ours)
    print(f"\n{session}: mean(ours - on-board roll) {offset:+.2f} deg; RMS {result.metrics.roll_rms_deg:.2f} deg, "
          f"above 0.3 Hz {result.metrics.roll_rms_above_0_3_hz_deg:.2f} deg")
    assert abs(offset) < 1.0
    bias = float(parse_labview_xml((folder / "configuration.xml").read_text())["Accelerometer Bias/Y (m/s)"])
    assert bias == pytest.approx(0.5797)
    twice = RunFile(
        config=run.config, metadata=run.metadata, epoch_ns=run.epoch_ns,
        messages=[
            (t, m.model_copy(update={"accel_m_s2": (m.accel_m_s2[0], m.accel_m_s2[1] - bias, m.accel_m_s2[2])}))
            if isinstance(m, ImuSample) else (t, m)
            for t, m in run.messages
        ],
    )
    shifted = _mean_roll_offset_deg(twice, [m for m in replay_run(twice, config).estimates
                                           if isinstance(m, LeanSteerEstimate)])
    expected = math.degrees(math.asin(bias / G_STANDARD_M_S2))
    print(f"with the bias removed twice {shifted:+.2f} deg (moved {offset - shifted:.2f}, asin(b/g) {expected:.2f})")
    assert 0.5 * expected < offset - shifted <= expected

"""Autobike log import: the shared logs of both vehicles as our runs; what real logs contain is a warning."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from core.autobike.data_log import parse_data_log
from core.autobike.errors import AutobikeFileError
from core.autobike.log_import import import_autobike
from core.autobike.mcap_io import read_run
from core.cli import main
from core.config import load_config
from core.messages import GnssFix, ImuSample, LeanSteerEstimate, SteeringReading
from core.runtime import foxglove

BIKE = "autobike-sessions/red-bike-2023-06-02-115810"
SCOOTER = "autobike-logs/escooter-test-session-01-06-data2.csv"


@pytest.mark.reference
def test_a_red_bike_folder_becomes_a_run(shared_reference: Path, configs_dir: Path, tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "bike.mcap"
    assert main(["import", "autobike", str(shared_reference / BIKE), "--config",
                 str(configs_dir / "bicycle-red.yaml"), "--out", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["rows"] == 4561 and summary["duration_s"] == pytest.approx(45.6, abs=0.01)
    assert summary["counts"]["/imu"] == summary["counts"]["/steering"] == 4561
    assert summary["events"] == 5 and summary["files"]["configuration"] == "configuration.xml"
    assert any("radians" in w for w in summary["warnings"])
    run = read_run(out)
    assert run.config.name == load_config(configs_dir / "bicycle-red.yaml").name
    assert "autobike.configuration" in run.metadata and "scooterdeck.import" in run.metadata
    fix = next(m for m in run.topic("/gnss") if isinstance(m, GnssFix))
    assert 57.6 < fix.lat_deg < 57.8 and 11.9 < fix.lon_deg < 12.1  # Gothenburg, from radians
    assert len(run.topic("/gnss/fix")) == len(run.topic("/gnss"))
    logs = [m for m in run.topic("/log") if isinstance(m, foxglove.Log)]
    assert any("Run started" in m.message for m in logs)
    assert any(m.level == foxglove.LogLevel.ERROR and "GNSS" in m.message for m in logs)
    assert run.topic("/onboard/estimate") and run.topic("/tf")
    # the bike's encoder counts our way (sign +1): the steering angle is the logged one
    steer = [m for m in run.topic("/steering") if isinstance(m, SteeringReading)]
    onboard = [m for m in run.topic("/onboard/estimate") if isinstance(m, LeanSteerEstimate)]
    assert steer[2000].angle_rad == pytest.approx(onboard[2000].steer_rad, abs=0.02)


@pytest.mark.reference
def test_the_scooter_csv_with_its_dead_wheel_speed(shared_reference: Path, configs_dir: Path, tmp_path: Path) -> None:
    result = import_autobike(shared_reference / SCOOTER, load_config(configs_dir / "escooter.yaml"),
                             tmp_path / "s.mcap")
    assert any("dead" in w and "GNSS speed" in w for w in result.warnings)
    assert any("gap" in w for w in result.warnings)  # a 170 ms gap in this log
    run = read_run(tmp_path / "s.mcap")
    drive = run.topic("/drive")
    assert max(m.wheel_speed_rad_s for m in drive) * 0.1079 == pytest.approx(1.389, abs=0.01)
    # the scooter's encoder counts the other way (sign -1)
    steer = [m for m in run.topic("/steering") if isinstance(m, SteeringReading)]
    onboard = [m for m in run.topic("/onboard/estimate") if isinstance(m, LeanSteerEstimate)]
    assert steer[1000].angle_rad == pytest.approx(-onboard[1000].steer_rad, abs=0.02)
    imu = [m for m in run.topic("/imu") if isinstance(m, ImuSample)]
    assert imu[0].accel_m_s2[2] == pytest.approx(9.80665)


@pytest.fixture
def sample(shared_reference: Path) -> list[str]:
    return (shared_reference / SCOOTER).read_text().splitlines()[:400]


def test_what_real_logs_contain_are_warnings(sample: list[str]) -> None:
    head, rows = sample[0], sample[1:]
    text = "\n".join([head, *rows[:100], rows[99], *rows[100:200]]) + "\n" + rows[200][:15]  # repeat, truncated end
    log = parse_data_log(text)
    assert any("repeated row" in w for w in log.warnings)
    assert any("truncated" in w for w in log.warnings)
    # a clock reset: time goes back in the middle
    reset = [*rows[:150]]
    for r in rows[150:250]:
        f = r.split(",")
        f[7] = str(int(f[7]) - 1_000_000)
        reset.append(",".join(f))
    log = parse_data_log("\n".join([head, *reset]))
    assert any("time went back" in w for w in log.warnings)
    assert all(b > a for a, b in zip(log.t_s, log.t_s[1:], strict=False))
    # missing rows
    log = parse_data_log("\n".join([head, *rows[:100], *rows[150:250]]))
    assert any("gap" in w and "missing" in w for w in log.warnings)


def test_garbage_is_an_error_and_writes_nothing(sample: list[str], tmp_path: Path, configs_dir: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run.mcap"
    cases = {
        "columns.csv": ("a,b,c\n1,2,3\n", "missing column"),
        "binary.csv": ("\x00\x01" * 100, "NUL"),
        "empty.csv": ("", "empty"),
        "header-only.csv": (sample[0] + "\n", "no data rows"),
        "mostly-bad.csv": ("\n".join([sample[0], *(["x,y"] * 50), *sample[1:20]]), "do not parse"),
    }
    for name, (text, message) in cases.items():
        f = tmp_path / name
        f.write_text(text, encoding="latin-1")
        code = main(["import", "autobike", str(f), "--config", str(configs_dir / "escooter.yaml"), "--out", str(out)])
        assert code == 2, name
        assert message in capsys.readouterr().err, name
        assert not out.exists() and not list(tmp_path.glob(".*partial"))
    assert main(["import", "autobike", str(tmp_path / "nothing"), "--config", str(configs_dir / "escooter.yaml"),
                 "--out", str(out)]) == 2
    with pytest.raises(AutobikeFileError, match="missing column"):
        parse_data_log("Time (ms),Gyroscope X (rad/s)\n1,2\n")
    assert math.isfinite(parse_data_log("\n".join(sample[:50])).duration_s)

"""LabVIEW configuration.xml: the shared files give valid configs carrying their values in our units."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from core.autobike.errors import AutobikeFileError
from core.autobike.labview_config import import_labview, parse_labview_xml
from core.cli import main
from core.config import load_config

SESSIONS = ["red-bike-2023-06-02-105059", "red-bike-2023-06-02-115810", "astazero-2024-08-29-rosette-r10"]


@pytest.mark.reference
@pytest.mark.parametrize("session", SESSIONS)
def test_import_labview_on_the_shared_files(
    shared_reference: Path, configs_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], session: str
) -> None:
    xml = shared_reference / "autobike-sessions" / session / "configuration.xml"
    values = parse_labview_xml(xml.read_text())
    out = tmp_path / "new.yaml"
    assert main(["config", "import-labview", str(xml), "--base", str(configs_dir / "bicycle-red.yaml"),
                 "--out", str(out), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    cfg = load_config(out)  # valid
    # units converted: rad -> deg, us -> s, motor rpm -> steer rate at the axis
    assert cfg.vehicle.lambda_deg == pytest.approx(math.degrees(values["lambda"]))  # type: ignore[arg-type]
    assert cfg.vehicle.lambda_deg == pytest.approx(70.0, abs=1e-6)
    assert cfg.motors.steering is not None and cfg.motors.drive is not None
    assert cfg.motors.steering.max_steer_angle_deg == pytest.approx(math.degrees(0.7), abs=1e-5)
    assert cfg.safety.steer_stop_limit_deg == pytest.approx(math.degrees(0.7), abs=1e-5)
    assert cfg.motors.steering.max_steer_rate_rad_s == pytest.approx(4000 * 2 * math.pi / 60 / 111, rel=1e-6)
    assert cfg.motors.steering.gearbox_ratio == 111 and cfg.motors.steering.encoder_counts_per_rev == 500
    assert cfg.tasks.imu_period_s == cfg.tasks.control_period_s == 0.01
    assert cfg.tasks.telemetry_period_s == 0.1
    assert cfg.vehicle.lr_m == 0.4964 and cfg.vehicle.lf_m == 0.5986 and cfg.vehicle.r_wheel_m == 0.35
    assert cfg.control.balance is not None
    assert cfg.control.balance.kp == values["Balancing Controller/Kp (/s)"]
    assert cfg.calibration.accel.offset_y_m_s2 == values["Accelerometer Bias/Y (m/s)"]
    assert cfg.calibration.gyro.bias_z_rad_s == values["Gyroscope Bias/Z (m/s)"]
    assert cfg.calibration.gyro.method == "gyro-calibration" and cfg.calibration.gyro.obtained_at is not None
    # the contradictions are reported, and the one the equations use is taken
    text = " ".join(report["contradictions"])
    assert "Fork Angle" in text and "lambda was taken" in text and "Wheelbase" in text
    not_placed = {n["labview"]: n["reason"] for n in report["not_placed"]}
    assert {"k1", "k2", "e1_max", "Drive Motor Gear Ratio", "Fork Angle (rad)"} <= set(not_placed)
    placed = {p["labview"] for p in report["placed"]}
    assert placed | set(not_placed) == set(values)  # every field is accounted for
    if session.startswith("astazero"):
        assert {"Vmin", "Vmax", "Ad_tmin", "Ad_tmax"} <= set(not_placed)


def test_bad_xml_is_refused_and_nothing_written(
    configs_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "new.yaml"
    cases = {
        "truncated.xml": ("<?xml version='1.0'?><LVData><Cluster><Name>Configuration</Name>", "not valid XML"),
        "other.xml": ("<root><a>1</a></root>", "not a LabVIEW data file"),
        "bomb.xml": ('<!DOCTYPE x [<!ENTITY a "aaaa">]><LVData>&a;</LVData>', "DOCTYPE"),
        "binary.xml": ("\x00\x01\x02", "NUL"),
        "nan.xml": ("<LVData><DBL><Name>lr</Name><Val>abc</Val></DBL></LVData>", "lr: 'abc' is not a number"),
    }
    for name, (text, message) in cases.items():
        f = tmp_path / name
        f.write_bytes(text.encode())
        code = main(["config", "import-labview", str(f), "--base", str(configs_dir / "bicycle-red.yaml"),
                     "--out", str(out)])
        assert code == 2, name
        assert message in capsys.readouterr().err, name
        assert not out.exists() and not list(tmp_path.glob(".*partial"))


def test_an_out_of_range_value_is_a_config_error(configs_dir: Path) -> None:
    from core.config import ConfigError

    values = {"lr": 5.0}  # vehicle.lr_m allows up to 3 m
    with pytest.raises(ConfigError, match=r"vehicle\.lr_m"):
        import_labview(values, load_config(configs_dir / "bicycle-red.yaml"))
    with pytest.raises(AutobikeFileError):
        parse_labview_xml("<LVData></LVData>")

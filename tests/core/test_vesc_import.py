"""``scooterdeck config import-vesc`` on the Autobike VESC Tool exports (../shared), and on bad input."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from core.config import ConfigError, load_config
from core.vesc_import import import_vesc
from scooterdeck.cli import main

CONFIGS = Path(__file__).resolve().parents[2] / "configs"

# (vehicle dir, base config, the values in that VESCMOTOR.xml)
CASES = [
    ("scooter", "escooter.yaml", {"max_current_a": 46.9, "max_brake_current_a": 46.9, "max_input_current_a": 100.0,
                                  "max_regen_input_current_a": 100.0, "battery_cut_start_v": 34.0,
                                  "battery_cut_end_v": 30.0, "wheel_diameter_m": 0.083}),
    ("red-bike", "bicycle-red.yaml", {"max_current_a": 66.53, "max_brake_current_a": 66.53,
                                      "max_input_current_a": 99.0, "max_regen_input_current_a": 60.0,
                                      "battery_cut_start_v": 20.4, "battery_cut_end_v": 18.0,
                                      "wheel_diameter_m": 0.35}),
]


@pytest.mark.parametrize(("vehicle", "base", "expected"), CASES, ids=[c[0] for c in CASES])
def test_import_of_the_shared_exports_gives_a_valid_config_with_their_limits(
    shared_reference: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str],
    vehicle: str, base: str, expected: dict[str, float],
) -> None:
    src = shared_reference / "vesc-configs" / vehicle
    out = tmp_path / "new.yaml"
    args = ["config", "import-vesc", str(src / "VESCMOTOR.xml"), str(src / "VESCAPP.xml"),
            "--base", str(CONFIGS / base), "--out", str(out), "--json"]
    assert main(args) == 0
    report = json.loads(capsys.readouterr().out)
    drive = load_config(out).motors.drive  # the written file is a valid config
    assert drive is not None
    for name, value in expected.items():
        assert getattr(drive, name) == pytest.approx(value), name
    # both exports: 14 poles, gear 2.769, +-100000 erpm, 85/100 degC
    assert (drive.motor_poles, drive.gear_ratio, drive.max_erpm, drive.max_reverse_erpm) == (14, 2.769, 1e5, 1e5)
    assert (drive.fet_temp_start_c, drive.fet_temp_end_c, drive.motor_temp_start_c, drive.motor_temp_end_c) == (
        85.0, 100.0, 85.0, 100.0)
    mapped = {m["path"]: m for m in report["mapped"]}
    assert len(mapped) == 15
    assert mapped["motors.drive.max_brake_current_a"]["source_value"] < 0  # converted to a magnitude
    left = {x["setting"] for x in report["left"]}
    assert {"l_abs_current_max", "l_min_vin", "controller_id", "timeout_msec"} <= left
    assert report["ignored_settings"] > 100
    # everything not under motors.drive is the base's
    base_cfg = load_config(CONFIGS / base)
    assert load_config(out).model_copy(update={"motors": base_cfg.motors}) == base_cfg
    # the human-readable form says the same
    out2 = tmp_path / "again.yaml"
    assert main([*args[:-3], "--out", str(out2)]) == 0
    text = capsys.readouterr().out
    assert "motors.drive.battery_cut_end_v" in text and "left:" in text and "<controller_id>" in text


def test_the_scooter_export_warns_about_its_wheel_and_direction(shared_reference: Path) -> None:
    src = shared_reference / "vesc-configs" / "scooter"
    result = import_vesc(load_config(CONFIGS / "escooter.yaml"), src / "VESCMOTOR.xml", src / "VESCAPP.xml")
    text = " ".join(result.warnings)
    assert "wheel diameter 0.083 m" in text and "inverts the motor direction" in text


def _edited(shared_reference: Path, tmp_path: Path, old: str, new: str) -> Path:
    text = (shared_reference / "vesc-configs" / "scooter" / "VESCMOTOR.xml").read_text()
    assert old in text
    path = tmp_path / "VESCMOTOR.xml"
    path.write_text(text.replace(old, new))  # every occurrence (opening and closing tags)
    return path


@pytest.mark.parametrize(
    ("old", "new", "words"),
    [
        ("<l_current_max>46.9<", "<l_current_max>fast<", ["<l_current_max>", "'fast'", "not a number"]),
        ("<l_current_max>46.9<", "<l_current_max>500<", ["motors.drive.max_current_a", "<l_current_max>", "200"]),
        ("<si_motor_poles>14<", "<si_motor_poles>14.5<", ["<si_motor_poles>", "whole number"]),
        ("<l_battery_cut_end>30<", "<l_battery_cut_end>36<", ["battery_cut_end_v", "below battery_cut_start_v"]),
        ("MCConfiguration>", "APPConfiguration>", ["expected <MCConfiguration>", "VESCAPP.xml"]),
        ("</MCConfiguration>", "", ["not valid XML"]),
    ],
    ids=["not-a-number", "out-of-range", "fractional-poles", "cut-off-order", "wrong-file", "broken-xml"],
)
def test_bad_input_is_named_and_nothing_is_written(
    shared_reference: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], old: str, new: str,
    words: list[str],
) -> None:
    motor = _edited(shared_reference, tmp_path, old, new)
    out = tmp_path / "new.yaml"
    out.write_text("precious\n")
    code = main(["config", "import-vesc", str(motor), "--base", str(CONFIGS / "escooter.yaml"), "--out", str(out)])
    assert code == 2
    err = capsys.readouterr().err
    assert all(w in err for w in words), err
    assert "nothing written" in err
    assert out.read_text() == "precious\n"
    assert [p.name for p in tmp_path.iterdir()] != [] and not any(p.suffix == ".tmp" for p in tmp_path.iterdir())


def test_a_base_without_a_drive_motor_is_refused(shared_reference: Path, tmp_path: Path) -> None:
    src = shared_reference / "vesc-configs" / "scooter" / "VESCMOTOR.xml"
    with pytest.raises(ConfigError, match="no drive motor"):
        import_vesc(load_config(CONFIGS / "segway.yaml"), src)
    out = tmp_path / "x.yaml"
    assert main(["config", "import-vesc", str(src), "--base", str(CONFIGS / "segway.yaml"),
                 "--out", str(out), "--json"]) == 2
    assert not out.exists()


def test_an_unwritable_output_is_an_error_and_leaves_nothing(
    shared_reference: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    src = shared_reference / "vesc-configs" / "scooter" / "VESCMOTOR.xml"
    out = tmp_path / "adir"
    out.mkdir()  # a directory where the file should go
    assert main(["config", "import-vesc", str(src), "--base", str(CONFIGS / "escooter.yaml"), "--out", str(out)]) == 2
    assert "cannot write" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == [out] and list(out.iterdir()) == []

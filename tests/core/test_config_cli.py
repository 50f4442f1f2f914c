"""``scooterdeck config validate|schema|diff`` through the real entry point."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from scooterdeck.cli import main

CONFIGS = Path(__file__).resolve().parents[2] / "configs"


def test_validate_shipped_configs(capsys: pytest.CaptureFixture[str]) -> None:
    files = [str(p) for p in sorted(CONFIGS.glob("*.yaml"))]
    assert main(["config", "validate", *files]) == 0
    out = capsys.readouterr().out
    assert out.count(": valid") == len(files)


def test_validate_reports_field_value_unit_and_range(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    text = (CONFIGS / "escooter.yaml").read_text().replace("h_m: 0.23 ", "h_m: -4 ")
    bad = tmp_path / "bad.yaml"
    bad.write_text(text)
    before = bad.read_bytes()
    assert main(["config", "validate", "--json", str(bad)]) == 1
    (result,) = json.loads(capsys.readouterr().out)
    assert result["valid"] is False
    (error,) = result["errors"]
    assert error["path"] == "vehicle.h_m"
    assert error["value"] == -4 and error["unit"] == "m" and "3.0" in error["allowed"]
    assert bad.read_bytes() == before  # validation never touches the file
    assert main(["config", "validate", str(bad)]) == 1
    assert "vehicle.h_m" in capsys.readouterr().out


def test_validate_unreadable_and_non_yaml(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    junk = tmp_path / "junk.yaml"
    junk.write_text("a: [unclosed\n")
    assert main(["config", "validate", str(junk), str(tmp_path / "missing.yaml")]) == 1
    out = capsys.readouterr().out
    assert "not valid YAML" in out and "cannot read" in out


def test_schema_and_diff(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["config", "schema"]) == 0
    schema = json.loads(capsys.readouterr().out)
    assert schema["title"] == "ScooterdeckConfig"
    a, b = str(CONFIGS / "escooter.yaml"), str(CONFIGS / "bicycle-red.yaml")
    assert main(["config", "diff", "--json", a, b]) == 0
    paths = {c["path"] for c in json.loads(capsys.readouterr().out)}
    assert {"vehicle.kind", "vehicle.m_kg", "control.active"} <= paths


def test_console_script_runs() -> None:
    exe = Path(sys.executable).parent / "scooterdeck"
    proc = subprocess.run([str(exe), "config", "validate", str(CONFIGS / "segway.yaml")],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr

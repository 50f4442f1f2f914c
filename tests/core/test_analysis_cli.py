"""``scooterdeck com|eig|vmin`` through scooterdeck.cli.main: JSON, tables, and clear errors with exit code 2."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from scooterdeck.cli import main

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
ESCOOTER = str(CONFIGS / "escooter.yaml")
BIKE = str(CONFIGS / "bicycle-red.yaml")
BENCHMARK = str(CONFIGS / "benchmark-bicycle.yaml")
SEGWAY = str(CONFIGS / "segway.yaml")


def _json(capsys: pytest.CaptureFixture[str], argv: list[str]) -> object:
    assert main(argv) == 0
    return json.loads(capsys.readouterr().out)


def test_com_json_reproduces_the_thesis(capsys: pytest.CaptureFixture[str]) -> None:
    data = _json(capsys, ["com", "--config", ESCOOTER, "--json"])
    assert set(data) == {"mass_kg", "a_m", "h_m"}  # type: ignore[arg-type]
    assert data["a_m"] == pytest.approx(0.4401, abs=5e-5)  # type: ignore[index]
    assert data["h_m"] == pytest.approx(0.2352, abs=5e-5)  # type: ignore[index]
    data = _json(capsys, ["com", "--config", ESCOOTER, "--add-mass", "10", "--at", "0.44,0.45", "--json"])
    assert data == {
        "mass_kg": pytest.approx(27.8), "a_m": pytest.approx(0.44, abs=5e-3), "h_m": pytest.approx(0.31, abs=5e-3)
    }


def test_com_accepts_several_added_masses(capsys: pytest.CaptureFixture[str]) -> None:
    data = _json(capsys, ["com", "--config", ESCOOTER, "--add-mass", "5", "--at", "0.44,0.45",
                          "--add-mass", "5", "--at", "0.44,0.45", "--json"])
    assert data["h_m"] == pytest.approx(0.31, abs=5e-3)  # type: ignore[index]


def test_com_table(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["com", "--config", ESCOOTER]) == 0
    out = capsys.readouterr().out
    assert "17.8000 kg" in out and "0.4401 m" in out and "0.2352 m" in out


def test_eig_json_for_the_benchmark(capsys: pytest.CaptureFixture[str]) -> None:
    data = _json(capsys, ["eig", "--config", BENCHMARK, "--speeds", "0:10:1", "--critical-speeds", "--json"])
    assert isinstance(data, dict)
    assert [row["speed_m_s"] for row in data["speeds"]] == [float(v) for v in range(11)]
    at5 = data["speeds"][5]["eigenvalues"]
    assert len(at5) == 4 and all(len(pair) == 2 for pair in at5)
    assert at5[0] == pytest.approx([-0.32286642900409, 0.0], abs=1e-10)
    assert data["weave_speed_m_s"] == pytest.approx(4.292382536341, abs=1e-8)
    assert data["capsize_speed_m_s"] == pytest.approx(6.024262015388, abs=1e-8)


def test_eig_without_critical_speeds_has_only_speeds(capsys: pytest.CaptureFixture[str]) -> None:
    data = _json(capsys, ["eig", "--config", BENCHMARK, "--speeds", "1:2:0.5", "--json"])
    assert list(data) == ["speeds"]  # type: ignore[arg-type]
    assert [r["speed_m_s"] for r in data["speeds"]] == [1.0, 1.5, 2.0]  # type: ignore[index]


def test_eig_for_a_lean_steer_config(capsys: pytest.CaptureFixture[str]) -> None:
    data = _json(capsys, ["eig", "--config", ESCOOTER, "--speeds", "0.5:5:0.5", "--critical-speeds", "--json"])
    assert isinstance(data, dict)
    assert len(data["speeds"][0]["eigenvalues"]) == 3
    assert 1.5 < data["weave_speed_m_s"] < 2.2
    assert data["capsize_speed_m_s"] == pytest.approx(0.7504, abs=1e-3)  # the trail speed


def test_eig_table_names_the_model(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["eig", "--config", BENCHMARK, "--speeds", "4:7:1", "--critical-speeds"]) == 0
    out = capsys.readouterr().out
    assert "Whipple" in out and "4.292382536341 m/s" in out and "6.024262015388 m/s" in out
    assert "-0.775342 + 4.464868i" in out


def test_eig_critical_speeds_none_in_range(capsys: pytest.CaptureFixture[str]) -> None:
    data = _json(capsys, ["eig", "--config", BENCHMARK, "--speeds", "0:3:1", "--critical-speeds", "--json"])
    assert data["weave_speed_m_s"] is None and data["capsize_speed_m_s"] is None  # type: ignore[index]


def test_vmin(capsys: pytest.CaptureFixture[str]) -> None:
    assert _json(capsys, ["vmin", "--config", ESCOOTER, "--k2", "3", "--json"]) == {
        "min_stable_speed_m_s": pytest.approx(1.70, abs=5e-3)
    }
    assert _json(capsys, ["vmin", "--config", BIKE, "--k2", "3", "--json"]) == {
        "min_stable_speed_m_s": pytest.approx(1.89, abs=5e-3)
    }
    assert main(["vmin", "--config", ESCOOTER, "--k2", "3"]) == 0
    assert "1.6963 m/s" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["eig", "--config", ESCOOTER, "--speeds", "fast"], "START:STOP:STEP"),
        (["eig", "--config", ESCOOTER, "--speeds=0:4:-1"], "STEP must be positive"),
        (["eig", "--config", SEGWAY, "--speeds", "0:4:1"], "segway"),
        (["vmin", "--config", SEGWAY, "--k2", "3"], "lean-steer"),
        (["vmin", "--config", ESCOOTER, "--k2", "-3"], "positive"),
        (["vmin", "--config", ESCOOTER, "--k2", "three"], "not a number"),
        (["com", "--config", SEGWAY], "segway"),
        (["com", "--config", BIKE], "com_parts"),
        (["com", "--config", ESCOOTER, "--add-mass", "10"], "--at"),
        (["com", "--config", ESCOOTER, "--add-mass", "10", "--at", "0.44"], "X,Y"),
        (["com", "--config", ESCOOTER, "--add-mass", "-1", "--at", "0.4,0.4"], "positive"),
        (["com", "--config", "/nonexistent/config.yaml"], "cannot read"),
    ],
)
def test_bad_input_is_a_clear_error_with_exit_code_2(
    capsys: pytest.CaptureFixture[str], argv: list[str], message: str
) -> None:
    assert main(argv) == 2
    captured = capsys.readouterr()
    assert message in captured.err
    assert "Traceback" not in captured.err and captured.out == ""

"""``scooterdeck run``: the headless loop prints its statistics and the path of a valid recording."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from mcap.reader import make_reader
from runtime_testkit import REPO

from scooterdeck.cli import main


def test_run_prints_loop_statistics_and_the_recording(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["run", "--config", str(REPO / "configs" / "escooter.yaml"), "--duration", "2.5",
                 "--out", str(tmp_path), "--isolation", "thread", "--calibrate", "0.5", "--speed", "2.0", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert code == 0, out["start_refused"]
    loop = out["loop"]
    assert loop["cycles"] > 0 and loop["period_s"] == 0.01
    assert loop["lateness_max_s"] >= loop["lateness_p99_s"] >= loop["lateness_p50_s"] >= 0.0
    states = [e["state"] for e in out["events"]]
    assert "CALIBRATING" in states and "RUNNING" in states and states[-1] == "READY"
    path = Path(out["recording"])
    assert path.parent == tmp_path
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None and summary.statistics.message_count > 100


def test_run_refuses_a_start_without_calibration(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["run", "--config", str(REPO / "configs" / "escooter.yaml"), "--duration", "1.5",
                 "--out", str(tmp_path), "--isolation", "thread", "--speed", "2.0"])
    text = capsys.readouterr().out
    assert code == 1
    assert "start refused: not ready: no gyro calibration" in text
    assert "recording: " in text and "lateness p50" in text


def test_run_rejects_bad_arguments(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["run", "--config", str(tmp_path / "missing.yaml"), "--duration", "1"]) == 2
    assert main(["run", "--config", str(REPO / "configs" / "escooter.yaml"), "--duration", "0"]) == 2

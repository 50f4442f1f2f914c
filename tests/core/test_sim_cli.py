"""``scooterdeck sim`` and ``scooterdeck sweep``: arguments, JSON fields, recording, errors."""

from __future__ import annotations

import io
import json
from pathlib import Path

import pytest

from scooterdeck.cli import main
from scooterdeck.commands.sim import speed_range

CONFIGS = Path(__file__).parents[2] / "configs"
STOP_FIELDS = {"stop_state", "stop_reason"}  # the supervisor's first stop (it is in the loop)
LEAN_FIELDS = {"fell", "max_abs_roll_deg", "rms_lateral_error_m", "settling_time_s", "overshoot_deg", "duration_s",
               *STOP_FIELDS}
SEGWAY_FIELDS = {"fell", "max_abs_pitch_deg", "settling_time_s", "overshoot_deg", "duration_s", *STOP_FIELDS}


def run_json(capsys: pytest.CaptureFixture[str], *args: str) -> dict:
    assert main(list(args)) == 0
    out = capsys.readouterr()
    assert out.err == ""  # no progress bar with --json (nor off a terminal)
    return json.loads(out.out)


def test_sim_lean_steer_json(capsys: pytest.CaptureFixture[str]) -> None:
    data = run_json(
        capsys,
        "sim",
        "--config",
        str(CONFIGS / "escooter.yaml"),
        "--controller",
        "cascade",
        "--speed",
        "3",
        "--trajectory",
        "line",
        "--initial-roll-deg",
        "4",
        "--duration",
        "3",
        "--seed",
        "2",
        "--json",
    )
    assert set(data) == LEAN_FIELDS
    assert data["fell"] is False and data["duration_s"] == pytest.approx(3.0)
    assert data["stop_state"] is None and data["stop_reason"] is None  # the supervisor never stopped it
    assert data["max_abs_roll_deg"] >= 4.0 - 1e-6


def test_sim_segway_json_and_text(capsys: pytest.CaptureFixture[str]) -> None:
    data = run_json(
        capsys,
        "sim",
        "--config",
        str(CONFIGS / "segway.yaml"),
        "--controller",
        "pole-placement",
        "--initial-pitch-deg",
        "8",
        "--duration",
        "2",
        "--json",
    )
    assert set(data) == SEGWAY_FIELDS and data["max_abs_pitch_deg"] >= 8.0 - 1e-6
    assert main(["sim", "--config", str(CONFIGS / "segway.yaml"), "--duration", "1"]) == 0
    text = capsys.readouterr().out
    assert "max_abs_pitch_deg" in text and "backstepping" in text


def test_sim_refuses_bad_arguments(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sim", "--config", str(CONFIGS / "segway.yaml"), "--initial-roll-deg", "3"]) == 2
    assert main(["sim", "--config", str(CONFIGS / "escooter.yaml"), "--initial-pitch-deg", "3"]) == 2
    assert main(["sim", "--config", str(CONFIGS / "escooter.yaml"), "--controller", "backstepping"]) == 2
    assert main(["sim", "--config", str(CONFIGS / "benchmark-bicycle.yaml")]) == 2
    assert main(["sim", "--config", "/nonexistent.yaml"]) == 2
    err = capsys.readouterr().err
    assert "error:" in err
    # the supervisor's start checks apply to a simulated start: 15 deg is beyond the 10 deg start limit
    assert main(["sim", "--config", str(CONFIGS / "segway.yaml"), "--initial-pitch-deg", "15", "--json"]) == 1
    err = capsys.readouterr().err
    assert "refused the start" in err and "exceeds the start limit 10 deg" in err
    with pytest.raises(SystemExit):
        main(["sim", "--config", str(CONFIGS / "escooter.yaml"), "--initial-roll-deg", "1", "--initial-pitch-deg", "1"])


def test_sim_out_records_mcap_or_says_it_cannot(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run.mcap"
    code = main(["sim", "--config", str(CONFIGS / "segway.yaml"), "--duration", "1", "--out", str(out), "--json"])
    assert code == 0, capsys.readouterr().err
    from mcap.reader import make_reader

    with out.open("rb") as f:
        reader = make_reader(f)
        topics = {ch.topic for ch in reader.get_summary().channels.values()}  # type: ignore[union-attr]
        count = sum(1 for _ in reader.iter_messages(topics=["/sim/truth"]))
    assert {"/imu", "/wheels", "/estimate", "/controller", "/cmd/wheels", "/sim/truth"} <= topics
    assert count == 201  # 1 s at 200 Hz, both ends


def test_speed_range() -> None:
    assert speed_range(0.5, 1.0, 0.25) == [0.5, 0.75, 1.0]
    assert speed_range(0.5, 0.9, 0.25) == [0.5, 0.75]
    with pytest.raises(ValueError):
        speed_range(1.0, 0.5, 0.1)


def test_sweep_speed_json(capsys: pytest.CaptureFixture[str]) -> None:
    cmd = ["sweep", "speed", "--config", str(CONFIGS / "escooter.yaml")]
    # the balancing loop alone (--no-follow), true state: below the linear boundary (1.82 m/s) it falls
    grid = ["--from", "1.0", "--to", "3.0", "--step", "1.0"]
    data = run_json(capsys, *cmd, *grid, "--duration", "8", "--ideal", "--no-follow", "--json")
    assert [s["speed_m_s"] for s in data["speeds"]] == [1.0, 2.0, 3.0]
    assert set(data["speeds"][0]) == {"speed_m_s", "stable", "fell", "fall_time_s", "max_abs_angle_deg"}
    assert [(s["stable"], s["fell"]) for s in data["speeds"]] == [(False, True), (True, False), (True, False)]
    assert data["min_stable_speed_m_s"] == 2.0
    # the full cycle (default): the same shape
    full = run_json(capsys, *cmd, "--from", "2.5", "--to", "2.5", "--step", "1", "--duration", "1", "--json")
    assert set(full) == set(data) and set(full["speeds"][0]) == set(data["speeds"][0])


def test_sweep_help_states_the_verdicts(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["sweep", "speed", "--help"])
    text = capsys.readouterr().out
    assert "fell" in text and "stable" in text and "max_roll_deg" in text and "twin" in text
    assert "--scheduler" in text and "--ideal" in text and "--no-follow" in text


def test_sweep_gains_json_and_table(capsys: pytest.CaptureFixture[str]) -> None:
    cfg = str(CONFIGS / "escooter.yaml")
    args = ["--kp", "1.3", "--kd", "1.2,3", "--speed", "2.5", "--duration", "8", "--ideal", "--no-follow"]
    data = run_json(capsys, "sweep", "gains", "--config", cfg, *args, "--json")
    assert data["speed_m_s"] == 2.5 and data["controller"] == "pd"
    # the linear boundary at P 1.3 and 2.5 m/s is D = 1.46 (docs/control.md)
    assert [(g["kp"], g["kd"], g["stable"]) for g in data["grid"]] == [(1.3, 1.2, False), (1.3, 3.0, True)]
    table = ["--kp", "1,2", "--kd", "3", "--speed", "2.5", "--duration", "1"]
    assert main(["sweep", "gains", "--config", cfg, *table]) == 0
    assert "kp \\ kd" in capsys.readouterr().out
    segway = str(CONFIGS / "segway.yaml")
    assert main(["sweep", "gains", "--config", segway, "--kp", "1", "--kd", "1", "--speed", "1"]) == 2
    assert main(["sweep", "gains", "--config", cfg, "--kp", "x", "--kd", "1", "--speed", "1"]) == 2
    assert main(["sweep", "speed", "--config", cfg, "--from", "1", "--to", "2", "--step", "1", "--workers", "0"]) == 2
    assert "--workers" in capsys.readouterr().err


def test_progress_bar_only_on_a_terminal(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    class Tty(io.StringIO):
        def isatty(self) -> bool:
            return True

    one = ["sweep", "speed", "--config", str(CONFIGS / "escooter.yaml"), "--from", "2", "--to", "2.5", "--step", "0.5"]
    for extra, unit in ((["--ideal"], "sim s"), ([], "run")):
        fake = Tty()
        monkeypatch.setattr("sys.stderr", fake)
        assert main([*one, "--duration", "1", *extra]) == 0
        assert unit in fake.getvalue()  # tqdm drew its bar on the terminal
        fake2 = Tty()
        monkeypatch.setattr("sys.stderr", fake2)
        assert main([*one, "--duration", "1", *extra, "--json"]) == 0
        assert fake2.getvalue() == ""


def test_sim_out_has_the_foxglove_views_valid_against_foxglove_schemas(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], shared_reference: Path
) -> None:
    """The recording goes through the runtime's recorder tap: /tf, /gnss/fix and /log as Foxglove has them."""
    import jsonschema
    from mcap.reader import make_reader

    out = tmp_path / "run.mcap"
    code = main(["sim", "--config", str(CONFIGS / "escooter.yaml"), "--duration", "2", "--out", str(out), "--json"])
    assert code == 0, capsys.readouterr().err
    assert list(tmp_path.iterdir()) == [out]  # one file: the whole run
    schemas = {
        name: jsonschema.Draft202012Validator(
            json.loads((shared_reference / "foxglove-schemas" / f"{name}.json").read_text())
        )
        for name in ("FrameTransform", "LocationFix", "Log")
    }
    kind = {"/tf": "FrameTransform", "/gnss/fix": "LocationFix", "/log": "Log"}
    seen: dict[str, list[dict]] = {t: [] for t in kind}
    with out.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        names = {ch.topic: summary.schemas[ch.schema_id].name for ch in summary.channels.values()}
        for _, channel, message in reader.iter_messages(topics=list(kind)):
            data = json.loads(message.data)
            schemas[kind[channel.topic]].validate(data)
            seen[channel.topic].append(data)
    assert names["/tf"] == "foxglove.FrameTransform" and names["/gnss/fix"] == "foxglove.LocationFix"
    assert names["/log"] == "foxglove.Log"
    # /tf: the estimate's and the truth's pose at the control rate; /gnss/fix at 10 Hz; /log the events
    frames = {m["child_frame_id"] for m in seen["/tf"]}
    assert len(frames) == 2 and all(m["parent_frame_id"] == "world" for m in seen["/tf"])
    assert len(seen["/tf"]) >= 2 * 190
    assert 18 <= len(seen["/gnss/fix"]) <= 21
    lines = [m["message"] for m in seen["/log"]]
    assert any("run started at 2.5 m/s" in line for line in lines)
    assert any("no gyro calibration" in line for line in lines)  # what the offline run assumed, on record

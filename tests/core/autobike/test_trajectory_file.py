"""trajectorymat CSVs: the AstaZero files, bad rows named, the config's table from a file, sim --trajectory-file."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from core.autobike.errors import AutobikeFileError
from core.autobike.trajectory_file import format_trajectory_csv, parse_trajectory_bytes, read_trajectory_csv
from core.cli import main
from core.config import ConfigError, TableTrajectory, parse_config
from core.control.trajectory import make_trajectory

ASTAZERO = "autobike-sessions/astazero-2024-08-29-rosette-r10"


@pytest.mark.reference
def test_the_astazero_files_read(shared_reference: Path) -> None:
    rosette = read_trajectory_csv(shared_reference / ASTAZERO / "Rosetv26R10.csv")
    full = read_trajectory_csv(shared_reference / ASTAZERO / "Reference_trajectory.csv")
    assert len(rosette.x_m) == 6050 and len(full.x_m) == 6110
    # Info.txt: v = 2.6 m/s; the reference adds a lead-in at 3 m/s; a 10 m rosette spans +-10 m
    p = rosette.preview()
    assert p["speed_min_m_s"] == p["speed_max_m_s"] == 2.6
    assert full.preview()["speed_max_m_s"] == 3.0
    assert max(abs(v) for v in rosette.x_m) == pytest.approx(9.8508)
    # Psi is the path's own heading where the path is straight (first rows, along +X)
    assert rosette.psi_rad[:10] == (0.0,) * 10
    assert 1800 < rosette.length_m < 1830
    # the controller's path is these points (one source: make_trajectory)
    traj = make_trajectory(TableTrajectory(kind="table", file=str(shared_reference / ASTAZERO / "Rosetv26R10.csv")))
    assert traj.points.shape[1] == 2 and np.allclose(traj.points[0], [0, 0])


def _problems(text: bytes) -> list[str]:
    with pytest.raises(AutobikeFileError) as exc:
        parse_trajectory_bytes(text, "t.csv")
    return exc.value.problems


def test_bad_rows_are_named() -> None:
    assert _problems(b"0,0,0,2\n1,0,0\n2,0,0,2\n") == [
        "row 2: 3 columns, expected 4 (X m, Y m, Psi rad, Vref m/s)"
    ]
    assert "row 1" in _problems(b"X,Y,Psi,Vref\n0,0,0,2\n1,0,0,2\n")[0]
    assert "header" in _problems(b"X,Y,Psi,Vref\n0,0,0,2\n1,0,0,2\n")[0]
    assert _problems(b"0,0,0,2\n1,0,nan,2\n")[0].startswith("row 2: not finite")
    assert _problems(b"0,0,0,2\n1,0,0,-1\n")[0].startswith("row 2: Vref -1")
    assert "degrees" in _problems(b"0,0,0,2\n1,0,90,2\n")[0]
    assert "at least 2" in _problems(b"0,0,0,2\n")[0]
    assert "NUL" in _problems(b"\x00\x01\x02binary")[0]
    assert "more than" in _problems(b"0,0,0,1\n" * 100_001)[0]


def test_a_truncated_file_names_its_last_row() -> None:
    good = b"".join(f"{i * 0.3:.1f},0,0,2.6\n".encode() for i in range(10))
    assert _problems(good + b"3.0,0")[0] == "row 11: 2 columns, expected 4 (X m, Y m, Psi rad, Vref m/s)"


def test_round_trip_and_repeats_warned() -> None:
    table = parse_trajectory_bytes(b"0,0,0,2\n0,0,0,2\n1,0,0,2\n2,1,0.5,3\n")
    assert table.warnings and "row 2" in table.warnings[0]
    again = parse_trajectory_bytes(format_trajectory_csv(table).encode())
    assert again.points == table.points and again.vref_m_s == table.vref_m_s
    assert table.preview()["length_m"] == pytest.approx(1 + math.sqrt(2))


def test_the_config_table_holds_points_or_names_a_file(configs_dir: Path, tmp_path: Path) -> None:
    from core.config import config_to_data, load_config

    data = config_to_data(load_config(configs_dir / "bicycle-red.yaml"))
    f = tmp_path / "t.csv"
    f.write_text("0,0,0,2\n1,0,0,2\n2,1,0,2\n")
    data["trajectory"]["shape"] = {"kind": "table", "file": str(f)}
    cfg = parse_config(data)
    assert np.allclose(make_trajectory(cfg.trajectory.shape).points, [[0, 0], [1, 0], [2, 1]])
    data["trajectory"]["shape"] = {"kind": "table", "file": str(f), "points": [[0, 0], [1, 0]]}
    with pytest.raises(ConfigError, match="exactly one of points or file"):
        parse_config(data)
    data["trajectory"]["shape"] = {"kind": "table"}
    with pytest.raises(ConfigError, match="exactly one of points or file"):
        parse_config(data)


def test_sim_refuses_a_bad_file_with_exit_2(
    configs_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.csv"
    bad.write_text("0,0,0,2\nnot,a,row,here\n")
    out = tmp_path / "run.mcap"
    code = main(["sim", "--config", str(configs_dir / "bicycle-red.yaml"), "--trajectory-file", str(bad),
                 "--duration", "1", "--out", str(out), "--json"])
    assert code == 2
    assert "row 2: not numbers" in capsys.readouterr().err
    assert not out.exists()


def test_sim_takes_vref_from_the_file(configs_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f = tmp_path / "line.csv"
    f.write_text("".join(f"{i * 0.5:.1f},0,0,3.5\n" for i in range(200)))
    assert main(["sim", "--config", str(configs_dir / "bicycle-red.yaml"), "--trajectory-file", str(f),
                 "--duration", "4", "--json"]) == 0
    m = json.loads(capsys.readouterr().out)
    assert not m["fell"] and m["rms_lateral_error_m"] < 0.2


@pytest.mark.reference
def test_red_bike_on_the_astazero_reference(configs_dir: Path, shared_reference: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    """The red bike on the AstaZero reference trajectory at its Vref (2.6 m/s after a 3 m/s lead-in).

    Printed, not bounded: over the 20 m lead-in and the first petal (R about 4.9 m, entered
    with a step in curvature from 0 to 0.204 1/m) it keeps up; at the next pass through the
    rosette's centre the roll reference saturates (15 deg), the steering hits its limit and
    it falls, as the real run hit its steering limit ("Steering angle limit was hit" in
    event.log). The lead-in and first petal must be followed without falling.
    """
    f = shared_reference / ASTAZERO / "Reference_trajectory.csv"
    assert main(["sim", "--config", str(configs_dir / "bicycle-red.yaml"), "--trajectory-file", str(f),
                 "--duration", "30", "--json"]) == 0
    m = json.loads(capsys.readouterr().out)
    print(f"\nred bike, AstaZero reference, first 30 s: {m}")
    assert not m["fell"]
    assert m["rms_lateral_error_m"] < 1.0  # a 1 m corridor: the 20 m x 20 m area of Info.txt

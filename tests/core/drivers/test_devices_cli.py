"""``scooterdeck devices check`` against emulated devices on ptys, a register file and a fake sysfs."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import yaml

import core.drivers.lsm9ds1 as lsm9ds1_module
from core.config import Lsm9ds1Driver
from core.drivers.lsm9ds1 import SpiRegisterBus
from core.drivers.vesc_codec import SetCurrent, SetCurrentBrake, SetDuty, SetRpm
from core.emulators import FakeSpiDev, FakeSysfs, Lsm9ds1RegisterFile, UbxEmulator, VescEmulator
from scooterdeck.cli import main

pytestmark = pytest.mark.timeout(60)

REPO = Path(__file__).resolve().parents[3]


@dataclass
class Bench:
    """The e-scooter's devices, emulated, and a config file pointing at them."""

    vesc: VescEmulator
    gnss: UbxEmulator
    sysfs: FakeSysfs
    chip: Lsm9ds1RegisterFile
    config: Path


def write_config(base: str, path: Path, drivers: dict[str, Any]) -> Path:
    """A shipped config with some driver settings changed (a role given a kind is replaced)."""
    data = yaml.safe_load((REPO / "configs" / base).read_text())
    for role, update in drivers.items():
        if "kind" in update:
            data["drivers"][role] = update
        else:
            data["drivers"][role].update(update)
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.fixture
def bench(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Bench]:
    vesc = VescEmulator().start()
    gnss = UbxEmulator().start()
    assert isinstance(vesc, VescEmulator) and isinstance(gnss, UbxEmulator)
    sysfs = FakeSysfs(tmp_path / "root")
    sysfs.add_pwm(0)
    sysfs.add_gpio(17, value=0)
    sysfs.add_gpio(27, value=1)
    sysfs.add_counter(0, count=-12)
    paths = sysfs.paths()
    chip = Lsm9ds1RegisterFile(free_running=True)
    chip.set_motion((0.0, 0.0, 0.0), (0.0, 0.0, 1.0))

    # no SPI device can be faked by a path: hand the driver the emulated chip behind spidev's framing
    def make_bus(settings: Lsm9ds1Driver) -> SpiRegisterBus:
        return SpiRegisterBus(settings.device, settings.spi_speed_hz, spi_factory=lambda: FakeSpiDev(chip))

    monkeypatch.setattr(lsm9ds1_module, "make_bus", make_bus)
    config = write_config(
        "escooter-hardware.yaml",
        tmp_path / "bench.yaml",
        {
            "drive": {"port": vesc.port, "timeout_s": 0.05},
            "gnss": {"port": gnss.port},
            "steering": {
                "pwm_chip": paths.pwm_chip,
                "gpio_sysfs_root": paths.gpio_sysfs_root,
                "counter_path": paths.counter_path,
            },
            "estop": {"gpio_sysfs_root": paths.gpio_sysfs_root},
        },
    )
    yield Bench(vesc, gnss, sysfs, chip, config)
    vesc.close()
    gnss.close()
    assert vesc.error is None and gnss.error is None


def motion_commands(emu: VescEmulator) -> list[object]:
    return [
        c for c in emu.snapshot().commands if isinstance(c, SetCurrent | SetCurrentBrake | SetRpm | SetDuty)
    ]


def run_json(config: Path, capsys: pytest.CaptureFixture[str]) -> tuple[int, list[dict[str, Any]]]:
    code = main(["devices", "check", "--config", str(config), "--json"])
    return code, json.loads(capsys.readouterr().out)


def test_all_devices_ok(bench: Bench, capsys: pytest.CaptureFixture[str]) -> None:
    code, rows = run_json(bench.config, capsys)
    assert [r["role"] for r in rows] == ["imu", "gnss", "steering", "drive", "estop"]
    assert all(set(r) == {"role", "kind", "ok", "detail"} for r in rows)
    assert all(r["ok"] for r in rows), rows
    assert code == 0
    by_role = {r["role"]: r for r in rows}
    assert by_role["imu"]["kind"] == "lsm9ds1" and "WHO_AM_I 0x68" in by_role["imu"]["detail"]
    assert "firmware 6.05" in by_role["drive"]["detail"]
    assert "3D fix" in by_role["gnss"]["detail"]
    assert "encoder -12 counts" in by_role["steering"]["detail"]
    assert "released" in by_role["estop"]["detail"]
    # it never moves a motor
    assert motion_commands(bench.vesc) == []
    assert bench.sysfs.gpio_value(17) == 0 and not bench.sysfs.pwm_enabled()


def test_a_broken_device_fails_alone(bench: Bench, capsys: pytest.CaptureFixture[str]) -> None:
    bench.vesc.answering = False
    bench.chip.who_am_i = 0x00
    bench.chip.write_register(0x22, 0x01)  # reset so the new WHO_AM_I shows
    code, rows = run_json(bench.config, capsys)
    assert code == 1
    by_role = {r["role"]: r for r in rows}
    assert not by_role["drive"]["ok"] and "no FW_VERSION reply" in by_role["drive"]["detail"]
    assert not by_role["imu"]["ok"] and "WHO_AM_I reads 0x00" in by_role["imu"]["detail"]
    assert by_role["gnss"]["ok"] and by_role["steering"]["ok"] and by_role["estop"]["ok"]


def test_unplugged_port_and_table_output(bench: Bench, capsys: pytest.CaptureFixture[str]) -> None:
    bench.gnss.unplug()
    code = main(["devices", "check", "--config", str(bench.config)])
    out = capsys.readouterr().out
    assert code == 1
    lines = out.splitlines()
    assert lines[0].split() == ["ROLE", "KIND", "OK", "DETAIL"]
    gnss_line = next(line for line in lines if line.startswith("gnss"))
    assert "FAIL" in gnss_line and "zed-f9p" in gnss_line
    assert lines[-1] == "4 of 5 devices ok"


def test_bad_config_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: x\n")
    assert main(["devices", "check", "--config", str(bad)]) == 2
    assert "config error" in capsys.readouterr().err


def test_segway_pair_over_can(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with VescEmulator(controller_id=0, can_ids=(1,)) as vesc:
        sysfs = FakeSysfs(tmp_path / "root")
        sysfs.add_gpio(27, value=0)  # e-stop pressed: still a working device
        config = write_config(
            "segway-hardware.yaml",
            tmp_path / "segway.yaml",
            {
                "imu": {"kind": "sim"},  # the simulator's IMU: sim and real roles mix
                "wheels": {"port": vesc.port, "timeout_s": 0.05},
                "estop": {"gpio_sysfs_root": sysfs.paths().gpio_sysfs_root},
            },
        )
        code, rows = run_json(config, capsys)
        assert code == 0, rows
        by_role = {r["role"]: r for r in rows}
        assert by_role["imu"]["kind"] == "sim"
        assert "left" in by_role["wheels"]["detail"] and "right CAN 1" in by_role["wheels"]["detail"]
        assert "PRESSED" in by_role["estop"]["detail"]


def test_as_a_subprocess(bench: Bench) -> None:
    # The child process reaches the ptys and the fake tree by their paths; only the SPI chip
    # has no path, so the child puts an emulated one behind spidev's framing before main().
    script = textwrap.dedent(
        """
        import sys
        import core.drivers.lsm9ds1 as m
        from core.emulators import FakeSpiDev, Lsm9ds1RegisterFile
        chip = Lsm9ds1RegisterFile(free_running=True)
        chip.set_motion((0.0, 0.0, 0.0), (0.0, 0.0, 1.0))
        m.make_bus = lambda s: m.SpiRegisterBus(s.device, s.spi_speed_hz, spi_factory=lambda: FakeSpiDev(chip))
        from scooterdeck.cli import main
        sys.exit(main(sys.argv[1:]))
        """
    )
    env = dict(os.environ, PYTHONPATH=str(REPO))
    args = [sys.executable, "-c", script, "devices", "check", "--config", str(bench.config), "--json"]
    proc = subprocess.run(args, capture_output=True, text=True, timeout=30, env=env, cwd=REPO, check=False)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    rows = json.loads(proc.stdout)
    assert len(rows) == 5 and all(r["ok"] for r in rows)
    assert motion_commands(bench.vesc) == []
    bench.vesc.answering = False
    proc = subprocess.run(args, capture_output=True, text=True, timeout=30, env=env, cwd=REPO, check=False)
    assert proc.returncode == 1
    assert [r["ok"] for r in json.loads(proc.stdout)] == [True, True, True, False, True]

"""build_drivers: real drivers by kind, simulated ones from core.sim for kind ``sim``."""

from __future__ import annotations

import sys
import types
from pathlib import Path
from typing import Any

import pytest

from core.config import ScooterdeckConfig, SimDriver, VescDriver, load_config
from core.drivers.base import DriverError, DriverSet, Lifecycle
from core.drivers.escon import EsconSteering
from core.drivers.factory import all_sim_config, build_drivers, build_real_driver, configured_roles
from core.drivers.gpio_estop import GpioEstop
from core.drivers.lsm9ds1 import Lsm9ds1Imu
from core.drivers.vesc import VescDriveMotor, VescPairWheelMotors
from core.drivers.zedf9p import ZedF9pGnss

REPO = Path(__file__).resolve().parents[3]


def test_hardware_configs_build_real_drivers_unopened() -> None:
    scooter = build_drivers(load_config(REPO / "configs/escooter-hardware.yaml"))
    assert isinstance(scooter.imu, Lsm9ds1Imu)
    assert isinstance(scooter.gnss, ZedF9pGnss)
    assert isinstance(scooter.steering, EsconSteering)
    assert isinstance(scooter.drive, VescDriveMotor)
    assert isinstance(scooter.estop, GpioEstop)
    assert scooter.wheels is None and scooter.truth is None
    assert all(d.lifecycle == Lifecycle.CONFIGURED for d in scooter.all())
    segway = build_drivers(load_config(REPO / "configs/segway-hardware.yaml"))
    assert isinstance(segway.wheels, VescPairWheelMotors)
    assert segway.steering is None and segway.drive is None


def test_hardware_configs_keep_the_vehicle_of_the_simulated_ones() -> None:
    for sim_name, hw_name in (
        ("escooter.yaml", "escooter-hardware.yaml"),
        ("segway.yaml", "segway-hardware.yaml"),
    ):
        sim, hw = load_config(REPO / "configs" / sim_name), load_config(REPO / "configs" / hw_name)
        for section in ("vehicle", "motors", "control", "tasks", "trajectory", "calibration", "safety", "sensors"):
            assert getattr(sim, section) == getattr(hw, section), (hw_name, section)
        assert all(kind != "sim" for _, kind in configured_roles(hw))


def _mixed(config: ScooterdeckConfig, **roles: Any) -> ScooterdeckConfig:
    drivers = config.drivers.model_copy(update=roles)
    return config.model_copy(update={"drivers": drivers})


def test_sim_roles_come_from_the_simulator(monkeypatch: pytest.MonkeyPatch) -> None:
    seen: dict[str, Any] = {}
    sims = {
        role: types.SimpleNamespace(role=role, kind="sim")
        for role in ("imu", "gnss", "steering", "drive", "estop")
    }
    truth = object()

    def build_sim_drivers(
        config: ScooterdeckConfig, *, seed: int | None = None, scenario: Any = None
    ) -> DriverSet:
        seen.update(config=config, seed=seed, scenario=scenario)
        return DriverSet(truth=truth, extra={"world": "w"}, **sims)  # type: ignore[arg-type]

    fake = types.ModuleType("core.sim.drivers")
    fake.build_sim_drivers = build_sim_drivers  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "core.sim.drivers", fake)
    base = load_config(REPO / "configs/escooter.yaml")
    config = _mixed(base, drive=VescDriver(kind="vesc", port="/dev/ttyACM0"))
    drivers = build_drivers(config, seed=7, scenario="tip-over")
    assert isinstance(drivers.drive, VescDriveMotor)
    assert drivers.imu is sims["imu"] and drivers.gnss is sims["gnss"] and drivers.estop is sims["estop"]
    assert drivers.truth is truth and drivers.extra == {"world": "w"}
    assert seen["seed"] == 7 and seen["scenario"] == "tip-over"
    # the simulator is given the whole vehicle simulated
    assert all(kind == "sim" for _, kind in configured_roles(seen["config"]))


def test_all_real_config_never_imports_the_simulator(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "core.sim.drivers", None)  # importing it would fail
    drivers = build_drivers(load_config(REPO / "configs/escooter-hardware.yaml"))
    assert drivers.truth is None


def test_all_sim_config_and_errors() -> None:
    hw = load_config(REPO / "configs/escooter-hardware.yaml")
    sim = all_sim_config(hw)
    assert [k for _, k in configured_roles(sim)] == ["sim"] * 5
    assert sim.motors == hw.motors
    with pytest.raises(DriverError, match="no driver"):
        build_real_driver(hw, "wheels")
    with pytest.raises(DriverError, match="no real driver"):
        build_real_driver(_mixed(hw, drive=SimDriver(kind="sim")), "drive")


def test_real_simulator_fills_sim_roles() -> None:
    config = _mixed(
        load_config(REPO / "configs/escooter.yaml"), drive=VescDriver(kind="vesc", port="/dev/ttyACM0")
    )
    drivers = build_drivers(config, seed=3)
    assert isinstance(drivers.drive, VescDriveMotor)
    assert drivers.imu.kind == "sim" and drivers.truth is not None


def test_the_real_drivers_take_the_sensor_mapping() -> None:
    """(logs) config.sensors reaches the ESCON encoder (sign), the LSM9DS1 (axes), the VESC (scale)."""
    from core.config import config_to_data, parse_config

    data = config_to_data(load_config(REPO / "configs/escooter-hardware.yaml"))
    data["sensors"] = {"steering_encoder_sign": -1, "imu_axes": ["-y", "+x", "+z"], "wheel_speed_scale": 1.5}
    drivers = build_drivers(parse_config(data))
    assert isinstance(drivers.steering, EsconSteering) and isinstance(drivers.imu, Lsm9ds1Imu)
    assert isinstance(drivers.drive, VescDriveMotor)
    steer = drivers.steering
    assert steer.angle_for(steer.zero_counts + 100) == pytest.approx(-100 * steer.rad_per_count)
    assert drivers.imu.axes == ((1, -1.0), (0, 1.0), (2, 1.0))
    assert drivers.imu._to_body((10, 20, 30), 1.0, (0.0, 0.0, 0.0)) == (-20.0, 10.0, 30.0)
    assert drivers.drive.wheel_speed_scale == 1.5

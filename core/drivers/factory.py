"""Build the drivers of one vehicle from its config: real ones by kind, simulated ones from core.sim.

``build_drivers(config)`` gives a DriverSet with the real driver for each role whose kind
is not ``sim`` and the simulator's driver for each role whose kind is ``sim`` (taken from
``core.sim.drivers.build_sim_drivers``, which also provides ``truth``). Nothing is opened.
"""

from __future__ import annotations

import importlib
from typing import Any

from core.config import (
    EsconDriver,
    GpioEstopDriver,
    Lsm9ds1Driver,
    ScooterdeckConfig,
    SimDriver,
    VescDriver,
    VescPairDriver,
    ZedF9pDriver,
)
from core.drivers.base import ROLES, Driver, DriverError, DriverSet, Role


def configured_roles(config: ScooterdeckConfig) -> list[tuple[Role, str]]:
    """(role, kind) for every role the config fills, in the order of ``ROLES``."""
    out: list[tuple[Role, str]] = []
    for role in ROLES:
        settings = getattr(config.drivers, role)
        if settings is not None:
            out.append((role, settings.kind))
    return out


def build_real_driver(config: ScooterdeckConfig, role: Role) -> Driver:
    """The real driver for one role whose kind is not ``sim``; raises DriverError otherwise."""
    settings = getattr(config.drivers, role)
    if settings is None:
        raise DriverError(role, "none", "the config has no driver for this role")
    motors = config.motors
    if role == "imu" and isinstance(settings, Lsm9ds1Driver):
        from core.drivers.lsm9ds1 import Lsm9ds1Imu

        return Lsm9ds1Imu(settings, config.calibration, axes=config.sensors.imu_axis_map())
    if role == "gnss" and isinstance(settings, ZedF9pDriver):
        from core.drivers.zedf9p import ZedF9pGnss

        return ZedF9pGnss(settings)
    if role == "steering" and isinstance(settings, EsconDriver):
        from core.drivers.escon import EsconSteering

        if motors.steering is None:
            raise DriverError(role, settings.kind, "motors.steering is required by the escon driver")
        return EsconSteering(
            settings, motors.steering, config.calibration.steering_encoder,
            encoder_sign=config.sensors.steering_encoder_sign,
        )
    if role == "drive" and isinstance(settings, VescDriver):
        from core.drivers.vesc import VescDriveMotor

        if motors.drive is None:
            raise DriverError(role, settings.kind, "motors.drive is required by the vesc driver")
        return VescDriveMotor(settings, motors.drive, wheel_speed_scale=config.sensors.wheel_speed_scale)
    if role == "wheels" and isinstance(settings, VescPairDriver):
        from core.drivers.vesc import VescPairWheelMotors

        if motors.wheels is None:
            raise DriverError(role, settings.kind, "motors.wheels is required by the vesc-pair driver")
        return VescPairWheelMotors(settings, motors.wheels)
    if role == "estop" and isinstance(settings, GpioEstopDriver):
        from core.drivers.gpio_estop import GpioEstop

        return GpioEstop(settings)
    raise DriverError(role, settings.kind, f"no real driver of kind {settings.kind!r} for this role")


def all_sim_config(config: ScooterdeckConfig) -> ScooterdeckConfig:
    """The same vehicle with every configured role simulated (the simulator needs them all)."""
    sim = SimDriver(kind="sim")
    update: dict[str, Any] = {role: sim for role, _ in configured_roles(config)}
    drivers = config.drivers.model_copy(update=update)
    return config.model_copy(update={"drivers": drivers})


def build_sim_driver_set(
    config: ScooterdeckConfig, *, seed: int | None = None, scenario: Any = None
) -> DriverSet:
    """The simulator's DriverSet for the vehicle, every role simulated."""
    sim_module = importlib.import_module("core.sim.drivers")
    result: DriverSet = sim_module.build_sim_drivers(all_sim_config(config), seed=seed, scenario=scenario)
    return result


def build_drivers(config: ScooterdeckConfig, *, seed: int | None = None, scenario: Any = None) -> DriverSet:
    """One driver per configured role: real by kind, simulated where the kind is ``sim``."""
    roles = configured_roles(config)
    sim_set = (
        build_sim_driver_set(config, seed=seed, scenario=scenario)
        if any(kind == "sim" for _, kind in roles)
        else None
    )
    chosen: dict[str, Any] = {}
    for role, kind in roles:
        if kind == "sim":
            assert sim_set is not None
            driver = getattr(sim_set, role)
            if driver is None:
                raise DriverError(role, "sim", "the simulator provides no driver for this role")
            chosen[role] = driver
        else:
            chosen[role] = build_real_driver(config, role)
    return DriverSet(
        imu=chosen["imu"],
        gnss=chosen.get("gnss"),
        steering=chosen.get("steering"),
        drive=chosen.get("drive"),
        wheels=chosen.get("wheels"),
        estop=chosen.get("estop"),
        truth=sim_set.truth if sim_set is not None else None,
        extra=dict(sim_set.extra) if sim_set is not None else {},
    )

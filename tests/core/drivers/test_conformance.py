"""One conformance suite for every implementation of every hardware role, real and simulated.

The real drivers run against the emulators (bytes on a pty, registers behind spidev's
framing, files in a fake sysfs tree); the simulated ones come from
``core.sim.drivers.build_sim_drivers`` (collected only where that module imports). Each
implementation must: satisfy its role's Protocol; follow the lifecycle of
``core.drivers.base`` (reads from inactive on, commands only when active, close from any
state, reopen after close); return readings of the role's message type stamped with the
t_s it was given (or the sample's own, earlier time); and pass ``check()`` without activating or moving anything.
"""

from __future__ import annotations

import importlib
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from core.config import (
    CalibrationConfig,
    EncoderCalibration,
    EsconDriver,
    GpioEstopDriver,
    Lsm9ds1Driver,
    VescDriver,
    VescPairDriver,
    ZedF9pDriver,
    load_config,
)
from core.drivers.base import (
    BaseDriver,
    DriveMotor,
    DriverError,
    EstopInput,
    Gnss,
    Imu,
    Lifecycle,
    SteeringActuator,
    WheelMotors,
)
from core.drivers.escon import EsconSteering
from core.drivers.gpio_estop import GpioEstop
from core.drivers.lsm9ds1 import Lsm9ds1Imu, SpiRegisterBus
from core.drivers.vesc import VescDriveMotor, VescPairWheelMotors
from core.drivers.vesc_codec import SetCurrent, SetCurrentBrake, SetDuty, SetRpm
from core.drivers.zedf9p import ZedF9pGnss
from core.emulators import FakeSpiDev, FakeSysfs, Lsm9ds1RegisterFile, UbxEmulator, VescEmulator
from core.messages import (
    DriveCommand,
    DriveReading,
    EstopReading,
    GnssFix,
    ImuSample,
    SteeringCommand,
    SteeringReading,
    WheelsCommand,
    WheelsReading,
)

pytestmark = pytest.mark.timeout(30)

REPO = Path(__file__).resolve().parents[3]
PROTOCOLS: dict[str, type] = {
    "imu": Imu,
    "gnss": Gnss,
    "steering": SteeringActuator,
    "drive": DriveMotor,
    "wheels": WheelMotors,
    "estop": EstopInput,
}
READING_TYPES: dict[str, type] = {
    "imu": ImuSample,
    "gnss": GnssFix,
    "steering": SteeringReading,
    "drive": DriveReading,
    "wheels": WheelsReading,
    "estop": EstopReading,
}
NEUTRAL_COMMANDS: dict[str, Any] = {
    "steering": SteeringCommand(t_s=0.0, steer_rate_rad_s=0.0, enabled=False),
    "drive": DriveCommand(t_s=0.0, mode="release"),
    "wheels": WheelsCommand(t_s=0.0, left_torque_nm=0.0, right_torque_nm=0.0, released=True),
}


@dataclass
class Harness:
    driver: Any
    moved: Callable[[], bool]  # True once the device has been told to move (or enabled)
    cleanup: Callable[[], None]
    real_time: bool  # readings arrive on the wall clock (emulators) or with t_s (simulator)


Maker = Callable[[Path], Harness]


# --------------------------------------------------------------------------- real drivers


def _vesc_moved(emu: VescEmulator, *can_ids: int | None) -> Callable[[], bool]:
    def moved() -> bool:
        motion = (SetCurrent, SetCurrentBrake, SetRpm, SetDuty)
        return any(
            isinstance(c, motion) and not (isinstance(c, SetCurrent) and c.current_a == 0.0)
            for cid in (can_ids or (None,))
            for c in emu.snapshot(cid).commands
        )

    return moved


def make_lsm9ds1(tmp: Path) -> Harness:
    chip = Lsm9ds1RegisterFile(free_running=True)  # samples at 952 Hz on its own
    chip.set_motion((0.5, -0.25, 1.0), (0.0, 0.0, 1.0))
    settings = Lsm9ds1Driver(kind="lsm9ds1", bus="spi", device="/dev/spidev1.0")
    spi = FakeSpiDev(chip)
    driver = Lsm9ds1Imu(
        settings,
        CalibrationConfig(),
        bus_factory=lambda: SpiRegisterBus(settings.device, settings.spi_speed_hz, spi_factory=lambda: spi),
    )
    return Harness(driver, lambda: False, lambda: None, real_time=True)


def make_zedf9p(tmp: Path) -> Harness:
    emu = UbxEmulator()
    emu.start()
    driver = ZedF9pGnss(ZedF9pDriver(kind="zed-f9p", port=emu.port), ack_timeout_s=0.5)
    return Harness(driver, lambda: False, emu.close, real_time=True)


def make_escon(tmp: Path) -> Harness:
    fake = FakeSysfs(tmp)
    fake.add_pwm(0)
    fake.add_gpio(17, value=0)
    fake.add_counter(0, count=3)
    p = fake.paths()
    settings = EsconDriver(
        kind="escon",
        pwm_chip=p.pwm_chip,
        gpio_sysfs_root=p.gpio_sysfs_root,
        enable_gpio_line=17,
        counter_path=p.counter_path,
    )
    config = load_config(REPO / "configs/escooter.yaml")
    assert config.motors.steering is not None
    driver = EsconSteering(settings, config.motors.steering, EncoderCalibration(), export_timeout_s=0.05)
    return Harness(driver, lambda: fake.gpio_value(17) == 1, lambda: None, real_time=True)


def make_vesc(tmp: Path) -> Harness:
    emu = VescEmulator()
    emu.start()
    config = load_config(REPO / "configs/escooter.yaml")
    assert config.motors.drive is not None
    driver = VescDriveMotor(VescDriver(kind="vesc", port=emu.port, timeout_s=0.03), config.motors.drive)
    return Harness(driver, _vesc_moved(emu), emu.close, real_time=True)


def make_vesc_pair(tmp: Path) -> Harness:
    emu = VescEmulator(can_ids=(1,))
    emu.start()
    config = load_config(REPO / "configs/segway.yaml")
    assert config.motors.wheels is not None
    driver = VescPairWheelMotors(
        VescPairDriver(kind="vesc-pair", port=emu.port, right_can_id=1, timeout_s=0.03), config.motors.wheels
    )
    return Harness(driver, _vesc_moved(emu, None, 1), emu.close, real_time=True)


def make_gpio_estop(tmp: Path) -> Harness:
    fake = FakeSysfs(tmp)
    fake.add_gpio(27, value=1)
    driver = GpioEstop(GpioEstopDriver(kind="gpio", gpio_sysfs_root=fake.paths().gpio_sysfs_root, line=27))
    return Harness(driver, lambda: False, lambda: None, real_time=True)


IMPLEMENTATIONS: list[tuple[str, str, Maker]] = [
    ("imu", "lsm9ds1", make_lsm9ds1),
    ("gnss", "zed-f9p", make_zedf9p),
    ("steering", "escon", make_escon),
    ("drive", "vesc", make_vesc),
    ("wheels", "vesc-pair", make_vesc_pair),
    ("estop", "gpio", make_gpio_estop),
]


# --------------------------------------------------------------------------- simulated drivers


def _sim_maker(config_name: str, role: str) -> Maker:
    def make(tmp: Path) -> Harness:
        sim = importlib.import_module("core.sim.drivers")
        drivers = sim.build_sim_drivers(load_config(REPO / "configs" / config_name), seed=1)
        return Harness(getattr(drivers, role), lambda: False, lambda: None, real_time=False)

    return make


def _sim_available() -> bool:
    try:
        importlib.import_module("core.sim.drivers")
    except ImportError:
        return False
    return True


if _sim_available():
    IMPLEMENTATIONS += [
        (role, "sim", _sim_maker("escooter.yaml", role))
        for role in ("imu", "gnss", "steering", "drive", "estop")
    ]
    IMPLEMENTATIONS += [("wheels", "sim", _sim_maker("segway.yaml", "wheels"))]


@pytest.fixture(params=IMPLEMENTATIONS, ids=[f"{role}-{kind}" for role, kind, _ in IMPLEMENTATIONS])
def impl(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[tuple[str, str, Harness]]:
    role, kind, make = request.param
    harness = make(tmp_path)
    try:
        yield role, kind, harness
    finally:
        try:
            harness.driver.close()
        finally:
            harness.cleanup()


def first_reading(role: str, h: Harness, t0: float = 0.0) -> Any:
    """Poll ``read`` until it returns something (GNSS: 10 Hz), stamping increasing t_s."""
    deadline = time.monotonic() + 1.5
    t_s = t0
    while time.monotonic() < deadline:
        t_s += 0.01
        reading = h.driver.read(t_s)
        if reading is not None:
            assert isinstance(reading, READING_TYPES[role])
            # stamped with the read's t_s, or with the sample's own time just before it
            assert t_s - 0.2 <= reading.t_s <= t_s + 1e-9
            return reading
        if h.real_time:
            time.sleep(0.005)
    raise AssertionError(f"{role}: no reading within 1.5 s")


# --------------------------------------------------------------------------- the suite


def test_satisfies_its_role_protocol(impl: tuple[str, str, Harness]) -> None:
    role, kind, h = impl
    d = h.driver
    assert isinstance(d, PROTOCOLS[role])
    assert isinstance(d, BaseDriver)
    assert d.role == role and d.kind == kind
    assert d.lifecycle == Lifecycle.CONFIGURED


def test_nothing_before_open(impl: tuple[str, str, Harness]) -> None:
    role, _, h = impl
    with pytest.raises(DriverError):
        h.driver.read(0.0)
    with pytest.raises(DriverError):
        h.driver.activate()
    if role in NEUTRAL_COMMANDS:
        with pytest.raises(DriverError):
            h.driver.write(NEUTRAL_COMMANDS[role])
    assert not h.moved()


def test_lifecycle_reads_and_reopen(impl: tuple[str, str, Harness]) -> None:
    role, _, h = impl
    d = h.driver
    d.open()
    assert d.lifecycle == Lifecycle.INACTIVE
    first_reading(role, h)  # reads are allowed while inactive
    d.activate()
    assert d.lifecycle == Lifecycle.ACTIVE
    first_reading(role, h, 2.0)
    d.deactivate()
    assert d.lifecycle == Lifecycle.INACTIVE
    d.close()
    assert d.lifecycle == Lifecycle.CLOSED
    d.close()  # idempotent
    assert d.lifecycle == Lifecycle.CLOSED
    with pytest.raises(DriverError):
        d.read(3.0)
    d.open()  # closed -> inactive again
    first_reading(role, h, 4.0)
    d.close()
    assert not h.moved()


def test_commands_only_while_active(impl: tuple[str, str, Harness]) -> None:
    role, _, h = impl
    if role not in NEUTRAL_COMMANDS:
        assert not hasattr(h.driver, "write")  # sensors take no commands
        return
    d = h.driver
    neutral = NEUTRAL_COMMANDS[role]
    d.open()
    with pytest.raises(DriverError):
        d.write(neutral)
    d.activate()
    d.write(neutral)
    d.deactivate()
    with pytest.raises(DriverError):
        d.write(neutral)
    d.close()
    assert not h.moved()


def test_close_from_active_releases(impl: tuple[str, str, Harness]) -> None:
    role, _, h = impl
    d = h.driver
    d.open()
    d.activate()
    if role in NEUTRAL_COMMANDS:
        d.write(NEUTRAL_COMMANDS[role])
    d.close()
    assert d.lifecycle == Lifecycle.CLOSED
    assert not h.moved()


def test_check_answers_without_moving(impl: tuple[str, str, Harness]) -> None:
    role, kind, h = impl
    result = h.driver.check()
    assert result.role == role and result.kind == kind
    assert result.ok, result.detail
    assert result.detail
    assert h.driver.lifecycle in (Lifecycle.CONFIGURED, Lifecycle.CLOSED)
    assert not h.moved()


def test_steering_zero_encoder(impl: tuple[str, str, Harness]) -> None:
    role, _, h = impl
    if role != "steering":
        return
    d = h.driver
    d.open()
    first_reading(role, h)
    zero = d.zero_encoder()
    assert isinstance(zero, int)
    after = first_reading(role, h, 1.0)
    assert after.angle_rad == pytest.approx(0.0, abs=2 * 2 * 3.1416 / 1400)
    d.close()

"""VESC drivers against the emulated VESC on a pseudo-terminal: bytes on a serial line."""

from __future__ import annotations

import math
import os
import threading
import time

import pytest

from core.config import DriveMotorConfig, VescDriver, VescPairDriver, WheelMotorsConfig
from core.drivers.base import DriverError, Lifecycle
from core.drivers.vesc import (
    VescDriveMotor,
    VescPairWheelMotors,
    erpm_to_wheel_speed,
    wheel_speed_to_erpm,
)
from core.drivers.vesc_codec import (
    GetValues,
    SetCurrent,
    SetCurrentBrake,
    SetRpm,
    encode_command,
)
from core.emulators import VescEmulator
from core.messages import DriveCommand, WheelsCommand

pytestmark = pytest.mark.timeout(30)

TIMEOUT_S = 0.1  # generous: the tests share two cores with other work


def make_drive(
    port: str, motor: DriveMotorConfig, *, can_id: int | None = None, **kw: object
) -> VescDriveMotor:
    settings = VescDriver(kind="vesc", port=port, can_id=can_id, timeout_s=TIMEOUT_S)
    return VescDriveMotor(settings, motor, open_timeout_s=0.3, **kw)  # type: ignore[arg-type]


def set_commands(emu: VescEmulator, can_id: int | None = None) -> list[object]:
    return [c for c in emu.snapshot(can_id).commands if isinstance(c, SetCurrent | SetRpm | SetCurrentBrake)]


def wait_for(pred: object, timeout_s: float = 1.0) -> bool:
    assert callable(pred)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.005)
    return bool(pred())


def test_speed_conversions_follow_poles_and_gear(drive_motor: DriveMotorConfig) -> None:
    # 1 wheel turn = 2.769 motor turns = 2.769 x 7 electrical turns
    erpm = wheel_speed_to_erpm(2 * math.pi, drive_motor.motor_poles, drive_motor.gear_ratio)
    assert erpm == pytest.approx(60 * 2.769 * 7)
    assert erpm_to_wheel_speed(erpm, 14, 2.769) == pytest.approx(2 * math.pi)


def test_open_reads_firmware_and_read_returns_telemetry(
    vesc_emu: VescEmulator, drive_motor: DriveMotorConfig
) -> None:
    vesc_emu.unit.erpm = 5000.0
    vesc_emu.unit.input_voltage_v = 41.5
    drive = make_drive(vesc_emu.port, drive_motor)
    drive.open()
    try:
        assert drive.lifecycle == Lifecycle.INACTIVE
        assert next(iter(drive.firmware.values())).major == 6
        r = drive.read(1.25)
        assert r is not None and r.t_s == 1.25
        assert r.erpm == pytest.approx(5000, rel=0.01)  # coasting slowly in the emulator
        assert r.wheel_speed_rad_s == pytest.approx(erpm_to_wheel_speed(r.erpm, 14, 2.769))
        assert r.input_voltage_v == pytest.approx(41.5)
        assert r.fault_code == 0
    finally:
        drive.close()


def test_commands_reach_the_device_clamped_to_the_configured_limits(
    vesc_emu: VescEmulator, drive_motor: DriveMotorConfig
) -> None:
    drive = make_drive(vesc_emu.port, drive_motor)
    drive.open()
    drive.activate()
    max_erpm = wheel_speed_to_erpm(56.0, 14, 2.769)
    sent = [
        (DriveCommand(t_s=0, mode="current", value=12.5), SetCurrent(12.5)),
        (DriveCommand(t_s=0, mode="current", value=500.0), SetCurrent(60.0)),
        (DriveCommand(t_s=0, mode="current", value=-500.0), SetCurrent(-60.0)),
        (DriveCommand(t_s=0, mode="brake", value=99.0), SetCurrentBrake(30.0)),
        (DriveCommand(t_s=0, mode="brake", value=-5.0), SetCurrentBrake(0.0)),
        (DriveCommand(t_s=0, mode="rpm", value=1e6), SetRpm(float(round(max_erpm)))),
        (DriveCommand(t_s=0, mode="rpm", value=-3000.0), SetRpm(-3000.0)),
        (DriveCommand(t_s=0, mode="release", value=42.0), SetCurrent(0.0)),
    ]
    try:
        for command, _ in sent:
            drive.write(command)
        assert wait_for(lambda: len(set_commands(vesc_emu)) == len(sent))
        assert set_commands(vesc_emu) == [expected for _, expected in sent]
        assert vesc_emu.snapshot().released
        drive.write(DriveCommand(t_s=0, mode="current", value=20.0))
        assert wait_for(lambda: vesc_emu.snapshot().mode == "current")
        r = drive.read(0.0)
        assert r is not None and r.motor_current_a == pytest.approx(20.0)
        drive.deactivate()  # releases the motor
        assert wait_for(lambda: vesc_emu.snapshot().released)
    finally:
        drive.close()


def test_no_command_before_activation_and_no_thread(
    vesc_emu: VescEmulator, drive_motor: DriveMotorConfig
) -> None:
    threads_before = threading.active_count()
    drive = make_drive(vesc_emu.port, drive_motor)
    with pytest.raises(DriverError, match="state"):
        drive.write(DriveCommand(t_s=0, mode="current", value=1.0))
    drive.open()
    try:
        assert threading.active_count() == threads_before  # no keep-alive thread
        with pytest.raises(DriverError, match="refused"):
            drive.write(DriveCommand(t_s=0, mode="current", value=1.0))
        assert drive.read(0.0) is not None
        assert set_commands(vesc_emu) == []
    finally:
        drive.close()


@pytest.mark.timeout(10)
def test_emulator_releases_after_one_second_of_silence(vesc_emu: VescEmulator) -> None:
    fd = os.open(vesc_emu.port, os.O_RDWR | os.O_NOCTTY)
    try:
        os.write(fd, encode_command(SetCurrent(8.0)))
        assert wait_for(lambda: vesc_emu.snapshot().mode == "current")
        t0 = time.monotonic()
        time.sleep(0.6)
        assert vesc_emu.snapshot().mode == "current"  # 0.6 s: still obeying
        os.write(fd, encode_command(GetValues()))  # a request is not a command
        assert wait_for(lambda: vesc_emu.snapshot().released, timeout_s=1.5)
        assert 0.95 <= time.monotonic() - t0 <= 1.3
        assert vesc_emu.snapshot().timeouts == 1
    finally:
        os.close(fd)


@pytest.mark.timeout(10)
def test_reads_alone_do_not_keep_the_motor_alive(
    vesc_emu: VescEmulator, drive_motor: DriveMotorConfig
) -> None:
    # the loop is "dead" for commands but still reading: the firmware timeout must win
    drive = make_drive(vesc_emu.port, drive_motor, max_missed_replies=50)
    drive.open()
    drive.activate()
    try:
        drive.write(DriveCommand(t_s=0, mode="current", value=10.0))
        deadline = time.monotonic() + 1.3
        replies = 0
        while time.monotonic() < deadline:
            replies += drive.read(0.0) is not None
            time.sleep(0.01)
        assert replies >= 20
        assert vesc_emu.snapshot().released
        assert vesc_emu.snapshot().timeouts == 1
    finally:
        drive.close()


@pytest.mark.parametrize(
    ("fault", "words"),
    [
        ("answering", "stopped answering"),
        ("corrupt_replies", "bad-crc"),
        ("truncate_replies", "truncated"),
        ("oversize_replies", "oversized"),
    ],
)
def test_bad_replies_give_a_clear_error_within_bounded_time(
    vesc_emu: VescEmulator, drive_motor: DriveMotorConfig, fault: str, words: str
) -> None:
    drive = make_drive(vesc_emu.port, drive_motor, max_missed_replies=3)
    drive.open()
    drive.activate()
    drive.write(DriveCommand(t_s=0, mode="current", value=5.0))
    assert drive.read(0.0) is not None
    setattr(vesc_emu, fault, fault != "answering")
    t0 = time.monotonic()
    assert drive.read(0.01) is None  # one missed reply is tolerated
    assert drive.read(0.02) is None
    with pytest.raises(DriverError) as err:
        drive.read(0.03)
    elapsed = time.monotonic() - t0
    assert words in err.value.message
    assert err.value.role == "drive" and err.value.kind == "vesc"
    assert drive.lifecycle == Lifecycle.FAULT
    assert elapsed < 3 * TIMEOUT_S + 0.3
    assert wait_for(lambda: vesc_emu.snapshot().released)  # released on the way into FAULT
    drive.close()
    assert drive.lifecycle == Lifecycle.CLOSED


def test_garbage_between_replies_is_skipped(vesc_emu: VescEmulator, drive_motor: DriveMotorConfig) -> None:
    vesc_emu.reply_prefix = b"\x02\x08\xff\x03\x00\x05garbage\x02"
    drive = make_drive(vesc_emu.port, drive_motor, max_missed_replies=1)
    drive.open()
    try:
        for i in range(20):
            vesc_emu.inject(b"\x13\x02\x37")  # unsolicited noise as well
            assert drive.read(float(i)) is not None
    finally:
        drive.close()


def test_rpm_set_points_keep_to_the_vescs_own_erpm_limits(drive_motor: DriveMotorConfig) -> None:
    motor = drive_motor.model_copy(update={"max_erpm": 5000.0, "max_reverse_erpm": 2000.0})
    drive = make_drive("/dev/null-not-opened", motor)
    assert drive.command_for(DriveCommand(t_s=0, mode="rpm", value=1e6)) == SetRpm(5000.0)
    assert drive.command_for(DriveCommand(t_s=0, mode="rpm", value=-3000.0)) == SetRpm(-2000.0)
    assert drive.command_for(DriveCommand(t_s=0, mode="rpm", value=-1500.0)) == SetRpm(-1500.0)


def test_a_reply_behind_a_stray_long_frame_header_is_still_read(
    vesc_emu: VescEmulator, drive_motor: DriveMotorConfig
) -> None:
    # "02 f0" announces a 240-byte frame: like the firmware, the parser waits for it; at its
    # deadline the driver gives up on that candidate and finds the reply inside it
    vesc_emu.reply_prefix = b"\x02\xf0"
    drive = make_drive(vesc_emu.port, drive_motor, max_missed_replies=1)
    drive.open()
    try:
        vesc_emu.set_health(input_voltage_v=33.3, temp_fet_c=71.2, temp_motor_c=55.5)
        for i in range(5):
            r = drive.read(float(i))
            assert r is not None
        assert (r.input_voltage_v, r.fet_temp_c, r.motor_temp_c) == pytest.approx((33.3, 71.2, 55.5))
        assert r.input_current_a is not None
    finally:
        drive.close()


def test_unplugged_port_is_a_driver_error(vesc_emu: VescEmulator, drive_motor: DriveMotorConfig) -> None:
    drive = make_drive(vesc_emu.port, drive_motor)
    drive.open()
    drive.activate()
    assert drive.read(0.0) is not None
    vesc_emu.unplug()
    with pytest.raises(DriverError, match="link lost"):
        drive.read(0.01)
    assert drive.lifecycle == Lifecycle.FAULT
    with pytest.raises(DriverError):
        drive.write(DriveCommand(t_s=0, mode="current", value=1.0))
    drive.close()  # never raises for a port that is gone
    assert drive.lifecycle == Lifecycle.CLOSED


def test_write_after_unplug_is_a_driver_error(vesc_emu: VescEmulator, drive_motor: DriveMotorConfig) -> None:
    drive = make_drive(vesc_emu.port, drive_motor)
    drive.open()
    drive.activate()
    vesc_emu.unplug()
    with pytest.raises(DriverError, match="link lost"):
        drive.write(DriveCommand(t_s=0, mode="current", value=1.0))
    drive.close()


def test_open_fails_clearly(drive_motor: DriveMotorConfig, tmp_path: object) -> None:
    with pytest.raises(DriverError, match="cannot open"):
        make_drive("/dev/does-not-exist-ttyACM9", drive_motor).open()
    silent = VescEmulator().start()
    silent.answering = False
    try:
        t0 = time.monotonic()
        drive = make_drive(silent.port, drive_motor)
        with pytest.raises(DriverError, match="no FW_VERSION reply"):
            drive.open()
        assert time.monotonic() - t0 < 1.0
        assert drive.lifecycle == Lifecycle.FAULT
        drive.close()
    finally:
        silent.close()


def test_non_finite_command_is_refused_and_releases(
    vesc_emu: VescEmulator, drive_motor: DriveMotorConfig
) -> None:
    drive = make_drive(vesc_emu.port, drive_motor)
    drive.open()
    drive.activate()
    drive.write(DriveCommand(t_s=0, mode="current", value=5.0))
    with pytest.raises(DriverError, match="non-finite"):
        drive.write(DriveCommand(t_s=0, mode="rpm", value=float("nan")))
    assert wait_for(lambda: vesc_emu.snapshot().released)
    drive.close()


def test_drive_over_can_forwarding(vesc_emu: VescEmulator, drive_motor: DriveMotorConfig) -> None:
    vesc_emu.can_units[7].erpm = 1234.0
    drive = make_drive(vesc_emu.port, drive_motor, can_id=7)
    drive.open()
    drive.activate()
    try:
        r = drive.read(0.0)
        assert r is not None and r.erpm == pytest.approx(1234, rel=0.01)
        drive.write(DriveCommand(t_s=0, mode="current", value=3.0))
        assert wait_for(lambda: set_commands(vesc_emu, 7) == [SetCurrent(3.0)])
        assert set_commands(vesc_emu) == []  # the local unit got nothing
    finally:
        drive.close()


def make_pair(
    port: str, motors: WheelMotorsConfig, *, right_port: str | None = None, right_can_id: int | None = None
) -> VescPairWheelMotors:
    settings = VescPairDriver(
        kind="vesc-pair", port=port, right_port=right_port, right_can_id=right_can_id, timeout_s=TIMEOUT_S
    )
    return VescPairWheelMotors(settings, motors, open_timeout_s=0.3)


def test_wheel_pair_over_can(vesc_emu: VescEmulator, wheel_motors: WheelMotorsConfig) -> None:
    wheels = make_pair(vesc_emu.port, wheel_motors, right_can_id=7)
    wheels.open()
    wheels.activate()
    try:
        first = wheels.read(0.0)
        assert first is not None and first.left_angle_rad == 0.0 and first.right_angle_rad == 0.0
        wheels.write(WheelsCommand(t_s=0, left_torque_nm=20.0, right_torque_nm=-400.0))
        assert wait_for(lambda: set_commands(vesc_emu) == [SetCurrent(20.0)])
        assert wait_for(lambda: set_commands(vesc_emu, 7) == [SetCurrent(-150.0)])  # clamped
        time.sleep(0.2)
        r = wheels.read(0.2)
        assert r is not None
        left, right = vesc_emu.snapshot(), vesc_emu.snapshot(7)
        assert r.left_speed_rad_s > 0 > r.right_speed_rad_s
        assert r.left_speed_rad_s == pytest.approx(erpm_to_wheel_speed(left.erpm, 30, 1.0), rel=0.2)
        assert r.right_speed_rad_s == pytest.approx(erpm_to_wheel_speed(right.erpm, 30, 1.0), rel=0.2)
        # 90 tachometer counts per turn
        assert r.left_angle_rad == pytest.approx(int(left.tachometer) * 2 * math.pi / 90, abs=0.2)
        wheels.write(WheelsCommand(t_s=0, left_torque_nm=5.0, right_torque_nm=5.0, released=True))
        assert wait_for(lambda: vesc_emu.snapshot().released and vesc_emu.snapshot(7).released)
    finally:
        wheels.close()


def test_wheel_pair_on_two_ports(wheel_motors: WheelMotorsConfig) -> None:
    with VescEmulator(controller_id=1) as left, VescEmulator(controller_id=2) as right:
        assert isinstance(left, VescEmulator) and isinstance(right, VescEmulator)
        wheels = make_pair(left.port, wheel_motors, right_port=right.port)
        assert wheels.check().ok
        wheels.open()
        wheels.activate()
        wheels.write(WheelsCommand(t_s=0, left_torque_nm=1.5, right_torque_nm=-2.5))
        assert wait_for(lambda: set_commands(left) == [SetCurrent(1.5)])
        assert wait_for(lambda: set_commands(right) == [SetCurrent(-2.5)])
        right.unplug()
        with pytest.raises(DriverError, match="link lost"):
            wheels.read(0.0)
        wheels.close()


def test_wheel_pair_rejects_a_reply_from_the_wrong_controller(
    vesc_emu: VescEmulator, wheel_motors: WheelMotorsConfig
) -> None:
    vesc_emu.can_units[7].controller_id = 9  # misconfigured CAN id on the bus
    wheels = VescPairWheelMotors(
        VescPairDriver(kind="vesc-pair", port=vesc_emu.port, right_can_id=7, timeout_s=TIMEOUT_S),
        wheel_motors,
        open_timeout_s=0.3,
        max_missed_replies=1,
    )
    wheels.open()
    with pytest.raises(DriverError, match="controller id 9"):
        wheels.read(0.0)
    wheels.close()


def test_check_reports_firmware_and_never_moves(
    vesc_emu: VescEmulator, drive_motor: DriveMotorConfig
) -> None:
    drive = make_drive(vesc_emu.port, drive_motor)
    result = drive.check()
    assert result.ok, result.detail
    assert "firmware 6.05" in result.detail and "36.0 V" in result.detail
    assert drive.lifecycle == Lifecycle.CLOSED
    assert set_commands(vesc_emu) == []
    vesc_emu.unit.fault_code = 4
    bad = make_drive(vesc_emu.port, drive_motor).check()
    assert not bad.ok and "ABS_OVER_CURRENT" in bad.detail

"""Small fakes of the driver and pipeline Protocols for the runtime's own tests.

A ``FakeWorld`` holds what the fake devices report (roll, steering angle, speed, e-stop
button) and which faults are on; the fake pipeline moves its speed toward the command in
``run`` and brakes in ``stop``/``estop`` (so standstill comes), and reports the world's
roll as its estimate. The drivers are ``BaseDriver`` subclasses, so their lifecycle is
the real one. Everything is module-level and plain, so it also works in a spawned process.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from core.config import ScooterdeckConfig, load_config
from core.control.pipeline import PipelineMode, PipelineOutput, PipelineOverrides, SensorFrame
from core.drivers.base import BaseDriver, DeviceCheck, DriverError, DriverSet
from core.messages import (
    ControllerInternals,
    DriveCommand,
    DriveReading,
    EstopReading,
    ImuSample,
    LeanSteerEstimate,
    OperatorCommand,
    SteeringCommand,
    SteeringReading,
)

REPO = Path(__file__).resolve().parents[3]


def escooter_config(**safety: Any) -> ScooterdeckConfig:
    """The shipped e-scooter config, with a gyro calibration present (READY at start)."""
    cfg = load_config(REPO / "configs" / "escooter.yaml")
    gyro = cfg.calibration.gyro.model_copy(update={"obtained_at": "2025-01-01T00:00:00Z", "method": "manual"})
    calibration = cfg.calibration.model_copy(update={"gyro": gyro})
    update: dict[str, Any] = {"calibration": calibration}
    if safety:
        update["safety"] = cfg.safety.model_copy(update=safety)
    return cfg.model_copy(update=update)


def uncalibrated(cfg: ScooterdeckConfig) -> ScooterdeckConfig:
    gyro = cfg.calibration.gyro.model_copy(update={"obtained_at": None, "method": "none"})
    return cfg.model_copy(update={"calibration": cfg.calibration.model_copy(update={"gyro": gyro})})


@dataclass
class FakeWorld:
    roll_rad: float = 0.0
    steer_rad: float = 0.0
    speed_m_s: float = 0.0
    gyro_noise_rad_s: float = 0.0
    gyro_bias_rad_s: float = 0.0
    estop_pressed: bool = False
    faults: dict[str, str] = field(default_factory=dict)  # role -> "nan" | "dropout" | "error" | "range"
    pipeline_fault: str | None = None  # "raise" | "nan"
    compute_s: float = 0.0  # extra virtual compute time per cycle (SteppedClock) or real sleep
    writes: list[tuple[float, str, Any]] = field(default_factory=list)  # (perf_counter, role, command)
    clock: Any = None


class _FakeDriver(BaseDriver):
    def __init__(self, role: Any, world: FakeWorld) -> None:
        super().__init__(role, "fake")
        self.world = world

    def check(self) -> DeviceCheck:
        return DeviceCheck(role=self.role, kind=self.kind, ok=True, detail="fake")

    def _fault(self) -> str | None:
        kind = self.world.faults.get(self.role)
        if kind == "error":
            raise DriverError(self.role, self.kind, "device stopped answering")
        return kind


class FakeImu(_FakeDriver):
    def __init__(self, world: FakeWorld) -> None:
        super().__init__("imu", world)
        self._n = 0

    def read(self, t_s: float) -> ImuSample | None:
        self._require_readable()
        fault = self._fault()
        if fault == "dropout":
            return None
        self._n += 1
        wiggle = self.world.gyro_noise_rad_s * math.sin(self._n * 1.7)
        b = self.world.gyro_bias_rad_s
        g = (b + wiggle, b - wiggle, b + 0.5 * wiggle)
        a = (0.0, 0.0, 9.81)
        if fault == "nan":
            g = (math.nan, 0.0, 0.0)
        elif fault == "range":
            g = (100.0, 0.0, 0.0)
        return ImuSample(t_s=t_s, gyro_rad_s=g, accel_m_s2=a)


class FakeSteering(_FakeDriver):
    def __init__(self, world: FakeWorld) -> None:
        super().__init__("steering", world)

    def read(self, t_s: float) -> SteeringReading | None:
        self._require_readable()
        fault = self._fault()
        if fault == "dropout":
            return None
        angle = math.nan if fault == "nan" else self.world.steer_rad
        return SteeringReading(t_s=t_s, counts=0, angle_rad=angle)

    def write(self, command: SteeringCommand) -> None:
        self._require_active()
        self.world.writes.append((time.perf_counter(), "steering", command))

    def zero_encoder(self) -> int:
        return 0


class FakeDrive(_FakeDriver):
    def __init__(self, world: FakeWorld) -> None:
        super().__init__("drive", world)

    def read(self, t_s: float) -> DriveReading | None:
        self._require_readable()
        fault = self._fault()
        if fault == "dropout":
            return None
        w = self.world.speed_m_s / 0.1079
        return DriveReading(t_s=t_s, erpm=w * 100, wheel_speed_rad_s=w, motor_current_a=0.0, input_voltage_v=40.0)

    def write(self, command: DriveCommand) -> None:
        self._require_active()
        if self.world.faults.get("drive_write") == "error":
            raise DriverError("drive", "fake", "write failed")
        self.world.writes.append((time.perf_counter(), "drive", command))


class FakeEstop(_FakeDriver):
    def __init__(self, world: FakeWorld) -> None:
        super().__init__("estop", world)

    def read(self, t_s: float) -> EstopReading | None:
        self._require_readable()
        self._fault()
        return EstopReading(t_s=t_s, pressed=self.world.estop_pressed)


def fake_drivers(world: FakeWorld) -> DriverSet:
    return DriverSet(imu=FakeImu(world), steering=FakeSteering(world), drive=FakeDrive(world), estop=FakeEstop(world))


class FakePipeline:
    """Speed follows the command at 2 m/s^2 in run, brakes at the safety rates in stop/estop."""

    def __init__(self, config: ScooterdeckConfig, world: FakeWorld) -> None:
        self.config = config
        self.world = world
        self.resets = 0
        self.modes: list[PipelineMode] = []

    def reset(self) -> None:
        self.resets += 1

    def apply_config(self, config: ScooterdeckConfig) -> None:
        self.config = config

    def set_overrides(self, overrides: PipelineOverrides) -> None:
        self.overrides = overrides

    def step(self, frame: SensorFrame, command: OperatorCommand, mode: PipelineMode, dt_s: float) -> PipelineOutput:
        w = self.world
        self.modes.append(mode)
        if w.compute_s:
            clock = w.clock
            if clock is not None and hasattr(clock, "_t"):
                clock._t += w.compute_s  # virtual compute time
            else:
                time.sleep(w.compute_s)
        if w.pipeline_fault == "raise":
            raise ValueError("estimator refused the measurement")
        safety = self.config.safety
        if mode == "run":
            target = command.speed_m_s
            step = 2.0 * dt_s
            w.speed_m_s += max(-step, min(step, target - w.speed_m_s))
        elif mode in ("stop", "estop"):
            decel = safety.stop_decel_m_s2 if mode == "stop" else safety.estop_decel_m_s2
            w.speed_m_s = max(0.0, w.speed_m_s - decel * dt_s)
        roll = math.nan if w.pipeline_fault == "nan" else w.roll_rad
        steer = frame.steering.angle_rad if frame.steering is not None else w.steer_rad
        estimate = LeanSteerEstimate(
            t_s=frame.t_s, x_m=0.0, y_m=0.0, yaw_rad=0.0, roll_rad=roll, roll_rate_rad_s=0.0,
            steer_rad=steer, speed_m_s=w.speed_m_s, covariance_diag=(0.01,) * 7,
        )
        internals = ControllerInternals(t_s=frame.t_s, controller="fake", speed_ref_m_s=command.speed_m_s)
        if mode == "hold":
            return PipelineOutput(None, None, None, estimate, internals, standstill=w.speed_m_s < 0.01)
        steering = SteeringCommand(t_s=frame.t_s, steer_rate_rad_s=0.0, enabled=True)
        if mode == "run":
            drive = DriveCommand(t_s=frame.t_s, mode="current", value=1.0)
        else:
            drive = DriveCommand(t_s=frame.t_s, mode="brake", value=5.0)
        return PipelineOutput(steering, drive, None, estimate, internals, standstill=w.speed_m_s < 0.01)


def read_messages(
    path: Path | Sequence[Path], topics: list[str] | None = None
) -> list[tuple[str, dict[str, Any]]]:
    """Every message of finished MCAP files (one, or a session's in order), as (topic, JSON)."""
    import json

    from mcap.reader import make_reader

    out: list[tuple[str, dict[str, Any]]] = []
    for p in [path] if isinstance(path, Path) else list(path):
        with p.open("rb") as f:
            reader = make_reader(f)
            out.extend(
                (channel.topic, json.loads(message.data))
                for _, channel, message in reader.iter_messages(topics=topics, log_time_order=False)
            )
    return out


def recorded_events(path: Path | Sequence[Path]) -> list[dict[str, Any]]:
    return [m for _, m in read_messages(path, ["/supervisor/events"])]


def wait_until(predicate: Any, timeout_s: float = 10.0, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out waiting for {what}")
        time.sleep(0.002)

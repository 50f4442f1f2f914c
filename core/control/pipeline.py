"""The estimator-plus-controller pipeline the runtime loop runs once per control period.

The loop hands it the readings that arrived this cycle and the operator's command, and
gets back the actuator commands. It holds the estimator and controller state; the
computations themselves are the pure step functions of ``core.estimation`` and
``core.control``. ``mode`` lets the supervisor switch between normal running and its
stops without knowing the controllers: ``run`` follows the operator, ``stop`` brakes to
standstill at ``safety.stop_decel_m_s2`` while balancing, ``estop`` brakes at
``safety.estop_decel_m_s2`` while balancing, ``hold`` keeps actuators released.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Protocol

from core.messages import (
    ControllerInternals,
    DriveCommand,
    DriveReading,
    GnssFix,
    ImuSample,
    LeanSteerEstimate,
    OperatorCommand,
    SegwayEstimate,
    SteeringCommand,
    SteeringReading,
    WheelsCommand,
    WheelsReading,
)

PipelineMode = Literal["run", "stop", "estop", "hold"]


@dataclass(frozen=True, slots=True)
class SensorFrame:
    """Readings that arrived during one control cycle (None: nothing new from that device)."""

    t_s: float
    imu: ImuSample | None = None
    gnss: GnssFix | None = None
    steering: SteeringReading | None = None
    drive: DriveReading | None = None
    wheels: WheelsReading | None = None


@dataclass(frozen=True, slots=True)
class PipelineOutput:
    steering: SteeringCommand | None
    drive: DriveCommand | None
    wheels: WheelsCommand | None
    estimate: LeanSteerEstimate | SegwayEstimate
    internals: ControllerInternals
    standstill: bool  # the stop it was asked for has reached standstill


class Pipeline(Protocol):
    def reset(self) -> None:
        """Forget estimator and controller state (before a new run)."""
        ...

    def step(
        self, frame: SensorFrame, command: OperatorCommand, mode: PipelineMode, dt_s: float
    ) -> PipelineOutput: ...

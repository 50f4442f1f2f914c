"""The estimator-plus-controller pipeline the runtime loop runs once per control period.

The loop hands it the readings that arrived this cycle and the operator's command, and
gets back the actuator commands. It holds the estimator and controller state; the
computations themselves are the pure step functions of ``core.estimation`` and
``core.control``. ``mode`` lets the supervisor switch between normal running and its
stops without knowing the controllers: ``run`` follows the operator, ``stop`` brakes at
``safety.stop_decel_m_s2`` while balancing (to standstill; a lean-steer vehicle, which
cannot balance below its minimum stable speed, to ``safety.catch_speed_m_s`` and holds it,
reporting ``at_catch_speed``), ``catch`` (lean-steer, after the operator caught the
vehicle) releases the drive and steers the bar back to centre, reporting ``standstill``
once centred, ``estop`` brakes at ``safety.estop_decel_m_s2`` to standstill while
balancing, ``hold`` keeps actuators released.

The loop talks to a pipeline only through this protocol: ``step`` each cycle, ``reset``
before a run, ``apply_config`` for live-tunable changes (ValueError when the config does
not suit the pipeline: the pipeline is then unchanged) and ``set_overrides`` for the typed
overrides of ``PipelineOverrides`` (research runs; none in normal operation).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, NamedTuple, Protocol

from core.config import ScooterdeckConfig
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

PipelineMode = Literal["run", "stop", "estop", "hold", "catch"]


@dataclass(frozen=True, slots=True)
class PipelineOverrides:
    """What a research run may override in the pipeline (None: the controller's own)."""

    pitch_ref_rad: float | None = None
    """Segway backstepping: track this pitch (rad) in ``run`` instead of the outer loop's (S0 figs. 10-11)."""


class SensorFrame(NamedTuple):
    """Readings that arrived during one control cycle (None: nothing new from that device).

    A named tuple, as ``PipelineOutput``: the loop makes one every cycle.
    """

    t_s: float
    imu: ImuSample | None = None
    gnss: GnssFix | None = None
    steering: SteeringReading | None = None
    drive: DriveReading | None = None
    wheels: WheelsReading | None = None


@dataclass(slots=True)
class PipelineOutput:
    """What a pipeline's step gives the loop: the commands, the estimate, the internals, the stop's progress.

    One is made every cycle and only read after: not frozen, because a frozen
    dataclass's ``__init__`` (``object.__setattr__`` per field) costs four times a plain
    one's (1.2 against 0.3 µs here). Treat it as read-only; ``dataclasses.replace``
    makes a changed copy.
    """

    steering: SteeringCommand | None
    drive: DriveCommand | None
    wheels: WheelsCommand | None
    estimate: LeanSteerEstimate | SegwayEstimate
    internals: ControllerInternals
    standstill: bool  # the stop it was asked for has reached standstill (catch: the bar is centred)
    at_catch_speed: bool = False  # stop, lean-steer: holding safety.catch_speed_m_s, ready to be caught


class Pipeline(Protocol):
    def reset(self) -> None:
        """Forget estimator and controller state (before a new run)."""
        ...

    def apply_config(self, config: ScooterdeckConfig) -> None:
        """Take new gains, limits and trajectory, keeping the estimate; ValueError (and no change) if unsuitable."""
        ...

    def set_overrides(self, overrides: PipelineOverrides) -> None:
        """Replace the overrides (``PipelineOverrides()``: none)."""
        ...

    def step(
        self, frame: SensorFrame, command: OperatorCommand, mode: PipelineMode, dt_s: float
    ) -> PipelineOutput: ...

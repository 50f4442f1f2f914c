"""What the server (or any other front end) may ask of a running vehicle.

The server adapts this to HTTP and websockets; it never touches drivers, the loop or
the supervisor directly. Every method is safe to call from any thread. Methods that the
supervisor may refuse raise ``Refused`` with the reason, and change nothing.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Literal, Protocol

from pydantic import BaseModel, ConfigDict

from core.config import ScooterdeckConfig
from core.messages import DriveHealth, LoopStats, OperatorCommand, SupervisorEvent, SupervisorState


class Refused(Exception):
    """The supervisor (or runtime) refused a request; ``reason`` says why. Nothing changed."""

    def __init__(self, reason: str) -> None:
        self.reason = reason
        super().__init__(reason)


class CalibrationResult(BaseModel):
    model_config = ConfigDict(frozen=True)

    bias_rad_s: tuple[float, float, float]
    noise_rad_s: tuple[float, float, float]
    samples: int
    duration_s: float


CalibrationState = Literal["idle", "running", "done", "rejected"]


class CalibrationProgress(BaseModel):
    """Progress of the gyro calibration job (GET /api/calibration/gyro; the /calibration topic adds t_s)."""

    model_config = ConfigDict(frozen=True)

    state: CalibrationState
    progress: float  # 0..1
    reason: str | None = None
    result: CalibrationResult | None = None


class RunInfo(BaseModel):
    """One recorded run (an MCAP file in the data directory)."""

    model_config = ConfigDict(frozen=True)

    name: str
    start_time: str | None  # ISO 8601
    duration_s: float | None
    size_bytes: int
    vehicle: str | None
    recovered: bool
    active: bool
    #: "run": the file of one run (from its Start); "idle": recorded between runs; None while recording.
    kind: Literal["run", "idle"] | None = None


class RuntimeStatus(BaseModel):
    model_config = ConfigDict(frozen=True)

    state: SupervisorState
    reason: str
    vehicle: str
    vehicle_kind: str
    drivers: dict[str, str]  # role -> "kind (lifecycle)"
    run_id: str | None
    loop: LoopStats | None
    calibration_present: bool
    config_version: int | None
    # seam 4: whether the present stretch (a run, or the time between runs) is being
    # recorded, and if not, why; and the last stop's first cause and what followed it
    recording: bool = False
    recording_problem: str | None = None
    first_cause: str | None = None
    chain: tuple[str, ...] = ()
    drive_health: DriveHealth | None = None  # newest /drive/health (battery, temperatures, fault)
    awaiting_catch: bool = False  # a controlled stop holds the catch speed: POST /api/run/catch when caught


class RuntimeApi(Protocol):
    @property
    def config(self) -> ScooterdeckConfig: ...

    def status(self) -> RuntimeStatus: ...
    def events(self, limit: int = 100) -> Sequence[SupervisorEvent]: ...

    # motion
    def start_run(self, speed_m_s: float | None = None, trajectory: str | None = None) -> None: ...
    def stop_run(self, reason: str = "operator stop") -> None: ...
    def estop(self, reason: str, source: str) -> None:
        """Latch an e-stop. Never refused, never blocks on anything but a lock-free flag."""
        ...

    def reset_estop(self, source: str) -> None: ...
    def stand_up(self, source: str) -> None:
        """Simulation only: stand a fallen or tilted vehicle back up at rest."""
        ...

    def catch_vehicle(self, source: str) -> None:
        """The operator has caught the vehicle a stop holds at the catch speed (Refused otherwise)."""
        ...

    def drive(self, command: OperatorCommand) -> None: ...

    # operator link (the server's control ownership feeds these)
    def set_operator(self, holder: str | None) -> None: ...
    def heartbeat(self) -> None: ...

    # configuration and calibration
    def apply_config(self, config: ScooterdeckConfig, version: int | None) -> None:
        """Use a new config; while RUNNING only live-tunable fields may differ (else Refused)."""
        ...

    def start_gyro_calibration(self, duration_s: float) -> None: ...
    def gyro_calibration(self) -> CalibrationProgress: ...

    # recordings
    def runs(self) -> list[RunInfo]: ...
    def run_path(self, name: str) -> Path: ...
    def export_csv(self, name: str) -> Path: ...
    def delete_run(self, name: str) -> None: ...

"""Request and response models of the Autobike routes (LabVIEW import, trajectory files, past runs, player)."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from core.config import FieldChange, ScooterdeckConfig


class _Response(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Placement(_Response):
    labview: str = Field(description="The LabVIEW field, as 'Cluster/Name'")
    labview_value: float
    path: str = Field(description="Where it went in our config (dotted path)")
    value: float
    unit: str
    note: str = ""


class NotPlaced(_Response):
    labview: str
    labview_value: float | bool | str
    reason: str


class LabviewImportPreview(_Response):
    """What importing a configuration.xml over the current config would give; nothing is saved yet."""

    import_id: str = Field(description="Save it with POST /api/config/import-labview/{import_id}/save")
    base_version: int | None = Field(description="The config version it was laid over")
    document: ScooterdeckConfig
    changes: list[FieldChange]
    placed: list[Placement]
    not_placed: list[NotPlaced]
    contradictions: list[str]


class TrajectorySummary(_Response):
    id: str = Field(description="Content id (16 hex digits)")
    name: str = Field(description="The uploaded file's name, made safe")
    rows: int
    length_m: float
    speed_min_m_s: float
    speed_max_m_s: float
    x_range_m: tuple[float, float]
    y_range_m: tuple[float, float]
    selected: bool = Field(description="The current config's trajectory is this file")
    warnings: list[str]


class TrajectoryPreview(TrajectorySummary):
    points: list[tuple[float, float]] = Field(description="X, Y (m, east and north of the start)")


class TrajectoriesResponse(_Response):
    trajectories: list[TrajectorySummary]


class RunOutcomeModel(_Response):
    """A run as the Logs view lists it."""

    name: str
    kind: Literal["recorded", "imported", "replayed"]
    vehicle: str | None
    start_time: str | None
    duration_s: float
    last_stop_reason: str | None
    max_roll_deg: float | None
    distance_m: float | None
    messages: int
    size_bytes: int
    active: bool


class RunsResponse(_Response):
    runs: list[RunOutcomeModel]
    problems: dict[str, str] = Field(default_factory=dict, description="Runs that could not be read, and why")


class ImportResponse(_Response):
    run: str = Field(description="The new run's name (GET /api/logs/{name} downloads it)")
    rows: int
    duration_s: float
    messages: int
    counts: dict[str, int]
    events: int
    files: dict[str, str]
    warnings: list[str]


class ReplayResponse(_Response):
    run: str = Field(description="The replay's run name")
    roll_rms_deg: float | None
    roll_rms_above_0_3_hz_deg: float | None
    steer_angle_correlation: float | None
    duration_s: float
    samples: int
    compared_with: str | None
    final_state: str
    final_reason: str
    warnings: list[str]


class PlayerIndex(_Response):
    """What a player needs first: the time span and the topics (with message counts)."""

    name: str
    t_start_s: float
    t_end_s: float
    topics: dict[str, int]
    estimate_topic: str | None
    outcome: RunOutcomeModel


class SeriesResponse(_Response):
    topic: str
    t_s: list[float]
    fields: dict[str, list[float]]
    stride: int = Field(description="Every stride-th message was taken")


class FrameResponse(_Response):
    t_s: float
    messages: dict[str, dict[str, Any]] = Field(description="The newest message of each topic at t_s")


class TrackResponse(_Response):
    topic: str | None
    t_s: list[float]
    x_m: list[float]
    y_m: list[float]
    gnss: list[tuple[float, float]] = Field(description="Latitude, longitude (deg) of the fixes")

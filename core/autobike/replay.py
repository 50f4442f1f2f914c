"""Replay a run (recorded, imported or replayed) through the one control cycle, offline.

Replay drivers stand behind the driver protocols (``Imu``, ``Gnss``, ``SteeringActuator``,
``DriveMotor``, ``EstopInput``): each ``read(t)`` returns the newest recorded reading with
``t_s <= t`` not returned before, exactly as a device returns its newest sample; the
actuators' ``write`` is recorded, never driven. ``core.runtime.offline.run_offline`` runs
``ControlLoop`` on a stepped clock over them, with the operator's requests scripted from
the recording (its ``/supervisor/events`` and ``/operator``), so a replay of one of our own
recordings with its own config goes through the same states and computes the same
estimate, to numerical precision.

The replay's MCAP has everything the cycle published (``/imu`` ... ``/estimate``,
``/cmd/*``, ``/supervisor/*``, ``/tf``) and, beside it, what the replayed file held:
``/onboard/*`` of an imported log as it was, and a recording's own ``/estimate``,
``/controller`` and ``/cmd/*`` as ``/recorded/...``. ``ReplayMetrics`` compares our
estimate with the recorded one (the on-board one of an imported log):

- ``roll_rms_deg``: RMS of our roll minus the recorded roll (deg), on our cycle times that
  have a recorded estimate within 1.5 periods, the recorded roll interpolated onto them;
- ``roll_rms_above_0_3_hz_deg``: the same after a 2nd-order Butterworth high-pass at 0.3 Hz
  (zero-phase), the band where both filters follow the same gyro;
- ``steer_angle_correlation``: Pearson correlation of our steer estimate with the recorded one;
- ``duration_s`` and ``samples`` (our estimates compared).
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel

from core.autobike.mcap_io import RunFile, read_run, write_run
from core.config import ScooterdeckConfig
from core.control.pipelines import make_pipeline
from core.drivers.base import BaseDriver, DeviceCheck, DriverSet, Role
from core.messages import (
    DriveCommand,
    DriveReading,
    EstopReading,
    GnssFix,
    ImuSample,
    LeanSteerEstimate,
    OperatorCommand,
    SegwayEstimate,
    SteeringCommand,
    SteeringReading,
    SupervisorEvent,
    SupervisorState,
    WheelsCommand,
    WheelsReading,
)
from core.runtime.offline import Scripted, Subscriber, run_offline

EPS_S = 50e-6  # a reading stamped within this of the read time is due (the loop's own tolerance)
HIGH_PASS_HZ = 0.3
RENAMED = {
    "/estimate": "/recorded/estimate",
    "/controller": "/recorded/controller",
    "/cmd/steering": "/recorded/cmd/steering",
    "/cmd/drive": "/recorded/cmd/drive",
    "/cmd/wheels": "/recorded/cmd/wheels",
}
KEPT = ("/onboard/estimate", "/onboard/controller", "/recorded/estimate", "/recorded/controller",
        "/recorded/cmd/steering", "/recorded/cmd/drive", "/recorded/cmd/wheels", "/log")
SENSOR_TOPICS = ("/imu", "/gnss", "/steering", "/drive", "/wheels", "/estop_input")


class _Feed:
    """Readings of one sensor in time order; ``next(t)`` gives the newest due and not yet given."""

    def __init__(self, messages: Sequence[BaseModel]) -> None:
        self.messages = sorted(messages, key=lambda m: float(getattr(m, "t_s", 0.0)))
        self.times = [float(getattr(m, "t_s", 0.0)) for m in self.messages]
        self.pos = 0

    def next(self, t_s: float) -> Any:
        j = bisect.bisect_right(self.times, t_s + EPS_S)
        if j <= self.pos:
            return None
        self.pos = j
        return self.messages[j - 1]


class _ReplayDriver(BaseDriver):
    def __init__(self, role: Role, feed: _Feed) -> None:
        super().__init__(role, "replay")
        self.feed = feed
        self.written: list[BaseModel] = []

    def check(self) -> DeviceCheck:
        return DeviceCheck(role=self.role, kind=self.kind, ok=True, detail=f"{len(self.feed.messages)} readings")

    def _read(self, t_s: float) -> Any:
        self._require_readable()
        return self.feed.next(t_s)

    def _record(self, command: BaseModel) -> None:
        self._require_active()
        self.written.append(command)  # recorded, not driven


class ReplayImu(_ReplayDriver):
    def read(self, t_s: float) -> ImuSample | None:
        out: ImuSample | None = self._read(t_s)
        return out


class ReplayGnss(_ReplayDriver):
    def read(self, t_s: float) -> GnssFix | None:
        out: GnssFix | None = self._read(t_s)
        return out


class ReplaySteering(_ReplayDriver):
    def read(self, t_s: float) -> SteeringReading | None:
        out: SteeringReading | None = self._read(t_s)
        return out

    def write(self, command: SteeringCommand) -> None:
        self._record(command)

    def zero_encoder(self) -> int:
        last = self.feed.messages[self.feed.pos - 1] if self.feed.pos else None
        return int(last.counts) if isinstance(last, SteeringReading) else 0


class ReplayDrive(_ReplayDriver):
    def read(self, t_s: float) -> DriveReading | None:
        out: DriveReading | None = self._read(t_s)
        return out

    def write(self, command: DriveCommand) -> None:
        self._record(command)


class ReplayWheels(_ReplayDriver):
    def read(self, t_s: float) -> WheelsReading | None:
        out: WheelsReading | None = self._read(t_s)
        return out

    def write(self, command: WheelsCommand) -> None:
        self._record(command)


class ReplayEstop(_ReplayDriver):
    """The recorded e-stop input, or (a run without one) a released button at every read."""

    def read(self, t_s: float) -> EstopReading | None:
        self._require_readable()
        if not self.feed.messages:
            return EstopReading(t_s=t_s, pressed=False)
        out: EstopReading | None = self.feed.next(t_s)
        return out


def replay_drivers(run: RunFile, config: ScooterdeckConfig) -> DriverSet:
    """Replay drivers for every role the config has, fed from the run's sensor topics."""
    def feed(topic: str) -> _Feed:
        return _Feed(run.topic(topic))

    d = config.drivers
    imu = ReplayImu("imu", feed("/imu"))
    return DriverSet(
        imu=imu,
        gnss=ReplayGnss("gnss", feed("/gnss")) if d.gnss is not None else None,
        steering=ReplaySteering("steering", feed("/steering")) if d.steering is not None else None,
        drive=ReplayDrive("drive", feed("/drive")) if d.drive is not None else None,
        wheels=ReplayWheels("wheels", feed("/wheels")) if d.wheels is not None else None,
        estop=ReplayEstop("estop", feed("/estop_input")) if d.estop is not None else None,
    )


def script_from(run: RunFile) -> list[Scripted]:
    """The operator's requests of a recording, from its supervisor events and operator commands."""
    S = SupervisorState
    script: list[Scripted] = []
    operators = [m for m in run.topic("/operator") if isinstance(m, OperatorCommand)]
    starts: set[float] = set()
    for e in run.topic("/supervisor/events"):
        if not isinstance(e, SupervisorEvent):
            continue
        operator = e.source == "operator" or e.source.startswith("operator:")
        if e.state == S.RUNNING and e.previous != S.RUNNING and operator:
            op = next((o for o in operators if abs(o.t_s - e.t_s) <= EPS_S), None)
            args: dict[str, Any] = {}
            if op is not None:
                args["speed_m_s"] = op.speed_m_s
                if op.follow_trajectory:
                    args["trajectory"] = "config"
            script.append(Scripted(e.t_s, "start", args))
            starts.add(e.t_s)
        elif e.state == S.STOPPING and e.previous != S.STOPPING and operator:
            script.append(Scripted(e.t_s, "stop", {"reason": e.reason, "source": e.source}))
        elif e.state == S.ESTOP and e.previous != S.ESTOP and e.source.startswith("estop:"):
            script.append(Scripted(e.t_s, "estop", {"reason": e.reason, "source": e.source}))
        elif e.state in (S.READY, S.IDLE) and e.previous in (S.ESTOP, S.FAULT) and operator:
            script.append(Scripted(e.t_s, "reset", {"source": e.source}))
    for op in operators:
        if not any(abs(op.t_s - t) <= EPS_S for t in starts):
            script.append(Scripted(op.t_s, "drive", {"command": op}))
    return sorted(script, key=lambda s: s.t_s)


@dataclass(frozen=True)
class ReplayMetrics:
    roll_rms_deg: float | None
    roll_rms_above_0_3_hz_deg: float | None
    steer_angle_correlation: float | None
    duration_s: float
    samples: int
    compared_with: str | None

    def as_json(self) -> dict[str, Any]:
        return dict(self.__dict__)


@dataclass
class ReplayResult:
    out: Path | None
    metrics: ReplayMetrics
    final_state: str
    final_reason: str
    counts: dict[str, int] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    estimates: list[BaseModel] = field(default_factory=list)

    def as_json(self) -> dict[str, Any]:
        return {
            **self.metrics.as_json(),
            "out": None if self.out is None else str(self.out),
            "final_state": self.final_state,
            "final_reason": self.final_reason,
            "messages": sum(self.counts.values()),
            "warnings": self.warnings,
        }


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


def compare(ours: Sequence[BaseModel], recorded: Sequence[BaseModel], period_s: float,
            compared_with: str | None) -> ReplayMetrics:
    """The replay's figures (see the module docstring) of our estimates against recorded ones."""
    mine = [m for m in ours if isinstance(m, LeanSteerEstimate | SegwayEstimate)]
    t = np.array([m.t_s for m in mine])
    duration = float(t[-1] - t[0]) if len(t) > 1 else 0.0
    rec = [m for m in recorded if isinstance(m, LeanSteerEstimate)]
    lean = [m for m in mine if isinstance(m, LeanSteerEstimate)]
    if len(rec) < 2 or len(lean) < 2:
        return ReplayMetrics(None, None, None, duration, len(mine), None)
    t_ours = np.array([m.t_s for m in lean])
    t_rec = np.array([m.t_s for m in rec])
    # only where a recorded estimate is near (an on-board estimate may be NaN for a stretch)
    j = np.clip(np.searchsorted(t_rec, t_ours), 1, len(t_rec) - 1)
    nearest = np.minimum(np.abs(t_rec[j] - t_ours), np.abs(t_rec[j - 1] - t_ours))
    inside = (t_ours >= t_rec[0]) & (t_ours <= t_rec[-1]) & (nearest <= 1.5 * period_s)
    t_ours = t_ours[inside]
    roll = np.array([m.roll_rad for m in lean])[inside]
    steer = np.array([m.steer_rad for m in lean])[inside]
    roll_rec = np.interp(t_ours, t_rec, np.array([m.roll_rad for m in rec]))
    steer_rec = np.interp(t_ours, t_rec, np.array([m.steer_rad for m in rec]))
    diff = roll - roll_rec
    band: float | None = None
    fs = 1.0 / period_s
    if len(diff) > 30:
        # here, not at the top: scipy.signal (with scipy.stats) is over a second of CPU that
        # every console start and command paid, through server.autobike_api, for this filter
        from scipy.signal import butter, filtfilt

        b, a = butter(2, HIGH_PASS_HZ / (fs / 2.0), "high")
        band = math.degrees(_rms(filtfilt(b, a, diff)))
    corr: float | None = None
    if np.std(steer) > 0 and np.std(steer_rec) > 0:
        corr = float(np.corrcoef(steer, steer_rec)[0, 1])
    return ReplayMetrics(
        roll_rms_deg=math.degrees(_rms(diff)),
        roll_rms_above_0_3_hz_deg=band,
        steer_angle_correlation=corr,
        duration_s=float(t_ours[-1] - t_ours[0]) if len(t_ours) > 1 else 0.0,
        samples=len(t_ours),
        compared_with=compared_with,
    )


def replay_run(run: RunFile, config: ScooterdeckConfig | None = None, out: Path | None = None) -> ReplayResult:
    """Replay ``run`` with ``config`` (default: its own) through the cycle; write ``out`` when given."""
    cfg = config or run.config
    sensors = [m for t, m in run.messages if t in SENSOR_TOPICS]
    if not sensors:
        raise ValueError("the run has no sensor messages to replay (/imu, /steering, ...)")
    t_end = max(float(getattr(m, "t_s", 0.0)) for m in sensors)
    drivers = replay_drivers(run, cfg)
    collected: list[tuple[str, BaseModel]] = []

    def collect(env: Any) -> None:
        collected.append((env.topic, env.message))

    result = run_offline(
        cfg, drivers, make_pipeline(cfg), duration_s=max(t_end, cfg.tasks.control_period_s),
        script=script_from(run), subscribers=[Subscriber(None, collect)], stop_on_refusal=False,
        epoch_ns=run.epoch_ns,
    )
    warnings = [f"scripted {r.kind} at {r.t_s:.3f} s refused: {r.value}" for r in result.refused]
    ours = [m for t, m in collected if t == "/estimate"]
    recorded_estimates = run.topic("/onboard/estimate")
    compared_with = "/onboard/estimate" if recorded_estimates else None
    if not recorded_estimates:
        recorded_estimates = run.topic("/estimate")
        compared_with = "/estimate" if recorded_estimates else None
    metrics = compare(ours, recorded_estimates, cfg.tasks.control_period_s, compared_with)
    counts: dict[str, int] = {}
    if out is not None:
        kept = [(RENAMED.get(t, t), m) for t, m in run.messages if t in RENAMED or (t in KEPT and t != "/log")]
        merged = sorted(
            collected + kept,
            key=lambda tm: float(getattr(tm[1], "t_s", 0.0)) if hasattr(tm[1], "t_s") else
            (tm[1].timestamp.to_ns() - run.epoch_ns) / 1e9,  # type: ignore[attr-defined]
        )
        written = write_run(
            out, cfg, merged, epoch_ns=run.epoch_ns, derive_views=False,
            metadata={"source": "replay", "replayed_from": run.metadata.get("scooterdeck.run", {}).get("run_id", "")},
        )
        counts = written.by_topic
    return ReplayResult(
        out=out, metrics=metrics, final_state=result.summary.final_state, final_reason=result.summary.final_reason,
        counts=counts, warnings=warnings, estimates=ours,
    )


def replay_file(path: Path, config: ScooterdeckConfig | None = None, out: Path | None = None) -> ReplayResult:
    return replay_run(read_run(path), config, out)

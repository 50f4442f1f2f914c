"""Offline closed-loop runs: the simulated drivers and the configured pipeline on a virtual clock.

``run_closed_loop`` builds the simulator (``core.sim.build_sim_drivers``) and the pipeline
(``core.control.pipelines.make_pipeline``) for one config, then steps them control period
by control period as fast as the CPU allows: read every driver at t, run the pipeline in
``run`` mode on the operator command, write the commands. The ground truth is read only
for the metrics; it never reaches the estimator.

Metrics (``ClosedLoopMetrics``; angles in degrees):

- ``fell``: the true roll (lean-steer) or pitch (segway) passed the safety limit
  (``safety.max_roll_deg`` / ``max_pitch_deg``, where the supervisor would stop) or the
  simulated vehicle fell; the run ends there;
- ``max_abs_roll_deg`` / ``max_abs_pitch_deg``: largest true |roll| / |pitch|;
- ``rms_lateral_error_m`` (lean-steer): true distance to the trajectory, RMS over the run;
- ``settling_time_s``: the last time the true angle error to the controller's reference
  (roll_ref / pitch_ref of the internals) was outside the band max(5 % of its initial
  value, ``SETTLING_FLOOR_DEG``); 0 when it never left it;
- ``overshoot_deg``: the largest excursion of that error past zero, on the side opposite
  to its initial sign (0 without one);
- ``duration_s``: simulated time covered.

``record`` (a path) writes the run to MCAP through ``core.runtime.recorder`` when that
module is present (``recording_available()``).
"""

from __future__ import annotations

import importlib
import importlib.util
import math
import shutil
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from core.config import (
    LEAN_STEER_KINDS,
    ScooterdeckConfig,
    config_to_data,
    parse_config,
)
from core.control.pipeline import PipelineMode, SensorFrame
from core.control.pipelines import make_pipeline
from core.control.trajectory import make_trajectory, path_errors
from core.messages import OperatorCommand, SimTruth
from core.sim import Scenario, build_sim_drivers

SETTLING_FRACTION = 0.05
"""Settling band: 5 % of the initial error (the common 5 % settling time)."""
SETTLING_FLOOR_DEG = 0.2
"""Smallest settling band (deg): below this the sensors' noise decides, not the controller."""


@dataclass(frozen=True)
class ClosedLoopMetrics:
    vehicle_kind: str
    controller: str
    fell: bool
    max_abs_roll_deg: float
    max_abs_pitch_deg: float
    rms_lateral_error_m: float
    settling_time_s: float
    overshoot_deg: float
    duration_s: float

    @property
    def lean_steer(self) -> bool:
        return self.vehicle_kind in LEAN_STEER_KINDS

    def as_json(self) -> dict[str, Any]:
        """The fields that apply to the vehicle (``scooterdeck sim --json``)."""
        out: dict[str, Any] = {"fell": self.fell}
        if self.lean_steer:
            out["max_abs_roll_deg"] = round(self.max_abs_roll_deg, 4)
            out["rms_lateral_error_m"] = round(self.rms_lateral_error_m, 4)
        else:
            out["max_abs_pitch_deg"] = round(self.max_abs_pitch_deg, 4)
        out["settling_time_s"] = round(self.settling_time_s, 4)
        out["overshoot_deg"] = round(self.overshoot_deg, 4)
        out["duration_s"] = round(self.duration_s, 4)
        return out


@dataclass
class ClosedLoopTrace:
    """What happened, one row per control cycle (SI units, radians)."""

    t_s: list[float] = field(default_factory=list)
    truth: list[SimTruth] = field(default_factory=list)
    angle_ref_rad: list[float] = field(default_factory=list)
    estimate_angle_rad: list[float] = field(default_factory=list)
    steer_limit_hit: list[bool] = field(default_factory=list)

    def array(self, name: str) -> np.ndarray:
        return np.array([getattr(s, name) for s in self.truth], dtype=np.float64)


@dataclass(frozen=True)
class ClosedLoopResult:
    metrics: ClosedLoopMetrics
    trace: ClosedLoopTrace
    config: ScooterdeckConfig
    wall_time_s: float
    recorded_to: Path | None = None


def with_overrides(
    config: ScooterdeckConfig,
    *,
    controller: str | None = None,
    trajectory: str | None = None,
    speed_m_s: float | None = None,
    updates: dict[str, Any] | None = None,
) -> ScooterdeckConfig:
    """A validated copy of ``config`` with the controller, trajectory kind or speed replaced.

    ``trajectory`` names a kind (line, circle, ascending_sine): the configured shape if it
    is of that kind, otherwise that kind with our default sizes (circle 5 m, the Autobike
    abort trajectory; ascending_sine 2 m x 30 m; line east). ``updates`` maps dotted paths
    (``control.balance.kp``) to values.
    """
    data = config_to_data(config)
    if controller is not None:
        data["control"]["active"] = controller
    if trajectory is not None and data["trajectory"]["shape"]["kind"] != trajectory:
        defaults: dict[str, dict[str, Any]] = {
            "line": {"kind": "line", "heading_deg": 0.0, "length_m": 100.0},
            "circle": {"kind": "circle", "radius_m": 5.0},
            "ascending_sine": {"kind": "ascending_sine", "amplitude_m": 2.0, "wavelength_m": 30.0, "length_m": 100.0},
        }
        if trajectory not in defaults:
            raise ValueError(f"unknown trajectory {trajectory!r} (choices: {', '.join(defaults)})")
        data["trajectory"]["shape"] = defaults[trajectory]
    if speed_m_s is not None:
        data["trajectory"]["reference_speed_m_s"] = speed_m_s
    for path, value in (updates or {}).items():
        node = data
        keys = path.split(".")
        for k in keys[:-1]:
            if node.get(k) is None:
                node[k] = {}
            node = node[k]
        node[keys[-1]] = value
    return parse_config(data, source=f"{config.name} (overrides)")


def recording_available() -> bool:
    """True when ``core.runtime.recorder`` (MCAP recording) is importable."""
    try:
        return importlib.util.find_spec("core.runtime.recorder") is not None
    except (ImportError, ValueError):
        return False


class _Recording:
    """The run on a topic bus, tapped by the runtime's MCAP recorder."""

    def __init__(self, config: ScooterdeckConfig, out: Path) -> None:
        bus_mod = importlib.import_module("core.runtime.bus")
        rec_mod = importlib.import_module("core.runtime.recorder")
        self.out = out
        self.tmp = Path(tempfile.mkdtemp(prefix="scooterdeck-sim-"))
        self.bus = bus_mod.TopicBus()
        self.recorder = rec_mod.Recorder(self.tmp, config, config_version=None, epoch_ns=time.time_ns(), fsync=False)
        if not self.recorder.start(self.bus.tap()):
            raise RuntimeError(f"recording could not start: {self.recorder.failed}")

    def publish(self, topic: str, message: Any) -> None:
        self.bus.publish(topic, message)

    def finish(self) -> Path:
        self.recorder.stop()
        if self.recorder.failed:
            raise RuntimeError(f"recording failed: {self.recorder.failed}")
        path = self.recorder.path
        assert path is not None
        self.out.parent.mkdir(parents=True, exist_ok=True)
        shutil.move(str(path), self.out)
        shutil.rmtree(self.tmp, ignore_errors=True)
        return self.out


def run_closed_loop(
    config: ScooterdeckConfig,
    *,
    duration_s: float = 20.0,
    speed_m_s: float | None = None,
    initial_roll_deg: float = 0.0,
    initial_pitch_deg: float = 0.0,
    seed: int | None = None,
    follow_trajectory: bool = True,
    turn: float = 0.0,
    scenario: Scenario | None = None,
    record: Path | None = None,
    mode_at: Callable[[float], PipelineMode] | None = None,
    stop_when_fallen: bool = True,
    pitch_ref_deg: float | None = None,
    progress: Callable[[float], None] | None = None,
) -> ClosedLoopResult:
    """Run the config's vehicle closed loop in simulation; see the module docstring.

    Lean-steer: the vehicle starts at the trajectory's start, heading along it, at
    ``speed_m_s`` (default ``trajectory.reference_speed_m_s``), leaning ``initial_roll_deg``,
    and is commanded that speed and, with ``follow_trajectory``, to follow the trajectory.
    Segway: it starts leaning ``initial_pitch_deg`` and is commanded ``speed_m_s`` (default 0);
    ``pitch_ref_deg`` makes the backstepping controller track that pitch (S0 figs. 10-11).
    The segway's settling and overshoot are of the pitch against ``pitch_ref_deg`` (0 when
    not given: upright), the lean-steer vehicle's of the roll against the controller's roll
    reference. ``mode_at(t)`` gives the pipeline mode (default ``run`` throughout).
    """
    if duration_s <= 0 or not math.isfinite(duration_s):
        raise ValueError("duration_s must be positive")
    lean = config.vehicle.kind in LEAN_STEER_KINDS
    if lean:
        speed = config.trajectory.reference_speed_m_s if speed_m_s is None else speed_m_s
        traj = make_trajectory(config.trajectory.shape)
        if scenario is None:
            scenario = Scenario(
                name="closed-loop",
                initial_roll_deg=initial_roll_deg,
                initial_speed_m_s=speed,
                initial_yaw_deg=math.degrees(traj.start_heading_rad),
            )
    else:
        speed = 0.0 if speed_m_s is None else speed_m_s
        traj = None
        if scenario is None:
            scenario = Scenario(name="closed-loop", initial_pitch_deg=initial_pitch_deg)
    drivers = build_sim_drivers(config, seed=seed, scenario=scenario)
    pipeline = make_pipeline(config)
    if pitch_ref_deg is not None:
        if lean or config.control.active != "backstepping":
            raise ValueError("pitch_ref_deg is for the segway's backstepping controller")
        pipeline.pitch_ref_override_rad = math.radians(pitch_ref_deg)  # type: ignore[attr-defined]
    for d in drivers.all():
        d.open()
        d.activate()
    recording = _Recording(config, Path(record)) if record is not None else None
    period = config.tasks.control_period_s
    n_steps = max(1, round(duration_s / period))
    limit = math.radians(config.safety.max_roll_deg if lean else config.safety.max_pitch_deg)
    trace = ClosedLoopTrace()
    command = OperatorCommand(t_s=0.0, speed_m_s=speed, turn=turn, follow_trajectory=follow_trajectory and lean)
    fell = False
    wall0 = time.perf_counter()
    t = 0.0
    assert drivers.truth is not None
    for k in range(n_steps + 1):
        t = k * period
        frame = SensorFrame(
            t_s=t,
            imu=drivers.imu.read(t),
            gnss=drivers.gnss.read(t) if drivers.gnss is not None else None,
            steering=drivers.steering.read(t) if drivers.steering is not None else None,
            drive=drivers.drive.read(t) if drivers.drive is not None else None,
            wheels=drivers.wheels.read(t) if drivers.wheels is not None else None,
        )
        if progress is not None:
            progress(t)
        mode: PipelineMode = mode_at(t) if mode_at is not None else "run"
        out = pipeline.step(frame, command.model_copy(update={"t_s": t}), mode, period)
        truth = drivers.truth.truth(t)
        trace.t_s.append(t)
        trace.truth.append(truth)
        trace.steer_limit_hit.append(out.internals.steer_limit_hit)
        if lean:
            trace.angle_ref_rad.append(out.internals.roll_ref_rad)
            trace.estimate_angle_rad.append(getattr(out.estimate, "roll_rad", 0.0))
        else:
            trace.angle_ref_rad.append(math.radians(pitch_ref_deg) if pitch_ref_deg is not None else 0.0)
            trace.estimate_angle_rad.append(getattr(out.estimate, "pitch_rad", 0.0))
        if recording is not None:
            for topic, msg in (
                ("/imu", frame.imu),
                ("/gnss", frame.gnss),
                ("/steering", frame.steering),
                ("/drive", frame.drive),
                ("/wheels", frame.wheels),
                ("/cmd/steering", out.steering),
                ("/cmd/drive", out.drive),
                ("/cmd/wheels", out.wheels),
                ("/estimate", out.estimate),
                ("/controller", out.internals),
                ("/sim/truth", truth),
            ):
                if msg is not None:
                    recording.publish(topic, msg)
        angle = truth.roll_rad if lean else truth.pitch_rad
        if truth.fallen or abs(angle) >= limit:
            fell = True
            if stop_when_fallen:
                break
        if k == n_steps:
            break
        if drivers.steering is not None and out.steering is not None:
            drivers.steering.write(out.steering)
        if drivers.drive is not None and out.drive is not None:
            drivers.drive.write(out.drive)
        if drivers.wheels is not None and out.wheels is not None:
            drivers.wheels.write(out.wheels)
    wall = time.perf_counter() - wall0
    for d in drivers.all():
        d.close()
    recorded = recording.finish() if recording is not None else None
    metrics = _metrics(config, trace, traj, fell, t)
    return ClosedLoopResult(metrics=metrics, trace=trace, config=config, wall_time_s=wall, recorded_to=recorded)


def settling_and_overshoot(t_s: np.ndarray, error_rad: np.ndarray) -> tuple[float, float]:
    """(settling time (s), overshoot (deg)) of an error signal; see the module docstring."""
    if len(error_rad) == 0:
        return 0.0, 0.0
    e = np.degrees(error_rad)
    e0 = e[0]
    band = max(SETTLING_FRACTION * abs(e0), SETTLING_FLOOR_DEG)
    outside = np.nonzero(np.abs(e) > band)[0]
    settling = float(t_s[outside[-1]]) if len(outside) else 0.0
    overshoot = float(max(0.0, np.max(-np.sign(e0) * e))) if e0 != 0.0 else 0.0
    return settling, overshoot


def _metrics(
    config: ScooterdeckConfig, trace: ClosedLoopTrace, traj: Any, fell: bool, t_end: float
) -> ClosedLoopMetrics:
    t = np.asarray(trace.t_s)
    lean = config.vehicle.kind in LEAN_STEER_KINDS
    roll = trace.array("roll_rad")
    pitch = trace.array("pitch_rad")
    ref = np.asarray(trace.angle_ref_rad)
    angle = roll if lean else pitch
    settling, overshoot = settling_and_overshoot(t, angle - ref)
    rms_lat = 0.0
    if lean and traj is not None:
        xs, ys, yaws = trace.array("x_m"), trace.array("y_m"), trace.array("yaw_rad")
        lat = [
            path_errors(traj, xs[i : i + 256], ys[i : i + 256], yaws[i : i + 256]).lateral_m
            for i in range(0, len(xs), 256)
        ]
        rms_lat = float(np.sqrt(np.mean(np.square(np.concatenate(lat))))) if lat else 0.0
    return ClosedLoopMetrics(
        vehicle_kind=config.vehicle.kind,
        controller=config.control.active,
        fell=fell,
        max_abs_roll_deg=float(np.degrees(np.max(np.abs(roll)))) if len(roll) else 0.0,
        max_abs_pitch_deg=float(np.degrees(np.max(np.abs(pitch)))) if len(pitch) else 0.0,
        rms_lateral_error_m=rms_lat,
        settling_time_s=settling,
        overshoot_deg=overshoot,
        duration_s=float(t_end),
    )

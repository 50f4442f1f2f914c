"""Offline closed-loop runs: the simulated vehicle on the real control cycle, on a virtual clock.

``run_closed_loop`` builds the simulator (``core.sim.build_sim_drivers``) and the pipeline
(``core.control.pipelines.make_pipeline``) for one config and hands them to
``core.runtime.offline.run_offline``: the runtime's own ``ControlLoop`` (supervisor, start
checks, monitors, actuator writes, publishing) stepped on a ``SteppedClock`` as fast as the
CPU allows. Nothing of the cycle is written here. The run starts the way the console starts
one: the loop boots READY (with the config's gyro calibration; see
``assume_gyro_calibration`` when the config has none), the operator's ``start`` comes at the
second control cycle (the first gave the start checks their estimate) and must pass every
start check, or the run is refused with the supervisor's reasons. The ground truth
(``/sim/truth``) is read only for the metrics; it never reaches the estimator.

The start of a lean-steer vehicle: in the console the simulated e-scooter starts at rest and
is held upright (by hand, as in the thesis' tests) until it reaches 2 m/s
(``Scenario.for_runtime``); below its minimum stable speed nothing else can keep it up. A
closed-loop run instead starts it *rolling* at the commanded speed, released, leaning
``initial_roll_deg``, as the thesis' simulations start: the run measures the controller at
that speed, not the hand (held until 2 m/s, a run at 1.7 m/s would never be let go). Pass
``scenario=Scenario.for_runtime(config)`` to simulate the console's held start instead.

Metrics (``ClosedLoopMetrics``; angles in degrees; every one from the ground truth):

- ``fell``: the supervisor stopped for roll (lean-steer) or pitch (segway) beyond
  ``safety.max_roll_deg`` / ``max_pitch_deg`` (its ``monitor:roll`` / ``monitor:pitch``
  stop, on its estimate, as on the vehicle), or the simulated vehicle fell over; with
  ``stop_when_fallen`` the run ends there;
- ``stop_reason`` / ``stop_state``: the supervisor's first stop of the run (its reason and
  the state it went to: STOPPING, ESTOP, FAULT), None when it ran to the end;
- ``max_abs_roll_deg`` / ``max_abs_pitch_deg``: largest true |roll| / |pitch|;
- ``rms_lateral_error_m`` (lean-steer): true distance to the trajectory, RMS over the run;
- ``settling_time_s``: the last time the true angle error to the controller's reference
  (roll_ref / pitch_ref of the internals) was outside the band max(5 % of its initial
  value, ``SETTLING_FLOOR_DEG``); 0 when it never left it;
- ``overshoot_deg``: the largest excursion of that error past zero, on the side opposite
  to its initial sign (0 without one);
- ``duration_s``: simulated time covered.

``record`` (a path) writes the run to one MCAP file through the runtime's recorder tap,
with the same topics as a console run, the derived Foxglove ``/tf``, ``/gnss/fix`` and
``/log`` included.

The sweeps (``core.sweep``) run their full-cycle scenarios through ``run_closed_loop``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from operator import attrgetter
from pathlib import Path
from typing import Any

import numpy as np

from core.config import (
    LEAN_STEER_KINDS,
    ScooterdeckConfig,
    config_to_data,
    parse_config,
)
from core.control.pipeline import PipelineMode, PipelineOverrides
from core.control.pipelines import make_pipeline
from core.control.trajectory import make_trajectory, path_errors
from core.messages import ControllerInternals, OperatorCommand, SimTruth, SupervisorEvent
from core.runtime.offline import Scripted, Subscriber, run_offline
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
    stop_reason: str | None = None
    stop_state: str | None = None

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
        out["stop_state"] = self.stop_state
        out["stop_reason"] = self.stop_reason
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
        return np.array(list(map(attrgetter(name), self.truth)), dtype=np.float64)


@dataclass(frozen=True)
class ClosedLoopResult:
    metrics: ClosedLoopMetrics
    trace: ClosedLoopTrace
    config: ScooterdeckConfig
    wall_time_s: float
    recorded_to: Path | None = None
    events: tuple[SupervisorEvent, ...] = ()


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



def assume_gyro_calibration(config: ScooterdeckConfig) -> tuple[ScooterdeckConfig, str | None]:
    """The config with a gyro calibration present, and a note saying what was assumed (None: nothing).

    A real start needs one (the supervisor stays IDLE without it). The shipped simulated
    configs carry none: a closed-loop run then takes the configured bias values as the
    calibration (method ``default``) and says so; the simulated gyro keeps its own per-seed
    bias, which the estimator has to live with, exactly as before the supervisor was in the
    loop. The runtime's own calibration job needs the vehicle standing still, which a run
    that starts rolling at speed never is.
    """
    if config.calibration.gyro_present:
        return config, None
    gyro = config.calibration.gyro.model_copy(
        update={"obtained_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "method": "default"}
    )
    calibrated = config.model_copy(update={"calibration": config.calibration.model_copy(update={"gyro": gyro})})
    g = config.calibration.gyro
    note = (
        "offline run: the config has no gyro calibration; the configured bias "
        f"({g.bias_x_rad_s:g}, {g.bias_y_rad_s:g}, {g.bias_z_rad_s:g}) rad/s is taken as calibrated"
    )
    return calibrated, note


def _requests_of(
    mode_at: Callable[[float], PipelineMode], period: float, n_steps: int, t_start: float
) -> list[Scripted]:
    """``mode_at`` as operator requests: the first ``stop`` a controlled stop, the first ``estop`` an e-stop."""
    out: list[Scripted] = []
    previous: PipelineMode = "run"
    for k in range(n_steps + 1):
        t = k * period
        if t < t_start:
            continue
        mode = mode_at(t)
        if mode == previous:
            continue
        if previous != "run" and mode != "estop":
            raise ValueError(f"mode_at: from {previous!r} the supervisor only goes on to 'estop', not {mode!r}")
        if mode == "stop":
            out.append(Scripted(t, "stop", {"reason": "mode_at: stop", "source": "operator"}))
        elif mode == "estop":
            out.append(Scripted(t, "estop", {"reason": "mode_at: e-stop", "source": "estop:script"}))
        else:
            raise ValueError(f"mode_at: {mode!r} is not a request (run, stop or estop)")
        previous = mode
    return out


class _TraceTap:
    """Builds the per-cycle trace from the published /estimate, /controller and /sim/truth."""

    TOPICS = ("/estimate", "/controller", "/sim/truth", "/supervisor/events")

    def __init__(self, lean: bool, pitch_ref_rad: float | None) -> None:
        self.lean = lean
        self.pitch_ref_rad = pitch_ref_rad
        self.trace = ClosedLoopTrace()
        self.estimate: Any = None
        self.internals: ControllerInternals | None = None
        self.fell = False

    def on_message(self, env: Any) -> None:
        msg = env.message
        if env.topic == "/estimate":
            self.estimate = msg
        elif env.topic == "/controller":
            self.internals = msg
        elif env.topic == "/supervisor/events":
            if isinstance(msg, SupervisorEvent) and msg.source in FELL_SOURCES:
                self.fell = True
        elif isinstance(msg, SimTruth):
            self._row(msg)

    def _row(self, truth: SimTruth) -> None:
        # the loop publishes a cycle's /estimate and /controller before its /sim/truth; none
        # since the last truth: the pipeline computed nothing this cycle
        tr = self.trace
        est, internals = self.estimate, self.internals
        self.estimate = self.internals = None
        tr.t_s.append(truth.t_s)
        tr.truth.append(truth)
        tr.steer_limit_hit.append(bool(internals.steer_limit_hit) if internals is not None else False)
        if self.lean:
            previous = tr.angle_ref_rad[-1] if tr.angle_ref_rad else 0.0
            tr.angle_ref_rad.append(internals.roll_ref_rad if internals is not None else previous)
            tr.estimate_angle_rad.append(float(getattr(est, "roll_rad", math.nan)))
        else:
            tr.angle_ref_rad.append(self.pitch_ref_rad if self.pitch_ref_rad is not None else 0.0)
            tr.estimate_angle_rad.append(float(getattr(est, "pitch_rad", math.nan)))
        if truth.fallen:
            self.fell = True


FELL_SOURCES = frozenset({"monitor:roll", "monitor:pitch"})
"""The supervisor's stops that mean the vehicle fell: roll (lean-steer) or pitch (segway) past its limit."""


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
    """Run the config's vehicle closed loop in simulation on the real cycle; see the module docstring.

    Lean-steer: the vehicle starts at the trajectory's start, heading along it, rolling at
    ``speed_m_s`` (default ``trajectory.reference_speed_m_s``), leaning ``initial_roll_deg``,
    and is commanded that speed and, with ``follow_trajectory``, to follow the trajectory.
    Segway: it starts leaning ``initial_pitch_deg`` and is commanded ``speed_m_s`` (default 0);
    ``pitch_ref_deg`` makes the backstepping controller track that pitch (S0 figs. 10-11).
    The segway's settling and overshoot are of the pitch against ``pitch_ref_deg`` (0 when
    not given: upright), the lean-steer vehicle's of the roll against the controller's roll
    reference. ``mode_at(t)``: the operator's requests over time (``stop``: a controlled
    stop, ``estop``: an e-stop, the first time it returns them; default ``run`` throughout).
    RuntimeError when the supervisor refuses the start (with its reasons).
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
            # held at theta0 until its wheels get their first command (the start), then let go, as
            # S0 lets go at theta0; on its stand again once its motors are cut at standstill after
            # a stop: the runtime's segway start (Scenario.for_runtime), leaning theta0
            scenario = Scenario(
                name="closed-loop", initial_pitch_deg=initial_pitch_deg, held=True, release_on_command=True
            )
    if pitch_ref_deg is not None and (lean or config.control.active != "backstepping"):
        raise ValueError("pitch_ref_deg is for the segway's backstepping controller")
    config, note = assume_gyro_calibration(config)
    drivers = build_sim_drivers(config, seed=seed, scenario=scenario)
    pipeline = make_pipeline(config)
    if pitch_ref_deg is not None:
        pipeline.set_overrides(PipelineOverrides(pitch_ref_rad=math.radians(pitch_ref_deg)))
    period = config.tasks.control_period_s
    n_steps = max(1, round(duration_s / period))
    script = start_script(config, speed_m_s=speed, follow_trajectory=follow_trajectory and lean, turn=turn)
    t_start = script[0].t_s
    if mode_at is not None:
        script.extend(_requests_of(mode_at, period, n_steps, t_start))
    tap = _TraceTap(lean, math.radians(pitch_ref_deg) if pitch_ref_deg is not None else None)
    result = run_offline(
        config,
        drivers,
        pipeline,
        duration_s=n_steps * period,
        script=script,
        subscribers=[Subscriber(_TraceTap.TOPICS, tap.on_message)],
        record_to=Path(record) if record is not None else None,
        until=(lambda loop: tap.fell) if stop_when_fallen else None,
        stop_on_refusal={"start"},  # a stop refused after a fall is no reason to end the run
        notes=[note] if note else (),
        progress=progress,
    )
    refused = [r for r in result.refused if r.kind == "start"]
    if refused:
        raise RuntimeError(f"the supervisor refused the start at t = {refused[0].t_s:g} s: {refused[0].value}")
    stop = result.first_stop
    metrics = _metrics(
        config, tap.trace, traj, tap.fell, result.t_end_s,
        stop_reason=stop.reason if stop is not None else None,
        stop_state=str(stop.state) if stop is not None else None,
    )
    return ClosedLoopResult(
        metrics=metrics, trace=tap.trace, config=config, wall_time_s=result.wall_time_s,
        recorded_to=result.recorded_to, events=result.events,
    )


def start_script(
    config: ScooterdeckConfig, *, speed_m_s: float, follow_trajectory: bool, turn: float = 0.0
) -> list[Scripted]:
    """The operator's start of an offline run: at the second control cycle (the first gave the
    start checks an estimate), ``start`` at ``speed_m_s`` (following the configured trajectory
    or not), then the turn as a drive command when there is one."""
    t = config.tasks.control_period_s
    script = [Scripted(t, "start", {"speed_m_s": speed_m_s, "trajectory": "config" if follow_trajectory else None})]
    if turn != 0.0:
        command = OperatorCommand(t_s=t, speed_m_s=speed_m_s, turn=turn, follow_trajectory=follow_trajectory)
        script.append(Scripted(t, "drive", {"command": command}))
    return script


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
    config: ScooterdeckConfig,
    trace: ClosedLoopTrace,
    traj: Any,
    fell: bool,
    t_end: float,
    *,
    stop_reason: str | None = None,
    stop_state: str | None = None,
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
        # the whole run at once, every segment searched (no hint: the closest pass), without
        # the preview's lists of curvature ahead
        xs, ys, yaws = trace.array("x_m"), trace.array("y_m"), trace.array("yaw_rad")
        lat = path_errors(traj, xs, ys, yaws, preview=False).lateral_m
        rms_lat = float(np.sqrt(np.mean(np.square(lat)))) if len(lat) else 0.0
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
        stop_reason=stop_reason,
        stop_state=stop_state,
    )

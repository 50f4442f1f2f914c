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

The sweeps below (``sweep``, the batch controllers) are still the vectorized true-state
batch; moving them onto this cycle is another change.
"""

from __future__ import annotations

import importlib.util
import math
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
from core.control.pipeline import PipelineMode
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
        return np.array([getattr(s, name) for s in self.truth], dtype=np.float64)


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


def recording_available() -> bool:
    """True when ``core.runtime.recorder`` (MCAP recording) is importable."""
    try:
        return importlib.util.find_spec("core.runtime.recorder") is not None
    except (ImportError, ValueError):
        return False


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
        # seam with helper "perf": becomes pipeline.set_overrides(PipelineOverrides(pitch_ref_rad=...))
        pipeline.pitch_ref_override_rad = math.radians(pitch_ref_deg)  # type: ignore[attr-defined]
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
        stop_reason=stop_reason,
        stop_state=stop_state,
    )


# --------------------------------------------------------------------------- sweeps (batch)

SWEEP_INITIAL_ROLL_DEG = 2.0
"""The roll the lean-steer vehicle starts each sweep scenario with (a small push)."""
SWEEP_DECAY_RATIO = 0.5
"""Stable: the roll error's largest |value| over the last quarter of the run is below this
fraction of the largest over the first quarter (or below ``SWEEP_QUIET_DEG``)."""
SWEEP_QUIET_DEG = 0.25


@dataclass(frozen=True)
class SweepOutcome:
    """One scenario of a sweep: its speed and gains, whether it balanced, and how."""

    speed_m_s: float
    kp: float
    kd: float
    stable: bool
    fell: bool
    fall_time_s: float | None
    max_abs_angle_deg: float
    final_error_deg: float

    def as_json(self) -> dict[str, Any]:
        return {
            "speed_m_s": round(self.speed_m_s, 6),
            "kp": round(self.kp, 6),
            "kd": round(self.kd, 6),
            "stable": self.stable,
            "fell": self.fell,
            "fall_time_s": None if self.fall_time_s is None else round(self.fall_time_s, 4),
            "max_abs_angle_deg": round(self.max_abs_angle_deg, 4),
        }


def _lean_batch_controller(
    config: ScooterdeckConfig, kp: np.ndarray, kd: np.ndarray, speeds: np.ndarray, references: list[np.ndarray]
) -> Callable[[float, np.ndarray], np.ndarray]:
    """The vectorized lean-steer controller of the sweeps, on the true state (N, 7).

    pd: delta_dot = kp (phi_ref - phi) - kd phi_dot; cascade: kp is the outer P and kd the
    inner P (S1 app. C.2's "P" and "D"), i.e. the PD kp kd, kd (+ inner_kd); path: the
    cascade with the path tracker's LQR. pd and cascade get the roll reference of the
    trajectory's curvature (the steady-turn feed-forward, no path feedback), so that what
    decides stability is the balancing loop, which is S1 4.1's question. Every roll
    reference it computes is appended to ``references`` (one (N,) array per call).
    """
    from core.config import LeanSteerVehicle, PathLQR
    from core.control.balance import PdGains, SteerLimits, limit_steer_rate
    from core.control.path import PathTracker, path_tracking
    from core.models.leansteer import LeanSteerParams

    assert isinstance(config.vehicle, LeanSteerVehicle)
    params = LeanSteerParams.from_vehicle(config.vehicle)
    traj = make_trajectory(config.trajectory.shape)
    limits = SteerLimits.from_config(config)
    rt = config.control.roll_tracking
    max_ref = math.radians(rt.max_roll_ref_deg if rt is not None else 15.0)
    active = config.control.active
    if active == "pd":
        kp_eff, kd_eff = kp, kd
    else:
        extra = rt.inner_kd if rt is not None else 0.0
        kp_eff, kd_eff = kp * kd, kd + extra
    weights = config.control.path_lqr or PathLQR(q_lateral=1.0, q_heading=1.0, r=1.0)
    pairs = list(zip(kp_eff.tolist(), kd_eff.tolist(), strict=True)) if active == "path" else [(1.0, 1.0)]
    trackers = [PathTracker.build(params, weights, PdGains(a, b)) for a, b in pairs]
    ff_tracker = trackers[0]

    hint: dict[str, np.ndarray | None] = {"index": None}

    def controller(t: float, x: np.ndarray) -> np.ndarray:
        roll_ref = _reference(x)
        references.append(roll_ref)
        rate = kp_eff * (roll_ref - x[:, 3]) - kd_eff * x[:, 4]
        limited, _ = limit_steer_rate(rate, x[:, 5], limits)
        return limited[:, None]

    def _reference(x: np.ndarray) -> np.ndarray:
        errs = path_errors(traj, x[:, 0], x[:, 1], x[:, 2], hint["index"])
        hint["index"] = errs.index
        if active == "path":
            ref = np.array(
                [
                    float(
                        path_tracking(
                            type(errs)(
                                lateral_m=errs.lateral_m[i],
                                heading_rad=errs.heading_rad[i],
                                curvature_1_m=errs.curvature_1_m[i],
                                path_heading_rad=errs.path_heading_rad[i],
                                index=errs.index[i],
                            ),
                            x[i, 3],
                            x[i, 4],
                            x[i, 5],
                            x[i, 6],
                            trackers[i],
                        )
                    )
                    for i in range(len(x))
                ]
            )
        else:
            _, ref = ff_tracker.feedforward(errs.curvature_1_m, x[:, 6])
        return np.asarray(np.clip(ref, -max_ref, max_ref), dtype=np.float64)

    return controller


def _segway_batch_controller(
    config: ScooterdeckConfig, speeds: np.ndarray
) -> Callable[[float, np.ndarray], np.ndarray]:
    """The segway's controller on the true S0 state (N, 4), commanded speeds ramping from 0."""
    from core.config import SegwayVehicle
    from core.control.segway import (
        BacksteppingGains,
        backstepping_step,
        pitch_reference,
        pole_placement_gain,
        pole_placement_torque,
    )
    from core.models.segway import SegwayParams

    assert isinstance(config.vehicle, SegwayVehicle)
    params = SegwayParams.from_vehicle(config.vehicle)
    wheels = config.motors.wheels
    assert wheels is not None
    max_total = 2.0 * wheels.torque_constant_nm_a * wheels.max_current_a * wheels.gear_ratio
    period = config.tasks.control_period_s
    ramp = 0.5
    z1_state = np.zeros(len(speeds))
    last_t = [-period]
    if config.control.active == "pole-placement":
        assert config.control.pole_placement is not None
        K = pole_placement_gain(params, config.control.pole_placement)
    else:
        bs = config.control.backstepping
        assert bs is not None
        gains = BacksteppingGains.from_config(bs, math.radians(max(1.0, config.safety.max_pitch_deg - 5.0)))

    def references(t: float) -> tuple[np.ndarray, np.ndarray]:
        t_ramp = np.abs(speeds) / ramp
        v = np.sign(speeds) * ramp * np.minimum(t, t_ramp)
        pos = np.where(t < t_ramp, 0.5 * np.sign(speeds) * ramp * t * t, 0.5 * speeds * t_ramp + speeds * (t - t_ramp))
        return pos, v

    def controller(t: float, x: np.ndarray) -> np.ndarray:
        pos_ref, v_ref = references(t)
        if config.control.active == "pole-placement":
            ref = np.column_stack([np.zeros_like(v_ref), np.zeros_like(v_ref), pos_ref, v_ref])
            torque = pole_placement_torque(x, ref, K)
        else:
            theta_ref = pitch_reference(pos_ref, x[:, 2], v_ref, x[:, 3], gains)
            dt = max(t - last_t[0], 0.0)
            z1, torque = backstepping_step(z1_state, x[:, 0], x[:, 1], theta_ref, dt, gains, params)
            z1_state[:] = z1
            last_t[0] = t
        return np.clip(torque, -max_total, max_total)[:, None]

    return controller


def _with_progress(
    controller: Callable[[float, np.ndarray], np.ndarray], progress: Callable[[float], None] | None
) -> Callable[[float, np.ndarray], np.ndarray]:
    if progress is None:
        return controller
    hook = progress

    def wrapped(t: float, x: np.ndarray) -> np.ndarray:
        hook(t)
        return controller(t, x)

    return wrapped


def _classify(t: np.ndarray, error_rad: np.ndarray, fallen: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(stable, max |error| deg, final |error| deg) per scenario from errors of shape (K, N)."""
    e = np.degrees(np.abs(error_rad))
    k = len(t)
    first = e[: max(1, k // 4)].max(axis=0)
    last = e[-max(1, k // 4) :].max(axis=0)
    stable = ~fallen & ((last < SWEEP_DECAY_RATIO * first) | (last < SWEEP_QUIET_DEG))
    return stable, e.max(axis=0), e[-1]


def sweep(
    config: ScooterdeckConfig,
    speeds_m_s: list[float],
    *,
    kp: list[float] | None = None,
    kd: list[float] | None = None,
    duration_s: float = 20.0,
    initial_roll_deg: float = SWEEP_INITIAL_ROLL_DEG,
    progress: Callable[[float], None] | None = None,
) -> list[SweepOutcome]:
    """Batch-simulate every (speed, kp, kd) combination at once (``core.sim.batch``).

    Lean-steer: the true-state controller of ``_lean_batch_controller`` at constant speed
    on the configured trajectory, from ``initial_roll_deg``; ``kp``/``kd`` default to the
    configured balancing gains (pd: control.balance; cascade/path: roll_tracking outer_kp,
    inner_kp). Segway: the configured controller commanded each speed from rest (kp/kd
    unused). A scenario is stable when it did not pass the safety angle limit and its
    angle error decayed (``SWEEP_DECAY_RATIO``) or stayed quiet (``SWEEP_QUIET_DEG``).
    ``progress(t)`` is called with the simulated time as the batch advances.
    """
    from core.models.leansteer import LeanSteerParams
    from core.models.segway import SegwayParams
    from core.sim.batch import leansteer_initial_states, simulate_batch

    lean = config.vehicle.kind in LEAN_STEER_KINDS
    period = config.tasks.control_period_s
    # RK4 at half the control period (at most the simulator's physics step x 10): the
    # fastest closed-loop poles are near -13 /s (lean-steer) and -10 /s (segway), so
    # |lambda h| < 0.07 and the integration error is far below what decides stability
    dt = min(0.5 * period, 10.0 / config.simulation.physics_rate_hz)
    if lean:
        active = config.control.active
        if active == "pd":
            assert config.control.balance is not None
            base_kp, base_kd = config.control.balance.kp, config.control.balance.kd
        else:
            rt = config.control.roll_tracking
            assert rt is not None
            base_kp, base_kd = rt.outer_kp, rt.inner_kp
        kps = kp if kp else [base_kp]
        kds = kd if kd else [base_kd]
        grid = [(v, a, b) for v in speeds_m_s for a in kps for b in kds]
        v_arr = np.array([g[0] for g in grid], dtype=np.float64)
        kp_arr = np.array([g[1] for g in grid], dtype=np.float64)
        kd_arr = np.array([g[2] for g in grid], dtype=np.float64)
        traj = make_trajectory(config.trajectory.shape)
        x0 = leansteer_initial_states(v_arr, roll_rad=math.radians(initial_roll_deg))
        x0[:, 2] = traj.start_heading_rad
        x0[:, 0], x0[:, 1] = traj.start[0], traj.start[1]
        params_l = LeanSteerParams.from_config(config)
        refs: list[np.ndarray] = []
        res = simulate_batch(
            "leansteer",
            params_l,
            x0,
            _with_progress(_lean_batch_controller(config, kp_arr, kd_arr, v_arr, refs), progress),
            duration_s=duration_s,
            dt_s=dt,
            control_period_s=period,
            fall_angle_rad=math.radians(config.safety.max_roll_deg),
        )
        # the reference each recorded state was controlled to (the last state: the last one)
        ref = np.array(refs[: len(res.t_s)] + [refs[-1]] * max(0, len(res.t_s) - len(refs)))
        angle = res.x[:, :, 3]
        error = angle - ref
    else:
        grid = [(v, 0.0, 0.0) for v in speeds_m_s]
        v_arr = np.array(speeds_m_s, dtype=np.float64)
        params_s = SegwayParams.from_config(config)
        x0 = np.zeros((len(v_arr), 4))
        res = simulate_batch(
            "segway-s0",
            params_s,
            x0,
            _with_progress(_segway_batch_controller(config, v_arr), progress),
            duration_s=duration_s,
            dt_s=dt,
            control_period_s=period,
            fall_angle_rad=math.radians(config.safety.max_pitch_deg),
        )
        angle = res.x[:, :, 0]
        error = angle
    stable, _max_err, final_err = _classify(res.t_s, error, res.fallen)
    max_angle = np.degrees(np.max(np.abs(angle), axis=0))
    out = []
    for i, (v, a, b) in enumerate(grid):
        ft = float(res.fall_time_s[i])
        out.append(
            SweepOutcome(
                speed_m_s=float(v),
                kp=float(a),
                kd=float(b),
                stable=bool(stable[i]),
                fell=bool(res.fallen[i]),
                fall_time_s=None if math.isnan(ft) else ft,
                max_abs_angle_deg=float(max_angle[i]),
                final_error_deg=float(final_err[i]),
            )
        )
    return out


def min_stable_speed(outcomes: list[SweepOutcome]) -> float | None:
    """The lowest swept speed from which every faster speed swept was stable (None: none)."""
    by_speed = sorted(outcomes, key=lambda o: o.speed_m_s)
    best: float | None = None
    for o in reversed(by_speed):
        if not o.stable:
            break
        best = o.speed_m_s
    return best

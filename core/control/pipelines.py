"""The concrete estimator + controller pipelines the runtime loop runs: ``make_pipeline(config)``.

Lean-steer (e-scooter, bicycle): ``core.estimation.escooter_kf`` -> roll reference (the
operator's turn, or the path tracker of ``core.control.path`` when following the
trajectory; always for ``path``) -> balancing law (``pd``: ``core.control.balance``;
``cascade`` and ``path``: ``core.control.cascade``) -> steering limit -> steering rate
command; ``core.control.speed`` PI -> drive current.

Segway: ``core.estimation.segway_kf`` pitch filter and wheel odometry ->
``pole-placement`` or ``backstepping`` (``core.control.segway``) -> total torque, split
into the two wheels by the yaw-rate loop of the operator's turn.

Modes (``core.control.pipeline``): ``run`` follows the operator's command; ``stop`` and
``estop`` keep balancing while the speed reference ramps to zero at
``safety.stop_decel_m_s2`` / ``estop_decel_m_s2`` and report ``standstill`` once the
reference is zero and the estimated speed is below ``STANDSTILL_SPEED_M_S``; ``hold``
releases every actuator (steering disabled, drive released, wheels released) while the
estimator keeps running. A measurement the estimator refuses (NaN, wrong shape) is left
out of that cycle and counted in ``rejected``; the estimate stays valid.

``apply_config(config)`` takes new live-tunable gains without losing the estimate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from core.config import (
    LeanSteerVehicle,
    PathLQR,
    ScooterdeckConfig,
    SegwayVehicle,
    SpeedPI,
)
from core.control.balance import PdGains, SteerLimits, balance_pd, limit_steer_rate
from core.control.cascade import CascadeGains, cascade_steer_rate, clip_roll_ref, equivalent_pd
from core.control.path import PathTracker, path_tracking
from core.control.pipeline import Pipeline, PipelineMode, PipelineOutput, SensorFrame
from core.control.segway import (
    BacksteppingGains,
    TurnParams,
    backstepping_step,
    pitch_reference,
    pole_placement_gain,
    pole_placement_torque,
    wheel_torques,
)
from core.control.speed import SpeedPiGains, ramp_toward, speed_pi_step
from core.control.trajectory import Trajectory, make_trajectory, path_errors
from core.estimation import MeasurementError
from core.estimation.escooter_kf import (
    IDELTA,
    IPHI,
    IPHI_DOT,
    IV,
    IX,
    IY,
    EscooterKfParams,
    EscooterKfState,
    EscooterMeasurements,
    escooter_kf_init,
    escooter_kf_step,
    wrapped_yaw,
)
from core.estimation.segway_kf import (
    OdometryParams,
    OdometryState,
    PitchFilterParams,
    PitchFilterState,
    odometry_step,
    pitch_filter_init,
    pitch_filter_step,
)
from core.messages import (
    ControllerInternals,
    DriveCommand,
    LeanSteerEstimate,
    OperatorCommand,
    SegwayEstimate,
    SteeringCommand,
    WheelsCommand,
)
from core.models.leansteer import LeanSteerParams
from core.models.segway import SegwayParams

STANDSTILL_SPEED_M_S = 0.1
"""Below this estimated speed, with the reference at zero, a stop has reached standstill."""
START_RADIUS_M = 2.0  # (logs) a vehicle this near the path's start follows it from its first segment
DEFAULT_SPEED_PI = SpeedPI(kp=8.0, ki=2.0, integral_limit_a=15.0)
"""Used when the config has no ``control.speed_pi`` (ours, the e-scooter's values)."""
DEFAULT_PATH_LQR = PathLQR(q_lateral=1.0, q_heading=1.0, r=1.0)
"""Used when the config has no ``control.path_lqr`` and the trajectory is followed."""
DEFAULT_MAX_ROLL_REF_DEG = 15.0
ACCEL_FILTER_GAIN = 0.5
"""First-order smoothing of the axle acceleration differentiated from the wheel speeds."""
SEGWAY_SPEED_RAMP_M_S2 = 0.5
"""How fast the segway's speed reference follows a new command in ``run`` (ours)."""


def _finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


# --------------------------------------------------------------------------- lean-steer


@dataclass
class _LeanSteerState:
    kf: EscooterKfState
    speed_ref_m_s: float = 0.0
    integral_a: float = 0.0
    last_rate_rad_s: float = 0.0
    applied_rate_rad_s: float = 0.0
    path_index: int | None = None
    started: bool = False


@dataclass
class LeanSteerPipeline:
    """Autobike estimator and the lean-steer controllers; see the module docstring."""

    config: ScooterdeckConfig
    rejected: dict[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.apply_config(self.config)
        self.reset()

    def apply_config(self, config: ScooterdeckConfig) -> None:
        """Take the config's gains, limits and trajectory (the estimate is kept)."""
        vehicle = config.vehicle
        if not isinstance(vehicle, LeanSteerVehicle):
            raise ValueError(f"{config.name!r} is not a lean-steer vehicle")
        self.config = config
        self.controller = config.control.active
        self.kf_params = EscooterKfParams.from_config(config)
        self.model = LeanSteerParams.from_vehicle(vehicle)
        balance = config.control.balance
        self.pd = PdGains.from_config(balance) if balance is not None else None
        rt = config.control.roll_tracking
        self.cascade = CascadeGains.from_config(rt) if rt is not None else None
        self.max_roll_ref_rad = math.radians(rt.max_roll_ref_deg if rt is not None else DEFAULT_MAX_ROLL_REF_DEG)
        self.limits = SteerLimits.from_config(config)
        drive = config.motors.drive
        assert drive is not None
        self.speed_pi = SpeedPiGains.from_config(config.control.speed_pi or DEFAULT_SPEED_PI, drive.max_current_a)
        self.trajectory: Trajectory = make_trajectory(config.trajectory.shape)
        if self.controller == "pd" and self.pd is None:
            raise ValueError("control.balance: required by the pd controller")
        if self.controller in ("cascade", "path") and self.cascade is None:
            raise ValueError(f"control.roll_tracking: required by the {self.controller} controller")
        inner = self.pd if self.controller == "pd" else equivalent_pd(self.cascade)  # type: ignore[arg-type]
        assert inner is not None
        self.tracker = PathTracker.build(self.model, config.control.path_lqr or DEFAULT_PATH_LQR, inner)
        steering = config.motors.steering
        assert steering is not None
        self.steer_tau_s = steering.time_constant_s

    def reset(self) -> None:
        self.state = _LeanSteerState(kf=escooter_kf_init(self.kf_params))
        self.rejected = {}

    def _near_start(self, x_m: float, y_m: float) -> bool:
        """Within START_RADIUS_M of the path's first point."""
        x0, y0, _ = self.trajectory.start
        return math.hypot(x_m - x0, y_m - y0) <= START_RADIUS_M

    # -- measurements ---------------------------------------------------------------
    def _reject(self, role: str) -> None:
        self.rejected[role] = self.rejected.get(role, 0) + 1

    def _measurements(self, frame: SensorFrame) -> EscooterMeasurements:
        imu_accel = imu_gyro = None
        if frame.imu is not None:
            if _finite(*frame.imu.accel_m_s2, *frame.imu.gyro_rad_s):
                imu_accel, imu_gyro = frame.imu.accel_m_s2, frame.imu.gyro_rad_s
            else:
                self._reject("imu")
        gnss = h_acc = speed = heading = None
        fix = frame.gnss
        if fix is not None and fix.has_fix:
            if _finite(fix.lat_deg, fix.lon_deg, fix.h_acc_m):
                gnss, h_acc = (fix.lat_deg, fix.lon_deg), fix.h_acc_m
                if _finite(fix.speed_m_s, fix.heading_deg):
                    speed, heading = fix.speed_m_s, fix.heading_deg
            else:
                self._reject("gnss")
        steer = None
        if frame.steering is not None:
            if _finite(frame.steering.angle_rad):
                steer = frame.steering.angle_rad
            else:
                self._reject("steering")
        wheel = None
        if frame.drive is not None:
            if _finite(frame.drive.wheel_speed_rad_s):
                wheel = frame.drive.wheel_speed_rad_s
            else:
                self._reject("drive")
        return EscooterMeasurements(
            gnss_lat_lon_deg=gnss,
            gnss_h_acc_m=h_acc,
            gnss_speed_m_s=speed,
            gnss_heading_deg=heading,
            accel_m_s2=imu_accel,
            gyro_rad_s=imu_gyro,
            steer_rad=steer,
            wheel_speed_rad_s=wheel,
        )

    # -- one cycle ------------------------------------------------------------------
    def step(self, frame: SensorFrame, command: OperatorCommand, mode: PipelineMode, dt_s: float) -> PipelineOutput:
        st = self.state
        meas = self._measurements(frame)
        # the steering motor's speed loop lags the command (first order, time_constant_s):
        # the estimator's input is the mean rate it applied over the period
        before = st.applied_rate_rad_s
        st.applied_rate_rad_s += (st.last_rate_rad_s - before) * (1.0 - math.exp(-dt_s / self.steer_tau_s))
        u = 0.5 * (before + st.applied_rate_rad_s)
        try:
            kf = escooter_kf_step(st.kf, meas, u, dt_s, self.kf_params)
        except MeasurementError:
            # belt and braces: the checks above should have caught it; predict only
            self._reject("estimator")
            kf = escooter_kf_step(st.kf, EscooterMeasurements(), u, dt_s, self.kf_params)
        st.kf = kf
        x = kf.x
        roll, roll_rate, steer, speed = float(x[IPHI]), float(x[IPHI_DOT]), float(x[IDELTA]), float(x[IV])
        yaw = wrapped_yaw(kf)
        t = frame.t_s
        safety = self.config.safety
        if not st.started:
            st.speed_ref_m_s = speed
            st.started = True

        # speed reference
        if mode == "run":
            target = max(-safety.max_speed_m_s, min(safety.max_speed_m_s, command.speed_m_s))
            st.speed_ref_m_s = target
        elif mode in ("stop", "estop"):
            decel = safety.stop_decel_m_s2 if mode == "stop" else safety.estop_decel_m_s2
            st.speed_ref_m_s = float(ramp_toward(st.speed_ref_m_s, 0.0, decel, dt_s))
        else:
            st.speed_ref_m_s = speed
        standstill = mode != "run" and st.speed_ref_m_s == 0.0 and abs(speed) < STANDSTILL_SPEED_M_S
        if mode == "hold":
            standstill = abs(speed) < STANDSTILL_SPEED_M_S

        # roll reference
        lateral = heading_err = 0.0
        follow = self.controller == "path" or (command.follow_trajectory and mode == "run")
        if follow:
            if st.path_index is None and self._near_start(float(x[IX]), float(x[IY])):
                # (logs) a path that passes its start again (a rosette) is followed from its
                # first segment, not from whichever pass through the start is nearest
                st.path_index = 0
            errs = path_errors(self.trajectory, float(x[IX]), float(x[IY]), yaw, st.path_index)
            st.path_index = int(errs.index)
            lateral, heading_err = float(errs.lateral_m), float(errs.heading_rad)
            roll_ref = float(path_tracking(errs, roll, roll_rate, steer, speed, self.tracker))
        else:
            roll_ref = max(-1.0, min(1.0, command.turn)) * self.max_roll_ref_rad if mode == "run" else 0.0
        roll_ref = float(clip_roll_ref(roll_ref, self.max_roll_ref_rad))

        # balancing law
        if self.controller == "pd":
            assert self.pd is not None
            rate = float(balance_pd(roll, roll_rate, roll_ref, self.pd))
        else:
            assert self.cascade is not None
            rate = float(cascade_steer_rate(roll, roll_rate, roll_ref, self.cascade)[0])
        measured_steer = meas.steer_rad if meas.steer_rad is not None else steer
        rate_arr, hit_arr = limit_steer_rate(rate, float(measured_steer), self.limits)
        rate, limit_hit = float(rate_arr), bool(hit_arr)

        # drive
        if mode == "hold":
            st.integral_a = 0.0
            current = 0.0
            steer_cmd = SteeringCommand(t_s=t, steer_rate_rad_s=0.0, enabled=False)
            drive_cmd = DriveCommand(t_s=t, mode="release", value=0.0)
            st.last_rate_rad_s = 0.0
        else:
            integral, current_arr = speed_pi_step(st.integral_a, st.speed_ref_m_s, speed, dt_s, self.speed_pi)
            st.integral_a, current = float(integral), float(current_arr)
            steer_cmd = SteeringCommand(t_s=t, steer_rate_rad_s=rate, enabled=True)
            drive_cmd = DriveCommand(t_s=t, mode="current", value=current)
            st.last_rate_rad_s = rate

        estimate = LeanSteerEstimate(
            t_s=t,
            x_m=float(x[IX]),
            y_m=float(x[IY]),
            yaw_rad=yaw,
            roll_rad=roll,
            roll_rate_rad_s=roll_rate,
            steer_rad=steer,
            speed_m_s=speed,
            covariance_diag=tuple(float(v) for v in np.diag(kf.P)),
        )
        internals = ControllerInternals(
            t_s=t,
            controller=self.controller,
            roll_ref_rad=roll_ref,
            lateral_error_m=lateral,
            heading_error_rad=heading_err,
            speed_ref_m_s=st.speed_ref_m_s,
            steer_rate_cmd_rad_s=steer_cmd.steer_rate_rad_s,
            drive_current_a=current,
            steer_limit_hit=limit_hit,
        )
        return PipelineOutput(
            steering=steer_cmd,
            drive=drive_cmd,
            wheels=None,
            estimate=estimate,
            internals=internals,
            standstill=standstill,
        )


# --------------------------------------------------------------------------- segway


@dataclass
class _SegwayState:
    pitch: PitchFilterState
    odo: OdometryState
    z1: float = 0.0
    speed_ref_m_s: float = 0.0
    position_ref_m: float = 0.0
    started: bool = False
    last_speed_m_s: float | None = None
    last_wheels_t_s: float | None = None
    accel_m_s2: float | None = None


@dataclass
class SegwayPipeline:
    """ASAC pitch filter, wheel odometry and the segway controllers; see the module docstring."""

    config: ScooterdeckConfig
    rejected: dict[str, int] = field(default_factory=dict)
    pitch_ref_override_rad: float | None = None
    """Backstepping: track this pitch (rad) instead of the outer loop's (S0 figs. 10-11)."""

    def __post_init__(self) -> None:
        self.apply_config(self.config)
        self.reset()

    def apply_config(self, config: ScooterdeckConfig) -> None:
        vehicle = config.vehicle
        if not isinstance(vehicle, SegwayVehicle):
            raise ValueError(f"{config.name!r} is not a segway")
        wheels = config.motors.wheels
        assert wheels is not None
        self.config = config
        self.controller = config.control.active
        self.model = SegwayParams.from_vehicle(vehicle)
        self.pitch_params = PitchFilterParams.from_config(config)
        self.odo_params = OdometryParams.from_config(config)
        self.max_torque_nm = wheels.torque_constant_nm_a * wheels.max_current_a * wheels.gear_ratio
        self.turn = TurnParams.build(self.model, self.max_torque_nm)
        pp = config.control.pole_placement
        self.K = pole_placement_gain(self.model, pp) if pp is not None else None
        bs = config.control.backstepping
        max_ref = math.radians(max(1.0, config.safety.max_pitch_deg - 5.0))
        self.bs = BacksteppingGains.from_config(bs, max_ref) if bs is not None else None
        if self.controller == "pole-placement" and self.K is None:
            raise ValueError("control.pole_placement: required by the pole-placement controller")
        if self.controller == "backstepping" and self.bs is None:
            raise ValueError("control.backstepping: required by the backstepping controller")

    def reset(self) -> None:
        self.state = _SegwayState(pitch=pitch_filter_init(self.pitch_params), odo=OdometryState())
        self.rejected = {}

    def step(self, frame: SensorFrame, command: OperatorCommand, mode: PipelineMode, dt_s: float) -> PipelineOutput:
        st = self.state
        imu = frame.imu
        accel = gyro = None
        if imu is not None:
            if _finite(*imu.accel_m_s2, *imu.gyro_rad_s):
                accel, gyro = imu.accel_m_s2, imu.gyro_rad_s
            else:
                self.rejected["imu"] = self.rejected.get("imu", 0) + 1
        # wheel odometry first (with the previous pitch rate): it gives the axle's
        # acceleration, which the pitch filter removes from the accelerometer's tilt
        w = frame.wheels
        if w is not None:
            speeds = (w.left_speed_rad_s, w.right_speed_rad_s)
            angles = (w.left_angle_rad, w.right_angle_rad)
            if _finite(*speeds, *angles):
                try:
                    st.odo = odometry_step(
                        st.odo, speeds, angles, st.pitch.pitch_rad, st.pitch.pitch_rate_rad_s, self.odo_params
                    )
                except MeasurementError:
                    self.rejected["wheels"] = self.rejected.get("wheels", 0) + 1
                else:
                    if st.last_speed_m_s is not None and st.last_wheels_t_s is not None and w.t_s > st.last_wheels_t_s:
                        raw = (st.odo.speed_m_s - st.last_speed_m_s) / (w.t_s - st.last_wheels_t_s)
                        prev = raw if st.accel_m_s2 is None else st.accel_m_s2
                        st.accel_m_s2 = prev + (raw - prev) * ACCEL_FILTER_GAIN
                    st.last_speed_m_s, st.last_wheels_t_s = st.odo.speed_m_s, w.t_s
            else:
                self.rejected["wheels"] = self.rejected.get("wheels", 0) + 1
        axle_accel = st.accel_m_s2 if st.accel_m_s2 is not None else 0.0
        waiting = not st.started and (accel is None or st.accel_m_s2 is None)
        if not st.started and not waiting:
            # the first pitch comes from a tilt with the axle's acceleration removed: until
            # two wheel readings gave that acceleration the controller waits (torque 0)
            st.pitch = pitch_filter_init(self.pitch_params, accel, axle_accel)
        st.pitch = pitch_filter_step(st.pitch, accel, gyro, dt_s, self.pitch_params, axle_accel)
        theta, theta_dot = st.pitch.pitch_rad, st.pitch.pitch_rate_rad_s
        odo = st.odo
        pos, speed = odo.position_m, odo.speed_m_s
        t = frame.t_s
        safety = self.config.safety
        if waiting or not st.started or mode == "hold":
            st.position_ref_m, st.speed_ref_m_s, st.z1 = pos, speed, 0.0
            st.started = not waiting

        if mode == "run":
            target = max(-safety.max_speed_m_s, min(safety.max_speed_m_s, command.speed_m_s))
            st.speed_ref_m_s = float(ramp_toward(st.speed_ref_m_s, target, SEGWAY_SPEED_RAMP_M_S2, dt_s))
        elif mode in ("stop", "estop"):
            decel = safety.stop_decel_m_s2 if mode == "stop" else safety.estop_decel_m_s2
            st.speed_ref_m_s = float(ramp_toward(st.speed_ref_m_s, 0.0, decel, dt_s))
        st.position_ref_m += st.speed_ref_m_s * dt_s

        pitch_ref = 0.0
        if self.controller == "pole-placement":
            assert self.K is not None
            torque = float(
                pole_placement_torque(
                    np.array([theta, theta_dot, pos, speed]),
                    np.array([0.0, 0.0, st.position_ref_m, st.speed_ref_m_s]),
                    self.K,
                )
            )
        else:
            assert self.bs is not None
            if self.pitch_ref_override_rad is not None and mode == "run":
                pitch_ref = self.pitch_ref_override_rad
            else:
                pitch_ref = float(pitch_reference(st.position_ref_m, pos, st.speed_ref_m_s, speed, self.bs))
            z1, torque_arr = backstepping_step(st.z1, theta, theta_dot, pitch_ref, dt_s, self.bs, self.model)
            st.z1, torque = float(z1), float(torque_arr)
        torque = max(-2.0 * self.max_torque_nm, min(2.0 * self.max_torque_nm, torque))
        if waiting:
            torque = 0.0
        turn = command.turn if mode == "run" else 0.0
        left, right, diff = (float(v) for v in wheel_torques(torque, turn, odo.yaw_rate_rad_s, self.turn))
        standstill = mode != "run" and st.speed_ref_m_s == 0.0 and abs(speed) < STANDSTILL_SPEED_M_S
        if mode == "hold":
            wheels_cmd = WheelsCommand(t_s=t, left_torque_nm=0.0, right_torque_nm=0.0, released=True)
            torque = diff = 0.0
            standstill = abs(speed) < STANDSTILL_SPEED_M_S
        else:
            wheels_cmd = WheelsCommand(t_s=t, left_torque_nm=left, right_torque_nm=right, released=False)
        P = st.pitch.P
        estimate = SegwayEstimate(
            t_s=t,
            pitch_rad=theta,
            pitch_rate_rad_s=theta_dot,
            gyro_bias_rad_s=st.pitch.gyro_bias_rad_s,
            position_m=pos,
            speed_m_s=speed,
            yaw_rad=odo.yaw_rad,
            x_m=odo.x_m,
            y_m=odo.y_m,
            covariance_diag=tuple(float(v) for v in np.diag(P)),
        )
        internals = ControllerInternals(
            t_s=t,
            controller=self.controller,
            pitch_ref_rad=pitch_ref,
            speed_ref_m_s=st.speed_ref_m_s,
            torque_nm=torque,
            turn_torque_nm=diff,
        )
        return PipelineOutput(
            steering=None,
            drive=None,
            wheels=wheels_cmd,
            estimate=estimate,
            internals=internals,
            standstill=standstill,
        )


def make_pipeline(config: ScooterdeckConfig) -> Pipeline:
    """The pipeline of the config's vehicle and ``control.active`` controller.

    ValueError for a vehicle without a pipeline (the benchmark bicycle is an analysis
    model) or a controller whose config section is missing.
    """
    if isinstance(config.vehicle, LeanSteerVehicle):
        return LeanSteerPipeline(config)
    if isinstance(config.vehicle, SegwayVehicle):
        return SegwayPipeline(config)
    raise ValueError(f"{config.name!r}: a {config.vehicle.kind} has no estimator/controller pipeline")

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

Stop with catch (lean-steer): below its minimum stable speed no steering law holds the
vehicle up, so ``stop`` ramps the speed reference down only to ``safety.catch_speed_m_s``
(or keeps a lower reference), holds it while balancing, and reports ``at_catch_speed``
once the estimated speed is within ``CATCH_SPEED_TOLERANCE_M_S`` of it. After the operator
has caught the vehicle the supervisor switches to ``catch``: the drive is released and the
bar is steered back to centre (``CENTRE_GAIN_1_S``), ``standstill`` once within
``CENTRED_RAD``. (A vehicle already at rest still stops to standstill.)

What both pipelines share is written once in ``_Common``: the speed reference of each
mode, the standstill rule, the released commands of ``hold`` and the assembly of the
output; each vehicle adds its estimator and its control law. ``apply_config(config)``
takes new live-tunable gains without losing the estimate; ``set_overrides`` the typed
research overrides. The messages of the output are built with
``core.messages.trusted`` (no validation inside the cycle: the values are this code's
own floats; the supervisor checks them for NaN).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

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
from core.control.pipeline import Pipeline, PipelineMode, PipelineOutput, PipelineOverrides, SensorFrame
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
    IPSI,
    IV,
    IX,
    IY,
    EscooterKfParams,
    EscooterKfState,
    EscooterMeasurements,
    escooter_kf_init,
    escooter_kf_step,
    wrap_yaw,
)
from core.estimation.segway_kf import (
    AXLE_ACCEL_BASELINE_S,
    AxleAccel,
    OdometryParams,
    OdometryState,
    PitchFilterParams,
    PitchFilterState,
    axle_accel_step,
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
    Vec3,
    WheelsCommand,
    released_commands,
    trusted,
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
SEGWAY_SPEED_RAMP_M_S2 = 0.5
"""How fast the segway's speed reference follows a new command in ``run`` (ours)."""
CATCH_SPEED_TOLERANCE_M_S = 0.2
"""A stop holds the catch speed once the estimated speed is this close to it (ours)."""
CENTRE_GAIN_1_S = 3.0
"""``catch``: steer rate (rad/s) per rad of steer angle that brings the bar back to centre (ours)."""
CENTRED_RAD = math.radians(1.0)
"""``catch``: the bar counts as centred within this angle (four encoder steps of the e-scooter)."""


_INTERNALS: dict[str, Any] = {
    name: f.default for name, f in ControllerInternals.model_fields.items() if not f.is_required()
}
"""``ControllerInternals``' defaults: what an internal a controller does not have reports."""


def _finite(*values: float) -> bool:
    # a loop, not all(genexpr): this runs on every reading of every cycle
    for v in values:  # noqa: SIM110
        if not math.isfinite(v):
            return False
    return True


# --------------------------------------------------------------------------- shared


class _Common:
    """What both pipelines do the same way; see the module docstring."""

    config: ScooterdeckConfig
    controller: str
    rejected: dict[str, int]
    overrides: PipelineOverrides

    def __init__(self, config: ScooterdeckConfig) -> None:
        self.rejected = {}
        self.overrides = PipelineOverrides()
        self.apply_config(config)
        self.reset()

    def apply_config(self, config: ScooterdeckConfig) -> None:  # pragma: no cover - each vehicle's own
        raise NotImplementedError

    def reset(self) -> None:  # pragma: no cover - each vehicle's own
        raise NotImplementedError

    def set_overrides(self, overrides: PipelineOverrides) -> None:
        """Research overrides (``core.control.pipeline.PipelineOverrides``); replaces the previous ones."""
        if not isinstance(overrides, PipelineOverrides):
            raise TypeError(f"expected PipelineOverrides, got {type(overrides).__name__}")
        self.overrides = overrides

    def _reject(self, role: str) -> None:
        self.rejected[role] = self.rejected.get(role, 0) + 1

    def _imu(self, frame: SensorFrame) -> tuple[Vec3 | None, Vec3 | None]:
        """(accel, gyro) of the cycle's IMU sample, or (None, None): none, or not finite (rejected)."""
        imu = frame.imu
        if imu is None:
            return None, None
        accel, gyro = imu.accel_m_s2, imu.gyro_rad_s
        a0, a1, a2 = accel
        g0, g1, g2 = gyro
        isfinite = math.isfinite
        if isfinite(a0) and isfinite(a1) and isfinite(a2) and isfinite(g0) and isfinite(g1) and isfinite(g2):
            return accel, gyro
        self._reject("imu")
        return None, None

    def _speed_reference(
        self,
        ref: float,
        speed: float,
        mode: PipelineMode,
        command: OperatorCommand,
        dt_s: float,
        run_ramp_m_s2: float | None,
        catch_speed_m_s: float | None,
    ) -> float:
        """The speed reference of this cycle (m/s) from the previous one.

        run: the command, clipped to +-max_speed (stepped, or ramped at ``run_ramp_m_s2``);
        stop / estop: ramped toward 0 (stop with ``catch_speed_m_s``: toward the catch
        speed, never up) at the stop's deceleration; hold and catch: the estimated speed.
        """
        safety = self.config.safety
        if mode == "run":
            target = max(-safety.max_speed_m_s, min(safety.max_speed_m_s, command.speed_m_s))
            return target if run_ramp_m_s2 is None else ramp_toward(ref, target, run_ramp_m_s2, dt_s)
        if mode == "stop" or mode == "estop":
            target = 0.0
            if mode == "stop" and catch_speed_m_s is not None:
                target = math.copysign(min(abs(ref), catch_speed_m_s), ref)
            decel = safety.stop_decel_m_s2 if mode == "stop" else safety.estop_decel_m_s2
            return ramp_toward(ref, target, decel, dt_s)
        return speed

    @staticmethod
    def _standstill(mode: PipelineMode, ref: float, speed: float) -> bool:
        """The stop asked for has reached standstill: reference 0 and speed below STANDSTILL_SPEED_M_S."""
        if mode == "run":
            return False
        slow = abs(speed) < STANDSTILL_SPEED_M_S
        return slow if mode == "hold" else slow and ref == 0.0

    def _output(
        self,
        steering: SteeringCommand | None,
        drive: DriveCommand | None,
        wheels: WheelsCommand | None,
        estimate: LeanSteerEstimate | SegwayEstimate,
        standstill: bool,
        at_catch_speed: bool = False,
        *,
        roll_ref_rad: float = _INTERNALS["roll_ref_rad"],
        pitch_ref_rad: float = _INTERNALS["pitch_ref_rad"],
        lateral_error_m: float = _INTERNALS["lateral_error_m"],
        heading_error_rad: float = _INTERNALS["heading_error_rad"],
        speed_ref_m_s: float = _INTERNALS["speed_ref_m_s"],
        steer_rate_cmd_rad_s: float = _INTERNALS["steer_rate_cmd_rad_s"],
        drive_current_a: float = _INTERNALS["drive_current_a"],
        torque_nm: float = _INTERNALS["torque_nm"],
        turn_torque_nm: float = _INTERNALS["turn_torque_nm"],
        steer_limit_hit: bool = _INTERNALS["steer_limit_hit"],
    ) -> PipelineOutput:
        """The cycle's output: the commands, the estimate and the internals (controller added).

        The internals are named parameters (the defaults are ``ControllerInternals``'
        own), passed on as every field in declaration order: ``trusted`` then takes the
        call's dict as the model's (no copy of a template), and no ``**kwargs`` dict is
        built twice.
        """
        internals = trusted(
            ControllerInternals,
            t_s=estimate.t_s,
            controller=self.controller,
            roll_ref_rad=roll_ref_rad,
            pitch_ref_rad=pitch_ref_rad,
            lateral_error_m=lateral_error_m,
            heading_error_rad=heading_error_rad,
            speed_ref_m_s=speed_ref_m_s,
            steer_rate_cmd_rad_s=steer_rate_cmd_rad_s,
            drive_current_a=drive_current_a,
            torque_nm=torque_nm,
            turn_torque_nm=turn_torque_nm,
            steer_limit_hit=steer_limit_hit,
        )
        return PipelineOutput(steering, drive, wheels, estimate, internals, standstill, at_catch_speed)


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


class LeanSteerPipeline(_Common):
    """Autobike estimator and the lean-steer controllers; see the module docstring."""

    state: _LeanSteerState

    def apply_config(self, config: ScooterdeckConfig) -> None:
        """Take the config's gains, limits and trajectory (the estimate is kept).

        ValueError, with nothing changed, when the config does not suit this pipeline.
        """
        vehicle = config.vehicle
        if not isinstance(vehicle, LeanSteerVehicle):
            raise ValueError(f"{config.name!r} is not a lean-steer vehicle")
        controller = config.control.active
        balance = config.control.balance
        pd = PdGains.from_config(balance) if balance is not None else None
        rt = config.control.roll_tracking
        cascade = CascadeGains.from_config(rt) if rt is not None else None
        if controller == "pd" and pd is None:
            raise ValueError("control.balance: required by the pd controller")
        if controller in ("cascade", "path") and cascade is None:
            raise ValueError(f"control.roll_tracking: required by the {controller} controller")
        drive, steering = config.motors.drive, config.motors.steering
        if drive is None or steering is None:
            raise ValueError("motors.drive and motors.steering: required by the lean-steer pipeline")
        model = LeanSteerParams.from_vehicle(vehicle)
        inner = pd if controller == "pd" else equivalent_pd(cascade)  # type: ignore[arg-type]
        assert inner is not None
        tracker = PathTracker.build(model, config.control.path_lqr or DEFAULT_PATH_LQR, inner)
        limits = SteerLimits.from_config(config)
        kf_params = EscooterKfParams.from_config(config)
        speed_pi = SpeedPiGains.from_config(config.control.speed_pi or DEFAULT_SPEED_PI, drive.max_current_a)
        trajectory: Trajectory = make_trajectory(config.trajectory.shape)
        # everything checked and built: take it
        self.config = config
        self.controller = controller
        self.kf_params = kf_params
        self.model = model
        self.pd, self.cascade = pd, cascade
        self.max_roll_ref_rad = math.radians(rt.max_roll_ref_deg if rt is not None else DEFAULT_MAX_ROLL_REF_DEG)
        self.limits = limits
        self.speed_pi = speed_pi
        self.trajectory = trajectory
        self.tracker = tracker
        self.steer_tau_s = steering.time_constant_s
        self._lag_dt_s, self._lag = math.nan, math.nan  # _lag_gain's, for this time constant
        self.catch_speed_m_s = config.safety.catch_speed_m_s

    def reset(self) -> None:
        self.state = _LeanSteerState(kf=escooter_kf_init(self.kf_params))
        self.rejected = {}

    def _lag_gain(self, dt_s: float) -> float:
        """1 - exp(-dt / tau) of the steering motor's lag, computed once per period length."""
        if dt_s != self._lag_dt_s:
            self._lag_dt_s, self._lag = dt_s, 1.0 - math.exp(-dt_s / self.steer_tau_s)
        return self._lag

    def _near_start(self, x_m: float, y_m: float) -> bool:
        """Within START_RADIUS_M of the path's first point."""
        x0, y0, _ = self.trajectory.start
        return math.hypot(x_m - x0, y_m - y0) <= START_RADIUS_M

    # -- measurements ---------------------------------------------------------------
    def _measurements(self, frame: SensorFrame) -> EscooterMeasurements:
        imu_accel, imu_gyro = self._imu(frame)
        gnss = h_acc = speed = heading = None
        fix = frame.gnss
        if fix is not None and fix.has_fix:
            if _finite(fix.lat_deg, fix.lon_deg, fix.h_acc_m):
                gnss, h_acc = (fix.lat_deg, fix.lon_deg), fix.h_acc_m
                if _finite(fix.speed_m_s, fix.heading_deg):
                    speed, heading = fix.speed_m_s, fix.heading_deg
            else:
                self._reject("gnss")
        steer = wheel = None
        steering, drive = frame.steering, frame.drive
        if steering is not None:
            if math.isfinite(steering.angle_rad):
                steer = steering.angle_rad
            else:
                self._reject("steering")
        if drive is not None:
            if math.isfinite(drive.wheel_speed_rad_s):
                wheel = drive.wheel_speed_rad_s
            else:
                self._reject("drive")
        # positional (gnss_lat_lon_deg, gnss_h_acc_m, gnss_speed_m_s, gnss_heading_deg, accel_m_s2,
        # gyro_rad_s, steer_rad, wheel_speed_rad_s): half the keyword call's cost
        return EscooterMeasurements(gnss, h_acc, speed, heading, imu_accel, imu_gyro, steer, wheel)

    # -- one cycle ------------------------------------------------------------------
    def step(self, frame: SensorFrame, command: OperatorCommand, mode: PipelineMode, dt_s: float) -> PipelineOutput:
        st = self.state
        meas = self._measurements(frame)
        t = float(frame.t_s)
        # the steering motor's speed loop lags the command (first order, time_constant_s):
        # the estimator's input is the mean rate it applied over the period
        before = st.applied_rate_rad_s
        st.applied_rate_rad_s += (st.last_rate_rad_s - before) * self._lag_gain(dt_s)
        u = 0.5 * (before + st.applied_rate_rad_s)
        try:
            kf = escooter_kf_step(st.kf, meas, u, dt_s, self.kf_params)
        except MeasurementError:
            # belt and braces: the checks above should have caught it; predict only
            self._reject("estimator")
            kf = escooter_kf_step(st.kf, EscooterMeasurements(), u, dt_s, self.kf_params)
        st.kf = kf
        x = kf.x.tolist()  # Python floats from here on
        yaw = wrap_yaw(x[IPSI])
        x_m, y_m, roll, roll_rate, steer, speed = x[IX], x[IY], x[IPHI], x[IPHI_DOT], x[IDELTA], x[IV]
        if not st.started:
            st.speed_ref_m_s = speed
            st.started = True

        st.speed_ref_m_s = ref = self._speed_reference(
            st.speed_ref_m_s, speed, mode, command, dt_s, None, self.catch_speed_m_s
        )
        standstill = self._standstill(mode, ref, speed)
        # the ramp has ended at the catch speed (or below it) and the speed followed
        at_catch = (
            mode == "stop" and 0.0 < abs(ref) <= self.catch_speed_m_s and abs(speed - ref) < CATCH_SPEED_TOLERANCE_M_S
        )

        # roll reference
        lateral = heading_err = 0.0
        follow = self.controller == "path" or (command.follow_trajectory and mode == "run")
        if follow:
            if st.path_index is None and self._near_start(x_m, y_m):
                # (logs) a path that passes its start again (a rosette) is followed from its
                # first segment, not from whichever pass through the start is nearest
                st.path_index = 0
            errs = path_errors(self.trajectory, x_m, y_m, yaw, st.path_index)
            st.path_index = int(errs.index)
            lateral, heading_err = float(errs.lateral_m), float(errs.heading_rad)
            roll_ref = float(path_tracking(errs, roll, roll_rate, steer, speed, self.tracker))
        else:
            roll_ref = max(-1.0, min(1.0, command.turn)) * self.max_roll_ref_rad if mode == "run" else 0.0
        roll_ref = clip_roll_ref(roll_ref, self.max_roll_ref_rad)

        # balancing law (catch: back to centre instead)
        measured_steer = meas.steer_rad if meas.steer_rad is not None else steer
        if mode == "catch":
            rate = -CENTRE_GAIN_1_S * measured_steer
            standstill = abs(measured_steer) < CENTRED_RAD
        elif self.controller == "pd":
            assert self.pd is not None
            rate = balance_pd(roll, roll_rate, roll_ref, self.pd)
        else:
            assert self.cascade is not None
            rate = cascade_steer_rate(roll, roll_rate, roll_ref, self.cascade)[0]
        limited, limit_hit = limit_steer_rate(float(rate), float(measured_steer), self.limits)
        rate = float(limited)

        # drive
        current = 0.0
        if mode == "hold":
            st.integral_a = 0.0
            steer_cmd, drive_cmd, _ = released_commands(t)
            rate = 0.0
        elif mode == "catch":
            st.integral_a = 0.0
            steer_cmd = trusted(SteeringCommand, t_s=t, steer_rate_rad_s=rate, enabled=True)
            drive_cmd = released_commands(t)[1]
        else:
            st.integral_a, current = speed_pi_step(st.integral_a, ref, speed, dt_s, self.speed_pi)
            steer_cmd = trusted(SteeringCommand, t_s=t, steer_rate_rad_s=rate, enabled=True)
            current = float(current)
            drive_cmd = trusted(DriveCommand, t_s=t, mode="current", value=current)
        st.last_rate_rad_s = rate

        estimate = trusted(
            LeanSteerEstimate,
            t_s=t,
            x_m=x_m,
            y_m=y_m,
            yaw_rad=yaw,
            roll_rad=roll,
            roll_rate_rad_s=roll_rate,
            steer_rad=steer,
            speed_m_s=speed,
            covariance_diag=tuple(kf.P.diagonal().tolist()),
        )
        return self._output(
            steer_cmd,
            drive_cmd,
            None,
            estimate,
            standstill,
            at_catch,
            roll_ref_rad=float(roll_ref),
            lateral_error_m=lateral,
            heading_error_rad=heading_err,
            speed_ref_m_s=ref,
            steer_rate_cmd_rad_s=rate,
            drive_current_a=current,
            steer_limit_hit=bool(limit_hit),
        )


# --------------------------------------------------------------------------- segway


_NO_AXLE_ACCEL = AxleAccel()


@dataclass
class _SegwayState:
    pitch: PitchFilterState
    odo: OdometryState
    z1: float = 0.0
    speed_ref_m_s: float = 0.0
    position_ref_m: float = 0.0
    started: bool = False
    pitch_measured: bool = False  # the pitch filter has stepped on a measurement (its rate is not the initial guess)
    axle: AxleAccel = _NO_AXLE_ACCEL  # (an immutable named tuple: one default serves every state)


class SegwayPipeline(_Common):
    """ASAC pitch filter, wheel odometry and the segway controllers; see the module docstring."""

    state: _SegwayState

    def apply_config(self, config: ScooterdeckConfig) -> None:
        """Take the config's gains and limits (the estimate is kept).

        ValueError, with nothing changed, when the config does not suit this pipeline.
        """
        vehicle = config.vehicle
        if not isinstance(vehicle, SegwayVehicle):
            raise ValueError(f"{config.name!r} is not a segway")
        wheels = config.motors.wheels
        if wheels is None:
            raise ValueError("motors.wheels: required by the segway pipeline")
        controller = config.control.active
        model = SegwayParams.from_vehicle(vehicle)
        pp = config.control.pole_placement
        K = pole_placement_gain(model, pp) if pp is not None else None
        bs = config.control.backstepping
        max_ref = math.radians(max(1.0, config.safety.max_pitch_deg - 5.0))
        gains = BacksteppingGains.from_config(bs, max_ref) if bs is not None else None
        if controller == "pole-placement" and K is None:
            raise ValueError("control.pole_placement: required by the pole-placement controller")
        if controller == "backstepping" and gains is None:
            raise ValueError("control.backstepping: required by the backstepping controller")
        max_torque = wheels.torque_constant_nm_a * wheels.max_current_a * wheels.gear_ratio
        self.config = config
        self.controller = controller
        self.model = model
        self.pitch_params = PitchFilterParams.from_config(config)
        self.odo_params = OdometryParams.from_config(config)
        self.max_torque_nm = max_torque
        self.turn = TurnParams.build(model, max_torque)
        self.K = K
        self.bs = gains

    def reset(self) -> None:
        self.state = _SegwayState(pitch=pitch_filter_init(self.pitch_params), odo=OdometryState())
        self.rejected = {}

    def step(self, frame: SensorFrame, command: OperatorCommand, mode: PipelineMode, dt_s: float) -> PipelineOutput:
        st = self.state
        accel, gyro = self._imu(frame)
        # wheel odometry first (with the previous pitch rate): it gives the axle's
        # acceleration, which the pitch filter removes from the accelerometer's tilt, and
        # that acceleration's variance, which it adds to the tilt's (core.estimation.segway_kf)
        w = frame.wheels
        if w is not None:
            speeds = (w.left_speed_rad_s, w.right_speed_rad_s)
            angles = (w.left_angle_rad, w.right_angle_rad)
            if _finite(*speeds, *angles):
                try:
                    pitch, pitch_rate, _ = st.pitch.x.tolist()
                    st.odo = odometry_step(st.odo, speeds, angles, pitch, pitch_rate, self.odo_params)
                except MeasurementError:
                    self._reject("wheels")
                else:
                    if st.pitch_measured:  # a speed made with the initial rate guess is no measurement
                        R = self.odo_params.wheel_radius_m
                        st.axle = axle_accel_step(st.axle, st.odo.speed_m_s, w.t_s, R * R * float(st.pitch.P[1, 1]))
            else:
                self._reject("wheels")
        axle = st.axle
        axle_accel = axle.accel_m_s2 if axle.accel_m_s2 is not None else 0.0
        waiting = not st.started and (accel is None or axle.accel_m_s2 is None)
        if not st.started and not waiting:
            # the first pitch comes from a tilt with the axle's acceleration removed: until
            # two wheel readings gave that acceleration the controller waits (torque 0)
            st.pitch = pitch_filter_init(self.pitch_params, accel, axle_accel, axle.var)
        # one acceleration serves every cycle of its baseline: its error is shared by their
        # tilts, so each takes its variance times their number (together they count once)
        shared_var = axle.var * max(1.0, AXLE_ACCEL_BASELINE_S / dt_s)
        st.pitch = pitch_filter_step(st.pitch, accel, gyro, dt_s, self.pitch_params, axle_accel, shared_var)
        st.pitch_measured = st.pitch_measured or accel is not None or gyro is not None
        theta, theta_dot, bias = st.pitch.x.tolist()
        odo = st.odo
        pos, speed = odo.position_m, odo.speed_m_s
        t = float(frame.t_s)
        holding = mode == "hold" or mode == "catch"
        if waiting or not st.started or holding:
            st.position_ref_m, st.speed_ref_m_s, st.z1 = pos, speed, 0.0
            st.started = not waiting

        if not holding:
            st.speed_ref_m_s = self._speed_reference(
                st.speed_ref_m_s, speed, mode, command, dt_s, SEGWAY_SPEED_RAMP_M_S2, None
            )
        ref = st.speed_ref_m_s
        st.position_ref_m += ref * dt_s

        pitch_ref = 0.0
        if self.controller == "pole-placement":
            assert self.K is not None
            torque = float(
                pole_placement_torque(
                    np.array([theta, theta_dot, pos, speed]),
                    np.array([0.0, 0.0, st.position_ref_m, ref]),
                    self.K,
                )
            )
        else:
            assert self.bs is not None
            override = self.overrides.pitch_ref_rad
            if override is not None and mode == "run":
                pitch_ref = override
            else:
                pitch_ref = float(pitch_reference(st.position_ref_m, pos, ref, speed, self.bs))
            z1, torque_arr = backstepping_step(st.z1, theta, theta_dot, pitch_ref, dt_s, self.bs, self.model)
            st.z1, torque = float(z1), float(torque_arr)
        torque = max(-2.0 * self.max_torque_nm, min(2.0 * self.max_torque_nm, torque))
        if waiting:
            torque = 0.0
        turn = command.turn if mode == "run" else 0.0
        left, right, diff = wheel_torques(torque, turn, odo.yaw_rate_rad_s, self.turn)  # floats in, floats out
        standstill = self._standstill("hold" if holding else mode, ref, speed)
        if holding:
            wheels_cmd = released_commands(t)[2]
            torque = diff = 0.0
        else:
            wheels_cmd = trusted(WheelsCommand, t_s=t, left_torque_nm=left, right_torque_nm=right, released=False)
        estimate = trusted(
            SegwayEstimate,
            t_s=t,
            pitch_rad=theta,
            pitch_rate_rad_s=theta_dot,
            gyro_bias_rad_s=bias,
            position_m=pos,
            speed_m_s=speed,
            yaw_rad=odo.yaw_rad,
            x_m=odo.x_m,
            y_m=odo.y_m,
            covariance_diag=tuple(st.pitch.P.diagonal().tolist()),
        )
        return self._output(
            None,
            None,
            wheels_cmd,
            estimate,
            standstill,
            pitch_ref_rad=pitch_ref,
            speed_ref_m_s=ref,
            torque_nm=torque,
            turn_torque_nm=diff,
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

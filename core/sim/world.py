"""The simulator's physical world: one vehicle, fixed-step RK4 at physics_rate_hz, deterministic per seed.

``SimWorld`` owns the plant (a lean-steer vehicle or the segway), the actuators' physical
state (steering motor speed loop, drive motor current, wheel torques), the scenario's
disturbances and the support of a person holding the vehicle. Time is an integer count of
physics steps, so a world advanced to the same times always computes the same numbers.
``advance_to(t_s)`` steps until the world's time reaches t_s (a no-op for t_s at or
before the present), all the steps in compiled stretches (``LeanSteerPlant.advance``,
``core.sim.physics.leansteer_advance``): the simulated drivers call it from ``read(t_s)``,
whether t_s comes from the wall clock or from a virtual clock that advances as fast as the
CPU allows.

Sensors sample the world at their own rates: for a sampler registered with ``add_sampler``,
``snapshot`` gives the state at the first physics step at or after its newest tick (the
world keeps the states of the last steps, as far back as one tick of its slowest sensor);
the driver turns that snapshot into a reading with its noise and quantization.

Actuator models (parameters from the config; the ones the config lacks are ours, marked):

- steering (ESCON in speed mode): the commanded steer rate, clipped to
  ``max_steer_rate_rad_s``, reaches the steering axis through a first-order lag of
  ``time_constant_s``; disabled, the set-point is zero (the 100:1 gearbox holds the bar);
  a mechanical end stop at 1.5 x ``max_steer_angle_deg`` (ours) stops the bar.
- drive (VESC current control, front hub): wheel torque = k_t I with k_t =
  ``DRIVE_VOLTAGE_V`` / ``max_wheel_speed_rad_s`` (ours: the motor's back-EMF reaches the
  battery voltage at the top speed), fading to zero at that speed; ``rpm`` mode closes a
  speed loop in the VESC with a 0.2 s time constant (ours); ``brake`` opposes the motion;
  rolling resistance and air drag (ours) slow the vehicle.
- segway wheels: the commanded torques, clipped to ``torque_constant * max_current *
  gear``, act at once.
"""

from __future__ import annotations

import math
from bisect import bisect_right
from collections.abc import Sequence
from typing import Literal, NamedTuple

import numpy as np

from core.config import LeanSteerVehicle, ScooterdeckConfig, SegwayVehicle
from core.messages import DriveMode, SimTruth, trusted
from core.models.leansteer import LeanSteerParams
from core.models.segway import SegwayParams, yaw_acceleration
from core.sim.physics import (
    DRIVE_BRAKE,
    DRIVE_CURRENT,
    DRIVE_FIXED,
    DRIVE_RELEASE,
    DRIVE_RPM,
    LeanSteerActuators,
    SegwayConstants,
    leansteer_advance,
    leansteer_advance_constants,
    leansteer_constants,
    leansteer_imu_read,
    leansteer_imu_truth,
    leansteer_wheel_speed,
    segway_advance,
    segway_advance_constants,
    segway_constants,
    segway_imu_read,
    segway_imu_truth,
)
from core.sim.physics import FALLEN_PITCH_RAD as FALLEN_PITCH_RAD  # where they were defined before
from core.sim.physics import FALLEN_ROLL_RAD as FALLEN_ROLL_RAD
from core.sim.scenarios import ActuatorFault, Scenario

Vec3 = tuple[float, float, float]

DRIVE_VOLTAGE_V = 36.0
"""Nominal battery voltage of the simulated drive (ours; the Xiaomi Pro 2 pack is 36 V)."""
ROLLING_RESISTANCE = 0.01
"""Rolling-resistance coefficient (ours)."""
DRAG_AREA_M2 = 0.3
"""Drag area C_d A of the vehicle (ours)."""
AIR_DENSITY_KG_M3 = 1.2
VESC_SPEED_LOOP_S = 0.2
"""Time constant of the VESC's rpm mode on the simulated vehicle (ours)."""
SEGWAY_IMU_HEIGHT_ABOVE_AXLE_M = 0.0
"""The segway's IMU sits on the platform at the axle (on the pitch axis)."""


class Snapshot(NamedTuple):
    """The world at a sensor tick: tick number and time (s), state and the inputs acting."""

    tick: int
    t_s: float
    state: Sequence[float]
    inputs: Sequence[float]


class _Sampler:
    __slots__ = ("period_s", "steps_per_tick")

    def __init__(self, rate_hz: float, dt_s: float) -> None:
        self.period_s = 1.0 / rate_hz
        self.steps_per_tick = self.period_s / dt_s


def _fault_at(faults: tuple[ActuatorFault, ...], t_s: float) -> ActuatorFault | None:
    for f in faults:
        if f.active(t_s):
            return f
    return None


def _first_step_at(t_s: float, h: float) -> int:
    """The first step n >= 0 whose time n * h is at or after t_s (as the steps compute their time)."""
    n = max(0, math.ceil(t_s / h))
    while n > 0 and (n - 1) * h >= t_s:
        n -= 1
    while n * h < t_s:
        n += 1
    return n


def _edge_steps(scenario: Scenario, faults: Sequence[ActuatorFault], h: float) -> list[int]:
    """The steps (> 0) at which something the plant takes from the time alone changes: a fault
    window, a push, the steady side force or the release time begins or ends (each is a test
    ``t >= edge`` on the step's time t = n * h). Between two such steps all of it is constant."""
    s = scenario
    edges: list[float] = [s.side_force_start_s]
    if s.release_s is not None:
        edges.append(s.release_s)
    for push in s.pushes:
        edges += [push.t_s, push.t_s + push.duration_s]
    for fault in faults:
        edges.append(fault.start_s)
        if fault.end_s is not None:
            edges.append(fault.end_s)
    return sorted({_first_step_at(e, h) for e in edges if math.isfinite(e)} - {0})


class LeanSteerPlant:
    """E-scooter or bicycle: ``core.models.leansteer`` plus the steering motor's rate state.

    State [X, Y, ψ, φ, φ̇, δ, v, ω] (the model's seven, then the steering axis rate ω,
    rad/s, that lags the set-point).
    """

    kind: Literal["leansteer"] = "leansteer"

    def __init__(self, config: ScooterdeckConfig, scenario: Scenario) -> None:
        vehicle = config.vehicle
        assert isinstance(vehicle, LeanSteerVehicle)
        steering, drive = config.motors.steering, config.motors.drive
        assert steering is not None and drive is not None
        self.params = LeanSteerParams.from_vehicle(vehicle)
        self.constants = leansteer_constants(self.params)
        self.vehicle = vehicle
        self.steering_cfg = steering
        self.drive_cfg = drive
        self.scenario = scenario
        self.max_rate = steering.max_steer_rate_rad_s
        self.inv_tau = 1.0 / steering.time_constant_s
        self.end_stop_rad = math.radians(1.5 * steering.max_steer_angle_deg)
        self.k_t = DRIVE_VOLTAGE_V / drive.max_wheel_speed_rad_s  # N m per A at the wheel
        self.r = vehicle.r_wheel_m
        self.m = vehicle.m_kg
        self.rolling_n = ROLLING_RESISTANCE * self.m * self.params.g_m_s2
        self.drag = 0.5 * AIR_DENSITY_KG_M3 * DRAG_AREA_M2
        pole_pairs = drive.motor_poles / 2.0
        self.erpm_per_wheel_rad_s = drive.gear_ratio * pole_pairs * 60.0 / (2.0 * math.pi)
        # P gain (A per erpm) giving the VESC speed loop its time constant on this vehicle.
        self.rpm_gain = self.m * self.r / (VESC_SPEED_LOOP_S * self.k_t * self.erpm_per_wheel_rad_s / self.r)
        s = scenario
        # What the compiled steps read (``core.sim.physics.leansteer_advance``), as floats.
        self.actuators: tuple[float, ...] = tuple(float(v) for v in (
            self.inv_tau, self.end_stop_rad, self.k_t, self.r, self.m, self.rolling_n, self.drag,
            drive.max_current_a, drive.max_brake_current_a, drive.max_wheel_speed_rad_s,
            self.erpm_per_wheel_rad_s, self.rpm_gain,
            math.nan if s.release_speed_m_s is None else s.release_speed_m_s,
            math.nan if s.catch_below_speed_m_s is None else s.catch_below_speed_m_s,
        ))
        self._named = LeanSteerActuators(*self.actuators)
        self._advance_constants = leansteer_advance_constants(self.constants, self.actuators)
        self.x: list[float] = [
            0.0, 0.0, math.radians(s.initial_yaw_deg), math.radians(s.initial_roll_deg),
            math.radians(s.initial_roll_rate_deg_s), math.radians(s.initial_steer_deg),
            s.initial_speed_m_s, 0.0,
        ]
        self.held = s.held
        self.hold_roll = math.radians(s.initial_roll_deg)
        if self.held:
            self.x[4] = 0.0
        self.released_once = not s.held
        self.fallen = False
        self.caught = False  # held by the operator's catch of a stop (``catch``)
        # Commands as received and as applied.
        self.steer_cmd = 0.0
        self.steer_enabled = False
        self.drive_mode: DriveMode = "release"
        self.drive_value = 0.0
        self.current_a = 0.0
        self._steer_faults = s.actuator_faults("steering")
        self._drive_faults = s.actuator_faults("drive")
        # What the stretches and commands read of the scenario (frozen), as plain attributes: a
        # pydantic model's attribute costs more than the arithmetic around it.
        self._forced = bool(s.pushes or s.side_force_n)  # side_force worth calling
        self._release_s = s.release_s
        self._release_on_command = s.release_on_command
        self._edges: tuple[float, list[int]] | None = None  # (h, _edge_steps)
        # Inputs of the latest step: (ω set-point, jammed 0/1, drive force N, side force N).
        self.inputs: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0)

    # -- commands -----------------------------------------------------------------
    def set_steering(self, rate_rad_s: float, enabled: bool) -> None:
        self.steer_cmd = rate_rad_s if math.isfinite(rate_rad_s) else 0.0
        self.steer_enabled = enabled
        if enabled and self._release_on_command:
            self._release()

    def set_drive(self, mode: DriveMode, value: float) -> None:
        self.drive_mode = mode
        self.drive_value = value if math.isfinite(value) else 0.0

    # -- physics ------------------------------------------------------------------
    def wheel_speed_rad_s(self, x: Sequence[float]) -> float:
        """Front wheel spin (rad/s): the front contact moves at vr / cos δf."""
        return leansteer_wheel_speed(x[5], x[6], self.params, self._named)

    def _drive_law(self, t_s: float) -> tuple[int, float]:
        """The drive's current law at t_s: (``DRIVE_*`` code, its set-point), faults applied."""
        fault = _fault_at(self._drive_faults, t_s) if self._drive_faults else None
        if fault is not None and fault.kind == "stuck":
            return DRIVE_FIXED, self.current_a
        if fault is not None and fault.kind == "saturated":
            return DRIVE_FIXED, math.copysign(self.drive_cfg.max_current_a, 1.0 if fault.value is None else fault.value)
        return _DRIVE_LAWS.get(self.drive_mode, DRIVE_RELEASE), float(self.drive_value)

    def side_force(self, t_s: float) -> float:
        s = self.scenario
        f = s.side_force_n if t_s >= s.side_force_start_s else 0.0
        for push in s.pushes:
            if push.t_s <= t_s < push.t_s + push.duration_s:
                f += push.impulse_n_s / push.duration_s
        return f

    def advance(self, n0: int, n1: int, h: float, states: np.ndarray, inputs: np.ndarray) -> None:
        """Physics steps n0 .. n1 - 1 of h seconds each (step n from time n h), compiled:
        ``core.sim.physics.leansteer_advance``, one call for each stretch over which nothing
        taken from the time alone changes (faults, pushes, side force, release time). Each
        step's state and inputs go to row (n + 1) % len of ``states`` and ``inputs``.

        The steering set-point, the drive force and the longitudinal acceleration are held
        over each step (zero-order hold at the physics rate); the steering axis rate ω is a
        state, so the lagging steering enters the roll dynamics inside the RK4 stages.
        """
        if self._edges is None or self._edges[0] != h:
            self._edges = (h, _edge_steps(self.scenario, self._steer_faults + self._drive_faults, h))
        edges = self._edges[1]
        release_s = self._release_s
        x = self.x
        while n0 < n1:
            if edges:
                i = bisect_right(edges, n0)
                n = n1 if i == len(edges) else min(n1, edges[i])
            else:  # nothing in the scenario changes with the time: one stretch
                n = n1
            t_s = n0 * h
            fault = _fault_at(self._steer_faults, t_s) if self._steer_faults else None
            jam = fault is not None and fault.kind == "stuck"
            if fault is not None and fault.kind == "saturated":
                w_set = math.copysign(self.max_rate, 1.0 if fault.value is None else fault.value)
            elif self.steer_enabled:
                w_set = max(-self.max_rate, min(self.max_rate, self.steer_cmd))
            else:
                w_set = 0.0
            code, value = self._drive_law(t_s)
            f_side = self.side_force(t_s) if self._forced else 0.0
            r = leansteer_advance(
                *x, n0, n, h, float(w_set), jam, code, float(value), float(f_side),
                release_s is not None and t_s >= release_s,
                self.held, self.caught, self.released_once, self.fallen, float(self.hold_roll),
                states, inputs, self._advance_constants,
            )
            x[:] = r[:8]
            self.held, self.caught, self.released_once, self.fallen, self.hold_roll, self.current_a = r[8:14]
            self.inputs = (w_set, 1.0 if jam else 0.0, r[14], f_side)
            n0 = n

    def stand_up(self) -> None:
        """Stand the scooter up where it is, at rest and held, as a person at the track would."""
        x = self.x
        x[3] = x[4] = x[5] = x[6] = x[7] = 0.0
        self.held = True
        self.hold_roll = 0.0
        self.released_once = False
        self.fallen = False
        self.caught = False

    def catch(self) -> None:
        """A person catches the moving scooter and holds it upright (S1's tests: caught by hand).

        Roll and roll rate go to zero and stay there while held; it rolls on, slowed by
        the rolling resistance and the drive (released by then), and the steering still moves.
        """
        if self.fallen:
            return
        x = self.x
        x[3] = x[4] = 0.0
        self.held = True
        self.caught = True
        self.hold_roll = 0.0

    def _release(self) -> None:
        if self.held:
            self.held = False
            self.released_once = True

    # -- what the sensors see -------------------------------------------------------
    def imu_truth(self, snap: Snapshot, offset_m: Vec3) -> tuple[Vec3, Vec3]:
        """True gyro (rad/s) and specific force (m/s²) in body axes at the snapshot, the IMU at
        ``offset_m`` (compiled: ``core.sim.physics.leansteer_imu_truth``)."""
        x = snap.state
        _, jam, f_drive, f_side = snap.inputs
        return leansteer_imu_truth(  # type: ignore[no-any-return]
            x[3], x[4], x[5], x[6], x[7], jam, f_drive, f_side, self.fallen or self.held,
            offset_m[0], offset_m[1], offset_m[2], self._advance_constants,
        )

    def imu_measured(
        self, states: np.ndarray, inputs: np.ndarray, row: int, offset_m: Vec3,
        z: np.ndarray, z_row: int, walk: float, bias: np.ndarray, c_imu: np.ndarray,
    ) -> tuple[float, float, float, float, float, float]:
        """``physics.imu_measure`` of ``imu_truth`` at row ``row`` of the world's ring, in one
        compiled call (``physics.leansteer_imu_read``): the simulated IMU's reading."""
        return leansteer_imu_read(  # type: ignore[no-any-return]
            states, inputs, row, self.fallen or self.held, offset_m[0], offset_m[1], offset_m[2],
            z, z_row, walk, bias, c_imu, self._advance_constants,
        )

    def course_rad(self, x: Sequence[float]) -> float:
        """Direction of the CoM's velocity (rad, counter-clockwise from east)."""
        p = self.params
        return x[2] + math.atan(p._k * p._sin_lambda * math.tan(x[5]))

    def truth(self, t_s: float) -> SimTruth:
        x = self.x
        # the state list holds Python floats: built without validation (core.messages.trusted)
        # every field, in declaration order (the pitch ones at their defaults): trusted's fast path
        return trusted(
            SimTruth, t_s=float(t_s), x_m=x[0], y_m=x[1], yaw_rad=x[2], roll_rad=x[3], roll_rate_rad_s=x[4],
            steer_rad=x[5], pitch_rad=0.0, pitch_rate_rad_s=0.0, speed_m_s=x[6], fallen=self.fallen,
        )

    def position(self) -> tuple[float, float, float]:
        """(X, Y, ψ) of the CoM ground point (m, m, rad)."""
        return self.x[0], self.x[1], self.x[2]


_DRIVE_LAWS: dict[str, int] = {"current": DRIVE_CURRENT, "rpm": DRIVE_RPM, "brake": DRIVE_BRAKE}

# A runtime segway whose motors are cut near standstill and upright rests on its stand.
STAND_MAX_PITCH_RAD = math.radians(15.0)
STAND_MAX_SPEED_M_S = 0.3


class SegwayPlant:
    """The segway: ``core.models.segway`` full state [θ, θ̇, x, ẋ, ψ, ψ̇, X, Y]."""

    kind: Literal["segway"] = "segway"

    def __init__(self, config: ScooterdeckConfig, scenario: Scenario) -> None:
        vehicle = config.vehicle
        assert isinstance(vehicle, SegwayVehicle)
        wheels = config.motors.wheels
        assert wheels is not None
        self.params = SegwayParams.from_vehicle(vehicle)
        self.constants = segway_constants(self.params)
        self.wheels_cfg = wheels
        self.scenario = scenario
        self.max_torque = wheels.torque_constant_nm_a * wheels.max_current_a * wheels.gear_ratio
        p = self.params
        self.m_x = 2.0 * p.M_W + p.M_B + 2.0 * p.I_W / p.R**2  # mass felt along x with the pitch held
        self._advance_constants = segway_advance_constants(self.constants, self.m_x)
        # the same values by name (``yaw_inertia`` resolved once instead of at every use)
        self._named = SegwayConstants(*self.constants)
        s = scenario
        self.x: list[float] = [
            math.radians(s.initial_pitch_deg), math.radians(s.initial_pitch_rate_deg_s),
            0.0, s.initial_speed_m_s, math.radians(s.initial_yaw_deg), 0.0, 0.0, 0.0,
        ]
        self.held = s.held
        self.hold_pitch = math.radians(s.initial_pitch_deg)
        if self.held:
            self.x[1] = 0.0
        self.fallen = False
        self.cmd_left = 0.0
        self.cmd_right = 0.0
        self.released = True
        self.torques = (0.0, 0.0)
        self._faults = s.actuator_faults("wheels")
        # a push or a steady force (of any sign, -0.0 included) makes side_force worth calling
        self._forced = bool(s.pushes) or s.side_force_n != 0.0 or math.copysign(1.0, s.side_force_n) < 0.0
        self._release_s = s.release_s  # the frozen scenario's, as plain attributes (as LeanSteerPlant's)
        self._release_on_command = s.release_on_command
        self._edges: tuple[float, list[int]] | None = None  # (h, _edge_steps)
        # Inputs of the latest step: (C_L, C_R, push force).
        self.inputs: tuple[float, ...] = (0.0, 0.0, 0.0)

    def stand_up(self) -> None:
        """Stand the segway up where it is, at rest and held until its wheels are commanded."""
        x = self.x
        x[0] = x[1] = x[3] = x[5] = 0.0
        self.held = True
        self.hold_pitch = 0.0
        self.fallen = False

    def catch(self) -> None:
        """A person takes hold of the segway: it is held upright where it is (pitch stays put)."""
        self.held = True

    def set_wheels(self, left_nm: float, right_nm: float, released: bool) -> None:
        self.cmd_left = left_nm if math.isfinite(left_nm) else 0.0
        self.cmd_right = right_nm if math.isfinite(right_nm) else 0.0
        self.released = released
        if not released and self.held and self._release_on_command:
            self.held = False
        elif (
            released
            and not self.held
            and not self.fallen
            and self._release_on_command
            and abs(self.x[0]) < STAND_MAX_PITCH_RAD
            and abs(self.x[3]) < STAND_MAX_SPEED_M_S
        ):
            # Motors cut at standstill: like the real one, it rests on its stand where it is.
            self.held = True
            self.hold_pitch = self.x[0]
            self.x[1] = 0.0

    def side_force(self, t_s: float) -> float:
        s = self.scenario
        f = s.side_force_n if t_s >= s.side_force_start_s else 0.0
        for push in s.pushes:
            if push.t_s <= t_s < push.t_s + push.duration_s:
                f += push.impulse_n_s / push.duration_s
        return f

    def _torques(self, t_s: float) -> tuple[float, float]:
        fault = _fault_at(self._faults, t_s) if self._faults else None
        if fault is not None and fault.kind == "stuck":
            return self.torques
        lim = self.max_torque
        if fault is not None and fault.kind == "saturated":
            tq = math.copysign(lim, 1.0 if fault.value is None else fault.value)
            return tq, tq
        if self.released:
            return 0.0, 0.0
        return max(-lim, min(lim, self.cmd_left)), max(-lim, min(lim, self.cmd_right))

    def advance(self, n0: int, n1: int, h: float, states: np.ndarray, inputs: np.ndarray) -> None:
        """Physics steps n0 .. n1 - 1 of h seconds each, compiled (``core.sim.physics.segway_advance``),
        torques held over each step; one call per stretch as in ``LeanSteerPlant.advance``."""
        if self._edges is None or self._edges[0] != h:
            self._edges = (h, _edge_steps(self.scenario, self._faults, h))
        edges = self._edges[1]
        release_s = self._release_s
        x = self.x
        while n0 < n1:
            if edges:
                i = bisect_right(edges, n0)
                n = n1 if i == len(edges) else min(n1, edges[i])
            else:  # nothing in the scenario changes with the time: one stretch
                n = n1
            t_s = n0 * h
            self.torques = self._torques(t_s)
            left, right = float(self.torques[0]), float(self.torques[1])
            f = float(self.side_force(t_s)) if self._forced else 0.0
            r = segway_advance(
                *x, n0, n, h, left, right, f, float(yaw_acceleration(left, right, self._named)),
                release_s is not None and t_s >= release_s, self.held, self.fallen, float(self.hold_pitch),
                states, inputs, self._advance_constants,
            )
            x[:] = r[:8]
            self.held, self.fallen = r[8], r[9]
            self.inputs = (left, right, f)
            n0 = n

    def imu_truth(self, snap: Snapshot, height_above_axle_m: float) -> tuple[Vec3, Vec3]:
        """True gyro (rad/s) and specific force (m/s²) in body axes at the snapshot
        (compiled: ``core.sim.physics.segway_imu_truth``)."""
        x = snap.state
        left, right, f = snap.inputs
        return segway_imu_truth(  # type: ignore[no-any-return]
            x[0], x[1], x[3], x[5], left, right, f, self.held, self.fallen, height_above_axle_m,
            self._advance_constants,
        )

    def imu_measured(
        self, states: np.ndarray, inputs: np.ndarray, row: int, offset_m: Vec3,
        z: np.ndarray, z_row: int, walk: float, bias: np.ndarray, c_imu: np.ndarray,
    ) -> tuple[float, float, float, float, float, float]:
        """As ``LeanSteerPlant.imu_measured``, the IMU ``offset_m[2]`` above the axle
        (``physics.segway_imu_read``)."""
        return segway_imu_read(  # type: ignore[no-any-return]
            states, inputs, row, self.held, self.fallen, offset_m[2], z, z_row, walk, bias, c_imu,
            self._advance_constants,
        )

    def wheel_relative_angles(self, x: Sequence[float]) -> tuple[float, float]:
        """Wheel angles relative to the body (rad): x_i / R − θ, what a Hall sensor on the stator sees."""
        p = self.params
        half = 0.5 * p.D * x[4]
        return (x[2] - half) / p.R - x[0], (x[2] + half) / p.R - x[0]

    def wheel_relative_speeds(self, x: Sequence[float]) -> tuple[float, float]:
        """Wheel spin relative to the body (rad/s): ẋ_i / R − θ̇."""
        p = self.params
        half = 0.5 * p.D * x[5]
        return (x[3] - half) / p.R - x[1], (x[3] + half) / p.R - x[1]

    def course_rad(self, x: Sequence[float]) -> float:
        return x[4]

    def truth(self, t_s: float) -> SimTruth:
        x = self.x
        return trusted(
            SimTruth, t_s=float(t_s), x_m=x[6], y_m=x[7], yaw_rad=x[4], roll_rad=0.0, roll_rate_rad_s=0.0,
            steer_rad=0.0, pitch_rad=x[0], pitch_rate_rad_s=x[1], speed_m_s=x[3], fallen=self.fallen,
        )

    def position(self) -> tuple[float, float, float]:
        return self.x[6], self.x[7], self.x[4]


Plant = LeanSteerPlant | SegwayPlant


class SimWorld:
    """One simulated vehicle and its time; see the module docstring.

    ``seed`` None takes ``config.simulation.seed``; ``scenario`` None takes
    ``Scenario.for_runtime(config)`` (the vehicle held until driven). The benchmark
    bicycle (a linear analysis model without devices) has no world: ValueError.
    """

    def __init__(
        self, config: ScooterdeckConfig, *, seed: int | None = None, scenario: Scenario | None = None
    ) -> None:
        self.config = config
        self.seed = config.simulation.seed if seed is None else int(seed)
        self.scenario = Scenario.for_runtime(config) if scenario is None else scenario
        self.rate_hz = config.simulation.physics_rate_hz
        self.dt_s = 1.0 / self.rate_hz
        self.noise_scale = config.simulation.noise_scale
        self.plant: Plant
        if isinstance(config.vehicle, LeanSteerVehicle):
            self.plant = LeanSteerPlant(config, self.scenario)
        elif isinstance(config.vehicle, SegwayVehicle):
            self.plant = SegwayPlant(config, self.scenario)
        else:
            raise ValueError(
                f"{config.name!r}: a {config.vehicle.kind} has no simulator (it is an analysis model)"
            )
        self._n = 0
        self._advanced_to_s = math.nan  # the latest t_s of advance_to (NaN: none yet)
        self._samplers: list[_Sampler] = []
        # The state after each of the last few steps (row n % len: after step n - 1) and the
        # inputs held over that step, from which the sensors take the sample of their newest
        # tick when read; the compiled steps write them (``plant.advance``).
        self._states = np.empty((2, len(self.plant.x)))
        self._inputs = np.empty((2, len(self.plant.inputs)))
        self._fill_ring()
        self.estop_override: bool | None = None
        self._estop_presses = self.scenario.estop_presses  # frozen: read once

    @property
    def t_s(self) -> float:
        """The world's present time (s): steps taken times the physics step."""
        return self._n * self.dt_s

    @property
    def steps(self) -> int:
        return self._n

    def add_sampler(self, rate_hz: float) -> int:
        """Register a sensor sampling at rate_hz; returns its id for ``snapshot``. First tick at t = 0."""
        sampler = _Sampler(rate_hz, self.dt_s)
        self._samplers.append(sampler)
        needed = math.ceil(sampler.steps_per_tick) + 2
        size = len(self._states)
        if needed > size:
            # The ring must reach back one tick of the slowest sensor.
            latest = self._n % size
            self._states = np.repeat(self._states[latest:latest + 1], needed, axis=0)
            self._inputs = np.repeat(self._inputs[latest:latest + 1], needed, axis=0)
        return len(self._samplers) - 1

    def _fill_ring(self) -> None:
        """Every row of the ring: the plant's present state and inputs (nothing before them counts)."""
        self._states[:] = self.plant.x
        self._inputs[:] = self.plant.inputs

    def snapshot(self, sampler_id: int) -> Snapshot:
        """That sensor's newest sample point: its newest tick at or before the world's time, and the
        state at the first physics step at or after that tick (with the inputs that led to it)."""
        snap = self.snapshot_after(sampler_id, -1)
        assert snap is not None  # ticks count from 0
        return snap

    def snapshot_after(self, sampler_id: int, tick: int) -> Snapshot | None:
        """``snapshot`` if the sensor's newest tick is later than ``tick``, else None (nothing is
        copied out of the ring for a sensor that has no new sample)."""
        sample = self.sample_after(sampler_id, tick)
        if sample is None:
            return None
        k, t_s, row = sample
        return Snapshot(k, t_s, self._states[row].tolist(), self._inputs[row].tolist())

    def sample_after(self, sampler_id: int, tick: int) -> tuple[int, float, int] | None:
        """(tick, its time in s, the ring's row) of the sensor's newest sample point if its tick
        is later than ``tick``, else None: ``snapshot_after`` without the copy (``measure_imu``
        reads the row in place)."""
        sampler = self._samplers[sampler_id]
        k = math.floor(self._n / sampler.steps_per_tick + 1e-9)
        if k <= tick:
            return None
        n_k = max(0, math.ceil(k * sampler.steps_per_tick - 1e-9))
        return k, k * sampler.period_s, n_k % len(self._states)

    def measure_imu(
        self, row: int, offset_m: Vec3, z: np.ndarray, z_row: int, walk: float, bias: np.ndarray, c_imu: np.ndarray
    ) -> tuple[float, float, float, float, float, float]:
        """The simulated IMU's reading of the sample at ring row ``row`` (``SimImu``; see
        ``physics.imu_measure`` for z, z_row, walk, bias and c_imu)."""
        return self.plant.imu_measured(self._states, self._inputs, row, offset_m, z, z_row, walk, bias, c_imu)

    def advance_to(self, t_s: float) -> None:
        """Step the physics until the world's time reaches t_s (s); earlier or equal t_s: no-op."""
        if t_s == self._advanced_to_s:  # every device reads at the cycle's time: once is enough
            return
        n_target = math.floor(t_s * self.rate_hz + 1e-6)
        if n_target > self._n:
            self.plant.advance(self._n, n_target, self.dt_s, self._states, self._inputs)
            self._n = n_target
        # the steps never go back, so the world stays at or past this t_s's step from now on
        self._advanced_to_s = t_s

    def start_at(self, t_s: float) -> None:
        """Begin the world's time at t_s (s) instead of 0, before its first step.

        A world built while the loop has been running for a while (a new config taken into
        use) starts at the loop's time instead of stepping the physics through all of it on
        the first read, which blocked the loop for seconds and left the IMU looking stale.
        """
        if self._n != 0:
            raise ValueError("the world has already stepped")
        self._n = max(0, math.floor(t_s * self.rate_hz + 1e-6))
        self._fill_ring()

    def stand_up(self) -> None:
        """Put a fallen or tilted vehicle back upright at rest (the simulator's "pick it up")."""
        self.plant.stand_up()
        self._fill_ring()

    def catch(self) -> None:
        """The operator's catch of a stop (``ControlLoop`` on ``catch``): the vehicle is held upright."""
        self.plant.catch()
        self._fill_ring()

    def truth(self, t_s: float | None = None) -> SimTruth:
        """Ground truth at t_s (advancing the world first), or at the present time."""
        if t_s is not None:
            self.advance_to(t_s)
        return self.plant.truth(self.t_s)

    def estop_pressed(self, t_s: float) -> bool:
        """The e-stop input: the scenario's presses, or ``estop_override`` when set."""
        if self.estop_override is not None:
            return self.estop_override
        presses = self._estop_presses
        return bool(presses) and any(p.active(t_s) for p in presses)

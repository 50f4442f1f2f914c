"""Simulation scenarios: initial conditions, pushes, side load, sensor and actuator faults, e-stop.

A ``Scenario`` is plain data (a frozen pydantic model), easy to build in a test:

    Scenario(initial_roll_deg=5, faults=[SensorFault(role="imu", kind="nan", start_s=1.0)])

Times are seconds of simulation time (the ``t_s`` the drivers are read with). A fault is
active on ``start_s <= t < end_s`` (``end_s`` None: to the end of the run).

Sensor fault kinds (``SensorFault``), applied to what the simulated device emits:

- ``dropout``: the device produces nothing (``read`` returns None);
- ``stuck``: the device keeps emitting the values of its last reading before the fault,
  with fresh timestamps;
- ``nan``: every float measurement field is NaN (integer fields, e.g. encoder counts, keep
  their values: the angle derived from them is NaN);
- ``spike``: ``magnitude`` is added to the measurement, once (first reading at or after
  ``start_s``) or on every reading in the window when ``end_s`` is given. Units per role:
  imu, to each gyro axis (rad/s) and each accelerometer axis (m/s²); gnss, metres north;
  steering, rad at the steering axis (through the counts); drive and wheels, rad/s of
  wheel speed; estop, ignored;
- ``no_fix`` (gnss only): the receiver loses its fix (fix_type 0, no carrier solution);
- ``error``: the device stops answering: ``read`` raises ``DriverError``.

Actuator fault kinds (``ActuatorFault``), role ``steering``, ``drive`` or ``wheels``:

- ``stuck``: commands are ignored; the steering jams at its present angle (rate 0), the
  drive and wheel motors hold the output they had when the fault began;
- ``saturated``: the output runs at its limit whatever is commanded: steering at the
  maximum rate (toward the left for ``value`` >= 0, right otherwise) until the end stop,
  the drive at ``sign(value) * max_current_a``, both wheels at ``sign(value) *`` their
  maximum torque (``value`` None means +1);
- ``error``: ``write`` raises ``DriverError``.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from core.config import LEAN_STEER_KINDS, ScooterdeckConfig

SensorRole = Literal["imu", "gnss", "steering", "drive", "wheels", "estop"]
ActuatorRole = Literal["steering", "drive", "wheels"]
SensorFaultKind = Literal["dropout", "stuck", "nan", "spike", "no_fix", "error"]
ActuatorFaultKind = Literal["stuck", "saturated", "error"]


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class _Window(_Frozen):
    start_s: float = Field(0.0, ge=0.0, description="Fault begins (s of simulation time)")
    end_s: float | None = Field(None, description="Fault ends (s); None: never")

    @model_validator(mode="after")
    def _ordered(self) -> _Window:
        if self.end_s is not None and self.end_s < self.start_s:
            raise ValueError("end_s must not be before start_s")
        return self

    def active(self, t_s: float) -> bool:
        """True while start_s <= t < end_s."""
        return t_s >= self.start_s and (self.end_s is None or t_s < self.end_s)


class SensorFault(_Window):
    """A fault of one simulated sensor's output (see the module docstring for the kinds)."""

    role: SensorRole
    kind: SensorFaultKind
    magnitude: float = Field(10.0, description="Spike size, in the role's unit (module docstring)")

    @model_validator(mode="after")
    def _no_fix_on_gnss(self) -> SensorFault:
        if self.kind == "no_fix" and self.role != "gnss":
            raise ValueError("no_fix applies to the gnss role only")
        return self


class ActuatorFault(_Window):
    """A fault of one simulated actuator (see the module docstring for the kinds)."""

    role: ActuatorRole
    kind: ActuatorFaultKind
    value: float | None = Field(None, description="Saturated: direction (sign); None = +1")


class Push(_Frozen):
    """An impulse (N s) at the CoM, spread evenly over ``duration_s``.

    Lean-steer: horizontal, positive toward the vehicle's left. Segway: positive forward.
    """

    t_s: float = Field(ge=0.0)
    impulse_n_s: float
    duration_s: float = Field(0.02, gt=0.0, le=5.0)


class EstopPress(_Window):
    """The hardware e-stop button is held pressed over the window."""


class DriveCondition(_Frozen):
    """What the simulated VESC reports of its battery and temperatures (a low battery, overheating).

    The battery's resting voltage falls by ``battery_drain_v_s`` per second of simulation
    time (and sags with the motor current); both temperatures rise by ``temp_rise_c_s``
    per second (a cooling failure). Defaults: a charged 36 V pack (40 V), 30/25 degC.
    """

    battery_v: float = Field(40.0, ge=0.0, le=150.0, description="Resting voltage at t = 0 (V)")
    battery_drain_v_s: float = Field(0.0, ge=0.0, le=100.0, description="Voltage lost per second (V/s)")
    fet_temp_c: float = Field(30.0, ge=-40.0, le=200.0)
    motor_temp_c: float = Field(25.0, ge=-40.0, le=250.0)
    temp_rise_c_s: float = Field(0.0, ge=0.0, le=100.0, description="Rise of both temperatures (degC/s)")


class Scenario(_Frozen):
    """Initial conditions, disturbances, faults and support of one simulated run.

    Angles in degrees (``_deg``), speeds m/s, forces N. The vehicle starts at the world
    origin heading ``initial_yaw_deg`` (counter-clockwise from east). ``held``: someone
    holds the vehicle upright at its initial roll (lean-steer) or pitch (segway), roll or
    pitch rate zero, until released: at ``release_s``, once the speed reaches
    ``release_speed_m_s``, or at the first enabled actuator command when
    ``release_on_command``. After release, ``catch_below_speed_m_s`` (lean-steer) has the
    person catch the vehicle again, upright, when it slows below that speed without having
    fallen; with ``release_on_command`` (segway) the vehicle rests on its stand again when
    its motors are cut near standstill and upright (``core.sim.world.STAND_MAX_*``).
    """

    name: str = "scenario"
    initial_roll_deg: float = Field(0.0, ge=-60, le=60)
    initial_roll_rate_deg_s: float = 0.0
    initial_steer_deg: float = Field(0.0, ge=-60, le=60)
    initial_pitch_deg: float = Field(0.0, ge=-60, le=60)
    initial_pitch_rate_deg_s: float = 0.0
    initial_speed_m_s: float = Field(0.0, ge=-20, le=20)
    initial_yaw_deg: float = 0.0
    pushes: tuple[Push, ...] = ()
    side_force_n: float = Field(
        0.0, description="Steady force at the CoM (N): lean-steer to the left, segway forward"
    )
    side_force_start_s: float = Field(0.0, ge=0.0)
    faults: tuple[SensorFault | ActuatorFault, ...] = ()
    estop_presses: tuple[EstopPress, ...] = ()
    steering_encoder_offset_counts: int = Field(
        0, description="Raw encoder count at steer angle zero (the mounting offset)"
    )
    held: bool = False
    release_s: float | None = None
    release_speed_m_s: float | None = None
    release_on_command: bool = False
    catch_below_speed_m_s: float | None = None
    drive: DriveCondition = DriveCondition()  # the drive VESC's battery and temperatures

    def sensor_faults(self, role: str) -> tuple[SensorFault, ...]:
        return tuple(f for f in self.faults if isinstance(f, SensorFault) and f.role == role)

    def actuator_faults(self, role: str) -> tuple[ActuatorFault, ...]:
        return tuple(f for f in self.faults if isinstance(f, ActuatorFault) and f.role == role)

    @classmethod
    def for_runtime(cls, config: ScooterdeckConfig) -> Scenario:
        """What ``build_sim_drivers`` uses without a scenario: the vehicle is held until driven.

        Lean-steer: held upright until it reaches 2 m/s (S1's balance tests: the speed was
        raised to 2 m/s by hand, then the vehicle released), caught again below 1 m/s.
        Segway: held until the wheels get their first command that is not a release.
        The drive VESC's battery is ``simulation.battery_v`` (a charged pack when None),
        draining by ``simulation.battery_drain_v_s``.
        """
        sim = config.simulation
        drive = DriveCondition(
            battery_v=DriveCondition().battery_v if sim.battery_v is None else sim.battery_v,
            battery_drain_v_s=sim.battery_drain_v_s,
        )
        if config.vehicle.kind in LEAN_STEER_KINDS:
            return cls(name="runtime", held=True, release_speed_m_s=2.0, catch_below_speed_m_s=1.0, drive=drive)
        return cls(name="runtime", held=True, release_on_command=True, drive=drive)

"""Typed vehicle configuration: what LabVIEW's Configuration.VI held, as frozen pydantic models.

One YAML document describes one vehicle: its physical parameters, motors, controller
values, task periods, trajectory, calibration, safety limits and which driver fills each
hardware role. Every numeric field carries its unit and allowed range in its metadata
(``json_schema_extra``), so the JSON schema, the CLI's error messages and the browser's
config editor all show the same units and ranges. Fields marked ``live_tunable`` may be
changed while the vehicle is running.

Sources: S0 = ASAC 2011 two-wheeled self-balancing scooter; S1 = Chalmers 2023
self-driving e-scooter thesis (Project Autobike); Meijaard et al. 2007 for the benchmark.
"""

from __future__ import annotations

import math
import unicodedata
from collections.abc import Iterable
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    Strict,
    ValidationError,
    field_validator,
    model_validator,
)
from pydantic.fields import FieldInfo


class Frozen(BaseModel):
    """Base of every config model: immutable, no unknown fields, no NaN or infinity."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


def num(
    default: Any = ...,
    *,
    unit: str,
    ge: float | None = None,
    le: float | None = None,
    gt: float | None = None,
    lt: float | None = None,
    description: str = "",
    live: bool = False,
) -> Any:
    """A numeric field with its unit, range and live-tunability in the schema metadata."""
    extra: dict[str, Any] = {"unit": unit}
    if live:
        extra["live_tunable"] = True
    return Field(
        default,
        ge=ge,
        le=le,
        gt=gt,
        lt=lt,
        strict=True,  # "2.5" is text, not a number: refused (an int stays a valid float)
        description=description,
        json_schema_extra=extra,
    )


# Characters a name may not hold: control characters (category Cc) and invisible format
# characters (Cf: bidi overrides such as U+202E, zero-width joiners), which make a name
# display as something other than what it is.
def _printable_name(value: str) -> str:
    for i, ch in enumerate(value):
        if unicodedata.category(ch) in ("Cc", "Cf"):
            raise ValueError(f"character {i} is the control or format character U+{ord(ch):04X}")
    return value


Name = Annotated[str, AfterValidator(_printable_name)]
StrictFloat = Annotated[float, Strict()]



# --------------------------------------------------------------------------- vehicle


class ComPart(Frozen):
    """One part of the centre-of-mass table (S1 eq. (13), tables 1-2)."""

    name: Name = Field(min_length=1, max_length=64)
    mass_kg: float = num(unit="kg", gt=0, le=1000)
    x_m: float = num(unit="m", ge=-5, le=5, description="Forward of the rear contact point")
    z_m: float = num(unit="m", ge=-5, le=5, description="Height above the ground")


class LeanSteerVehicle(Frozen):
    """A vehicle balanced by steering (e-scooter, bicycle): the Autobike parameter set (S1 app. C)."""

    kind: Literal["escooter", "bicycle"]
    inertia_front_kg_m2: float = num(
        unit="kg m^2", ge=1e-4, le=10, description="Front (steered) assembly inertia about the steer axis"
    )
    r_wheel_m: float = num(unit="m", gt=0.01, le=1.0, description="Wheel radius")
    h_m: float = num(unit="m", gt=0.01, le=3.0, description="Centre-of-mass height")
    lr_m: float = num(unit="m", ge=0.05, le=3.0, description="Rear contact to centre of mass, along x")
    lf_m: float = num(unit="m", ge=0.05, le=3.0, description="Centre of mass to front contact, along x")
    c_m: float = num(unit="m", ge=-0.5, le=0.5, description="Trail")
    m_kg: float = num(unit="kg", ge=1, le=500, description="Total mass")
    # Below about 30 deg the steer axis lies nearly flat: steering no longer turns the
    # wheel's contact line (sin lambda -> 0) and the balancing models become singular.
    lambda_deg: float = num(
        unit="deg", ge=30, le=90, description="Fork (steer) axis angle from the horizontal"
    )
    imu_height_m: float = num(unit="m", ge=0, le=3.0, description="IMU height above the ground")
    imu_offset_x_m: float = num(0.0, unit="m", ge=-3, le=3, description="IMU forward of the CoM")
    imu_offset_y_m: float = num(0.0, unit="m", ge=-3, le=3, description="IMU left of the centre plane")
    gps_offset_x_m: float = num(0.0, unit="m", ge=-3, le=3, description="GNSS antenna forward of the CoM")
    gps_offset_y_m: float = num(0.0, unit="m", ge=-3, le=3, description="GNSS antenna left of the centre plane")
    com_parts: tuple[ComPart, ...] | None = Field(
        None, description="Optional parts list for the centre-of-mass calculation (S1 eq. (13))"
    )

    @property
    def wheelbase_m(self) -> float:
        """b = lr + lf."""
        return self.lr_m + self.lf_m

    @property
    def lambda_rad(self) -> float:
        return math.radians(self.lambda_deg)


class SegwayVehicle(Frozen):
    """The two-wheeled balancing scooter of S0 (symbols as in the paper)."""

    kind: Literal["segway"]
    M_W: float = num(unit="kg", ge=0.1, le=100, description="Mass of each wheel")
    M_B: float = num(unit="kg", ge=1, le=500, description="Body mass (without rider)")
    R: float = num(unit="m", gt=0.01, le=1.0, description="Wheel radius")
    L: float = num(unit="m", gt=0.01, le=3.0, description="Wheel axle to body centre of mass")
    D: float = num(unit="m", gt=0.05, le=3.0, description="Track width (distance between wheels)")
    g: float = num(9.8, unit="m/s^2", gt=0, le=20, description="Gravity")
    rider_mass_kg: float = num(
        0.0, unit="kg", ge=0, le=150, description="Rider mass added to the body (S0: up to 70 kg)"
    )


class BenchmarkBicycleVehicle(Frozen):
    """The 25 parameters of the Whipple-Carvallo benchmark bicycle (Meijaard et al. 2007, table 1)."""

    kind: Literal["benchmark-bicycle"]
    w: float = num(unit="m", gt=0, le=5, description="Wheelbase")
    c: float = num(unit="m", ge=-1, le=1, description="Trail")
    lam: float = num(unit="rad", ge=-1.5, le=1.5, description="Steer axis tilt (lambda) from vertical")
    g: float = num(9.81, unit="m/s^2", gt=0, le=20, description="Gravity")
    r_R: float = num(unit="m", gt=0, le=2, description="Rear wheel radius")
    m_R: float = num(unit="kg", gt=0, le=100, description="Rear wheel mass")
    I_Rxx: float = num(unit="kg m^2", ge=0, le=100)
    I_Ryy: float = num(unit="kg m^2", ge=0, le=100)
    x_B: float = num(unit="m", ge=-5, le=5, description="Rear body CoM x")
    z_B: float = num(unit="m", ge=-5, le=5, description="Rear body CoM z (down positive)")
    m_B: float = num(unit="kg", gt=0, le=500)
    I_Bxx: float = num(unit="kg m^2", ge=0, le=100)
    I_Byy: float = num(unit="kg m^2", ge=0, le=100)
    I_Bzz: float = num(unit="kg m^2", ge=0, le=100)
    I_Bxz: float = num(unit="kg m^2", ge=-100, le=100)
    x_H: float = num(unit="m", ge=-5, le=5, description="Front frame CoM x")
    z_H: float = num(unit="m", ge=-5, le=5, description="Front frame CoM z (down positive)")
    m_H: float = num(unit="kg", gt=0, le=100)
    I_Hxx: float = num(unit="kg m^2", ge=0, le=100)
    I_Hyy: float = num(unit="kg m^2", ge=0, le=100)
    I_Hzz: float = num(unit="kg m^2", ge=0, le=100)
    I_Hxz: float = num(unit="kg m^2", ge=-100, le=100)
    r_F: float = num(unit="m", gt=0, le=2, description="Front wheel radius")
    m_F: float = num(unit="kg", gt=0, le=100)
    I_Fxx: float = num(unit="kg m^2", ge=0, le=100)
    I_Fyy: float = num(unit="kg m^2", ge=0, le=100)


VehicleConfig = Annotated[
    LeanSteerVehicle | SegwayVehicle | BenchmarkBicycleVehicle, Field(discriminator="kind")
]
LEAN_STEER_KINDS = ("escooter", "bicycle")

# --------------------------------------------------------------------------- motors


class DriveMotorConfig(Frozen):
    """Drive (hub) motor behind a VESC (S1: VESC 6 in the front wheel)."""

    gear_ratio: float = num(unit="1", gt=0, le=100, description="Motor turns per wheel turn")
    motor_poles: int = num(unit="1", ge=2, le=64, description="Motor poles (erpm = rpm * poles / 2)")
    max_wheel_speed_rad_s: float = num(unit="rad/s", gt=0, le=500)
    max_current_a: float = num(unit="A", gt=0, le=200, description="Motor current limit")
    max_brake_current_a: float = num(unit="A", gt=0, le=200, description="Brake current limit")
    # --- the VESC's own limits (VESC Tool motor settings; `scooterdeck config import-vesc`).
    # None: not known. The battery and temperature limits drive the supervisor's drive
    # health monitors (docs/runtime.md); the rest documents what the VESC enforces itself.
    max_input_current_a: float | None = num(
        None, unit="A", gt=0, le=500, description="Battery current limit while driving (VESC l_in_current_max)"
    )
    max_regen_input_current_a: float | None = num(
        None, unit="A", gt=0, le=500,
        description="Battery current limit while braking, as a magnitude (VESC l_in_current_min)",
    )
    max_erpm: float | None = num(
        None, unit="erpm", gt=0, le=1_000_000, description="Electrical rpm limit forward (VESC l_max_erpm)"
    )
    max_reverse_erpm: float | None = num(
        None, unit="erpm", gt=0, le=1_000_000,
        description="Electrical rpm limit in reverse, as a magnitude (VESC l_min_erpm)",
    )
    wheel_diameter_m: float | None = num(
        None, unit="m", gt=0, le=3, description="Wheel diameter the VESC computes speed with (si_wheel_diameter)"
    )
    battery_cut_start_v: float | None = num(
        None, unit="V", gt=0, le=150,
        description="Input voltage below which the VESC starts limiting current; below it the supervisor warns",
    )
    battery_cut_end_v: float | None = num(
        None, unit="V", gt=0, le=150,
        description="Input voltage at which the VESC allows no current; below it the supervisor stops the run",
    )
    fet_temp_start_c: float | None = num(
        None, unit="degC", ge=-40, le=150, description="FET temperature where current limiting starts; warns"
    )
    fet_temp_end_c: float | None = num(
        None, unit="degC", ge=-40, le=150, description="FET temperature where the VESC allows no current; stops"
    )
    motor_temp_start_c: float | None = num(
        None, unit="degC", ge=-40, le=200, description="Motor temperature where current limiting starts; warns"
    )
    motor_temp_end_c: float | None = num(
        None, unit="degC", ge=-40, le=200, description="Motor temperature where the VESC allows no current; stops"
    )

    @model_validator(mode="after")
    def _ordered_vesc_limits(self) -> DriveMotorConfig:
        pairs = (
            ("battery_cut_end_v", "battery_cut_start_v"),
            ("fet_temp_start_c", "fet_temp_end_c"),
            ("motor_temp_start_c", "motor_temp_end_c"),
        )
        for low, high in pairs:
            a, b = getattr(self, low), getattr(self, high)
            if a is not None and b is not None and not a < b:
                raise ValueError(f"{low} ({a:g}) must be below {high} ({b:g})")
        return self


class SteeringMotorConfig(Frozen):
    """Steering motor in speed mode behind an ESCON, with its encoder (S1: SD3039, ESCON 50/5)."""

    gearbox_ratio: float = num(unit="1", gt=0, le=1000)
    encoder_counts_per_rev: int = num(unit="counts/rev", ge=1, le=100000)
    pulley_ratio: float = num(unit="1", gt=0, le=20, description="Motor pulley turns per steer turn")
    max_steer_angle_deg: float = num(unit="deg", gt=0, le=60)
    max_steer_rate_rad_s: float = num(unit="rad/s", gt=0, le=20)
    time_constant_s: float = num(
        0.02, unit="s", gt=0, le=1, description="Speed-loop lag of the motor and its controller"
    )

    @property
    def rad_per_count(self) -> float:
        """Steering angle per encoder count at the steering axis."""
        return 2 * math.pi / (self.encoder_counts_per_rev * self.gearbox_ratio * self.pulley_ratio)


class WheelMotorsConfig(Frozen):
    """The segway's two wheel motors (S0), here behind two VESCs."""

    torque_constant_nm_a: float = num(unit="N m/A", gt=0, le=10)
    max_current_a: float = num(unit="A", gt=0, le=200)
    gear_ratio: float = num(1.0, unit="1", gt=0, le=100)
    motor_poles: int = num(unit="1", ge=2, le=64)
    hall_counts_per_rev: int = num(unit="counts/rev", ge=1, le=10000)


class MotorsConfig(Frozen):
    drive: DriveMotorConfig | None = None
    steering: SteeringMotorConfig | None = None
    wheels: WheelMotorsConfig | None = None


# --------------------------------------------------------------------------- control

ControllerName = Literal["pd", "cascade", "path", "pole-placement", "backstepping"]
LEAN_STEER_CONTROLLERS: tuple[str, ...] = ("pd", "cascade", "path")
SEGWAY_CONTROLLERS: tuple[str, ...] = ("pole-placement", "backstepping")


class BalancePD(Frozen):
    """Balancing PD: steer_rate = Kp (phi_ref - phi) - Kd phi_dot (S1 sec. 2.4, fig. 8)."""

    kp: float = num(unit="1/s", ge=0, le=100, live=True, description="rad/s of steer rate per rad of roll error")
    kd: float = num(unit="1", ge=0, le=100, live=True, description="rad/s of steer rate per rad/s of roll rate")


class RollTracking(Frozen):
    """Cascade roll tracking (S1 sec. 4.1: outer P 1.3, inner P 3).

    Outer: roll-rate reference = outer_kp (phi_ref - phi); inner: steer rate =
    inner_kp (roll-rate reference - phi_dot) - inner_kd phi_dot (see docs/control.md).
    """

    outer_kp: float = num(unit="1/s", ge=0, le=100, live=True, description="rad/s of roll rate per rad of roll error")
    inner_kp: float = num(unit="1", ge=0, le=100, live=True, description="rad/s of steer rate per rad/s of roll rate")
    inner_kd: float = num(unit="1", ge=0, le=100, live=True, description="extra roll-rate damping")
    max_roll_ref_deg: float = num(15.0, unit="deg", gt=0, le=45, live=True)


class SpeedPI(Frozen):
    """PI speed controller of the drive motor: current = kp e + ki integral(e)."""

    kp: float = num(unit="A s/m", ge=0, le=1000, live=True)
    ki: float = num(unit="A/m", ge=0, le=1000, live=True)
    integral_limit_a: float = num(unit="A", ge=0, le=200, live=True)


class PathLQR(Frozen):
    """Path-tracking LQR weights on lateral and heading error (Autobike form)."""

    q_lateral: float = num(unit="1/m^2", gt=0, le=1e6, live=True)
    q_heading: float = num(unit="1/rad^2", gt=0, le=1e6, live=True)
    r: float = num(unit="1/rad^2", gt=0, le=1e6, live=True, description="weight on the roll reference")


class PolePlacement(Frozen):
    """Closed-loop poles of the segway's linear model, as [re, im] pairs (S0: -0.7±1i, -8.2±3i)."""

    poles: tuple[tuple[StrictFloat, StrictFloat], ...] = Field(
        min_length=4, max_length=4, json_schema_extra={"unit": "1/s", "live_tunable": True}
    )

    @field_validator("poles")
    @classmethod
    def _stable_conjugate(cls, poles: tuple[tuple[float, float], ...]) -> tuple[tuple[float, float], ...]:
        for re, _ in poles:
            if re >= 0:
                raise ValueError("every pole needs a negative real part")
        multiset = sorted((re, im) for re, im in poles)
        conj = sorted((re, -im) for re, im in poles)
        if multiset != conj:
            raise ValueError("complex poles must come in conjugate pairs")
        return poles


class Backstepping(Frozen):
    """Backstepping pitch tracking (S0 eq. (5)-(16))."""

    k1: float = num(unit="1/s", gt=0, le=1000, live=True)
    k2: float = num(unit="1/s", gt=0, le=1000, live=True)
    c1: float = num(unit="1/s", ge=0, le=1000, live=True)
    position_kp: float = num(
        0.0, unit="rad/m", ge=0, le=10, live=True, description="Pitch reference per metre of position error"
    )
    velocity_kp: float = num(
        0.0, unit="rad s/m", ge=0, le=10, live=True, description="Pitch reference per m/s of speed error"
    )


class ControlConfig(Frozen):
    active: ControllerName = Field(description="Controller that runs the vehicle")
    balance: BalancePD | None = None
    roll_tracking: RollTracking | None = None
    speed_pi: SpeedPI | None = None
    path_lqr: PathLQR | None = None
    pole_placement: PolePlacement | None = None
    backstepping: Backstepping | None = None


# --------------------------------------------------------------------------- tasks


class TasksConfig(Frozen):
    """Task periods (Main.VI's loops)."""

    imu_period_s: float = num(0.01, unit="s", ge=0.0005, le=1.0)
    gnss_period_s: float = num(0.1, unit="s", ge=0.01, le=10.0)
    control_period_s: float = num(0.01, unit="s", ge=0.0005, le=1.0)
    telemetry_period_s: float = num(0.05, unit="s", ge=0.005, le=10.0)
    recorder_flush_period_s: float = num(1.0, unit="s", ge=0.05, le=1.0)

    @model_validator(mode="after")
    def _sensor_not_slower_than_needed(self) -> TasksConfig:
        if self.imu_period_s > self.control_period_s:
            raise ValueError("imu_period_s must not exceed control_period_s")
        return self


# --------------------------------------------------------------------------- trajectory


class LineTrajectory(Frozen):
    kind: Literal["line"]
    heading_deg: float = num(0.0, unit="deg", ge=-360, le=360)
    length_m: float = num(100.0, unit="m", gt=0, le=10000)


class CircleTrajectory(Frozen):
    kind: Literal["circle"]
    radius_m: float = num(unit="m", gt=0.5, le=10000)


class AscendingSineTrajectory(Frozen):
    kind: Literal["ascending_sine"]
    amplitude_m: float = num(unit="m", gt=0, le=1000)
    wavelength_m: float = num(unit="m", gt=0.5, le=10000)
    length_m: float = num(100.0, unit="m", gt=0, le=10000)


class TableTrajectory(Frozen):
    """A path given point by point: held here (``points``) or in a trajectorymat CSV (``file``).

    ``file`` names a LabVIEW trajectorymat CSV (X m, Y m, Psi rad, Vref m/s per row, as
    Autobike's ``Startup_labview_v2.m`` writes it; read by ``core.autobike.trajectory_file``),
    absolute or relative to the working directory. Exactly one of the two is given.
    """

    kind: Literal["table"]
    points: tuple[tuple[StrictFloat, StrictFloat], ...] | None = Field(
        None,
        min_length=2,
        max_length=100000,
        description="X, Y points in metres (local east, north)",
        json_schema_extra={"unit": "m"},
    )
    file: str | None = Field(
        None, min_length=1, max_length=4096, description="A trajectorymat CSV (X, Y, Psi, Vref per row)"
    )

    @model_validator(mode="after")
    def _one_source(self) -> TableTrajectory:
        if (self.points is None) == (self.file is None):
            raise ValueError("give exactly one of points or file")
        return self

    @field_validator("points")
    @classmethod
    def _distinct_points(
        cls, points: tuple[tuple[float, float], ...] | None
    ) -> tuple[tuple[float, float], ...] | None:
        if points is None:
            return None
        # A closed path may end where it began; any other repeat is a typing error and would
        # give a zero-length segment with no heading.
        body = points[:-1] if len(points) > 2 and points[0] == points[-1] else points
        seen: dict[tuple[float, float], int] = {}
        for i, p in enumerate(body):
            if p in seen:
                raise ValueError(f"point {i} repeats point {seen[p]}: {list(p)}")
            seen[p] = i
        return points


TrajectoryShape = Annotated[
    LineTrajectory | CircleTrajectory | AscendingSineTrajectory | TableTrajectory,
    Field(discriminator="kind"),
]


class TrajectoryConfig(Frozen):
    shape: TrajectoryShape
    reference_speed_m_s: float = num(unit="m/s", ge=0, le=15, live=True)


# --------------------------------------------------------------------------- calibration

CalibrationMethod = Literal["none", "gyro-calibration", "manual", "encoder-reset", "default"]


class Provenance(Frozen):
    obtained_at: str | None = Field(None, description="ISO 8601 time the value was obtained")
    method: CalibrationMethod = "none"


class GyroCalibration(Provenance):
    bias_x_rad_s: float = num(0.0, unit="rad/s", ge=-1, le=1)
    bias_y_rad_s: float = num(0.0, unit="rad/s", ge=-1, le=1)
    bias_z_rad_s: float = num(0.0, unit="rad/s", ge=-1, le=1)
    noise_x_rad_s: float | None = num(None, unit="rad/s", ge=0, le=1)
    noise_y_rad_s: float | None = num(None, unit="rad/s", ge=0, le=1)
    noise_z_rad_s: float | None = num(None, unit="rad/s", ge=0, le=1)


class AccelCalibration(Provenance):
    offset_x_m_s2: float = num(0.0, unit="m/s^2", ge=-5, le=5)
    offset_y_m_s2: float = num(0.0, unit="m/s^2", ge=-5, le=5)
    offset_z_m_s2: float = num(0.0, unit="m/s^2", ge=-5, le=5)


class EncoderCalibration(Provenance):
    zero_counts: int = num(0, unit="counts", ge=-10_000_000, le=10_000_000)


# --------------------------------------------------------------------------- sensor mapping
# (logs) How this vehicle's sensors read, so that nothing is hard-coded per vehicle. The real
# drivers, the simulated drivers, the Autobike log importer and the replay all apply these.
# The encoder zero and the accelerometer bias live in ``calibration`` (they are measured).

ImuAxis = Literal["+x", "-x", "+y", "-y", "+z", "-z"]


class SensorMapping(Frozen):
    """Signs and scales between what the sensors report and the body frame (x fwd, y left, z up)."""

    steering_encoder_sign: Literal[1, -1] = Field(
        1, description="+1: encoder counts grow steering LEFT (our convention); -1: they grow right"
    )
    imu_axes: tuple[ImuAxis, ImuAxis, ImuAxis] = Field(
        ("+x", "+y", "+z"), description="Sensor axis (with sign) read as body x, y and z"
    )
    wheel_speed_scale: float = num(
        1.0,
        unit="1",
        gt=0.05,
        le=20,
        description="Wheel speed (rad/s at r_wheel_m) per rad/s the drive reports (VESC, 'Speed VESC')",
    )

    @field_validator("imu_axes")
    @classmethod
    def _permutation(cls, axes: tuple[str, str, str]) -> tuple[str, str, str]:
        if sorted(a[1] for a in axes) != ["x", "y", "z"]:
            raise ValueError(f"imu_axes {list(axes)} must use each of x, y, z once")
        return axes

    def imu_axis_map(self) -> tuple[tuple[int, float], tuple[int, float], tuple[int, float]]:
        """For body x, y, z: (sensor axis index, sign), as the IMU drivers take it."""
        out = [("xyz".index(a[1]), 1.0 if a[0] == "+" else -1.0) for a in self.imu_axes]
        return out[0], out[1], out[2]


class CalibrationConfig(Frozen):
    gyro: GyroCalibration = GyroCalibration()
    accel: AccelCalibration = AccelCalibration()
    steering_encoder: EncoderCalibration = EncoderCalibration()

    @property
    def gyro_present(self) -> bool:
        return self.gyro.obtained_at is not None and self.gyro.method != "none"


# --------------------------------------------------------------------------- safety


class StalenessConfig(Frozen):
    """How old each sensor's newest reading may be before the supervisor stops."""

    imu_s: float = num(0.05, unit="s", gt=0, le=5)
    gnss_s: float = num(1.0, unit="s", gt=0, le=30)
    steering_s: float = num(0.05, unit="s", gt=0, le=5)
    drive_s: float = num(0.2, unit="s", gt=0, le=5)
    wheels_s: float = num(0.05, unit="s", gt=0, le=5)


class SafetyConfig(Frozen):
    max_roll_deg: float = num(30.0, unit="deg", gt=0, le=60, description="Roll beyond this stops")
    max_pitch_deg: float = num(25.0, unit="deg", gt=0, le=60, description="S0: no balance beyond 25 deg")
    steer_stop_limit_deg: float = num(
        40.0, unit="deg", gt=0, le=60, description="Steering angle at which the loop stops (S1 fig. 68)"
    )
    start_max_roll_deg: float = num(20.0, unit="deg", gt=0, le=45)
    start_max_steer_deg: float = num(20.0, unit="deg", gt=0, le=45)
    start_max_pitch_deg: float = num(10.0, unit="deg", gt=0, le=45)
    heartbeat_timeout_s: float = num(0.5, unit="s", ge=0.05, le=5.0)
    staleness: StalenessConfig = StalenessConfig()
    max_loop_overruns: int = num(10, unit="cycles", ge=1, le=1000, description="Consecutive overruns that stop")
    max_missed_deadlines: int = num(
        10, unit="cycles", ge=1, le=1000,
        description="Control deadlines the loop may miss in a row (one late wake-up) while moving; more e-stop",
    )
    max_speed_m_s: float = num(6.0, unit="m/s", gt=0, le=15)
    # Lower bounds: an e-stop gentler than 0.5 m/s^2 (12 s from 6 m/s) or a controlled stop
    # gentler than 0.2 m/s^2 is no stop; every stop also has a deadline (docs/runtime.md).
    estop_decel_m_s2: float = num(
        1.5, unit="m/s^2", ge=0.5, le=10, description="Braking rate of the category 1 stop"
    )
    stop_decel_m_s2: float = num(0.8, unit="m/s^2", ge=0.2, le=10, description="Braking rate of a controlled stop")
    estop_requires_token: bool = Field(False, strict=True)
    # perf: stop with catch (lean-steer). A controlled stop brakes to this speed, holds it
    # and waits for the operator to catch the vehicle (docs/runtime.md "Stopping the
    # e-scooter"). Default just above the e-scooter's minimum stable speed: v_min =
    # sqrt(b g / k2) = 1.7 m/s (S1 eq. (12)), 1.7-1.8 m/s in the thesis' tests.
    catch_speed_m_s: float = num(
        2.0, unit="m/s", gt=0, le=5,
        description="Lean-steer: a controlled stop brakes to this speed (just above the minimum stable "
        "speed), holds it and waits for the operator to catch the vehicle",
    )
    catch_wait_s: float = num(
        60.0, unit="s", ge=5, le=600,
        description="Lean-steer: how long a stop holds the catch speed waiting for the operator's catch "
        "before it e-stops (the stop must end even if nobody confirms)",
    )
    start_requires_recording: bool = Field(
        False, strict=True,
        description="Refuse to start a run that would not be recorded (off: start, with a warning)",
    )

    @model_validator(mode="after")
    def _estop_not_gentler(self) -> SafetyConfig:
        if self.estop_decel_m_s2 < self.stop_decel_m_s2:
            raise ValueError(
                f"estop_decel_m_s2 ({self.estop_decel_m_s2:g}) must not be below stop_decel_m_s2 "
                f"({self.stop_decel_m_s2:g}): an e-stop brakes at least as hard as a controlled stop"
            )
        return self


# --------------------------------------------------------------------------- drivers


class SimDriver(Frozen):
    kind: Literal["sim"]


class VescDriver(Frozen):
    kind: Literal["vesc"]
    port: str = Field(min_length=1, description="Serial device, e.g. /dev/ttyACM0")
    baudrate: int = num(115200, unit="baud", ge=1200, le=4_000_000)
    can_id: int | None = num(None, unit="1", ge=0, le=254, description="Forward over CAN to this id")
    timeout_s: float = num(0.05, unit="s", gt=0, le=2)


class VescPairDriver(Frozen):
    """Two VESCs for the segway's wheels: the left on the port, the right on the port or over CAN."""

    kind: Literal["vesc-pair"]
    port: str = Field(min_length=1)
    baudrate: int = num(115200, unit="baud", ge=1200, le=4_000_000)
    right_port: str | None = None
    right_can_id: int | None = num(None, unit="1", ge=0, le=254)
    timeout_s: float = num(0.05, unit="s", gt=0, le=2)

    @model_validator(mode="after")
    def _one_right(self) -> VescPairDriver:
        if (self.right_port is None) == (self.right_can_id is None):
            raise ValueError("give exactly one of right_port or right_can_id")
        return self


class ZedF9pDriver(Frozen):
    kind: Literal["zed-f9p"]
    port: str = Field(min_length=1)
    baudrate: int = num(38400, unit="baud", ge=1200, le=4_000_000)
    rate_hz: float = num(10.0, unit="Hz", gt=0, le=25)


class Lsm9ds1Driver(Frozen):
    kind: Literal["lsm9ds1"]
    bus: Literal["spi", "i2c"]
    device: str = Field(min_length=1, description="/dev/spidev1.0 or /dev/i2c-1")
    i2c_address: int = num(0x6B, unit="1", ge=0x03, le=0x77)
    spi_speed_hz: int = num(1_000_000, unit="Hz", ge=10_000, le=10_000_000)
    gyro_odr_hz: float = Field(
        952.0, strict=True, description="Gyro output data rate (CTRL_REG1_G ODR_G)", json_schema_extra={"unit": "Hz"}
    )
    gyro_full_scale_dps: Literal[245, 500, 2000] = 500
    accel_odr_hz: Literal[10, 50, 119, 238, 476, 952] = 952
    accel_full_scale_g: Literal[2, 4, 8, 16] = 4


    @field_validator("gyro_odr_hz")
    @classmethod
    def _gyro_odr(cls, v: float) -> float:
        if v not in GYRO_ODRS_HZ:
            raise ValueError(f"the gyro rate must be one of {', '.join(str(r) for r in GYRO_ODRS_HZ)} Hz")
        return v


GYRO_ODRS_HZ = (14.9, 59.5, 119.0, 238.0, 476.0, 952.0)


class EsconDriver(Frozen):
    """ESCON in speed mode: PWM set-point and enable line, encoder through the Linux counter."""

    kind: Literal["escon"]
    pwm_chip: str = Field("/sys/class/pwm/pwmchip0", min_length=1)
    pwm_channel: int = num(0, unit="1", ge=0, le=64)
    pwm_period_ns: int = num(1_000_000, unit="ns", ge=1000, le=100_000_000)
    pwm_min_duty: float = num(0.1, unit="1", ge=0, le=1, description="Duty for full speed one way")
    pwm_max_duty: float = num(0.9, unit="1", ge=0, le=1, description="Duty for full speed the other way")
    max_motor_speed_rpm: float = num(
        4000.0, unit="rpm", gt=0, le=100000, description="Speed mapped to the duty range ends"
    )
    enable_gpio_chip: str = Field("/dev/gpiochip0", min_length=1)
    enable_gpio_line: int = num(0, unit="1", ge=0, le=1024)
    gpio_sysfs_root: str = Field("/sys/class/gpio", min_length=1)
    counter_path: str = Field("/sys/bus/counter/devices/counter0/count0", min_length=1)

    @model_validator(mode="after")
    def _duty_order(self) -> EsconDriver:
        if self.pwm_min_duty >= self.pwm_max_duty:
            raise ValueError("pwm_min_duty must be below pwm_max_duty")
        return self


class GpioEstopDriver(Frozen):
    kind: Literal["gpio"]
    gpio_sysfs_root: str = Field("/sys/class/gpio", min_length=1)
    line: int = num(unit="1", ge=0, le=1024)
    active_low: bool = Field(True, strict=True)
    debounce_s: float = num(0.01, unit="s", ge=0, le=1)


ImuDriver = Annotated[SimDriver | Lsm9ds1Driver, Field(discriminator="kind")]
GnssDriver = Annotated[SimDriver | ZedF9pDriver, Field(discriminator="kind")]
SteeringDriver = Annotated[SimDriver | EsconDriver, Field(discriminator="kind")]
DriveDriver = Annotated[SimDriver | VescDriver, Field(discriminator="kind")]
WheelsDriver = Annotated[SimDriver | VescPairDriver, Field(discriminator="kind")]
EstopDriver = Annotated[SimDriver | GpioEstopDriver, Field(discriminator="kind")]


class DriversConfig(Frozen):
    imu: ImuDriver
    gnss: GnssDriver | None = None
    steering: SteeringDriver | None = None
    drive: DriveDriver | None = None
    wheels: WheelsDriver | None = None
    estop: EstopDriver | None = None


class SimulationConfig(Frozen):
    """The simulator behind the ``sim`` drivers."""

    physics_rate_hz: float = num(1000.0, unit="Hz", ge=100, le=20000)
    seed: int = num(0, unit="1", ge=0, le=2**32 - 1)
    origin_lat_deg: float = num(57.6896, unit="deg", ge=-90, le=90, description="Simulated GNSS origin")
    origin_lon_deg: float = num(11.9745, unit="deg", ge=-180, le=180)
    noise_scale: float = num(1.0, unit="1", ge=0, le=10, description="Multiplies every sensor noise")


# --------------------------------------------------------------------------- document


class ScooterdeckConfig(Frozen):
    """One vehicle's whole configuration document."""

    format_version: Literal[1] = 1
    name: Name = Field(min_length=1, max_length=120)
    vehicle: VehicleConfig
    motors: MotorsConfig
    control: ControlConfig
    tasks: TasksConfig = TasksConfig()
    trajectory: TrajectoryConfig
    calibration: CalibrationConfig = CalibrationConfig()
    safety: SafetyConfig = SafetyConfig()
    drivers: DriversConfig
    simulation: SimulationConfig = SimulationConfig()
    sensors: SensorMapping = SensorMapping()  # (logs) sensor signs and scales

    @property
    def is_lean_steer(self) -> bool:
        return self.vehicle.kind in LEAN_STEER_KINDS

    @model_validator(mode="after")
    def _consistent(self) -> ScooterdeckConfig:
        kind = self.vehicle.kind
        errors: list[str] = []
        if kind in LEAN_STEER_KINDS:
            if self.motors.drive is None or self.motors.steering is None:
                errors.append("motors: a lean-steer vehicle needs motors.drive and motors.steering")
            if self.control.active not in LEAN_STEER_CONTROLLERS:
                errors.append(
                    f"control.active: {self.control.active!r} is not a lean-steer controller "
                    f"(choices: {', '.join(LEAN_STEER_CONTROLLERS)})"
                )
            if self.control.balance is None:
                errors.append("control.balance: required for a lean-steer vehicle")
            if self.control.active == "cascade" and self.control.roll_tracking is None:
                errors.append("control.roll_tracking: required by the cascade controller")
            if self.control.active == "path" and (
                self.control.path_lqr is None or self.control.roll_tracking is None
            ):
                errors.append("control.path_lqr and control.roll_tracking: required by the path controller")
            for role in ("gnss", "steering", "drive"):
                if getattr(self.drivers, role) is None:
                    errors.append(f"drivers.{role}: required for a lean-steer vehicle")
            if self.drivers.wheels is not None:
                errors.append("drivers.wheels: only the segway has wheel motors")
        elif kind == "segway":
            if self.motors.wheels is None:
                errors.append("motors.wheels: the segway needs its wheel motors")
            if self.control.active not in SEGWAY_CONTROLLERS:
                errors.append(
                    f"control.active: {self.control.active!r} is not a segway controller "
                    f"(choices: {', '.join(SEGWAY_CONTROLLERS)})"
                )
            if self.control.active == "pole-placement" and self.control.pole_placement is None:
                errors.append("control.pole_placement: required by the pole-placement controller")
            if self.control.active == "backstepping" and self.control.backstepping is None:
                errors.append("control.backstepping: required by the backstepping controller")
            if self.drivers.wheels is None:
                errors.append("drivers.wheels: required for the segway")
            for role in ("steering", "drive"):
                if getattr(self.drivers, role) is not None:
                    errors.append(f"drivers.{role}: the segway has no {role} motor")
        errors.extend(timing_problems(self))
        if errors:
            raise ValueError("; ".join(errors))
        return self


def fall_time_s(config: ScooterdeckConfig) -> float | None:
    """The vehicle's falling time constant sqrt(h / g) (inverted pendulum), None for the benchmark."""
    v = config.vehicle
    if isinstance(v, LeanSteerVehicle):
        return math.sqrt(v.h_m / 9.81)
    if isinstance(v, SegwayVehicle):
        return math.sqrt(v.L / v.g)
    return None


# A control period longer than this fraction of the fall time cannot balance the vehicle
# (it falls between two corrections); a sensor reading older than the fall time is blind.
MAX_PERIOD_PER_FALL_TIME = 0.2
MIN_STALENESS_PERIODS = 2.0


def timing_problems(config: ScooterdeckConfig) -> list[str]:
    """Periods against each other, against the staleness limits and against the fall time."""
    tasks, st = config.tasks, config.safety.staleness
    problems: list[str] = []
    pairs = [("imu", tasks.imu_period_s, "tasks.imu_period_s")]
    for role in ("steering", "drive", "wheels"):
        pairs.append((role, tasks.control_period_s, "tasks.control_period_s"))
    pairs.append(("gnss", tasks.gnss_period_s, "tasks.gnss_period_s"))
    for role, period, name in pairs:
        if getattr(config.drivers, role) is None:
            continue
        limit: float = getattr(st, f"{role}_s")
        if limit < MIN_STALENESS_PERIODS * period:
            problems.append(
                f"safety.staleness.{role}_s: {limit:g} s is less than {MIN_STALENESS_PERIODS:g} x {name} "
                f"({period:g} s): every reading would look stale"
            )
    tau = fall_time_s(config)
    if tau is not None:
        max_period = MAX_PERIOD_PER_FALL_TIME * tau
        if tasks.control_period_s > max_period:
            problems.append(
                f"tasks.control_period_s: {tasks.control_period_s:g} s is too slow to balance this vehicle "
                f"(at most {max_period:.3g} s, {MAX_PERIOD_PER_FALL_TIME:g} x its fall time {tau:.3g} s)"
            )
        for role in ("imu", "steering", "wheels"):
            if getattr(config.drivers, role) is None:
                continue
            limit = getattr(st, f"{role}_s")
            if limit > tau:
                problems.append(
                    f"safety.staleness.{role}_s: {limit:g} s is longer than the vehicle's fall time "
                    f"{tau:.3g} s: it would fall before the stale reading stops it"
                )
    return problems


def console_problems(config: ScooterdeckConfig) -> list[str]:
    """Why a valid config cannot run on a console (empty: it can). Analysis may still use it."""
    if config.vehicle.kind == "benchmark-bicycle":
        return [
            "vehicle.kind: the benchmark bicycle is for analysis only (eigenvalues, weave and capsize); "
            "it has no controller or drivers to run on a console"
        ]
    return []


# --------------------------------------------------------------------------- loading


class ConfigError(Exception):
    """A configuration that cannot be used, with one readable line per problem."""

    def __init__(self, source: str, problems: list[ConfigProblem]) -> None:
        self.source = source
        self.problems = problems
        super().__init__(f"{source}: " + "; ".join(p.text() for p in problems))


class ConfigProblem(BaseModel):
    """One validation error: where, what was given, and what is allowed."""

    model_config = ConfigDict(frozen=True)

    path: str
    loc: tuple[str | int, ...] = ()  # the same place as a list of keys and indices
    message: str
    value: Any = None
    unit: str | None = None
    allowed: str | None = None

    def text(self) -> str:
        parts = [f"{self.path or '<document>'}: {self.message}"]
        if self.value is not None:
            parts.append(f"got {self.value!r}")
        if self.unit:
            parts.append(f"unit {self.unit}")
        if self.allowed:
            parts.append(f"allowed {self.allowed}")
        return ", ".join(parts)


def _field_info(loc: Iterable[str | int]) -> tuple[FieldInfo | None, str, tuple[str | int, ...]]:
    """Find the field a pydantic error location points at, and its path without union tags.

    pydantic puts the discriminator tag of a tagged union into the location
    (``vehicle.escooter.h_m``); the document itself has no such level, so the returned
    path drops it (``vehicle.h_m``), as a user editing the YAML would write it.
    """
    candidates: list[type[BaseModel]] = [ScooterdeckConfig]
    info: FieldInfo | None = None
    path = ""
    clean: list[str | int] = []
    for part in loc:
        clean.append(part)
        if isinstance(part, int):
            path += f"[{part}]"
            continue
        found: FieldInfo | None = None
        next_models: list[type[BaseModel]] = []
        for model in candidates:
            if part in model.model_fields:
                found = model.model_fields[part]
                next_models.extend(_models_in(found.annotation))
                break
        if found is None:
            tagged = [m for m in candidates if part in _tags_of(m)]
            if tagged:
                candidates = tagged
                clean.pop()
                continue
            info = None
            candidates = []
        else:
            info = found
            candidates = next_models
        path = f"{path}.{part}" if path else str(part)
    return info, path, tuple(clean)


def field_bounds(loc: Iterable[str | int]) -> tuple[float | None, float | None] | None:
    """The (lower, upper) bounds of the numeric field at a document location, None if not numeric."""
    info, _, _ = _field_info(loc)
    if info is None or info.annotation not in (float, int, float | None, int | None):
        return None
    lo = hi = None
    for m in info.metadata:
        for name in ("ge", "gt"):
            if getattr(m, name, None) is not None:
                lo = float(getattr(m, name))
        for name in ("le", "lt"):
            if getattr(m, name, None) is not None:
                hi = float(getattr(m, name))
    return lo, hi


def _tags_of(model: type[BaseModel]) -> tuple[str, ...]:
    field = model.model_fields.get("kind")
    if field is None:
        return ()
    args = getattr(field.annotation, "__args__", ())
    return tuple(a for a in args if isinstance(a, str))


def _models_in(annotation: Any) -> list[type[BaseModel]]:
    out: list[type[BaseModel]] = []
    stack = [annotation]
    while stack:
        a = stack.pop()
        if isinstance(a, type) and issubclass(a, BaseModel):
            out.append(a)
            continue
        stack.extend(getattr(a, "__args__", ()) or ())
        origin_meta = getattr(a, "__origin__", None)
        if origin_meta is not None and hasattr(a, "__metadata__"):
            stack.append(origin_meta)
    return out


def _allowed(info: FieldInfo | None, ctx: dict[str, Any] | None) -> str | None:
    bounds: list[str] = []
    if info is not None:
        for m in info.metadata:
            for name, sym in (("ge", ">="), ("gt", ">"), ("le", "<="), ("lt", "<")):
                v = getattr(m, name, None)
                if v is not None:
                    bounds.append(f"{sym} {v}")
    if bounds:
        return " and ".join(bounds)
    if ctx and "expected" in ctx:
        return str(ctx["expected"])
    if ctx and "discriminator" in ctx and "expected_tags" in ctx:
        return str(ctx["expected_tags"])
    if info is not None:
        args = getattr(info.annotation, "__args__", None)
        if args and all(isinstance(a, (str, int, float)) for a in args):
            return ", ".join(repr(a) for a in args)
    return None


def problems_from(exc: ValidationError) -> list[ConfigProblem]:
    """Turn pydantic's errors into problems that name the field, value, unit and range."""
    out: list[ConfigProblem] = []
    for err in exc.errors(include_url=False):
        info, path, loc = _field_info(tuple(err["loc"]))
        extra = info.json_schema_extra if info is not None else None
        unit = extra.get("unit") if isinstance(extra, dict) else None
        value = err.get("input")
        if isinstance(value, dict | list) and err["type"] != "extra_forbidden":
            value = None
        out.append(
            ConfigProblem(
                path=path,
                loc=loc,
                message=err["msg"],
                value=value,
                unit=str(unit) if unit else None,
                allowed=_allowed(info, err.get("ctx")),
            )
        )
    return out


def parse_config(data: Any, source: str = "<config>") -> ScooterdeckConfig:
    """Validate a plain document (from YAML or JSON); raises ConfigError naming every bad field."""
    if not isinstance(data, dict):
        raise ConfigError(source, [ConfigProblem(path="", message="the document must be a mapping")])
    try:
        return ScooterdeckConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(source, problems_from(exc)) from None


class _UniqueKeyLoader(yaml.SafeLoader):
    """A YAML loader that refuses duplicate keys instead of silently keeping the last one."""


def _construct_mapping(loader: _UniqueKeyLoader, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
    seen: set[Any] = set()
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=deep)  # type: ignore[no-untyped-call]
        if key in seen:
            raise yaml.constructor.ConstructorError(
                None, None, f"duplicate key {key!r}", key_node.start_mark
            )
        seen.add(key)
    return loader.construct_mapping(node, deep=deep)


_UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)


def load_yaml_text(text: str, source: str = "<config>") -> Any:
    try:
        return yaml.load(text, Loader=_UniqueKeyLoader)  # a SafeLoader subclass
    except yaml.YAMLError as exc:
        raise ConfigError(source, [ConfigProblem(path="", message=f"not valid YAML: {exc}")]) from None


def load_config(path: str | Path) -> ScooterdeckConfig:
    """Load and validate one YAML config file."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(str(p), [ConfigProblem(path="", message=f"cannot read: {exc.strerror}")]) from None
    return parse_config(load_yaml_text(text, str(p)), str(p))


def config_to_data(config: ScooterdeckConfig) -> dict[str, Any]:
    """The plain JSON-compatible document of a config (tuples as lists)."""
    return config.model_dump(mode="json", exclude_none=False)


def dump_yaml(config: ScooterdeckConfig) -> str:
    return yaml.safe_dump(config_to_data(config), sort_keys=False, allow_unicode=True)


def config_schema() -> dict[str, Any]:
    """The JSON schema of the whole document (units, ranges and live-tunable flags included)."""
    return ScooterdeckConfig.model_json_schema()


def flatten(data: Any, prefix: str = "") -> dict[str, Any]:
    """Flatten a document to dotted paths; lists of scalars stay whole, lists of mappings index."""
    out: dict[str, Any] = {}
    if isinstance(data, dict):
        for k, v in data.items():
            out.update(flatten(v, f"{prefix}.{k}" if prefix else str(k)))
    elif isinstance(data, list) and any(isinstance(v, dict) for v in data):
        for i, v in enumerate(data):
            out.update(flatten(v, f"{prefix}[{i}]"))
    else:
        out[prefix] = data
    return out


class FieldChange(BaseModel):
    model_config = ConfigDict(frozen=True)

    path: str
    a: Any
    b: Any


_MISSING = "<absent>"


def diff_documents(a: Any, b: Any) -> list[FieldChange]:
    """Field-by-field difference of two config documents (plain data)."""
    fa, fb = flatten(a), flatten(b)
    changes = []
    for key in sorted(set(fa) | set(fb)):
        va, vb = fa.get(key, _MISSING), fb.get(key, _MISSING)
        if va != vb:
            changes.append(FieldChange(path=key, a=va, b=vb))
    return changes


def live_tunable_paths() -> set[str]:
    """Dotted paths (without union tags) of every field marked live-tunable."""
    paths: set[str] = set()

    def walk(model: type[BaseModel], prefix: str) -> None:
        for name, info in model.model_fields.items():
            path = f"{prefix}.{name}" if prefix else name
            extra = info.json_schema_extra
            if isinstance(extra, dict) and extra.get("live_tunable"):
                paths.add(path)
            for sub in _models_in(info.annotation):
                walk(sub, path)

    walk(ScooterdeckConfig, "")
    return paths


def non_live_changes(a: ScooterdeckConfig, b: ScooterdeckConfig) -> list[str]:
    """Paths that differ between a and b and may not change while running."""
    tunable = live_tunable_paths()
    out = []
    for change in diff_documents(config_to_data(a), config_to_data(b)):
        path = change.path
        if not any(path == t or path.startswith(t + ".") or path.startswith(t + "[") for t in tunable):
            out.append(path)
    return out

"""Simulated drivers: each emits what its real device would, from one shared ``SimWorld``.

``build_sim_drivers(config, seed=..., scenario=...)`` returns a ``DriverSet`` with a
simulated driver for every role the vehicle has (lean-steer: imu, gnss, steering, drive,
estop; segway: imu, wheels, estop) and ``truth`` (``/sim/truth``). The world is in
``DriverSet.extra["world"]``; ``drivers_for_world(world)`` builds the drivers for a world
made separately. ``read(t_s)`` advances the world to t_s and returns the newest reading
the device produced since the previous read, or None; ``write(command)`` sets the
actuator's set-point from the world's present time on.

What each device emits (sensor noise multiplied by ``simulation.noise_scale``, which also
scales the IMU's bias and offsets; 0 gives ideal sensors apart from quantization):

- IMU, an LSM9DS1 as the real driver sets it up (gyro ±500 dps, 17.5 mdps/LSB; accel ±4 g,
  0.122 mg/LSB; both at 952 Hz): per-seed gyro bias (σ 0.01 rad/s per axis) with a slow
  random walk, white noise (σ 0.01 rad/s, 0.04 m/s²), accelerometer offsets (σ 0.05 m/s²),
  int16 quantization and clipping; then ``config.calibration`` is applied as the real
  driver does (configured gyro bias and accel offsets subtracted). Body axes x forward,
  y left, z up; the accelerometer reads specific force (+g on z when upright at rest).
  Lean-steer: mounted at ``imu_height_m`` and the configured offsets; segway: on the
  platform at the axle.
- GNSS (ZED-F9P, RTK fixed, 10 Hz): lat/lon of the antenna (``gps_offset_*`` from the CoM)
  around ``simulation.origin_*`` (pymap3d ENU to geodetic, height 0), σ 0.02 m; ground
  speed (σ 0.02 m/s) and heading of motion as NAV-PVT's headMot: degrees clockwise
  from north.
- steering encoder: raw counts = round(δ / rad_per_count) + the scenario's mounting
  offset, rad_per_count = 2π / (counts_per_rev x gearbox x pulley); angle =
  (counts − zero) x rad_per_count with zero from ``calibration.steering_encoder`` or
  ``zero_encoder()``. Polled: a new reading at every read with a later t.
- drive (VESC GET_VALUES): erpm as an integer, erpm = wheel rad/s x gear x poles/2 x 60/2π,
  wheel speed back from it, motor current, battery voltage with sag. Polled.
- segway wheels: Hall counts (``hall_counts_per_rev``) of each wheel relative to the body
  (the stator is on the body: wheel angle − pitch), speed from the VESC's integer erpm.
  Polled.
- e-stop: not pressed unless the scenario presses it (or ``world.estop_override``). Polled.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from core.config import LeanSteerVehicle, ScooterdeckConfig
from core.drivers.base import BaseDriver, DeviceCheck, DriverSet, Lifecycle
from core.messages import (
    DriveCommand,
    DriveReading,
    EstopReading,
    GnssFix,
    ImuSample,
    SimTruth,
    SteeringCommand,
    SteeringReading,
    WheelsCommand,
    WheelsReading,
    trusted,
)
from core.sim.physics import ImuConstants
from core.sim.scenarios import ActuatorFault, DriveCondition, Scenario, SensorFault
from core.sim.world import SEGWAY_IMU_HEIGHT_ABOVE_AXLE_M, LeanSteerPlant, SegwayPlant, SimWorld, Vec3

STANDARD_GRAVITY = 9.80665
GYRO_LSB_RAD_S = 17.5e-3 * math.pi / 180.0
"""LSM9DS1 gyro sensitivity at ±500 dps: 17.5 mdps per LSB."""
ACCEL_LSB_M_S2 = 0.122e-3 * STANDARD_GRAVITY
"""LSM9DS1 accelerometer sensitivity at ±4 g: 0.122 mg per LSB."""
IMU_ODR_HZ = 952.0
GNSS_RATE_HZ = 10.0
DRIVE_BATTERY_V = DriveCondition().battery_v
"""Simulated battery voltage at rest (a charged 36 V pack); a scenario's ``drive`` changes it."""


@dataclass(frozen=True, slots=True)
class SensorNoise:
    """Standard deviations of the simulated sensors, before ``noise_scale``."""

    gyro_bias_rad_s: float = 0.01
    gyro_bias_walk_rad_s_sqrt_s: float = 1e-4
    gyro_noise_rad_s: float = 0.01
    accel_offset_m_s2: float = 0.05
    accel_noise_m_s2: float = 0.04
    gnss_position_m: float = 0.02
    gnss_speed_m_s: float = 0.02
    gnss_h_acc_m: float = 0.014
    battery_voltage_v: float = 0.05


WGS84_A_M = 6378137.0
WGS84_E2 = 6.69437999014e-3


class LocalTangentPlane:
    """East-north (m) on the ground plane at an origin to WGS84 latitude/longitude (deg), exactly.

    ENU to ECEF is a rotation about the origin's ECEF point (height 0); ECEF to geodetic
    iterates the latitude (converged to 1e-15 rad in a handful of steps near the ground).
    The same numbers as pymap3d's ``enu2geodetic`` at a fraction of its cost.
    """

    def __init__(self, lat0_deg: float, lon0_deg: float) -> None:
        lat0, lon0 = math.radians(lat0_deg), math.radians(lon0_deg)
        self._sl, self._cl = math.sin(lat0), math.cos(lat0)
        self._so, self._co = math.sin(lon0), math.cos(lon0)
        n0 = WGS84_A_M / math.sqrt(1.0 - WGS84_E2 * self._sl**2)
        self._x0 = n0 * self._cl * self._co
        self._y0 = n0 * self._cl * self._so
        self._z0 = n0 * (1.0 - WGS84_E2) * self._sl
        self._lat0 = lat0

    def to_geodetic(self, east_m: float, north_m: float, up_m: float = 0.0) -> tuple[float, float]:
        sl, cl, so, co = self._sl, self._cl, self._so, self._co
        x = self._x0 - so * east_m - sl * co * north_m + cl * co * up_m
        y = self._y0 + co * east_m - sl * so * north_m + cl * so * up_m
        z = self._z0 + cl * north_m + sl * up_m
        p = math.hypot(x, y)
        lat = self._lat0
        for _ in range(6):
            s = math.sin(lat)
            n = WGS84_A_M / math.sqrt(1.0 - WGS84_E2 * s * s)
            h = p / math.cos(lat) - n
            lat = math.atan2(z, p * (1.0 - WGS84_E2 * n / (n + h)))
        return math.degrees(lat), math.degrees(math.atan2(y, x))


def _rng(seed: int, stream: int) -> np.random.Generator:
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, stream])))


class _Normals:
    """Standard normals of one generator, ``width`` per reading, drawn ``BLOCK`` readings at a time.

    The generator yields the same numbers in the same order whether drawn one at a time or
    in blocks, so the readings are those of a draw per reading, without a numpy call each.
    """

    BLOCK = 256

    def __init__(self, rng: np.random.Generator, width: int) -> None:
        self._rng = rng
        self._width = width
        self._block: list[list[float]] = []

    def next(self) -> list[float]:
        if not self._block:
            self._block = self._rng.standard_normal((self.BLOCK, self._width)).tolist()[::-1]
        return self._block.pop()


def _write_errors(world: SimWorld, role: str) -> tuple[ActuatorFault, ...]:
    """The scenario's ``error`` faults of an actuator (its ``write`` raises while one is active)."""
    return tuple(f for f in world.scenario.actuator_faults(role) if f.kind == "error")


class _SimSensor(BaseDriver):
    """Fault handling shared by the simulated sensors."""

    def __init__(self, role: str, world: SimWorld) -> None:
        super().__init__(role, "sim")  # type: ignore[arg-type]
        self.world = world
        self._faults: tuple[SensorFault, ...] = world.scenario.sensor_faults(role)
        self._spiked: set[int] = set()
        self._last_good: object | None = None

    def check(self) -> DeviceCheck:
        return DeviceCheck(role=self.role, kind=self.kind, ok=True, detail=self._describe())

    def _describe(self) -> str:
        return "simulated"

    def _fault(self, t_s: float) -> SensorFault | None:
        """The first fault active at t_s (a one-shot spike already spent no longer counts)."""
        for f in self._faults:
            if f.active(t_s) and not (f.kind == "spike" and f.end_s is None and id(f) in self._spiked):
                return f
        return None

    def _begin_read(self, t_s: float) -> SensorFault | None:
        """Every read's start: lifecycle, the world advanced to t_s, then the fault active at t_s."""
        if self.lifecycle is not Lifecycle.ACTIVE:
            self._require_readable()
        self.world.advance_to(t_s)
        if not self._faults:  # decided by the scenario, which is frozen: no fault can ever be active
            return None
        fault = self._fault(t_s)
        if fault is not None and fault.kind == "error":
            self._fail(f"simulated device stopped answering at t = {fault.start_s} s")
        return fault

    def _spike_now(self, fault: SensorFault) -> bool:
        """A spike fault applies once, or on every reading when it has an end."""
        if fault.end_s is not None:
            return True
        key = id(fault)
        if key in self._spiked:
            return False
        self._spiked.add(key)
        return True


class SimImu(_SimSensor):
    """LSM9DS1 as the real driver configures it, on the simulated vehicle."""

    def __init__(self, world: SimWorld, noise: SensorNoise = SensorNoise()) -> None:
        super().__init__("imu", world)
        config = world.config
        scale = world.noise_scale
        self._rng = _rng(world.seed, 1)
        self._noise = noise
        self._scale = scale
        # the bias walks (``imu_measure`` steps it in place); the offsets stay
        self._bias = np.array([float(b) for b in self._rng.standard_normal(3) * noise.gyro_bias_rad_s * scale])
        self._accel_offset = [
            float(b) for b in self._rng.standard_normal(3) * noise.accel_offset_m_s2 * scale
        ]
        cal = config.calibration
        self._sampler = world.add_sampler(IMU_ODR_HZ)
        self._last_tick = -1
        self._last_t: float | None = None
        self._stuck: ImuSample | None = None
        self._walk = noise.gyro_bias_walk_rad_s_sqrt_s * scale
        # What imu_measure takes (ImuConstants' fields, in order), as one float array.
        self._constants = np.array([float(v) for v in (
            GYRO_LSB_RAD_S, ACCEL_LSB_M_S2, noise.gyro_noise_rad_s * scale, noise.accel_noise_m_s2 * scale,
            *self._accel_offset,
            cal.gyro.bias_x_rad_s, cal.gyro.bias_y_rad_s, cal.gyro.bias_z_rad_s,
            cal.accel.offset_x_m_s2, cal.accel.offset_y_m_s2, cal.accel.offset_z_m_s2,
        )])
        assert len(self._constants) == len(ImuConstants._fields)
        # 9 standard normals a reading (gyro 3, accel 3, bias walk 3), drawn _Normals.BLOCK readings
        # at a time after the bias and offsets: the stream a draw per reading would give.
        self._z = np.empty((0, 9))
        self._z_row = 0
        vehicle = config.vehicle
        if isinstance(vehicle, LeanSteerVehicle):
            self._offset: Vec3 = (vehicle.imu_offset_x_m, vehicle.imu_offset_y_m, vehicle.imu_height_m)
        else:
            self._offset = (0.0, 0.0, SEGWAY_IMU_HEIGHT_ABOVE_AXLE_M)

    @property
    def true_gyro_bias_rad_s(self) -> tuple[float, float, float]:
        """The simulated gyro's present bias (rad/s), before calibration: for tests."""
        b = self._bias.tolist()
        return b[0], b[1], b[2]

    @property
    def true_accel_offset_m_s2(self) -> tuple[float, float, float]:
        return self._accel_offset[0], self._accel_offset[1], self._accel_offset[2]

    def _describe(self) -> str:
        return "simulated LSM9DS1: gyro ±500 dps, accel ±4 g, both at 952 Hz"

    def read(self, t_s: float) -> ImuSample | None:
        fault = self._begin_read(t_s)
        world = self.world
        due = world.sample_after(self._sampler, self._last_tick)
        if due is None:
            return None
        tick, t, row = due
        self._last_tick = tick
        dt = 0.0 if self._last_t is None else max(t - self._last_t, 0.0)  # None: first read
        self._last_t = t
        if fault is not None and fault.kind == "dropout":
            return None
        if self._z_row == len(self._z):
            self._z = self._rng.standard_normal((_Normals.BLOCK, 9))
            self._z_row = 0
        # the truth and the measurement in one compiled call (physics.leansteer_imu_read, segway_imu_read)
        g0, g1, g2, a0, a1, a2 = world.measure_imu(
            row, self._offset, self._z, self._z_row, self._walk * math.sqrt(dt), self._bias, self._constants
        )
        self._z_row += 1
        if g0 != g0 or g1 != g1 or g2 != g2 or a0 != a0 or a1 != a1 or a2 != a2:
            snap = world.snapshot_after(self._sampler, tick - 1)
            assert snap is not None
            plant = world.plant
            if isinstance(plant, LeanSteerPlant):
                gyro_true, accel_true = plant.imu_truth(snap, self._offset)
            else:
                gyro_true, accel_true = plant.imu_truth(snap, self._offset[2])
            raise ValueError(f"simulated IMU at t = {t} s: the true motion is not finite "
                             f"(gyro {gyro_true}, specific force {accel_true})")
        gyro = (g0, g1, g2)
        accel = (a0, a1, a2)
        # Python floats computed here: built without validation (core.messages.trusted)
        sample = trusted(ImuSample, t_s=float(t), gyro_rad_s=gyro, accel_m_s2=accel)
        if fault is None:
            self._stuck = sample
            return sample
        if fault.kind == "stuck":
            held = self._stuck or sample
            self._stuck = held
            return trusted(ImuSample, t_s=float(t), gyro_rad_s=held.gyro_rad_s, accel_m_s2=held.accel_m_s2)
        if fault.kind == "nan":
            nan3 = (math.nan, math.nan, math.nan)
            return trusted(ImuSample, t_s=float(t), gyro_rad_s=nan3, accel_m_s2=nan3)
        if fault.kind == "spike" and self._spike_now(fault):
            m = float(fault.magnitude)
            return trusted(
                ImuSample,
                t_s=float(t),
                gyro_rad_s=(gyro[0] + m, gyro[1] + m, gyro[2] + m),
                accel_m_s2=(accel[0] + m, accel[1] + m, accel[2] + m),
            )
        self._stuck = sample
        return sample


class SimGnss(_SimSensor):
    """ZED-F9P with an RTK fixed solution at 10 Hz."""

    def __init__(self, world: SimWorld, noise: SensorNoise = SensorNoise()) -> None:
        super().__init__("gnss", world)
        self._rng = _rng(world.seed, 2)
        self._normals = _Normals(self._rng, 3).next
        self._noise = noise
        self._sampler = world.add_sampler(GNSS_RATE_HZ)
        self._last_tick = -1
        sim = world.config.simulation
        self._geo = LocalTangentPlane(sim.origin_lat_deg, sim.origin_lon_deg)
        vehicle = world.config.vehicle
        if isinstance(vehicle, LeanSteerVehicle):
            self._antenna = (vehicle.gps_offset_x_m, vehicle.gps_offset_y_m)
        else:
            self._antenna = (0.0, 0.0)
        self._stuck: GnssFix | None = None

    def _describe(self) -> str:
        return "simulated ZED-F9P: RTK fixed at 10 Hz"

    def read(self, t_s: float) -> GnssFix | None:
        fault = self._begin_read(t_s)
        snap = self.world.snapshot_after(self._sampler, self._last_tick)
        if snap is None:
            return None
        self._last_tick = snap.tick
        if fault is not None and fault.kind == "dropout":
            return None
        plant = self.world.plant
        x = snap.state
        if isinstance(plant, LeanSteerPlant):
            east, north, yaw = x[0], x[1], x[2]
            speed = x[6]
        else:
            east, north, yaw = x[6], x[7], x[4]
            speed = x[3]
        course = plant.course_rad(x)
        if speed < 0:
            course += math.pi
        ax, ay = self._antenna
        east += ax * math.cos(yaw) - ay * math.sin(yaw)
        north += ax * math.sin(yaw) + ay * math.cos(yaw)
        scale = self.world.noise_scale
        z = self._normals()
        sigma = self._noise.gnss_position_m * scale
        east += sigma * z[0]
        north += sigma * z[1]
        if fault is not None and fault.kind == "spike" and self._spike_now(fault):
            north += fault.magnitude
        lat, lon = self._to_geodetic(east, north)
        heading = (90.0 - math.degrees(course)) % 360.0
        fix = trusted(
            GnssFix, t_s=float(snap.t_s), fix_type=3, carr_soln=2, num_sv=18, lat_deg=float(lat),
            lon_deg=float(lon), h_acc_m=float(self._noise.gnss_h_acc_m * max(scale, 0.1)),
            speed_m_s=float(abs(speed) + self._noise.gnss_speed_m_s * scale * z[2]),
            heading_deg=float(heading),
        )
        if fault is None or fault.kind == "spike":
            self._stuck = fix
            return fix
        if fault.kind == "stuck":
            held = self._stuck or fix
            self._stuck = held
            return held.model_copy(update={"t_s": snap.t_s})
        if fault.kind == "nan":
            return fix.model_copy(
                update={"lat_deg": math.nan, "lon_deg": math.nan, "speed_m_s": math.nan, "heading_deg": math.nan}
            )
        # no_fix: the receiver keeps reporting, without a solution.
        last = self._stuck or fix
        return trusted(
            GnssFix, t_s=float(snap.t_s), fix_type=0, carr_soln=0, num_sv=3, lat_deg=last.lat_deg,
            lon_deg=last.lon_deg, h_acc_m=50.0, speed_m_s=0.0, heading_deg=0.0,
        )

    def _to_geodetic(self, east_m: float, north_m: float) -> tuple[float, float]:
        return self._geo.to_geodetic(east_m, north_m)


class _Polled(_SimSensor):
    """A device the driver polls: a new reading whenever read with a later time."""

    def __init__(self, role: str, world: SimWorld) -> None:
        super().__init__(role, world)
        self._last_read_t = -math.inf

    def _poll(self, t_s: float) -> tuple[bool, SensorFault | None]:
        fault = self._begin_read(t_s)
        if t_s <= self._last_read_t:
            return False, fault
        self._last_read_t = t_s
        if fault is not None and fault.kind == "dropout":
            return False, fault
        return True, fault


class SimSteering(_Polled):
    """ESCON in speed mode driving the steering, and its motor encoder."""

    def __init__(self, world: SimWorld) -> None:
        super().__init__("steering", world)
        plant = world.plant
        assert isinstance(plant, LeanSteerPlant)
        self.plant = plant
        self.rad_per_count = plant.steering_cfg.rad_per_count
        self._zero = world.config.calibration.steering_encoder.zero_counts
        self._mount = world.scenario.steering_encoder_offset_counts
        self._sign = world.config.sensors.steering_encoder_sign  # (logs) the encoder's counting sense
        self._stuck: SteeringReading | None = None
        self._write_errors = _write_errors(world, "steering")

    def _describe(self) -> str:
        return f"simulated ESCON speed mode, encoder {self.rad_per_count:.3e} rad/count"

    def raw_counts(self) -> int:
        return self._sign * round(self.plant.x[5] / self.rad_per_count) + self._mount

    def read(self, t_s: float) -> SteeringReading | None:
        new, fault = self._poll(t_s)
        if not new:
            return None
        counts = self.raw_counts()
        t = t_s
        if fault is not None and fault.kind == "spike" and self._spike_now(fault):
            counts += self._sign * round(fault.magnitude / self.rad_per_count)
        reading = trusted(
            SteeringReading, t_s=float(t), counts=counts,
            angle_rad=float(self._sign * (counts - self._zero) * self.rad_per_count),
        )
        if fault is None or fault.kind == "spike":
            self._stuck = reading
            return reading
        if fault.kind == "stuck":
            held = self._stuck or reading
            self._stuck = held
            return held.model_copy(update={"t_s": t})
        return reading.model_copy(update={"angle_rad": math.nan})

    def write(self, command: SteeringCommand) -> None:
        self._require_active()
        if self._write_errors and any(f.active(self.world.t_s) for f in self._write_errors):
            self._fail("simulated ESCON stopped answering")
        self.plant.set_steering(command.steer_rate_rad_s, command.enabled)

    def zero_encoder(self) -> int:
        self._require_readable()
        self._zero = self.raw_counts()
        return self._zero

    def _deactivate(self) -> None:
        self.plant.set_steering(0.0, False)


class SimDrive(_Polled):
    """VESC 6 driving the hub motor, with its GET_VALUES telemetry."""

    def __init__(self, world: SimWorld, noise: SensorNoise = SensorNoise()) -> None:
        super().__init__("drive", world)
        plant = world.plant
        assert isinstance(plant, LeanSteerPlant)
        self.plant = plant
        self._rng = _rng(world.seed, 3)
        self._normal = _Normals(self._rng, 1).next
        self._noise = noise
        self._stuck: DriveReading | None = None
        self._write_errors = _write_errors(world, "drive")
        # Read once (the config and the scenario are frozen), not at every reading.
        self._wheel_scale = world.config.sensors.wheel_speed_scale  # (logs) what the drive reports per wheel rad/s
        self._cond = cond = world.scenario.drive
        self._volts_sigma = noise.battery_voltage_v * world.noise_scale
        # Without drain or heating the resting voltage and the temperatures never change.
        self._rest_v = max(0.0, cond.battery_v - 0.0) if cond.battery_drain_v_s == 0.0 else None
        self._temps = (
            (float(round(cond.fet_temp_c + 0.0, 1)), float(round(cond.motor_temp_c + 0.0, 1)))
            if cond.temp_rise_c_s == 0.0 else None
        )
        self._per = plant.erpm_per_wheel_rad_s
        self._max_wheel_rad_s = plant.drive_cfg.max_wheel_speed_rad_s

    def _describe(self) -> str:
        return "simulated VESC 6 in current / rpm / brake mode"

    def read(self, t_s: float) -> DriveReading | None:
        new, fault = self._poll(t_s)
        if not new:
            return None
        plant = self.plant
        t = t_s
        wheel = plant.wheel_speed_rad_s(plant.x)
        if fault is not None and fault.kind == "spike" and self._spike_now(fault):
            wheel += fault.magnitude
        per = self._per
        scale = self._wheel_scale
        erpm = float(round(wheel / scale * per))
        current = plant.current_a
        rest_v = self._rest_v
        temps = self._temps
        if rest_v is None or temps is None:
            cond = self._cond
            elapsed = max(0.0, self.world.t_s)
            if rest_v is None:
                rest_v = max(0.0, cond.battery_v - cond.battery_drain_v_s * elapsed)
            if temps is None:
                heat = cond.temp_rise_c_s * elapsed
                temps = float(round(cond.fet_temp_c + heat, 1)), float(round(cond.motor_temp_c + heat, 1))
        volts = rest_v - 0.02 * current + self._volts_sigma * self._normal()[0]
        # battery current ~ motor current x duty; duty ~ wheel speed / the configured maximum
        duty = min(1.0, abs(wheel) / self._max_wheel_rad_s)
        reading = trusted(
            DriveReading, t_s=float(t), erpm=erpm, wheel_speed_rad_s=float(erpm / per * scale),
            motor_current_a=float(round(current, 2)), input_voltage_v=float(round(max(0.0, volts), 1)), fault_code=0,
            input_current_a=float(round(current * duty, 2)), fet_temp_c=temps[0], motor_temp_c=temps[1],
        )
        if fault is None or fault.kind == "spike":
            self._stuck = reading
            return reading
        if fault.kind == "stuck":
            held = self._stuck or reading
            self._stuck = held
            return held.model_copy(update={"t_s": t})
        return reading.model_copy(
            update={"erpm": math.nan, "wheel_speed_rad_s": math.nan, "motor_current_a": math.nan}
        )

    def write(self, command: DriveCommand) -> None:
        self._require_active()
        if self._write_errors and any(f.active(self.world.t_s) for f in self._write_errors):
            self._fail("simulated VESC stopped answering")
        self.plant.set_drive(command.mode, command.value)

    def _deactivate(self) -> None:
        self.plant.set_drive("release", 0.0)


class SimWheels(_Polled):
    """The segway's two hub motors behind VESCs, speeds and angles from their Hall sensors."""

    def __init__(self, world: SimWorld) -> None:
        super().__init__("wheels", world)
        plant = world.plant
        assert isinstance(plant, SegwayPlant)
        self.plant = plant
        cfg = plant.wheels_cfg
        self.rad_per_count = 2.0 * math.pi / (cfg.hall_counts_per_rev * cfg.gear_ratio)
        self.erpm_per_rad_s = cfg.gear_ratio * cfg.motor_poles / 2.0 * 60.0 / (2.0 * math.pi)
        self._stuck: WheelsReading | None = None
        self._write_errors = _write_errors(world, "wheels")

    def _describe(self) -> str:
        return "simulated VESC pair with Hall sensors"

    def read(self, t_s: float) -> WheelsReading | None:
        new, fault = self._poll(t_s)
        if not new:
            return None
        plant = self.plant
        t = t_s
        left_a, right_a = plant.wheel_relative_angles(plant.x)
        left_w, right_w = plant.wheel_relative_speeds(plant.x)
        if fault is not None and fault.kind == "spike" and self._spike_now(fault):
            left_w += fault.magnitude
            right_w += fault.magnitude
        q = self.rad_per_count
        per = self.erpm_per_rad_s
        reading = trusted(
            WheelsReading,
            t_s=float(t),
            left_speed_rad_s=round(left_w * per) / per,
            right_speed_rad_s=round(right_w * per) / per,
            left_angle_rad=math.floor(left_a / q) * q,
            right_angle_rad=math.floor(right_a / q) * q,
        )
        if fault is None or fault.kind == "spike":
            self._stuck = reading
            return reading
        if fault.kind == "stuck":
            held = self._stuck or reading
            self._stuck = held
            return held.model_copy(update={"t_s": t})
        nan = math.nan
        return trusted(
            WheelsReading, t_s=float(t), left_speed_rad_s=nan, right_speed_rad_s=nan, left_angle_rad=nan,
            right_angle_rad=nan,
        )

    def write(self, command: WheelsCommand) -> None:
        self._require_active()
        if self._write_errors and any(f.active(self.world.t_s) for f in self._write_errors):
            self._fail("simulated VESC pair stopped answering")
        self.plant.set_wheels(command.left_torque_nm, command.right_torque_nm, command.released)

    def _deactivate(self) -> None:
        self.plant.set_wheels(0.0, 0.0, True)


class SimEstop(_Polled):
    """The hardware e-stop button: pressed only when the scenario (or the override) says so."""

    def __init__(self, world: SimWorld) -> None:
        super().__init__("estop", world)

    def _describe(self) -> str:
        return "simulated e-stop button"

    def read(self, t_s: float) -> EstopReading | None:
        new, _ = self._poll(t_s)
        if not new:
            return None
        t = t_s
        return trusted(EstopReading, t_s=float(t), pressed=bool(self.world.estop_pressed(t_s)))


class SimTruthSource:
    """Ground truth for ``/sim/truth`` (never for the estimator)."""

    def __init__(self, world: SimWorld) -> None:
        self.world = world

    def truth(self, t_s: float) -> SimTruth:
        world = self.world  # SimWorld.truth(t_s), one call less
        world.advance_to(t_s)
        return world.plant.truth(world.t_s)


def drivers_for_world(world: SimWorld) -> DriverSet:
    """The simulated drivers of a world built separately (all sharing it)."""
    if isinstance(world.plant, LeanSteerPlant):
        return DriverSet(
            imu=SimImu(world),
            gnss=SimGnss(world),
            steering=SimSteering(world),
            drive=SimDrive(world),
            estop=SimEstop(world),
            truth=SimTruthSource(world),
            extra={"world": world},
        )
    return DriverSet(
        imu=SimImu(world),
        wheels=SimWheels(world),
        estop=SimEstop(world),
        truth=SimTruthSource(world),
        extra={"world": world},
    )


def world_of(drivers: DriverSet) -> SimWorld:
    """The ``SimWorld`` behind a simulated ``DriverSet`` (TypeError for real drivers)."""
    world = drivers.extra.get("world")
    if not isinstance(world, SimWorld):
        raise TypeError("these drivers are not simulated: no SimWorld in DriverSet.extra['world']")
    return world


def build_sim_drivers(
    config: ScooterdeckConfig, *, seed: int | None = None, scenario: Scenario | None = None
) -> DriverSet:
    """Simulated drivers for every role of the config's vehicle, sharing one new ``SimWorld``.

    ``seed`` None takes ``config.simulation.seed``; ``scenario`` None takes
    ``Scenario.for_runtime(config)`` (held upright until driven). ValueError for the
    benchmark bicycle, which has no devices.
    """
    return drivers_for_world(SimWorld(config, seed=seed, scenario=scenario))

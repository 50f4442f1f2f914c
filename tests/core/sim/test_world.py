"""The simulator's world: physics sanity, time semantics, determinism, support, pushes, falls."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from core.config import ScooterdeckConfig, load_config
from core.messages import DriveCommand, SteeringCommand, WheelsCommand
from core.models.segway import SegwayParams, segway_energy
from core.sim import ActuatorFault, Push, Scenario, SimWorld, build_sim_drivers
from core.sim.world import FALLEN_ROLL_RAD

CONFIGS = Path(__file__).resolve().parents[3] / "configs"


@pytest.fixture(scope="module")
def escooter() -> ScooterdeckConfig:
    return load_config(CONFIGS / "escooter.yaml")


@pytest.fixture(scope="module")
def segway() -> ScooterdeckConfig:
    return load_config(CONFIGS / "segway.yaml")


def _roll_trace(world: SimWorld, duration_s: float) -> tuple[np.ndarray, np.ndarray]:
    ts, rolls = [], []
    for k in range(1, round(duration_s * 1000) + 1):
        truth = world.truth(k * 1e-3)
        ts.append(truth.t_s)
        rolls.append(truth.roll_rad)
    return np.array(ts), np.array(rolls)


@pytest.mark.parametrize("speed", [0.0, 3.0])
def test_straight_steering_falls_with_the_open_loop_time_constant(escooter: ScooterdeckConfig, speed: float) -> None:
    """Steering held straight, the e-scooter is an inverted pendulum: φ = φ0 cosh(t / τ), τ = sqrt(h/g).

    Fitted over the first 10° of the fall (sin φ ≈ φ to 0.5 %), at standstill and at 3 m/s
    (straight steering decouples the speed): τ within 0.5 % of sqrt(0.23 / 9.81) = 0.153 s.
    """
    phi0 = math.radians(0.5)
    world = SimWorld(escooter, scenario=Scenario(initial_roll_deg=0.5, initial_speed_m_s=speed))
    t, phi = _roll_trace(world, 1.0)
    small = phi < math.radians(10.0)
    tau_fit = np.polyfit(np.arccosh(phi[small] / phi0), t[small], 1)[0]
    tau = math.sqrt(escooter.vehicle.h_m / 9.81)  # type: ignore[union-attr]
    assert tau_fit == pytest.approx(tau, rel=5e-3)
    assert world.truth().fallen  # and after a second it lies on the ground
    assert world.truth().roll_rad == pytest.approx(FALLEN_ROLL_RAD)


def test_the_same_seed_gives_bit_identical_runs(escooter: ScooterdeckConfig) -> None:
    """Two runs of a virtual-clock closed loop on the sensors, same seed: every reading identical."""

    def run(seed: int) -> list[object]:
        drivers = build_sim_drivers(escooter, seed=seed, scenario=Scenario(initial_roll_deg=2.0, initial_speed_m_s=3.0))
        for d in drivers.all():
            d.open()
            d.activate()
        out: list[object] = []
        roll = 0.0
        assert drivers.steering and drivers.drive and drivers.gnss and drivers.estop and drivers.truth
        for k in range(1, 201):
            t = k * 0.01
            imu = drivers.imu.read(t)
            out += [imu, drivers.gnss.read(t), drivers.steering.read(t), drivers.drive.read(t), drivers.estop.read(t)]
            if imu is not None:
                roll += 0.01 * imu.gyro_rad_s[0]
                rate = -(1.0 * roll + 3.0 * imu.gyro_rad_s[0])
                drivers.steering.write(SteeringCommand(t_s=t, steer_rate_rad_s=rate, enabled=True))
            drivers.drive.write(DriveCommand(t_s=t, mode="current", value=1.0))
        out.append(drivers.truth.truth(2.0))
        return out

    a, b, c = run(7), run(7), run(8)
    assert a == b
    imu_a = [r for r in a if r is not None and type(r).__name__ == "ImuSample"]
    imu_c = [r for r in c if r is not None and type(r).__name__ == "ImuSample"]
    assert imu_a != imu_c  # another seed, other noise


def test_time_is_whole_steps_and_advancing_is_monotonic(escooter: ScooterdeckConfig) -> None:
    world = SimWorld(escooter, scenario=Scenario(initial_speed_m_s=2.0, held=True))
    world.advance_to(0.0105)
    assert world.steps == 10 and world.t_s == pytest.approx(0.010)
    before = world.truth()
    world.advance_to(0.0105)  # equal time: nothing
    world.advance_to(0.005)  # earlier time: nothing
    assert world.steps == 10 and world.truth() == before
    world.advance_to(0.01)  # 0.01 s is 10 steps despite binary rounding
    assert world.steps == 10


def test_a_wall_clock_and_a_virtual_clock_give_the_same_physics(escooter: ScooterdeckConfig) -> None:
    """The state depends on the steps taken, not on how the reads were spaced."""
    scenario = Scenario(initial_roll_deg=1.0, initial_speed_m_s=3.0)
    regular, irregular = SimWorld(escooter, scenario=scenario), SimWorld(escooter, scenario=scenario)
    regular.advance_to(0.4)
    rng = np.random.default_rng(0)
    t = 0.0
    while t < 0.4:
        t = min(0.4, t + float(rng.uniform(0.0001, 0.02)))
        irregular.advance_to(t)
    assert regular.truth() == irregular.truth()


@pytest.mark.parametrize("vehicle", ["escooter", "segway"])
def test_stretches_of_steps_give_what_single_steps_give(
    escooter: ScooterdeckConfig, segway: ScooterdeckConfig, vehicle: str
) -> None:
    """The compiled stretches break where a push, the side force, the release time or an
    actuator fault begins or ends (at odd times here, inside control periods): advancing a
    whole period at a time gives, bit for bit, the world advanced one physics step at a time."""
    config = escooter if vehicle == "escooter" else segway
    role = "steering" if vehicle == "escooter" else "wheels"
    scenario = Scenario(
        initial_roll_deg=1.0, initial_pitch_deg=1.0, initial_speed_m_s=3.0 if vehicle == "escooter" else 0.0,
        held=True, release_s=0.0333,
        pushes=(Push(t_s=0.1017, impulse_n_s=3.0, duration_s=0.0333), Push(t_s=0.12, impulse_n_s=-2.0)),
        side_force_n=2.0, side_force_start_s=0.2229,
        faults=(
            ActuatorFault(role=role, kind="stuck", start_s=0.0417, end_s=0.0891),
            ActuatorFault(role=role, kind="saturated", start_s=0.1503, end_s=0.1577, value=-1.0),
            ActuatorFault(role="drive", kind="stuck", start_s=0.0551, end_s=0.0707),
        ),
    )

    def run(sub_steps: int) -> list[object]:
        world = SimWorld(config, scenario=scenario)
        sampler = world.add_sampler(952.0)
        plant = world.plant
        out: list[object] = []
        for k in range(1, 31):
            for j in range(1, sub_steps + 1):
                world.advance_to((k - 1 + j / sub_steps) * 0.01)
            out += [list(plant.x), plant.inputs, world.snapshot(sampler), plant.held]
            x = plant.x
            if vehicle == "escooter":
                plant.set_steering(-(2.0 * x[3] + 0.3 * x[4]), True)  # type: ignore[union-attr]
                plant.set_drive("rpm" if k % 2 else "current", 900.0 if k % 2 else 3.0)  # type: ignore[union-attr]
                out.append(plant.current_a)  # type: ignore[union-attr]
            else:
                torque = -(40.0 * x[0] + 5.0 * x[1])
                plant.set_wheels(torque, torque + 0.5, released=False)  # type: ignore[union-attr]
                out.append(plant.torques)  # type: ignore[union-attr]
        return out

    whole, single = run(1), run(10)
    assert world_steps_taken(whole) and whole == single


def world_steps_taken(out: list[object]) -> bool:
    """The runs moved (the comparison is not one of two resting worlds)."""
    return out[0] != out[-5]


def test_physics_rate_follows_the_config(escooter: ScooterdeckConfig) -> None:
    data = escooter.model_dump()
    data["simulation"]["physics_rate_hz"] = 500.0
    config = ScooterdeckConfig.model_validate(data)
    world = SimWorld(config, scenario=Scenario())
    world.advance_to(1.0)
    assert world.dt_s == 0.002 and world.steps == 500


def test_runtime_default_holds_the_scooter_until_it_reaches_2_m_s(escooter: ScooterdeckConfig) -> None:
    """Without a scenario the vehicle is held upright until 2 m/s, and caught again below 1 m/s."""
    drivers = build_sim_drivers(escooter)
    world = drivers.extra["world"]
    assert isinstance(world, SimWorld) and world.scenario.name == "runtime"
    assert drivers.drive is not None and drivers.truth is not None
    drivers.drive.open()
    drivers.drive.activate()
    drivers.drive.write(DriveCommand(t_s=0.0, mode="current", value=10.0))
    t = 0.0
    while drivers.truth.truth(t).speed_m_s < 2.0:
        assert world.plant.held
        assert world.truth().roll_rad == 0.0 and world.truth().roll_rate_rad_s == 0.0
        t += 0.01
        assert t < 10, "never reached 2 m/s"
    drivers.truth.truth(t + 0.02)
    assert not world.plant.held  # let go
    drivers.drive.write(DriveCommand(t_s=t, mode="brake", value=20.0))
    while drivers.truth.truth(t).speed_m_s >= 1.0:
        t += 0.01
        assert t < 20, "never slowed below 1 m/s"
    drivers.truth.truth(t + 0.02)
    assert world.plant.held and world.truth().roll_rad == 0.0  # caught


def test_an_impulse_push_changes_the_roll_rate_by_j_over_m_h(escooter: ScooterdeckConfig) -> None:
    """Δφ̇ = −J / (m h) for a leftward impulse J at the CoM (to 3 %: gravity acts during the 20 ms)."""
    impulse = 5.0
    world = SimWorld(escooter, scenario=Scenario(pushes=[Push(t_s=0.1, impulse_n_s=impulse, duration_s=0.02)]))
    world.advance_to(0.1)
    assert world.truth().roll_rate_rad_s == 0.0
    world.advance_to(0.12)
    m, h = escooter.vehicle.m_kg, escooter.vehicle.h_m  # type: ignore[union-attr]
    assert world.truth().roll_rate_rad_s == pytest.approx(-impulse / (m * h), rel=0.03)
    assert world.truth().roll_rad < 0  # pushed to the left, it leans left


def test_a_steady_side_load_is_balanced_by_a_steady_turn_into_it(escooter: ScooterdeckConfig) -> None:
    """A PD on the steer rate integrates into the steer angle, so under a steady 20 N push to the
    left it ends upright (φ → 0) steering left, into a turn whose centrifugal force balances the
    push: 0 = b_δ δ − F/(m h), δ = F / (m h b_δ(v)) (linear roll row; to 3 %).
    """
    from core.models.leansteer import LeanSteerParams, roll_coefficients

    force = 20.0
    world = SimWorld(escooter, scenario=Scenario(initial_speed_m_s=3.0, side_force_n=force))
    plant = world.plant
    for k in range(1, 801):
        truth = world.truth(k * 0.01)
        plant.set_steering(-(1.0 * truth.roll_rad + 3.0 * truth.roll_rate_rad_s), True)  # type: ignore[union-attr]
        plant.set_drive("rpm", 3.0 / 0.1079 * plant.erpm_per_wheel_rad_s)  # type: ignore[union-attr]
    truth = world.truth()
    params = LeanSteerParams.from_config(escooter)
    b_delta = roll_coefficients(truth.speed_m_s, params)[1]
    assert not truth.fallen
    assert abs(truth.roll_rad) < math.radians(0.1)
    assert truth.steer_rad == pytest.approx(force / (params.m_kg * params.h_m * b_delta), rel=0.03)
    assert truth.yaw_rad > 1.0  # turning left, toward the push


def test_segway_unforced_energy_is_conserved_by_the_world(segway: ScooterdeckConfig) -> None:
    """No torque, no damping: E = T + V constant to 1e-10 relative while it falls (fixed-step RK4)."""
    world = SimWorld(segway, scenario=Scenario(initial_pitch_deg=2.0, initial_speed_m_s=0.5))
    params = SegwayParams.from_config(segway)
    energies = []
    for k in range(1, 81):
        world.advance_to(k * 0.01)
        if world.truth().fallen:
            break
        energies.append(float(segway_energy(np.array(world.plant.x), params)))
    assert len(energies) > 40
    assert max(abs(e - energies[0]) for e in energies) < 1e-10 * abs(energies[0])


def test_segway_held_until_the_wheels_are_driven(segway: ScooterdeckConfig) -> None:
    drivers = build_sim_drivers(segway, scenario=Scenario(initial_pitch_deg=3.0, held=True, release_on_command=True))
    assert drivers.wheels is not None and drivers.truth is not None
    drivers.wheels.open()
    drivers.wheels.activate()
    assert drivers.truth.truth(1.0).pitch_rad == pytest.approx(math.radians(3.0))
    drivers.wheels.write(WheelsCommand(t_s=1.0, left_torque_nm=0.0, right_torque_nm=0.0, released=False))
    assert drivers.truth.truth(1.5).pitch_rad > math.radians(3.5)  # let go, it tips forward


def test_segway_torque_difference_turns_it(segway: ScooterdeckConfig) -> None:
    world = SimWorld(segway, scenario=Scenario(held=True))
    world.plant.set_wheels(-5.0, 5.0, released=False)  # type: ignore[union-attr]
    world.advance_to(1.0)
    assert world.truth().yaw_rad > 0.05  # counter-clockwise
    assert world.truth().pitch_rad == 0.0


def test_benchmark_bicycle_has_no_world() -> None:
    with pytest.raises(ValueError, match="no simulator"):
        SimWorld(load_config(CONFIGS / "benchmark-bicycle.yaml"))


def test_segway_pole_placement_on_the_derived_model_balances_s0s_10_degree_start(segway: ScooterdeckConfig) -> None:
    """S0's poles (−0.7 ± 1i, −8.2 ± 3i) placed by Ackermann's formula on ``segway_linearization``
    bring the nonlinear simulated segway back from θ0 = 10° (S0 fig. 8) within 8 s: |θ| < 0.1°,
    position within 1 cm, the torque never beyond the motors' 2 x 150 N m.
    """
    import control as ct

    from core.models.segway import segway_linearization

    A, B = segway_linearization(SegwayParams.from_config(segway))
    K = np.asarray(ct.acker(A, B, [-0.7 + 1j, -0.7 - 1j, -8.2 + 3j, -8.2 - 3j])).ravel()
    world = SimWorld(segway, scenario=Scenario(initial_pitch_deg=10.0))
    peak = 0.0
    for k in range(1, 1601):
        truth = world.truth(k * 0.005)
        x = np.array([truth.pitch_rad, truth.pitch_rate_rad_s, world.plant.x[2], truth.speed_m_s])
        torque = float(-(K @ x))
        peak = max(peak, abs(torque))
        world.plant.set_wheels(torque / 2, torque / 2, released=False)  # type: ignore[union-attr]
    truth = world.truth()
    assert not truth.fallen
    assert abs(truth.pitch_rad) < math.radians(0.1)
    assert abs(world.plant.x[2]) < 0.01
    assert peak <= 300.0

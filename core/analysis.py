"""Analysis tools of the thesis: CoM by parts, eigenvalues against speed, weave/capsize speeds, v_min.

Sources: S1 (Chalmers 2023 e-scooter thesis) eq. (12)-(15); Meijaard et al. 2007 for the
benchmark bicycle's eigenvalues and critical speeds.

Linear stability against speed is computed for two kinds of vehicle:

- the benchmark bicycle (``kind: benchmark-bicycle``): the uncontrolled Whipple-Carvallo
  model, states [φ, δ, φ̇, δ̇] (``core.models.whipple``);
- a lean-steer vehicle (e-scooter, bicycle): its linearized roll dynamics [φ, φ̇, δ]
  (``core.models.leansteer``), whose open loop does not depend on speed (the steer rate is
  an input), so by default under the configured balancing PD δ̇ = −kp φ − kd φ̇;
  ``open_loop=True`` gives the open loop.

Critical speeds are where the eigenvalues cross the imaginary axis: the *weave* speed where
a complex pair crosses (the Hurwitz determinant of order n−1 changes sign), the *capsize*
speed where a real eigenvalue crosses zero (the characteristic polynomial's constant term
changes sign). Both are found by bracketing on a grid and refining with Brent's method on
the polynomial coefficients. For the benchmark these are the paper's weave (4.29 m/s) and
capsize (6.02 m/s) speeds; for the lean-steer closed loop, the capsize-type crossing is the
trail speed sqrt(g lr c / h) and the weave-type one the PD's oscillatory stability limit.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from core.config import (
    BenchmarkBicycleVehicle,
    ComPart,
    LeanSteerVehicle,
    ScooterdeckConfig,
)
from core.models.leansteer import (
    G_STANDARD_M_S2,
    LeanSteerParams,
    leansteer_closed_loop_matrix,
    leansteer_linearization,
)
from core.models.whipple import WhippleMatrices, state_matrix, whipple_characteristic_polynomial, whipple_matrices

FloatArray = NDArray[np.float64]
ComplexArray = NDArray[np.complex128]


class AnalysisError(ValueError):
    """The analysis asked for does not apply to this vehicle or these inputs."""


# --------------------------------------------------------------------------- centre of mass


@dataclass(frozen=True, slots=True)
class MassPoint:
    """A point mass: kg, forward of the rear contact (m), height above the ground (m)."""

    mass_kg: float
    x_m: float
    z_m: float


@dataclass(frozen=True, slots=True)
class ComResult:
    """Total mass (kg) and centre of mass: a forward of the rear contact, h above the ground (m)."""

    mass_kg: float
    a_m: float
    h_m: float


def centre_of_mass(parts: Iterable[MassPoint | ComPart]) -> ComResult:
    """S1 eq. (13): (a, h) = Σ m_i (x_i, z_i) / Σ m_i, over the parts given (kg, m).

    S1 divides by the parts' own total (17.8 kg for the e-scooter's four parts), which
    gives the thesis' (0.4401, 0.2352).
    """
    total = sx = sz = 0.0
    for part in parts:
        if part.mass_kg <= 0 or not math.isfinite(part.mass_kg):
            raise AnalysisError(f"a part's mass must be positive, got {part.mass_kg} kg")
        total += part.mass_kg
        sx += part.mass_kg * part.x_m
        sz += part.mass_kg * part.z_m
    if total <= 0:
        raise AnalysisError("no parts to take the centre of mass of")
    return ComResult(mass_kg=total, a_m=sx / total, h_m=sz / total)


def vehicle_mass_points(config: ScooterdeckConfig) -> list[MassPoint]:
    """The vehicle's parts as point masses: ``com_parts`` of a lean-steer vehicle, or the
    benchmark bicycle's four bodies (Meijaard et al. 2007, z down turned into height up).
    """
    vehicle = config.vehicle
    if isinstance(vehicle, LeanSteerVehicle):
        if not vehicle.com_parts:
            raise AnalysisError(f"{config.name!r} has no vehicle.com_parts to compute the centre of mass from")
        return [MassPoint(p.mass_kg, p.x_m, p.z_m) for p in vehicle.com_parts]
    if isinstance(vehicle, BenchmarkBicycleVehicle):
        return [
            MassPoint(vehicle.m_R, 0.0, vehicle.r_R),
            MassPoint(vehicle.m_B, vehicle.x_B, -vehicle.z_B),
            MassPoint(vehicle.m_H, vehicle.x_H, -vehicle.z_H),
            MassPoint(vehicle.m_F, vehicle.w, vehicle.r_F),
        ]
    raise AnalysisError(
        f"{config.name!r} is a {vehicle.kind}: the centre of mass by parts is for lean-steer vehicles "
        "(vehicle.com_parts) and the benchmark bicycle"
    )


def config_centre_of_mass(config: ScooterdeckConfig, added: Sequence[MassPoint] = ()) -> ComResult:
    """S1 eq. (13) over the config's parts plus the added masses (S1 sec. 2.2.1 alterations)."""
    return centre_of_mass([*vehicle_mass_points(config), *added])


def front_wheel_inertia(mass_kg: float, radius_m: float) -> float:
    """S1 eq. (14): J = ½ m r² (kg m²), the front wheel as a uniform disc."""
    return 0.5 * mass_kg * radius_m**2


def product_of_inertia(mass_kg: float, a_m: float, h_m: float) -> float:
    """S1 eq. (15): D = −J_xz = m a h (kg m²) of a point mass a ahead of the rear contact, h up."""
    return mass_kg * a_m * h_m


# --------------------------------------------------------------------------- v_min


def min_stable_speed(wheelbase_m: float, k2: float, g_m_s2: float = G_STANDARD_M_S2) -> float:
    """S1 eq. (12): with δ = −k2 φ the roll dynamics are stable iff v > sqrt(b g / k2) (m/s)."""
    if not (k2 > 0 and math.isfinite(k2)):
        raise AnalysisError(f"k2 must be a positive number, got {k2}")
    if not wheelbase_m > 0:
        raise AnalysisError(f"the wheelbase must be positive, got {wheelbase_m} m")
    return math.sqrt(wheelbase_m * g_m_s2 / k2)


def config_min_stable_speed(config: ScooterdeckConfig, k2: float) -> float:
    """``min_stable_speed`` with the wheelbase b = lr + lf of a lean-steer config (m/s)."""
    vehicle = config.vehicle
    if not isinstance(vehicle, LeanSteerVehicle):
        raise AnalysisError(
            f"{config.name!r} is a {vehicle.kind}: the analytic minimum stable speed (S1 eq. (12)) "
            "is for the lean-steer vehicles (kind escooter or bicycle)"
        )
    return min_stable_speed(vehicle.wheelbase_m, k2)


# --------------------------------------------------------------------------- stability vs speed


@dataclass(frozen=True)
class StabilityModel:
    """A linear model whose state matrix depends on speed: A(v) and its characteristic polynomial."""

    description: str
    state_names: tuple[str, ...]
    state_matrix: Callable[[float], FloatArray]
    char_poly: Callable[[float], FloatArray]

    def eigenvalues(self, v_m_s: float) -> ComplexArray:
        """Eigenvalues (1/s) at speed v (m/s), sorted by real part then imaginary part, descending."""
        ev = np.linalg.eigvals(self.state_matrix(v_m_s)).astype(complex)
        return np.asarray(sorted(ev, key=lambda z: (-z.real, -z.imag)), dtype=complex)


def stability_model(config: ScooterdeckConfig, *, open_loop: bool = False) -> StabilityModel:
    """The speed-dependent linear model of a config (see the module docstring); AnalysisError for a segway."""
    vehicle = config.vehicle
    if isinstance(vehicle, BenchmarkBicycleVehicle):
        m: WhippleMatrices = whipple_matrices(vehicle)
        return StabilityModel(
            description=(
                "uncontrolled Whipple-Carvallo bicycle (Meijaard et al. 2007), x = [phi, delta, phi_dot, delta_dot]"
            ),
            state_names=("roll_rad", "steer_rad", "roll_rate_rad_s", "steer_rate_rad_s"),
            state_matrix=lambda v: state_matrix(m, v),
            char_poly=lambda v: whipple_characteristic_polynomial(m, v),
        )
    if isinstance(vehicle, LeanSteerVehicle):
        p = LeanSteerParams.from_vehicle(vehicle)
        names = ("roll_rad", "roll_rate_rad_s", "steer_rad")
        if open_loop:
            def a_open(v: float) -> FloatArray:
                return leansteer_linearization(v, p)[0]

            return StabilityModel(
                description="lean-steer roll dynamics, open loop (steer rate an input), x = [phi, phi_dot, delta]",
                state_names=names,
                state_matrix=a_open,
                char_poly=lambda v: np.real(np.poly(a_open(v))),
            )
        balance = config.control.balance
        if balance is None:
            raise AnalysisError(f"{config.name!r} has no control.balance for the closed loop (use open loop)")
        kp, kd = balance.kp, balance.kd

        def a_closed(v: float) -> FloatArray:
            return leansteer_closed_loop_matrix(v, p, kp, kd)

        return StabilityModel(
            description=(
                f"lean-steer roll dynamics under the balancing PD steer_rate = -kp phi - kd phi_dot "
                f"(kp = {kp:g}, kd = {kd:g}), x = [phi, phi_dot, delta]"
            ),
            state_names=names,
            state_matrix=a_closed,
            char_poly=lambda v: _poly3_closed(v, p, kp, kd),
        )
    raise AnalysisError(
        f"{config.name!r} is a segway: it balances by wheel torque, not by steering, so its linear "
        "model (S0 eq. (4)) does not depend on speed and has no weave or capsize speed; "
        "eigenvalues against speed apply to the benchmark bicycle and the lean-steer vehicles"
    )


def _poly3_closed(v: float, p: LeanSteerParams, kp: float, kd: float) -> FloatArray:
    """det(sI − A_cl) of the lean-steer PD loop, exactly: s³ + b_r kd s² + (b_r kp + b_δ kd − a) s + b_δ kp."""
    from core.models.leansteer import roll_coefficients

    a, b_delta, b_rate = roll_coefficients(v, p)
    return np.array([1.0, b_rate * kd, b_rate * kp + b_delta * kd - a, b_delta * kp])


def hurwitz_determinant(coeffs: FloatArray, order: int) -> float:
    """The Hurwitz determinant Δ_order of a polynomial with coefficients highest first."""
    a = np.asarray(coeffs, dtype=float)
    n = a.size - 1
    H = np.zeros((order, order))
    for i in range(order):
        for j in range(order):
            k = 2 * (j + 1) - (i + 1)  # a_k with a_0 the leading coefficient
            if 0 <= k <= n:
                H[i, j] = a[k]
    return float(np.linalg.det(H))


def eigenvalues_vs_speed(model: StabilityModel, speeds_m_s: Iterable[float]) -> list[tuple[float, ComplexArray]]:
    """[(v (m/s), eigenvalues (1/s))] for each speed."""
    return [(float(v), model.eigenvalues(float(v))) for v in speeds_m_s]


@dataclass(frozen=True, slots=True)
class CriticalSpeeds:
    """Lowest weave-type and capsize-type crossing speeds in the range searched (m/s), or None."""

    weave_speed_m_s: float | None
    capsize_speed_m_s: float | None


def _roots(fn: Callable[[float], float], lo: float, hi: float, n_grid: int) -> list[float]:
    # here, not at the top: scipy.optimize is most of a second of CPU that every
    # ``scooterdeck`` command and console start paid, through the CLI's analysis commands
    from scipy.optimize import brentq

    grid = np.linspace(lo, hi, n_grid)
    values = [fn(float(v)) for v in grid]
    roots: list[float] = []
    for i in range(len(grid) - 1):
        f0, f1 = values[i], values[i + 1]
        if f0 == 0.0:
            roots.append(float(grid[i]))
        elif f0 * f1 < 0.0:
            roots.append(float(brentq(fn, grid[i], grid[i + 1], xtol=1e-14, rtol=4 * np.finfo(float).eps, maxiter=200)))
    if values[-1] == 0.0:
        roots.append(float(grid[-1]))
    return roots


def critical_speeds(model: StabilityModel, lo_m_s: float, hi_m_s: float, n_grid: int = 400) -> CriticalSpeeds:
    """Weave and capsize speeds of the model in [lo, hi] (m/s); see the module docstring.

    Speeds within 1e-9 m/s of zero are skipped: at standstill the polynomial is even in s
    and every Hurwitz determinant vanishes trivially.
    """
    lo = max(lo_m_s, 1e-9)
    if hi_m_s <= lo:
        return CriticalSpeeds(None, None)
    n = model.char_poly(lo).size - 1

    def constant_term(v: float) -> float:
        c = model.char_poly(v)
        return float(c[-1] / c[0])

    def hurwitz(v: float) -> float:
        c = model.char_poly(v)
        return hurwitz_determinant(c / c[0], n - 1)

    capsize = next(iter(_roots(constant_term, lo, hi_m_s, n_grid)), None)
    weave = None
    for v in _roots(hurwitz, lo, hi_m_s, n_grid):
        ev = model.eigenvalues(v)
        # A Hopf crossing: a complex pair on the imaginary axis (not a real pair ±r).
        scale = max(1.0, float(np.max(np.abs(ev))))
        if np.any((np.abs(ev.real) < 1e-6 * scale) & (np.abs(ev.imag) > 1e-6 * scale)):
            weave = v
            break
    return CriticalSpeeds(weave_speed_m_s=weave, capsize_speed_m_s=capsize)


def parse_speed_range(text: str) -> list[float]:
    """Speeds from ``START:STOP:STEP`` (m/s, STOP included when it falls on a step) or one ``V``.

    ValueError with a readable message for anything else, a step <= 0, STOP < START or
    more than 100000 speeds.
    """
    parts = text.split(":")
    try:
        nums = [float(s) for s in parts]
    except ValueError:
        raise ValueError(f"--speeds {text!r}: expected START:STOP:STEP in m/s, e.g. 0:10:0.5") from None
    if not all(math.isfinite(x) for x in nums):
        raise ValueError(f"--speeds {text!r}: speeds must be finite numbers")
    if len(nums) == 1:
        return [nums[0]]
    if len(nums) != 3:
        raise ValueError(f"--speeds {text!r}: expected START:STOP:STEP in m/s, e.g. 0:10:0.5")
    start, stop, step = nums
    if step <= 0:
        raise ValueError(f"--speeds {text!r}: STEP must be positive, got {step:g}")
    if stop < start:
        raise ValueError(f"--speeds {text!r}: STOP ({stop:g}) is below START ({start:g})")
    count = math.floor((stop - start) / step + 1e-9) + 1
    if count > 100000:
        raise ValueError(f"--speeds {text!r}: {count} speeds is too many (at most 100000)")
    return [round(start + i * step, 12) for i in range(count)]

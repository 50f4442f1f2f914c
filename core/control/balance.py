"""Balancing PD of the lean-steer vehicles: roll error to steering RATE, with the steering limit.

S1 sec. 2.4 (fig. 8) and Autobike's ``balancing_controller``: the steering motor runs in
speed mode, so the balancing law commands the steer rate

    delta_dot = Kp (phi_ref - phi) - Kd phi_dot          (rad/s)

with Kp in rad/s per rad and Kd in rad/s per rad/s (S1 hardware tests: Kp = 1, Kd = 3).
Signs as in ``core.messages``: leaning right (phi > 0) steers right (delta_dot < 0),
"steering into the fall". With S1 eq. (8) and the steering angle's own integrator the
closed loop is third order; ``core.models.leansteer.leansteer_closed_loop_matrix`` gives it.

The steering limit (S1 fig. 68: a maximum steering angle that stops the steering when
reached): at |delta| >= max_angle a rate that would turn the bar further out is replaced
by 0 and ``limit_hit`` is reported (the pipeline passes it to the supervisor); a rate back
toward the centre passes. The rate itself is clipped to the motor's maximum.

Every function works element-wise on floats or on numpy arrays of many vehicles (the
batch sweeps), and is pure. On floats it stays in Python floats (no 0-d arrays: a numpy
call on a scalar costs a microsecond, and the loop runs these every cycle); the result has
the type of the first argument (``Num``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, TypeVar, cast

import numpy as np
import numpy.typing as npt

from core.config import BalancePD, ScooterdeckConfig

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
ArrayLike = float | FloatArray
Num = TypeVar("Num", float, FloatArray)
"""A float, or an array of many vehicles: what goes in comes out."""


_SCALARS = (float, int)


def clip(value: Any, lo: Any, hi: Any) -> Any:
    """np.clip, in Python floats for a float (NaN passes through as in numpy)."""
    if type(value) is float and type(lo) in _SCALARS and type(hi) in _SCALARS:
        return lo if value < lo else hi if value > hi else value
    return np.clip(value, lo, hi)


def where(condition: Any, yes: Any, no: Any) -> Any:
    """np.where, in Python for a bool condition."""
    if isinstance(condition, bool | np.bool_):
        return yes if condition else no
    return np.where(condition, yes, no)


@dataclass(frozen=True, slots=True)
class PdGains:
    """Balancing PD gains: kp (1/s), kd (1); floats, or arrays of one gain per vehicle (batch sweeps)."""

    kp_1_s: ArrayLike
    kd: ArrayLike

    @classmethod
    def from_config(cls, balance: BalancePD) -> PdGains:
        return cls(kp_1_s=balance.kp, kd=balance.kd)


@dataclass(frozen=True, slots=True)
class SteerLimits:
    """Steering angle limit (rad) and steering motor rate limit (rad/s)."""

    max_angle_rad: float
    max_rate_rad_s: float

    @classmethod
    def from_config(cls, config: ScooterdeckConfig) -> SteerLimits:
        steering = config.motors.steering
        if steering is None:
            raise ValueError("motors.steering: the lean-steer pipeline needs the steering motor")
        return cls(
            max_angle_rad=float(np.radians(steering.max_steer_angle_deg)),
            max_rate_rad_s=steering.max_steer_rate_rad_s,
        )


def balance_pd(roll_rad: Num, roll_rate_rad_s: ArrayLike, roll_ref_rad: ArrayLike, gains: PdGains) -> Num:
    """delta_dot = Kp (phi_ref - phi) - Kd phi_dot (rad/s), S1 sec. 2.4."""
    out: Any = gains.kp_1_s * (roll_ref_rad - roll_rad) - gains.kd * roll_rate_rad_s
    return cast(Num, out)


def limit_steer_rate(
    steer_rate_rad_s: ArrayLike, steer_rad: ArrayLike, limits: SteerLimits
) -> tuple[FloatArray, BoolArray]:
    """(rate, limit_hit): clip to the motor's rate; stop at the angle limit, back toward 0 allowed.

    For a float rate and angle: a Python float and bool (0-dimensional, like the arrays'
    elements; no numpy scalars made each cycle).
    """
    if isinstance(steer_rate_rad_s, float) and isinstance(steer_rad, float):
        r = clip(steer_rate_rad_s, -limits.max_rate_rad_s, limits.max_rate_rad_s)
        out = (steer_rad >= limits.max_angle_rad and r > 0.0) or (steer_rad <= -limits.max_angle_rad and r < 0.0)
        return cast(FloatArray, 0.0 if out else r), cast(BoolArray, out)
    rate = clip(steer_rate_rad_s, -limits.max_rate_rad_s, limits.max_rate_rad_s)
    angle = steer_rad
    outward = ((angle >= limits.max_angle_rad) & (rate > 0.0)) | ((angle <= -limits.max_angle_rad) & (rate < 0.0))
    return np.asarray(np.where(outward, 0.0, rate), dtype=np.float64), np.asarray(outward, dtype=np.bool_)


def pd_closed_loop_polynomial(
    kp_1_s: float, kd: float, a_phi: float, b_delta: float, b_rate: float
) -> tuple[float, float, float, float]:
    """Coefficients (1, a2, a1, a0) of s^3 + a2 s^2 + a1 s + a0 for the PD on the linear roll row.

    phi_ddot = a_phi phi + b_delta delta + b_rate delta_dot, delta_dot = -kp phi - kd phi_dot:
    a2 = b_rate kd, a1 = b_delta kd + b_rate kp - a_phi, a0 = b_delta kp. Hurwitz (stable)
    iff all are positive and a2 a1 > a0.
    """
    return 1.0, b_rate * kd, b_delta * kd + b_rate * kp_1_s - a_phi, b_delta * kp_1_s


def hurwitz_third_order(coeffs: tuple[float, float, float, float]) -> bool:
    """Routh-Hurwitz for s^3 + a2 s^2 + a1 s + a0: a2, a1, a0 > 0 and a2 a1 > a0."""
    _, a2, a1, a0 = coeffs
    return a2 > 0.0 and a1 > 0.0 and a0 > 0.0 and a2 * a1 > a0

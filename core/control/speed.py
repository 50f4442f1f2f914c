"""PI speed control of the drive motor, and the speed-reference ramps of the controlled stops.

S1 (Main.VI's forward controller; Autobike's ``pid_speed_controller``): the drive motor
gets a current set-point from a PI on the speed error

    e = v_ref - v,   I_k+1 = clip(I_k + ki e dt, -I_max, I_max),   i = clip(kp e + I, -i_max, i_max)

(kp in A s/m, ki in A/m, I_max = ``integral_limit_a``). Anti-windup: the integral does not
grow while the output is saturated in the direction of the error. Positive current drives
forward; a negative current brakes a vehicle moving forward.

``ramp_toward`` moves a reference toward a target at a bounded rate: the stop (safety
``stop_decel_m_s2``) and the e-stop (``estop_decel_m_s2``, IEC 60204-1 category 1: brake
while balancing, then cut power) ramp the speed reference to zero with it.
Element-wise on floats or arrays; pure.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import cast

from core.config import SpeedPI
from core.control.balance import ArrayLike, Num, clip, where


@dataclass(frozen=True, slots=True)
class SpeedPiGains:
    kp_a_s_m: float
    ki_a_m: float
    integral_limit_a: float
    max_current_a: float

    @classmethod
    def from_config(cls, pi: SpeedPI, max_current_a: float) -> SpeedPiGains:
        return cls(kp_a_s_m=pi.kp, ki_a_m=pi.ki, integral_limit_a=pi.integral_limit_a, max_current_a=max_current_a)


def speed_pi_step(
    integral_a: Num, speed_ref_m_s: ArrayLike, speed_m_s: ArrayLike, dt_s: float, gains: SpeedPiGains
) -> tuple[Num, Num]:
    """(new integral (A), current set-point (A)) of one PI step of dt_s seconds."""
    e = speed_ref_m_s - speed_m_s
    integral = integral_a
    raw = gains.kp_a_s_m * e + integral
    saturated_same_way = ((raw >= gains.max_current_a) & (e > 0)) | ((raw <= -gains.max_current_a) & (e < 0))
    grown = where(saturated_same_way, integral, integral + gains.ki_a_m * e * dt_s)
    new_integral = clip(grown, -gains.integral_limit_a, gains.integral_limit_a)
    current = clip(gains.kp_a_s_m * e + new_integral, -gains.max_current_a, gains.max_current_a)
    return new_integral, current


def ramp_toward(value: Num, target: ArrayLike, max_rate: float, dt_s: float) -> Num:
    """``value`` moved toward ``target`` by at most max_rate dt_s."""
    return cast(Num, value + clip(target - value, -max_rate * dt_s, max_rate * dt_s))

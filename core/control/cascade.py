"""Cascaded roll tracking of the lean-steer vehicles: outer roll loop, inner balancing loop.

S1 appendix C.1 lists the controller of the thesis' simulations (Autobike's simulator):
"Outer loop - Roll Tracking: P 1.3, I 0, D 0; Inner loop - Balancing: P 3, I 0, D 0".
An inner loop with only a P on the roll ANGLE would command delta_dot = 3 (phi_ref - phi)
with no damping and could never balance, so the inner loop acts on the roll RATE, as in
Autobike's Simulink balancing block:

    outer (roll tracking)   phi_dot_ref = outer_kp (phi_ref - phi)              (rad/s)
    inner (balancing)       delta_dot   = inner_kp (phi_dot_ref - phi_dot) - inner_kd phi_dot

phi_ref comes from the operator or from the path tracker (``core.control.path``) and is
clipped to +-max_roll_ref. ``inner_kd`` is extra roll-rate damping on top of the inner P
(0 in the thesis' simulations). The cascade equals the balancing PD of
``core.control.balance`` with Kp = inner_kp outer_kp and Kd = inner_kp + inner_kd
(``equivalent_pd``): with the thesis' P 1.3 / P 3 that is Kp = 3.9 /s, Kd = 3, and the
thesis' appendix C.2 "P" and "D" are outer_kp and inner_kp ("the bike has P = 1.3, D = 3").

Units: outer_kp 1/s, inner_kp and inner_kd dimensionless (rad/s of steer rate per rad/s).
Element-wise on floats or arrays; pure.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import cast

from core.config import RollTracking
from core.control.balance import ArrayLike, Num, PdGains, clip


@dataclass(frozen=True, slots=True)
class CascadeGains:
    """Cascade gains; the three gains may be arrays of one per vehicle (batch sweeps)."""

    outer_kp_1_s: ArrayLike
    inner_kp: ArrayLike
    inner_kd: ArrayLike
    max_roll_ref_rad: float

    @classmethod
    def from_config(cls, rt: RollTracking) -> CascadeGains:
        return cls(
            outer_kp_1_s=rt.outer_kp,
            inner_kp=rt.inner_kp,
            inner_kd=rt.inner_kd,
            max_roll_ref_rad=math.radians(rt.max_roll_ref_deg),
        )


def equivalent_pd(gains: CascadeGains) -> PdGains:
    """The balancing PD the cascade equals: Kp = inner_kp outer_kp, Kd = inner_kp + inner_kd."""
    return PdGains(kp_1_s=gains.inner_kp * gains.outer_kp_1_s, kd=gains.inner_kp + gains.inner_kd)


def clip_roll_ref(roll_ref_rad: Num, max_roll_ref_rad: float) -> Num:
    return cast(Num, clip(roll_ref_rad, -max_roll_ref_rad, max_roll_ref_rad))


def cascade_steer_rate(
    roll_rad: Num, roll_rate_rad_s: ArrayLike, roll_ref_rad: ArrayLike, gains: CascadeGains
) -> tuple[Num, Num]:
    """(delta_dot (rad/s), phi_dot_ref (rad/s)) of the cascade for a roll reference (rad)."""
    ref = clip(roll_ref_rad, -gains.max_roll_ref_rad, gains.max_roll_ref_rad)
    rate_ref = gains.outer_kp_1_s * (ref - roll_rad)
    steer_rate = gains.inner_kp * (rate_ref - roll_rate_rad_s) - gains.inner_kd * roll_rate_rad_s
    return cast(Num, steer_rate), cast(Num, rate_ref)

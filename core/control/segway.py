"""Controllers of the two-wheeled balancing scooter (S0, ASAC 2011): pole placement, backstepping, turning.

State x = [theta, theta_dot, x, x_dot] (rad, rad/s, m, m/s) as S0's x1..x4; input the total
wheel torque C = C_L + C_R (N m, positive driving forward); ``core.models.segway`` gives the
model (re-derived S0 eq. (1)-(4)).

Pole placement (S0 sec. IV.A). C = -K (x - x_ref) with K from Ackermann's formula for the
linear model (A, B) and the configured poles (S0: -0.7 +- 1i, -8.2 +- 3i), computed by
python-control's ``acker``. Forward/backward by a speed command: x_ref = [0, 0, p_ref,
v_ref] with p_ref the integral of v_ref (the controller's state).

Backstepping pitch tracking (S0 sec. IV.B, eq. (5)-(16)). With the model written as
theta_ddot = f(theta, theta_dot) + g1(theta) C (S0's f1 + f2 and g1, here taken from the
re-derived model: f = theta_ddot at C = 0, g1 = its change per N m, exact because the model
is affine in C):

    e1 = theta_ref - theta,  z1 = integral of e1,  alpha = k1 e1 + c1 z1 + theta_ref_dot,
    e2 = alpha - theta_dot,
    C = [(1 + c1 - k1^2) e1 + (k1 + k2) e2 - k1 c1 z1 + theta_ref_ddot - f] / g1   (16)

which gives e1_dot = -k1 e1 - c1 z1 + e2 and e2_dot = -k2 e2 - e1, so V2 = c1 z1^2/2 +
e1^2/2 + e2^2/2 has V2_dot = -k1 e1^2 - k2 e2^2 (S0 eq. (15)). S0: k1 = 20, k2 = 5, c1 = 0.2.
The references' derivatives are taken as 0 (a step in theta_ref, S0 figs. 10-11, or the
slow outer loop below). Backstepping alone regulates pitch, not position: forward and
backward come from a pitch reference, which the outer loop makes from the speed command
and the position error (``backstepping.position_kp``, ``velocity_kp``; 0 in S0):

    theta_ref = position_kp (p_ref - p) + velocity_kp (v_ref - v),  clipped to +-max_pitch_ref.

Turning by the wheel-torque difference (S0: yaw from C_R - C_L over the track width): a
yaw-rate loop dC = k_yaw (psi_dot_ref - psi_dot), psi_dot_ref = -turn * max_yaw_rate
(turn +1 = full right = clockwise), k_yaw = 2 R J_psi / (D tau_yaw) so that the yaw rate
settles with time constant tau_yaw; C_L = C/2 - dC/2, C_R = C/2 + dC/2, each clipped to
the wheel's torque limit.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import Any, cast

import numpy as np

from core.config import Backstepping, PolePlacement
from core.control.balance import ArrayLike, FloatArray, Num, clip
from core.control.linear import acker
from core.models.segway import SegwayParams, segway_linearization, segway_terms

DEFAULT_MAX_YAW_RATE_RAD_S = 1.0
"""Yaw rate of a full turn command (ours; S0 gives none)."""
DEFAULT_YAW_TIME_CONSTANT_S = 0.25
"""Time constant of the yaw-rate loop (ours)."""
S0_PRINTED_KOPT = (-44.6979, -51.6130, -408.7307, -77.7115)
"""S0 sec. IV.A, table I: the printed 'optimal gain' of the pole-placement controller."""


def configured_poles(pp: PolePlacement) -> list[complex]:
    """The configured [re, im] pairs as complex poles (1/s)."""
    return [complex(re, im) for re, im in pp.poles]


def ackermann_gain(A: FloatArray, B: FloatArray, poles: list[complex]) -> FloatArray:
    """K (1 x n) with eig(A - B K) = poles, by Ackermann's formula (as python-control's ``acker``)."""
    return acker(A, B, poles).reshape(1, -1)


def pole_placement_gain(params: SegwayParams, pp: PolePlacement) -> FloatArray:
    """K for the segway's linearization and the configured poles."""
    A, B = segway_linearization(params)
    return ackermann_gain(A, B, configured_poles(pp))


def pole_placement_torque(x: ArrayLike, x_ref: ArrayLike, K: FloatArray) -> FloatArray:
    """C = -K (x - x_ref) (N m) for states of shape (4,) or (N, 4)."""
    e = np.asarray(x, dtype=np.float64) - np.asarray(x_ref, dtype=np.float64)
    return np.asarray(-(e @ K[0]), dtype=np.float64)


@dataclass(frozen=True, slots=True)
class KoptCheck:
    """One reading of the printed gain: the state order it assumes, its signs, the poles it gives."""

    order: tuple[int, ...]
    signs: tuple[int, ...]
    poles: tuple[complex, ...]

    @property
    def stable(self) -> bool:
        return max(p.real for p in self.poles) < 0.0


def printed_kopt_readings(A: FloatArray, B: FloatArray, kopt: tuple[float, ...] = S0_PRINTED_KOPT) -> list[KoptCheck]:
    """Closed-loop poles of u = -K x for every ordering and sign pattern of the printed Kopt.

    ``order[i]`` is the index of the printed entry used as the gain of state i.
    """
    k0 = np.asarray(kopt, dtype=np.float64)
    n = len(k0)
    out = []
    for order in itertools.permutations(range(n)):
        for signs in itertools.product((1, -1), repeat=n):
            K = (k0[list(order)] * np.asarray(signs)).reshape(1, n)
            ev = np.linalg.eigvals(A - B @ K)
            out.append(KoptCheck(order=tuple(order), signs=tuple(signs), poles=tuple(complex(e) for e in ev)))
    return out


# --------------------------------------------------------------------------- backstepping


@dataclass(frozen=True, slots=True)
class BacksteppingGains:
    k1: float
    k2: float
    c1: float
    position_kp: float
    velocity_kp: float
    max_pitch_ref_rad: float
    z1_limit: float = 1.0  # rad s: bound on the integral state (ours; S0 has none)

    @classmethod
    def from_config(cls, bs: Backstepping, max_pitch_ref_rad: float) -> BacksteppingGains:
        return cls(
            k1=bs.k1,
            k2=bs.k2,
            c1=bs.c1,
            position_kp=bs.position_kp,
            velocity_kp=bs.velocity_kp,
            max_pitch_ref_rad=max_pitch_ref_rad,
        )


def pitch_dynamics_affine(
    theta: Num, theta_dot: ArrayLike, params: SegwayParams
) -> tuple[Num, Num]:
    """(f, g1) with theta_ddot = f + g1 C, from the model (S0's f1 + f2 and g1; 1/s^2, 1/(N m s^2))."""
    xp: Any = math if isinstance(theta, float) and isinstance(theta_dot, float) else np
    f0, _ = segway_terms(theta, theta_dot, 0.0, 0.0, params, xp)
    f1, _ = segway_terms(theta, theta_dot, 1.0, 0.0, params, xp)
    return cast(Num, f0), cast(Num, f1 - f0)


def backstepping_step(
    z1: ArrayLike,
    theta: Num,
    theta_dot: ArrayLike,
    theta_ref: ArrayLike,
    dt_s: float,
    gains: BacksteppingGains,
    params: SegwayParams,
) -> tuple[Num, Num]:
    """(new z1 (rad s), torque C (N m)) of S0 eq. (16) for one control period of dt_s seconds."""
    th, thd, z = theta, theta_dot, z1
    e1 = theta_ref - th
    k1, k2, c1 = gains.k1, gains.k2, gains.c1
    e2 = k1 * e1 + c1 * z - thd
    f, g1 = pitch_dynamics_affine(th, thd, params)
    torque: Any = ((1.0 + c1 - k1 * k1) * e1 + (k1 + k2) * e2 - k1 * c1 * z - f) / g1
    new_z: Any = clip(z + e1 * dt_s, -gains.z1_limit, gains.z1_limit)
    return cast(Num, new_z), cast(Num, torque)


def pitch_reference(
    position_ref_m: Num,
    position_m: ArrayLike,
    speed_ref_m_s: ArrayLike,
    speed_m_s: ArrayLike,
    gains: BacksteppingGains,
) -> Num:
    """theta_ref = position_kp (p_ref - p) + velocity_kp (v_ref - v), clipped (rad)."""
    ref = gains.position_kp * (position_ref_m - position_m) + gains.velocity_kp * (speed_ref_m_s - speed_m_s)
    return cast(Num, clip(ref, -gains.max_pitch_ref_rad, gains.max_pitch_ref_rad))


# --------------------------------------------------------------------------- turning


@dataclass(frozen=True, slots=True)
class TurnParams:
    k_yaw_nm_s: float
    max_yaw_rate_rad_s: float
    max_wheel_torque_nm: float

    @classmethod
    def build(
        cls,
        params: SegwayParams,
        max_wheel_torque_nm: float,
        max_yaw_rate_rad_s: float = DEFAULT_MAX_YAW_RATE_RAD_S,
        time_constant_s: float = DEFAULT_YAW_TIME_CONSTANT_S,
    ) -> TurnParams:
        k = 2.0 * params.R * params.yaw_inertia / (params.D * time_constant_s)
        return cls(k_yaw_nm_s=k, max_yaw_rate_rad_s=max_yaw_rate_rad_s, max_wheel_torque_nm=max_wheel_torque_nm)


def wheel_torques(
    total_torque_nm: Num, turn: ArrayLike, yaw_rate_rad_s: ArrayLike, tp: TurnParams
) -> tuple[Num, Num, Num]:
    """(C_L, C_R, dC) (N m): the total torque split with the yaw-rate loop's difference.

    ``turn`` -1 (full left) .. 1 (full right); the difference is bounded so that it never
    takes more than the torque the balance leaves to the wheel.
    """
    c: Any = total_torque_nm
    rate_ref = -clip(turn, -1.0, 1.0) * tp.max_yaw_rate_rad_s
    diff = tp.k_yaw_nm_s * (rate_ref - yaw_rate_rad_s)
    lim = tp.max_wheel_torque_nm
    room = clip(2.0 * lim - abs(c), 0.0, math.inf)
    diff = clip(diff, -room, room)
    left: Any = clip(0.5 * (c - diff), -lim, lim)
    right: Any = clip(0.5 * (c + diff), -lim, lim)
    return left, right, cast(Num, diff)


def settle_time_constant(poles: list[complex]) -> float:
    """1 / min |Re p| (s): the slowest time constant of a pole set."""
    return 1.0 / min(abs(p.real) for p in poles) if poles else math.inf

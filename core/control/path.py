"""Path tracking of the lean-steer vehicles: an LQR on lateral and heading error (Autobike form).

The tracker works on the errors of ``core.control.trajectory.path_errors`` (e_y positive
left of the path, e_psi = psi - psi_path). Project Autobike's trajectory controller
(REFERENCE.md sec. 2; S1 eq. (7) with beta = lr/b delta_f) uses the error model

    d/dt [e_y, e_psi] = [[0, v], [0, 0]] [e_y, e_psi] + [lr v / b, v / b]^T delta_f,

with the steer angle as its input. On this vehicle the steer angle is not an input: the
path tracker hands a roll reference to the balancing loop, which steers. An LQR that
ignores that loop is too fast for it (with the e-scooter's weights 1, 1, 1 the error
poles at 2.5 m/s sit at -2.4 +- 1.2i while the balancing PD Kp = 1, Kd = 3 tracks roll with
a -0.85 /s pole, and the path loop oscillates). So the Autobike error model is extended by
the roll row and the balancing law it drives (``core.models.leansteer.roll_coefficients``,
delta_f = sin(lambda) delta):

    z = [e_y, e_psi, phi - phi_ff, phi_dot, delta - delta_ff],   u = phi_ref - phi_ff
    phi_ddot = a_phi phi + b_delta delta + b_rate delta_dot,
    delta_dot = Kp (phi_ref - phi) - Kd phi_dot      (the PD, or the cascade's equivalent PD)

and the LQR with Q = diag(q_lateral, q_heading, 0, 0, 0), R = r (``control.path_lqr``)
gives K(v), solved by python-control's ``lqr`` on a schedule of speeds 0.5 .. 15 m/s and
interpolated at the current speed (below 0.5 m/s the 0.5 m/s gains). The feed-forward of
the path's curvature kappa: the steady turn tan(delta_f,ff) = b kappa, and the roll of
that steady turn from the roll row, phi_ff = -(b_delta / a_phi) delta_ff (leaning into the
turn; below 1 m/s the 1 m/s coefficients, near the trail speed the relation degenerates).

    phi_ref = phi_ff - K(v) z.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any, cast

import numpy as np

from core.config import PathLQR
from core.control import linear as control  # python-control's lqr without its 2 s import
from core.control.balance import ArrayLike, FloatArray, PdGains
from core.control.trajectory import PathErrors
from core.models.leansteer import LeanSteerParams, roll_coefficients

SCHEDULE_SPEEDS_M_S = np.round(np.arange(0.5, 15.0001, 0.25), 6)
MIN_ROLL_CONVERSION_SPEED_M_S = 1.0
N_Z = 5


def tracking_model(speed_m_s: float, params: LeanSteerParams, inner: PdGains) -> tuple[FloatArray, FloatArray]:
    """(A, B) of z = [e_y, e_psi, phi, phi_dot, delta] with input phi_ref at speed v (m/s)."""
    v = float(speed_m_s)
    b = params.b_m
    sl = math.sin(params.lambda_rad)
    a_phi, b_delta, b_rate = roll_coefficients(v, params)
    kp, kd = inner.kp_1_s, inner.kd
    A = np.array(
        [
            [0.0, v, 0.0, 0.0, params.lr_m * v * sl / b],
            [0.0, 0.0, 0.0, 0.0, v * sl / b],
            [0.0, 0.0, 0.0, 1.0, 0.0],
            [0.0, 0.0, a_phi - b_rate * kp, -b_rate * kd, b_delta],
            [0.0, 0.0, -kp, -kd, 0.0],
        ]
    )
    B = np.array([[0.0], [0.0], [0.0], [b_rate * kp], [kp]])
    return A, B


def path_lqr_gain(speed_m_s: float, params: LeanSteerParams, weights: PathLQR, inner: PdGains) -> FloatArray:
    """K (5,) of the tracking LQR at one speed (m/s, > 0): phi_ref = phi_ff - K z."""
    if speed_m_s <= 0.0:
        raise ValueError("the path LQR needs a positive speed")
    A, B = tracking_model(speed_m_s, params, inner)
    Q = np.diag([weights.q_lateral, weights.q_heading, 0.0, 0.0, 0.0])
    K, _, _ = control.lqr(A, B, Q, np.array([[weights.r]]))
    return np.asarray(K, dtype=np.float64).ravel()


def steady_roll_per_steer(speed_m_s: float, params: LeanSteerParams) -> float:
    """phi / delta of a steady turn at speed v: -b_delta / a_phi (rad/rad)."""
    a_phi, b_delta, _ = roll_coefficients(max(float(speed_m_s), MIN_ROLL_CONVERSION_SPEED_M_S), params)
    return -b_delta / a_phi


@dataclass(frozen=True, slots=True)
class PathTracker:
    """Gain schedule K(v) (speeds x 5), steady-turn coefficients and geometry."""

    speeds_m_s: FloatArray
    gains: FloatArray
    roll_per_steer: FloatArray
    wheelbase_m: float
    sin_lambda: float
    # the schedule as Python lists, for one vehicle per call (the loop) without numpy
    _speeds: list[float] = field(init=False, repr=False, compare=False)
    _rows: list[list[float]] = field(init=False, repr=False, compare=False)
    _rps: list[float] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_speeds", [float(v) for v in self.speeds_m_s])
        object.__setattr__(self, "_rows", [[float(g) for g in row] for row in self.gains])
        object.__setattr__(self, "_rps", [float(v) for v in self.roll_per_steer])

    def _bracket(self, v: float) -> tuple[int, float]:
        """(i, w): |v| lies between speeds i and i + 1 at fraction w (np.interp's clamping)."""
        sp = self._speeds
        if v <= sp[0]:
            return 0, 0.0
        if v >= sp[-1]:
            return len(sp) - 2, 1.0
        i = bisect.bisect_right(sp, v) - 1
        return i, (v - sp[i]) / (sp[i + 1] - sp[i])

    def _scalar(self, curvature: float, speed: float) -> tuple[list[float], float, float]:
        """(K, delta_ff, phi_ff) at one speed and curvature: ``gain_at`` and ``feedforward`` in floats."""
        i, w = self._bracket(abs(speed))
        lo, hi = self._rows[i], self._rows[i + 1]
        K = [a + (b - a) * w for a, b in zip(lo, hi, strict=True)]
        rps = self._rps[i] + (self._rps[i + 1] - self._rps[i]) * w
        delta_ff = math.atan(math.tan(math.atan(self.wheelbase_m * curvature)) / self.sin_lambda)
        return K, delta_ff, rps * delta_ff

    @classmethod
    def build(cls, params: LeanSteerParams, weights: PathLQR, inner: PdGains) -> PathTracker:
        """The schedule for these parameters (cached: the 59 LQR solutions take a while)."""
        return _build_tracker(params, weights, inner)

    @classmethod
    def _solve(cls, params: LeanSteerParams, weights: PathLQR, inner: PdGains) -> PathTracker:
        gains = np.array([path_lqr_gain(float(v), params, weights, inner) for v in SCHEDULE_SPEEDS_M_S])
        rps = np.array([steady_roll_per_steer(float(v), params) for v in SCHEDULE_SPEEDS_M_S])
        return cls(
            speeds_m_s=SCHEDULE_SPEEDS_M_S.astype(np.float64),
            gains=gains,
            roll_per_steer=rps,
            wheelbase_m=params.b_m,
            sin_lambda=math.sin(params.lambda_rad),
        )

    def gain_at(self, speed_m_s: ArrayLike) -> FloatArray:
        """K interpolated at |v|, shape (..., 5)."""
        v = np.abs(np.asarray(speed_m_s, dtype=np.float64))
        return np.stack([np.interp(v, self.speeds_m_s, self.gains[:, i]) for i in range(N_Z)], axis=-1)

    def feedforward(self, curvature_1_m: ArrayLike, speed_m_s: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """(delta_ff, phi_ff) (rad) of the steady turn on curvature kappa (1/m) at speed v."""
        delta_f = np.arctan(self.wheelbase_m * np.asarray(curvature_1_m, dtype=np.float64))
        delta_ff = np.arctan(np.tan(delta_f) / self.sin_lambda)
        v = np.abs(np.asarray(speed_m_s, dtype=np.float64))
        rps = np.interp(v, self.speeds_m_s, self.roll_per_steer)
        return np.asarray(delta_ff, dtype=np.float64), np.asarray(rps * delta_ff, dtype=np.float64)


@lru_cache(maxsize=64)
def _build_tracker(params: LeanSteerParams, weights: PathLQR, inner: PdGains) -> PathTracker:
    return PathTracker._solve(params, weights, inner)


def path_tracking(
    errors: PathErrors,
    roll_rad: ArrayLike,
    roll_rate_rad_s: ArrayLike,
    steer_rad: ArrayLike,
    speed_m_s: ArrayLike,
    tracker: PathTracker,
) -> FloatArray:
    """The roll reference phi_ref (rad) for the path errors and the balancing states.

    One vehicle (float states, 0-d errors) in Python floats; many with numpy.
    """
    if isinstance(speed_m_s, float) and np.ndim(errors.lateral_m) == 0:
        return _path_tracking_scalar(errors, roll_rad, roll_rate_rad_s, steer_rad, speed_m_s, tracker)
    delta_ff, phi_ff = tracker.feedforward(errors.curvature_1_m, speed_m_s)
    K = tracker.gain_at(speed_m_s)
    z = np.stack(
        np.broadcast_arrays(
            errors.lateral_m,
            errors.heading_rad,
            np.asarray(roll_rad, dtype=np.float64) - phi_ff,
            np.asarray(roll_rate_rad_s, dtype=np.float64),
            np.asarray(steer_rad, dtype=np.float64) - delta_ff,
        ),
        axis=-1,
    )
    return np.asarray(phi_ff - np.sum(K * z, axis=-1), dtype=np.float64)


def _path_tracking_scalar(
    errors: PathErrors, roll: Any, roll_rate: Any, steer: Any, speed: float, tracker: PathTracker
) -> FloatArray:
    """``path_tracking`` of one vehicle in Python floats (a numpy float64 as result: 0-d, like the array path)."""
    K, delta_ff, phi_ff = tracker._scalar(float(errors.curvature_1_m), speed)
    z = (float(errors.lateral_m), float(errors.heading_rad), roll - phi_ff, roll_rate, steer - delta_ff)
    return cast(FloatArray, np.float64(phi_ff - sum(k * v for k, v in zip(K, z, strict=True))))

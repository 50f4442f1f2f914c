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

    phi_ref = phi_ff - K(v) z + preview.

Preview (``preview_kernel``, ``PathTracker.preview_term``). Where the curvature changes
(a rosette's petal starts: 0 -> 0.204 1/m in one 0.3 m segment) the shift of z by the
steady turn jumps with it: phi - phi_ff and delta - delta_ff are off by the whole turn at
once, and the roll reference jumps to its limit. A vehicle that leans by steering cannot
lean into a turn in no time; it has to start before the curve. The LQR's own optimal
preview does that (the tracking problem with a disturbance known ahead; e.g. Tomizuka,
"Optimal continuous finite preview problem", IEEE TAC 1975): a change of the curvature
ahead moves z by -G d(delta_ff), G = [0, 0, rps, 0, 1]^T, and its optimal response is

    preview = sum over the changes ahead of k(d / v) d(delta_ff),
    k(tau) = R^-1 B^T exp((A - B K)^T tau) P G,

d the arc length to the change, P the Riccati solution of K. Nothing in it is tuned: the
weights are the tracker's, and how far ahead it looks follows from the closed loop (the
kernel decays with its slowest poles: below 1 % of its peak after 1.2-2.7 s for the red
bike, 2.1-5.7 s for the e-scooter; at the rosette's 2.6 m/s the red bike's reaches about
3 m ahead). k(0) = K G: as the change reaches the vehicle the preview's
part hands over to the feedback without a jump. A line or a circle has nothing ahead.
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
from core.estimation.kernel import compiled
from core.models.leansteer import LeanSteerParams, roll_coefficients

SCHEDULE_SPEEDS_M_S = np.round(np.arange(0.5, 15.0001, 0.25), 6)
MIN_ROLL_CONVERSION_SPEED_M_S = 1.0
N_Z = 5
PREVIEW_DT_S = 0.02
"""Time step (s) of the tabulated preview kernel: the control period of both vehicles' tasks
at 50 Hz, a fifth of the fastest closed-loop time constant in the schedule (about 0.1 s)."""
PREVIEW_HORIZON_S = 6.0
"""How far ahead in time the kernel is tabulated: past its decay below 1 % of its peak at
every schedule speed with the shipped configs (by 2.7 s for the red bike, 5.7 s for the
e-scooter; ``tests/core/control/test_trajectory_path.py`` checks it)."""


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


def _tracking_lqr(
    speed_m_s: float, params: LeanSteerParams, weights: PathLQR, inner: PdGains
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """(K (1, 5), P (5, 5), A, B) of the tracking LQR at one speed (m/s, > 0)."""
    if speed_m_s <= 0.0:
        raise ValueError("the path LQR needs a positive speed")
    A, B = tracking_model(speed_m_s, params, inner)
    Q = np.diag([weights.q_lateral, weights.q_heading, 0.0, 0.0, 0.0])
    K, P, _ = control.lqr(A, B, Q, np.array([[weights.r]]))
    return np.asarray(K, dtype=np.float64), np.asarray(P, dtype=np.float64), A, B


def path_lqr_gain(speed_m_s: float, params: LeanSteerParams, weights: PathLQR, inner: PdGains) -> FloatArray:
    """K (5,) of the tracking LQR at one speed (m/s, > 0): phi_ref = phi_ff - K z."""
    return _tracking_lqr(speed_m_s, params, weights, inner)[0].ravel()


def preview_kernel(speed_m_s: float, params: LeanSteerParams, weights: PathLQR, inner: PdGains) -> FloatArray:
    """k(tau) (rad of phi_ref per rad of delta_ff) at tau = 0, PREVIEW_DT_S, ... PREVIEW_HORIZON_S.

    The optimal preview (the LQR's own, for a disturbance known ahead: z' = A z + B u + G w
    gives u = -K z - R^-1 B^T g, g(t) = int_0^inf exp(Ac^T tau) P G w(t + tau) dtau, Ac = A - B K)
    of the path's curvature. z shifts with the steady turn of the curvature where the
    vehicle is, s = [0, 0, phi_ff, 0, delta_ff] = [0, 0, rps, 0, 1] delta_ff, so a change of
    the curvature ahead enters as w = -d(delta_ff)/dt along G = [0, 0, rps, 0, 1]^T:

        phi_ref += int_0^inf k(tau) d(delta_ff)(t + tau),   k(tau) = R^-1 B^T exp(Ac^T tau) P G.

    k(0) = K G: as a change reaches the vehicle the preview hands over to the feedback on z
    without a jump. It decays with the slowest closed-loop pole.
    """
    return _preview_kernel(speed_m_s, params, weights.r, *_tracking_lqr(speed_m_s, params, weights, inner))


def _preview_kernel(
    speed_m_s: float, params: LeanSteerParams, r: float, K: FloatArray, P: FloatArray, A: FloatArray, B: FloatArray
) -> FloatArray:
    Ac = A - B @ K
    g = np.zeros(N_Z)
    g[2], g[4] = steady_roll_per_steer(speed_m_s, params), 1.0
    # exp(Ac^T tau) P g on the whole tau grid through Ac's eigenvectors (its poles are
    # distinct: the LQR's; a test checks against expm)
    lam, vec = np.linalg.eig(Ac.T)
    coef = np.linalg.solve(vec, P @ g)
    tau = np.arange(round(PREVIEW_HORIZON_S / PREVIEW_DT_S) + 1) * PREVIEW_DT_S
    bv = B[:, 0] @ vec
    return np.asarray(np.real(np.exp(np.outer(tau, lam)) @ (bv * coef)) / r, dtype=np.float64)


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
    preview: FloatArray  # speeds x preview kernel samples (``preview_kernel``)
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

    def _scalar(self, curvature: float, speed: float) -> tuple[tuple[float, float, float, float, float], float, float]:
        """(K, delta_ff, phi_ff) at one speed and curvature: ``gain_at`` and ``feedforward`` in floats."""
        i, w = self._bracket(abs(speed))
        rps_ = self._rps
        (a0, a1, a2, a3, a4), (b0, b1, b2, b3, b4) = self._rows[i], self._rows[i + 1]
        K = (a0 + (b0 - a0) * w, a1 + (b1 - a1) * w, a2 + (b2 - a2) * w, a3 + (b3 - a3) * w, a4 + (b4 - a4) * w)
        rps = rps_[i] + (rps_[i + 1] - rps_[i]) * w
        delta_ff = math.atan(math.tan(math.atan(self.wheelbase_m * curvature)) / self.sin_lambda)
        return K, delta_ff, rps * delta_ff

    @classmethod
    def build(cls, params: LeanSteerParams, weights: PathLQR, inner: PdGains) -> PathTracker:
        """The schedule for these parameters (cached: the 59 LQR solutions take a while)."""
        return _build_tracker(params, weights, inner)

    @classmethod
    def _solve(cls, params: LeanSteerParams, weights: PathLQR, inner: PdGains) -> PathTracker:
        solved = [_tracking_lqr(float(v), params, weights, inner) for v in SCHEDULE_SPEEDS_M_S]
        gains = np.array([K.ravel() for K, _, _, _ in solved])
        rps = np.array([steady_roll_per_steer(float(v), params) for v in SCHEDULE_SPEEDS_M_S])
        preview = np.array(
            [
                _preview_kernel(float(v), params, weights.r, *lqr)
                for v, lqr in zip(SCHEDULE_SPEEDS_M_S, solved, strict=True)
            ]
        )
        tracker = cls(
            speeds_m_s=SCHEDULE_SPEEDS_M_S.astype(np.float64),
            gains=gains,
            roll_per_steer=rps,
            wheelbase_m=params.b_m,
            sin_lambda=math.sin(params.lambda_rad),
            preview=preview,
        )
        # load (or compile) the preview's kernel now, where a pipeline is made, not in a control cycle
        tracker._preview_scalar(0.0, np.array([0.1]), np.array([1.0]), 1.0)
        return tracker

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

    def preview_term(self, errors: PathErrors, speed_m_s: ArrayLike) -> FloatArray:
        """The preview's part of phi_ref (rad): sum over the curvature changes ahead of k(tau) d(delta_ff).

        A change of the curvature from one segment to the next, ``errors.ahead_m`` ahead,
        comes at tau = distance / v and is weighted by the kernel there (0 beyond
        ``PREVIEW_HORIZON_S``); zero without ``errors.curvature_ahead_1_m`` (a line or a circle).
        """
        if errors.curvature_ahead_1_m is None or errors.ahead_m is None:
            return np.zeros(np.shape(errors.lateral_m))
        ahead = errors.curvature_ahead_1_m
        before = np.concatenate([np.asarray(errors.curvature_1_m)[..., None], ahead[..., :-1]], axis=-1)
        scale = self.wheelbase_m / self.sin_lambda
        d_ff = np.arctan(scale * ahead) - np.arctan(scale * before)
        v = np.maximum(np.abs(np.asarray(speed_m_s, dtype=np.float64)), 1e-6)
        # the kernel at |v| (linear between the schedule's speeds, clamped at its ends) ...
        sp = self.speeds_m_s
        i = np.clip(np.searchsorted(sp, v, side="right") - 1, 0, len(sp) - 2)
        w = np.clip((v - sp[i]) / (sp[i + 1] - sp[i]), 0.0, 1.0)[..., None]
        kern = self.preview[i] * (1.0 - w) + self.preview[i + 1] * w  # (..., n_tau)
        # ... at the arrival times of the changes
        last = kern.shape[-1] - 1
        pos = np.maximum(errors.ahead_m, 0.0) / (v[..., None] * PREVIEW_DT_S)
        j = np.minimum(pos.astype(np.int64), last)
        f = pos - j
        k0 = np.take_along_axis(kern, j, axis=-1)
        k = k0 + (np.take_along_axis(kern, np.minimum(j + 1, last), axis=-1) - k0) * f
        k = np.where(pos <= last, k, 0.0)
        return np.asarray(np.sum(k * d_ff, axis=-1), dtype=np.float64)

    def _preview_scalar(self, curvature: float, ahead: FloatArray, ahead_m: FloatArray, speed: float) -> float:
        """``preview_term`` of one vehicle: only the changes there are (a table's arcs have none inside).

        The terms come from the compiled ``_preview_terms``; their sum is numpy's dot product
        (as it was before the terms were compiled: its order of summation is the BLAS one).
        """
        v = max(abs(speed), 1e-6)
        i, w = self._bracket(v)
        k, d = np.empty(len(ahead)), np.empty(len(ahead))
        n = _preview_terms(
            float(curvature), ahead, ahead_m, 1.0 / (v * PREVIEW_DT_S), self.preview, i, w,
            self.wheelbase_m / self.sin_lambda, k, d,
        )
        return float(k[:n] @ d[:n]) if n else 0.0


@compiled
def _preview_terms(
    curvature: float,
    ahead: FloatArray,
    ahead_m: FloatArray,
    per_sample: float,
    preview: FloatArray,
    i: int,
    w: float,
    scale: float,
    k: FloatArray,
    d: FloatArray,
) -> int:
    """The preview's terms of one vehicle: n, with k[:n] the kernel at each curvature change
    ahead and d[:n] its change of delta_ff (``preview_term``'s sum is k[:n] @ d[:n]).

    The changes in order along the path: where the curvature differs from the one before
    (``curvature`` here, then ``ahead``), ``ahead_m`` ahead, at kernel sample
    ``max(ahead_m, 0) * per_sample`` (per_sample = 1 / (v PREVIEW_DT_S)), kept if before the
    kernel's last sample. The kernel: rows ``i``, ``i + 1`` of ``preview`` (the schedule's
    speeds around v) linear between samples, then between the rows at fraction ``w``;
    d = atan(scale kappa_after) - atan(scale kappa_before), scale = b / sin(lambda); atan is
    libm's, as numpy's ``arctan`` of the former numpy version was on x86 without AVX-512
    (with it, numpy takes SVML's, which may differ in the last bit).
    """
    last = preview.shape[1] - 1
    n = 0
    before = curvature
    # atan(scale before), when the last change kept computed it as its atan(scale after)
    # (a sampled curve changes at every segment); kept over equal curvatures, where it is
    # the same but for the sign of a zero, which changes no difference of a change
    atan_before, known = 0.0, False
    for m in range(ahead.shape[0]):
        after = ahead[m]
        if after != before:
            known_next = False
            a = ahead_m[m]
            pos = (a if (a >= 0.0 or a != a) else 0.0) * per_sample  # np.maximum(a, 0.0): NaN stays
            if pos < last:
                j = int(pos)
                f = pos - j
                lo0, lo1, hi0, hi1 = preview[i, j], preview[i, j + 1], preview[i + 1, j], preview[i + 1, j + 1]
                k_lo = lo0 + (lo1 - lo0) * f
                k_hi = hi0 + (hi1 - hi0) * f
                k[n] = k_lo + (k_hi - k_lo) * w
                atan_after = math.atan(after * scale)
                d[n] = atan_after - (atan_before if known else math.atan(before * scale))
                n += 1
                atan_before, known_next = atan_after, True
            known = known_next
        before = after
    return n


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
    if isinstance(speed_m_s, float) and (isinstance(errors.lateral_m, float) or np.ndim(errors.lateral_m) == 0):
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
    ref = phi_ff - np.sum(K * z, axis=-1)
    if errors.curvature_ahead_1_m is not None:
        ref = ref + tracker.preview_term(errors, speed_m_s)
    return np.asarray(ref, dtype=np.float64)


def _path_tracking_scalar(
    errors: PathErrors, roll: Any, roll_rate: Any, steer: Any, speed: float, tracker: PathTracker
) -> FloatArray:
    """``path_tracking`` of one vehicle in Python floats (a float as result: 0-d, like the array path's)."""
    curvature = float(errors.curvature_1_m)
    (k0, k1, k2, k3, k4), delta_ff, phi_ff = tracker._scalar(curvature, speed)
    # phi_ff - K z, z = (e_y, e_psi, phi - phi_ff, phi_dot, delta - delta_ff), summed in z's order
    ref = phi_ff - (
        k0 * float(errors.lateral_m) + k1 * float(errors.heading_rad) + k2 * (roll - phi_ff) + k3 * roll_rate
        + k4 * (steer - delta_ff)
    )
    if errors.curvature_ahead_1_m is not None and errors.ahead_m is not None:
        ref += tracker._preview_scalar(curvature, errors.curvature_ahead_1_m, errors.ahead_m, speed)
    return cast(FloatArray, ref)

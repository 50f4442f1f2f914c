"""Batch simulation: many scenarios at once, vectorized over scenarios with numpy, fixed-step RK4.

For sweeps (speeds, gains, initial conditions): N scenarios advance together as state
arrays of shape (N, n), under a vectorized feedback ``controller(t_s, x) -> u`` with x of
shape (N, n) and u of shape (N, m), called every ``control_period_s`` and held in between
(zero-order hold; the default calls it at every physics step). The plant is the pure model
of ``core.models`` (no sensors, no actuator lag: the controller sees the true state), the
same right-hand side the device-level ``SimWorld`` integrates.

Models (``model=``):

- ``"leansteer"``: x = [X, Y, ψ, φ, φ̇, δ, v] (``core.models.leansteer``), u = [δ̇, a]
  (rad/s, m/s²) or just [δ̇] (a = 0: constant speed);
- ``"segway"``: x = [θ, θ̇, x, ẋ, ψ, ψ̇, X, Y] (``core.models.segway``), u = [C_L, C_R] (N m);
- ``"segway-s0"``: x = [θ, θ̇, x, ẋ], u = [C] with C = C_L + C_R (N m).

A scenario whose roll (lean-steer) or pitch (segway) reaches ``fall_angle_rad`` has fallen:
its state is frozen there and ``fall_time_s`` records when. ``force_n`` is a disturbance at
the CoM (N: lean-steer to the left, segway forward): a scalar, an (N,) array, or a
callable ``force_n(t_s) -> (N,)``.

Example, a speed sweep of the balancing PD (36 speeds, 20 s at 1 kHz)::

    speeds = np.linspace(0.5, 9.25, 36)
    x0 = leansteer_initial_states(speeds, roll_rad=np.radians(2))
    res = simulate_batch("leansteer", params, x0,
                         lambda t, x: -(kp * x[:, 3:4] + kd * x[:, 4:5]), duration_s=20)
    stable = ~res.fallen & (np.abs(res.x[-1, :, 3]) < 1e-3)
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from core.models import leansteer as ls
from core.models import segway as sg
from core.models.leansteer import (
    LeanSteerParams,
    leansteer_planar_rates,
    leansteer_roll_acceleration,
    leansteer_steer_terms,
)
from core.models.segway import SegwayParams, segway_terms

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
Controller = Callable[[float, FloatArray], ArrayLike]
"""``controller(t_s, x) -> u``: x of shape (N, n), u of shape (N, m) (or broadcastable to it)."""
BatchModel = Literal["leansteer", "segway", "segway-s0"]

DEFAULT_FALL_ANGLE_RAD = {
    "leansteer": math.radians(70.0),
    "segway": math.radians(50.0),
    "segway-s0": math.radians(50.0),
}


@dataclass(frozen=True)
class BatchResult:
    """Trajectories of N scenarios.

    t_s (K,) recording times (s); x (K, N, n) states at those times; u (K, N, m) the inputs
    applied from each recording time on; max_abs (N, n) the largest |x| over every physics
    step; fallen (N,) and fall_time_s (N,) (NaN where the scenario did not fall).
    """

    model: BatchModel
    t_s: FloatArray
    x: FloatArray
    u: FloatArray
    max_abs: FloatArray
    fallen: BoolArray
    fall_time_s: FloatArray
    state_names: tuple[str, ...]
    input_names: tuple[str, ...]

    @property
    def final(self) -> FloatArray:
        """States at the end of the run, shape (N, n)."""
        return np.asarray(self.x[-1])

    def state(self, name: str) -> FloatArray:
        """One state over time, shape (K, N), by its name (e.g. ``"roll_rad"``)."""
        return np.asarray(self.x[:, :, self.state_names.index(name)])


def leansteer_initial_states(
    speeds_m_s: ArrayLike, roll_rad: ArrayLike = 0.0, roll_rate_rad_s: ArrayLike = 0.0, steer_rad: ArrayLike = 0.0
) -> FloatArray:
    """x0 of shape (N, 7) for the speeds given (m/s), other entries broadcast (rad, rad/s)."""
    v = np.atleast_1d(np.asarray(speeds_m_s, dtype=float))
    x0 = np.zeros((v.size, ls.N_STATES))
    x0[:, ls.IV] = v
    x0[:, ls.IPHI] = roll_rad
    x0[:, ls.IPHI_DOT] = roll_rate_rad_s
    x0[:, ls.IDELTA] = steer_rad
    return x0


def _force_fn(force_n: float | ArrayLike | Callable[[float], ArrayLike] | None, n: int) -> Callable[[float], object]:
    if force_n is None:
        return lambda t: 0.0
    if callable(force_n):
        fn = force_n
        return lambda t: np.broadcast_to(np.asarray(fn(t), dtype=float), (n,))
    arr = np.asarray(force_n, dtype=float)
    if arr.ndim == 0:
        value = float(arr)
        return lambda t: value
    fixed = np.broadcast_to(arr, (n,)).copy()
    return lambda t: fixed


def simulate_batch(
    model: BatchModel,
    params: LeanSteerParams | SegwayParams,
    x0: ArrayLike,
    controller: Controller | None = None,
    *,
    duration_s: float,
    dt_s: float = 1e-3,
    control_period_s: float | None = None,
    record_period_s: float | None = None,
    force_n: float | ArrayLike | Callable[[float], ArrayLike] | None = None,
    fall_angle_rad: float | None = None,
) -> BatchResult:
    """Run N scenarios for ``duration_s`` with fixed-step RK4 of ``dt_s`` (s); see the module docstring.

    ``control_period_s`` None calls the controller every step; ``record_period_s`` None
    records every control period (a value of ``math.inf`` keeps only the first and last).
    Both are rounded to whole physics steps.
    """
    if duration_s < 0 or dt_s <= 0:
        raise ValueError("duration_s must be >= 0 and dt_s > 0")
    x = np.array(x0, dtype=float, ndmin=2)
    n_scen, n_states = x.shape
    expected = {"leansteer": ls.N_STATES, "segway": sg.N_STATES, "segway-s0": 4}[model]
    if n_states != expected:
        raise ValueError(f"model {model!r} has {expected} states, x0 has {n_states}")
    if model == "leansteer" and not isinstance(params, LeanSteerParams):
        raise TypeError("model 'leansteer' needs LeanSteerParams")
    if model != "leansteer" and not isinstance(params, SegwayParams):
        raise TypeError(f"model {model!r} needs SegwayParams")
    n_inputs = {"leansteer": 2, "segway": 2, "segway-s0": 1}[model]
    n_steps = round(duration_s / dt_s)
    ctrl_every = 1 if control_period_s is None else max(1, round(control_period_s / dt_s))
    rec_every = ctrl_every if record_period_s is None else (
        n_steps + 1 if math.isinf(record_period_s) else max(1, round(record_period_s / dt_s))
    )
    fall = DEFAULT_FALL_ANGLE_RAD[model] if fall_angle_rad is None else fall_angle_rad
    tilt = ls.IPHI if model == "leansteer" else sg.ITHETA
    force = _force_fn(force_n, n_scen)

    # Internally the state is (n, N): each state a contiguous row.
    xs = np.ascontiguousarray(x.T)
    u = np.zeros((n_inputs, n_scen))
    rec_idx = list(range(0, n_steps + 1, rec_every))
    if rec_idx[-1] != n_steps:
        rec_idx.append(n_steps)
    t_rec = np.array(rec_idx, dtype=float) * dt_s
    x_rec = np.empty((len(rec_idx), n_scen, n_states))
    u_rec = np.zeros((len(rec_idx), n_scen, n_inputs))
    max_abs = np.abs(xs)
    fallen = np.abs(xs[tilt]) >= fall
    fall_time = np.where(fallen, 0.0, np.nan)
    any_fallen = bool(fallen.any())
    step: Callable[[FloatArray, FloatArray, object, float], FloatArray]
    if isinstance(params, LeanSteerParams):
        lp = params
        step = lambda xs, u, f, h: _leansteer_step(xs, u, f, lp, h)  # noqa: E731
    elif model == "segway":
        sp = params
        step = lambda xs, u, f, h: _segway_step(xs, u, f, sp, h)  # noqa: E731
    else:
        sp0 = params
        step = lambda xs, u, f, h: _segway_s0_step(xs, u, f, sp0, h)  # noqa: E731

    r = 0
    for k in range(n_steps + 1):
        t = k * dt_s
        if k % ctrl_every == 0 and k < n_steps:
            u = _inputs(controller, t, xs, n_inputs, n_scen)
        if rec_idx[r] == k:
            x_rec[r] = xs.T
            u_rec[r] = u.T
            r += 1
            if k == n_steps:
                break
        x_new = step(xs, u, force(t), dt_s)
        newly = np.abs(x_new[tilt]) >= fall
        if any_fallen:
            newly &= ~fallen
        if newly.any():
            # These fall during this step: they stay at the fall angle, at rest in tilt.
            x_new[tilt, newly] = np.copysign(fall, x_new[tilt, newly])
            x_new[tilt + 1, newly] = 0.0
            fall_time[newly] = t + dt_s
            if any_fallen:
                x_new = np.where(fallen, xs, x_new)
            fallen |= newly
            any_fallen = True
        elif any_fallen:
            x_new = np.where(fallen, xs, x_new)
        xs = x_new
        np.maximum(max_abs, np.abs(xs), out=max_abs)

    names = {"leansteer": ls.STATE_NAMES, "segway": sg.STATE_NAMES, "segway-s0": sg.STATE_NAMES[:4]}[model]
    inputs = {"leansteer": ls.INPUT_NAMES, "segway": sg.INPUT_NAMES, "segway-s0": ("torque_nm",)}[model]
    return BatchResult(
        model=model, t_s=t_rec, x=x_rec, u=u_rec, max_abs=max_abs.T.copy(), fallen=fallen,
        fall_time_s=fall_time, state_names=names, input_names=inputs,
    )


def _inputs(controller: Controller | None, t: float, xs: FloatArray, m: int, n: int) -> FloatArray:
    """The controller's u as (m, N); a narrower u (e.g. lean-steer [δ̇] only) is padded with zeros."""
    if controller is None:
        return np.zeros((m, n))
    u = np.asarray(controller(t, xs.T), dtype=float)
    if u.shape == (n, m):
        return np.ascontiguousarray(u.T)
    out = np.zeros((m, n))
    if u.shape == (n, 1):
        out[0] = u[:, 0]
        return out
    if u.ndim == 0:
        u = u.reshape(1, 1)
    elif u.ndim == 1:
        # One value per scenario (a single input), or one input vector for all scenarios.
        u = u.reshape(n, 1) if u.size == n else u.reshape(1, -1)
    if u.shape[-1] > m:
        raise ValueError(f"the controller returned {u.shape[-1]} inputs, the model takes {m}")
    out[: u.shape[-1]] = np.broadcast_to(u, (n, u.shape[-1])).T
    return out


_STAGE_TIMES = np.array([0.0, 0.5, 1.0])[:, None]  # δ and v at the step's start, middle, end
_SIMPSON = np.array([1.0, 2.0, 2.0, 1.0])
_STAGE_OF = np.array([0, 1, 1, 2])  # RK4 stage k sees δ and v at _STAGE_TIMES[_STAGE_OF[k]]


def _leansteer_step(xs: FloatArray, u: FloatArray, force: object, p: LeanSteerParams, h: float) -> FloatArray:
    """One RK4 step of the lean-steer model on (7, N) states with inputs held over the step.

    δ and v move linearly over the step (their rates are the held inputs), and ψ̇ depends
    on δ and v only, so everything but the roll is known for all four stages up front:
    ``leansteer_steer_terms`` is evaluated once on the (3, N) stack of δ, v at the start,
    middle and end of the step, ``leansteer_planar_rates`` once on the (4, N) stack of the
    stages' headings; only ``leansteer_roll_acceleration`` runs stage by stage.
    """
    rate, accel_row = u[0], u[1]
    X, Y, psi, phi, phid, delta, v = xs
    times = h * _STAGE_TIMES
    deltas = delta + times * rate
    if accel_row.any():
        accel: object = accel_row
        speeds = v + times * accel_row
    else:
        accel = 0.0
        speeds = np.broadcast_to(v, deltas.shape)
    st = leansteer_steer_terms(deltas, speeds, rate, accel, p, np)
    psi_dot = st[2]
    hh = 0.5 * h
    headings = np.stack([psi, psi + hh * psi_dot[0], psi + hh * psi_dot[1], psi + h * psi_dot[1]])
    stage = _STAGE_OF
    xd, yd = leansteer_planar_rates(headings, (st[0][stage], st[1][stage], *st[2:]), np)  # type: ignore[arg-type]

    def at(i: int) -> ls.SteerTerms:
        return (st[0][i], st[1][i], st[2][i], st[3][i], st[4][i], st[5][i], st[6][i])

    s0, sh, s1 = at(0), at(1), at(2)
    a1 = leansteer_roll_acceleration(phi, s0, force, p, np)
    p2 = phid + hh * a1
    a2 = leansteer_roll_acceleration(phi + hh * phid, sh, force, p, np)
    p3 = phid + hh * a2
    a3 = leansteer_roll_acceleration(phi + hh * p2, sh, force, p, np)
    p4 = phid + h * a3
    a4 = leansteer_roll_acceleration(phi + h * p3, s1, force, p, np)
    h6 = h / 6.0
    out = np.empty_like(xs)
    out[0] = X + h6 * (_SIMPSON @ xd)
    out[1] = Y + h6 * (_SIMPSON @ yd)
    out[2] = psi + h6 * (psi_dot[0] + 4.0 * psi_dot[1] + psi_dot[2])
    out[3] = phi + h6 * (phid + 2.0 * (p2 + p3) + p4)
    out[4] = phid + h6 * (a1 + 2.0 * (a2 + a3) + a4)
    out[5] = deltas[2]
    out[6] = speeds[2]
    return out


def _segway_step(xs: FloatArray, u: FloatArray, force: object, p: SegwayParams, h: float) -> FloatArray:
    """One RK4 step of the full segway model on (8, N) states with torques held over the step."""
    left, right = u[0], u[1]
    c = left + right
    yaw_acc = sg.yaw_acceleration(left, right, p)
    th, thd, pos, vel, psi, psid, X, Y = xs
    hh = 0.5 * h
    a1 = segway_terms(th, thd, c, force, p, np)
    th2, thd2, vel2 = th + hh * thd, thd + hh * a1[0], vel + hh * a1[1]
    psid2 = psid + hh * yaw_acc
    psi2 = psi + hh * psid
    a2 = segway_terms(th2, thd2, c, force, p, np)
    th3, thd3, vel3 = th + hh * thd2, thd + hh * a2[0], vel + hh * a2[1]
    psi3 = psi + hh * psid2
    a3 = segway_terms(th3, thd3, c, force, p, np)
    th4, thd4, vel4 = th + h * thd3, thd + h * a3[0], vel + h * a3[1]
    psid4 = psid + h * yaw_acc
    psi4 = psi + h * psid2
    a4 = segway_terms(th4, thd4, c, force, p, np)
    h6 = h / 6.0
    out = np.empty_like(xs)
    out[0] = th + h6 * (thd + 2.0 * (thd2 + thd3) + thd4)
    out[1] = thd + h6 * (a1[0] + 2.0 * (a2[0] + a3[0]) + a4[0])
    out[2] = pos + h6 * (vel + 2.0 * (vel2 + vel3) + vel4)
    out[3] = vel + h6 * (a1[1] + 2.0 * (a2[1] + a3[1]) + a4[1])
    out[4] = psi + h6 * (psid + 4.0 * psid2 + psid4)
    out[5] = psid + h * yaw_acc
    c1, c2, c3, c4 = np.cos(psi), np.cos(psi2), np.cos(psi3), np.cos(psi4)
    s1, s2, s3, s4 = np.sin(psi), np.sin(psi2), np.sin(psi3), np.sin(psi4)
    out[6] = X + h6 * (vel * c1 + 2.0 * (vel2 * c2 + vel3 * c3) + vel4 * c4)
    out[7] = Y + h6 * (vel * s1 + 2.0 * (vel2 * s2 + vel3 * s3) + vel4 * s4)
    return out


def _segway_s0_step(xs: FloatArray, u: FloatArray, force: object, p: SegwayParams, h: float) -> FloatArray:
    """One RK4 step of S0's four-state model on (4, N) states with the torque held over the step."""
    c = u[0]
    th, thd, pos, vel = xs
    hh = 0.5 * h
    a1 = segway_terms(th, thd, c, force, p, np)
    th2, thd2, vel2 = th + hh * thd, thd + hh * a1[0], vel + hh * a1[1]
    a2 = segway_terms(th2, thd2, c, force, p, np)
    th3, thd3, vel3 = th + hh * thd2, thd + hh * a2[0], vel + hh * a2[1]
    a3 = segway_terms(th3, thd3, c, force, p, np)
    th4, thd4, vel4 = th + h * thd3, thd + h * a3[0], vel + h * a3[1]
    a4 = segway_terms(th4, thd4, c, force, p, np)
    h6 = h / 6.0
    out = np.empty_like(xs)
    out[0] = th + h6 * (thd + 2.0 * (thd2 + thd3) + thd4)
    out[1] = thd + h6 * (a1[0] + 2.0 * (a2[0] + a3[0]) + a4[0])
    out[2] = pos + h6 * (vel + 2.0 * (vel2 + vel3) + vel4)
    out[3] = vel + h6 * (a1[1] + 2.0 * (a2[1] + a3[1]) + a4[1])
    return out

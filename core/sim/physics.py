"""The plants' physics, compiled with numba from the model functions of ``core.models``.

``SimWorld`` steps its plant 1000 times per simulated second; in pure Python the RK4 stages
(20 model evaluations, each a handful of ``math`` calls) were the largest share of an
offline run outside the pipeline. Here the same model functions
(``core.models.leansteer.leansteer_steer_terms``, ``leansteer_roll_acceleration``,
``leansteer_planar_rates``; ``core.models.segway.segway_terms``) are compiled by
``numba.njit`` from their own source: nothing of the model is written again. The compiled
code does the same IEEE double operations in the same order (no fast-math), calling the
same libm functions, so a world gives the same numbers, bit for bit, as the Python step
did (tests/core/sim/test_physics.py compares the two on random states).

Two levels: one RK4 step (``leansteer_rk4``, ``segway_rk4``), and a stretch of steps in
one call (``leansteer_advance``, ``segway_advance``: the drive current and force, the fallen
slide, the end stop, the person's support, each step's state and inputs into the world's
ring), which is what ``SimWorld.advance_to`` runs; the plant-side functions they compose
(``leansteer_drive_current``, ``leansteer_support``, ...) are defined here once, in Python,
and compiled. The IMU's truth (``leansteer_imu_truth``, ``segway_imu_truth``; with the
measurement in one call: ``leansteer_imu_read``, ``segway_imu_read``) is compiled from the
model's kinematics, which square and cube as products, not with ``**``: CPython's float
``**`` calls libm's ``pow``, which is not correctly rounded, where numba multiplies.

The model functions read their parameters as attributes (``p._sin_lambda``, ``p.M_B``);
numba cannot take the frozen dataclasses, so the kernels get the same values in a tuple
type whose fields carry those names (``leansteer_constants``, ``segway_constants``; the
stretch kernels take them as one float array, named inside).
Compiled once per checkout (about 2 s): the machine code is kept beside the sources
(``__pycache__``, numba's ``cache=True``) for the next process, keyed on a hash of the model
sources as well (``MODEL_STAMP``: numba alone would not see an edit of the model files).
"""

from __future__ import annotations

import hashlib
import math
import sys
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import fields
from operator import itemgetter
from pathlib import Path
from typing import Any, Protocol, TypeVar, cast

import numba  # type: ignore[import-untyped]
import numpy as np
from numba.core.caching import FunctionCache  # type: ignore[import-untyped]

from core.models import leansteer as ls
from core.models import segway as sg
from core.models.leansteer import LeanSteerParams
from core.models.segway import SegwayParams

T = TypeVar("T")


def _model_stamp() -> str:
    """A hash of the model sources the kernels compile in (and of this file)."""
    digest = hashlib.sha256()
    for module in (ls, sg, sys.modules[__name__]):
        digest.update(Path(str(module.__file__)).read_bytes())
    return digest.hexdigest()


MODEL_STAMP = _model_stamp()


class _StampedCache(FunctionCache):  # type: ignore[misc]
    """numba's on-disk cache of a kernel, keyed on the model sources too.

    numba invalidates a cached kernel when the kernel's own file changes, not when a function
    it calls from another file does (its documented limitation): an edit of
    ``core.models.leansteer`` would otherwise leave the old physics running from the cache.
    """

    def _index_key(self, sig: Any, codegen: Any) -> tuple[Any, ...]:
        return (*super()._index_key(sig, codegen), MODEL_STAMP)  # type: ignore[no-untyped-call]


def _callee(fn: Callable[..., T]) -> Callable[..., T]:
    """Compiled into the kernels that call it (not cached by itself)."""
    return numba.njit(nogil=True)(fn)  # type: ignore[no-any-return]


def _kernel(fn: Callable[..., T]) -> Callable[..., T]:
    """Compiled, cached on disk under the model stamp; numba types the arguments when called."""
    dispatcher: Any = numba.njit(nogil=True)(fn)
    dispatcher._cache = _StampedCache(fn)  # type: ignore[no-untyped-call]  # cache=True's, with the stamp
    return dispatcher  # type: ignore[no-any-return]


def _named_floats(name: str, field_names: tuple[str, ...], doc: str) -> type[tuple[float, ...]]:
    """A named-tuple type of floats that numba types as one, with any field names.

    ``collections.namedtuple`` refuses names with a leading underscore, and the model
    functions read ``p._k``, ``p._sin_lambda``: this builds the same kind of class (tuple
    base, ``_fields``, ``_make``, ``_asdict``, a ``__new__`` naming every field, which numba
    needs to construct one inside compiled code, and read-only properties).
    """
    args = ", ".join(field_names)
    namespace: dict[str, Any] = {}
    exec(f"def __new__(cls, {args}):\n    return tuple.__new__(cls, ({args},))\n", namespace)

    def _make(cls: type[tuple[float, ...]], values: Iterable[float]) -> tuple[float, ...]:
        return tuple.__new__(cls, values)

    def _asdict(self: tuple[float, ...]) -> dict[str, float]:
        return dict(zip(field_names, self, strict=True))

    body: dict[str, Any] = {
        "__doc__": doc, "__slots__": (), "__module__": __name__, "_fields": field_names,
        "__new__": namespace["__new__"], "_make": classmethod(_make), "_asdict": _asdict,
    }
    body.update({f: property(itemgetter(i)) for i, f in enumerate(field_names)})
    return type(name, (tuple,), body)


LeanSteerConstants: Any = _named_floats(
    "LeanSteerConstants",
    tuple(f.name for f in fields(LeanSteerParams)),
    "``LeanSteerParams`` as floats in a named tuple numba can type (every field, the derived ones too).",
)
SegwayConstants: Any = _named_floats(
    "SegwayConstants",
    ("M_W", "M_B", "R", "L", "D", "g", "I_W", "body_pitch_inertia", "yaw_inertia"),
    "The ``SegwayParams`` values ``segway_terms`` and ``yaw_acceleration`` read, the inertias resolved.",
)


def _reader(cls: Any, offset: int) -> Callable[[Any], Any]:
    """A function building ``cls`` from the floats ``c[offset:offset + len(cls._fields)]`` of an
    array: a kernel takes its constants as one float array (numba types an array argument at
    a fraction of the cost of a tuple of floats, element by element, on every call)."""
    args = ", ".join(f"float(c[{offset + i}])" for i in range(len(cls._fields)))
    namespace: dict[str, Any] = {"cls": cls}
    exec(f"def read(c):\n    return cls({args})\n", namespace)
    return _callee(namespace["read"])


def leansteer_constants(p: LeanSteerParams) -> tuple[float, ...]:
    """The parameters (every field, derived ones included) as a plain tuple of floats, in
    ``LeanSteerConstants._fields`` order: what the compiled step takes (a plain tuple crosses
    into numba cheaply; the kernel names it)."""
    return tuple(float(getattr(p, name)) for name in LeanSteerConstants._fields)  # type: ignore[attr-defined]


def segway_constants(p: SegwayParams) -> tuple[float, ...]:
    """The ``SegwayConstants`` values of ``p`` as a plain tuple of floats (see ``leansteer_constants``)."""
    return tuple(float(getattr(p, name)) for name in SegwayConstants._fields)  # type: ignore[attr-defined]


_steer = _callee(ls.leansteer_steer_terms)
_roll = _callee(ls.leansteer_roll_acceleration)
_planar = _callee(ls.leansteer_planar_rates)
_segway_terms = _callee(sg.segway_terms)


@_kernel
def leansteer_rk4(
    x0: float, x1: float, x2: float, x3: float, x4: float, x5: float, x6: float, x7: float,
    w_set: float, jam: bool, accel: float, f_side: float, inv_tau: float, h: float, constants: tuple[float, ...],
) -> tuple[float, float, float, float, float, float, float, float]:
    """One RK4 step of the lean-steer plant [X, Y, ψ, φ, φ̇, δ, v, ω] (``LeanSteerPlant.step``).

    The steering set-point ``w_set``, the longitudinal acceleration and the side force are
    held over the step; ω = δ̇ is a state lagging the set-point with ``inv_tau`` (0 and ω = 0
    when the steering is jammed), so the lagging steering enters the roll inside the stages.
    Stages: ψ̇ from the steer terms, φ̈ from the roll, (Ẋ, Ẏ) from the heading.
    """
    p = LeanSteerConstants(*constants)
    inv = 0.0 if jam else inv_tau
    on = 0.0 if jam else 1.0
    hh = 0.5 * h
    w1 = on * x7
    s1 = _steer(x5, x6, w1, accel, p)
    a1 = _roll(x3, s1, f_side, p)
    q1 = _planar(x2, s1)
    d1 = (w_set - x7) * inv
    p2 = x4 + hh * a1
    w2 = on * (x7 + hh * d1)
    s2 = _steer(x5 + hh * w1, x6 + hh * accel, w2, accel, p)
    a2 = _roll(x3 + hh * x4, s2, f_side, p)
    q2 = _planar(x2 + hh * s1[2], s2)
    d2 = (w_set - w2) * inv
    p3 = x4 + hh * a2
    w3 = on * (x7 + hh * d2)
    s3 = _steer(x5 + hh * w2, x6 + hh * accel, w3, accel, p)
    a3 = _roll(x3 + hh * p2, s3, f_side, p)
    q3 = _planar(x2 + hh * s2[2], s3)
    d3 = (w_set - w3) * inv
    p4 = x4 + h * a3
    w4 = on * (x7 + h * d3)
    s4 = _steer(x5 + h * w3, x6 + h * accel, w4, accel, p)
    a4 = _roll(x3 + h * p3, s4, f_side, p)
    q4 = _planar(x2 + h * s3[2], s4)
    d4 = (w_set - w4) * inv
    h6 = h / 6.0
    return (
        x0 + h6 * (q1[0] + 2.0 * (q2[0] + q3[0]) + q4[0]),
        x1 + h6 * (q1[1] + 2.0 * (q2[1] + q3[1]) + q4[1]),
        x2 + h6 * (s1[2] + 2.0 * (s2[2] + s3[2]) + s4[2]),
        x3 + h6 * (x4 + 2.0 * (p2 + p3) + p4),
        x4 + h6 * (a1 + 2.0 * (a2 + a3) + a4),
        x5 + h6 * (w1 + 2.0 * (w2 + w3) + w4),
        x6 + h * accel,
        0.0 if jam else x7 + h6 * (d1 + 2.0 * (d2 + d3) + d4),
    )


@_kernel
def segway_accelerations(
    theta: float, theta_dot: float, c: float, f: float, held: bool, constants: tuple[float, ...], m_x: float
) -> tuple[float, float]:
    """(θ̈, ẍ); held, the hand takes the body's reaction: θ̈ = 0, ẍ = (C/R + F) / m_x."""
    return _segway_accelerations(theta, theta_dot, c, f, held, SegwayConstants(*constants), m_x)


@_callee
def _segway_accelerations(
    theta: float, theta_dot: float, c: float, f: float, held: bool, p: Any, m_x: float
) -> tuple[float, float]:
    if held:
        return 0.0, (c / p.R + f) / m_x
    return _segway_terms(theta, theta_dot, c, f, p)  # type: ignore[no-any-return]


@_callee
def _segway_rhs(
    x0: float, x1: float, x3: float, x4: float, x5: float,
    c: float, yaw_acc: float, f: float, held: bool, p: Any, m_x: float,
) -> tuple[float, float, float, float, float, float, float, float]:
    """The derivative of the full state (only θ, θ̇, ẋ, ψ, ψ̇ enter it)."""
    theta_ddot, x_ddot = _segway_accelerations(x0, x1, c, f, held, p, m_x)
    return x1, theta_ddot, x3, x_ddot, x5, yaw_acc, x3 * math.cos(x4), x3 * math.sin(x4)


@_kernel
def segway_rk4(
    x0: float, x1: float, x2: float, x3: float, x4: float, x5: float, x6: float, x7: float,
    c: float, yaw_acc: float, f: float, held: bool, h: float, constants: tuple[float, ...], m_x: float,
) -> tuple[float, float, float, float, float, float, float, float]:
    """One RK4 step of the segway [θ, θ̇, x, ẋ, ψ, ψ̇, X, Y] (``SegwayPlant.step``), torques held."""
    p = SegwayConstants(*constants)
    hh = 0.5 * h
    k1 = _segway_rhs(x0, x1, x3, x4, x5, c, yaw_acc, f, held, p, m_x)
    k2 = _segway_rhs(
        x0 + hh * k1[0], x1 + hh * k1[1], x3 + hh * k1[3], x4 + hh * k1[4], x5 + hh * k1[5],
        c, yaw_acc, f, held, p, m_x,
    )
    k3 = _segway_rhs(
        x0 + hh * k2[0], x1 + hh * k2[1], x3 + hh * k2[3], x4 + hh * k2[4], x5 + hh * k2[5],
        c, yaw_acc, f, held, p, m_x,
    )
    k4 = _segway_rhs(
        x0 + h * k3[0], x1 + h * k3[1], x3 + h * k3[3], x4 + h * k3[4], x5 + h * k3[5],
        c, yaw_acc, f, held, p, m_x,
    )
    h6 = h / 6.0
    return (
        x0 + h6 * (k1[0] + 2.0 * (k2[0] + k3[0]) + k4[0]),
        x1 + h6 * (k1[1] + 2.0 * (k2[1] + k3[1]) + k4[1]),
        x2 + h6 * (k1[2] + 2.0 * (k2[2] + k3[2]) + k4[2]),
        x3 + h6 * (k1[3] + 2.0 * (k2[3] + k3[3]) + k4[3]),
        x4 + h6 * (k1[4] + 2.0 * (k2[4] + k3[4]) + k4[4]),
        x5 + h6 * (k1[5] + 2.0 * (k2[5] + k3[5]) + k4[5]),
        x6 + h6 * (k1[6] + 2.0 * (k2[6] + k3[6]) + k4[6]),
        x7 + h6 * (k1[7] + 2.0 * (k2[7] + k3[7]) + k4[7]),
    )


# -- many steps in one call -------------------------------------------------------------
# ``SimWorld.advance_to`` steps its plant 10 times per 10 ms control cycle. Done one step per
# call, the Python around each compiled RK4 step (the drive current and force, the
# constraints, storing the state) cost several times the step itself; here a whole stretch
# of steps runs in one compiled call, the per-step inputs computed inside, each step's state
# and inputs written into the world's ring (what the sensors' snapshots read). What varies
# with time alone (actuator faults, pushes, the steady side force, the release time) is
# resolved by the plant for each stretch over which none of it changes (``world.py``:
# ``LeanSteerPlant.advance``); everything that depends on the state is computed here, step by
# step, in the order the per-step Python did it.

FALLEN_ROLL_RAD = math.radians(70.0)
"""A lean-steer vehicle leaning this far lies on the ground."""
FALLEN_PITCH_RAD = math.radians(50.0)
"""The segway's platform touches the ground at this pitch (ours)."""
FALLEN_DECEL_M_S2 = 5.0
"""A fallen vehicle slides to a stop at this deceleration."""
CAUGHT_REST_SPEED_M_S = 0.05
"""A caught scooter is let go (held as at the start) once slower than this (m/s)."""
CATCH_MAX_ROLL_RAD = math.radians(45.0)
"""A person catches a slowing vehicle only while it leans less than this."""

DRIVE_RELEASE, DRIVE_CURRENT, DRIVE_RPM, DRIVE_BRAKE, DRIVE_FIXED = 0, 1, 2, 3, 4
"""The drive's current law in ``leansteer_advance``: the VESC modes, and a fixed current (a
stuck or saturated drive: ``drive_value`` is the current, A)."""

LeanSteerActuators: Any = _named_floats(
    "LeanSteerActuators",
    (
        "inv_tau", "end_stop_rad", "k_t", "r", "m", "rolling_n", "drag", "max_current_a",
        "max_brake_current_a", "max_wheel_speed_rad_s", "erpm_per_wheel_rad_s", "rpm_gain",
        "release_speed_m_s", "catch_below_speed_m_s",
    ),
    "The lean-steer plant's actuator and support constants (``LeanSteerPlant.actuators``; a "
    "scenario's release or catch speed that is None is NaN: no comparison with it holds).",
)


class ActuatorValues(Protocol):
    """What the lean-steer functions below read of a ``LeanSteerActuators`` (floats, by name)."""

    @property
    def inv_tau(self) -> float: ...
    @property
    def end_stop_rad(self) -> float: ...
    @property
    def k_t(self) -> float: ...
    @property
    def r(self) -> float: ...
    @property
    def m(self) -> float: ...
    @property
    def rolling_n(self) -> float: ...
    @property
    def drag(self) -> float: ...
    @property
    def max_current_a(self) -> float: ...
    @property
    def max_brake_current_a(self) -> float: ...
    @property
    def max_wheel_speed_rad_s(self) -> float: ...
    @property
    def erpm_per_wheel_rad_s(self) -> float: ...
    @property
    def rpm_gain(self) -> float: ...
    @property
    def release_speed_m_s(self) -> float: ...
    @property
    def catch_below_speed_m_s(self) -> float: ...


def leansteer_wheel_speed(delta: float, v: float, p: LeanSteerParams, a: ActuatorValues) -> float:
    """Front wheel spin (rad/s): the front contact moves at vr / cos δf."""
    t = p._sin_lambda * math.tan(delta)
    c_beta = 1.0 / math.sqrt(1.0 + p._k * p._k * t * t)
    return v * c_beta * math.sqrt(1.0 + t * t) / a.r


def leansteer_drive_current(code: int, value: float, erpm: float, v: float, a: ActuatorValues) -> float:
    """Motor current (A) of the drive law ``code`` (``DRIVE_*``) for its set-point ``value``;
    ``erpm`` is the motor's (rpm mode only), ``v`` the speed (m/s)."""
    if code == DRIVE_CURRENT:
        return max(-a.max_current_a, min(a.max_current_a, value))
    if code == DRIVE_RPM:
        i = a.rpm_gain * (value - erpm)
        return max(-a.max_current_a, min(a.max_current_a, i))
    if code == DRIVE_BRAKE:
        i = min(abs(value), a.max_brake_current_a)
        # Braking current opposes the motion and vanishes at standstill.
        return -math.copysign(i, v) * min(1.0, abs(v) / 0.05)
    if code == DRIVE_FIXED:
        return value
    return 0.0


def leansteer_drive_force(current_a: float, v: float, a: ActuatorValues) -> float:
    """Force at the ground (N) of the motor current, fading with speed when motoring."""
    force = a.k_t * current_a / a.r
    if force * v > 0.0:
        force *= max(0.0, 1.0 - abs(v) / (a.max_wheel_speed_rad_s * a.r))
    return force


def leansteer_accel(f_drive: float, v: float, a: ActuatorValues) -> float:
    """Longitudinal acceleration (m/s²): drive force less rolling resistance and drag."""
    return (f_drive - a.rolling_n * math.tanh(v / 0.05) - a.drag * v * abs(v)) / a.m


def leansteer_end_stop(delta: float, omega: float, a: ActuatorValues) -> tuple[float, float]:
    """(δ, ω) after the steering's mechanical end stop."""
    if abs(delta) > a.end_stop_rad:
        delta = math.copysign(a.end_stop_rad, delta)
        if omega * delta > 0.0:
            omega = 0.0
    return delta, omega


def leansteer_support(
    phi: float, phi_dot: float, v: float, held: bool, caught: bool, released_once: bool, hold_roll: float,
    a: ActuatorValues,
) -> tuple[float, float, bool, bool, bool, float, bool]:
    """The person's support and the ground after a step: (φ, φ̇, held, caught, released_once,
    hold_roll, fell)."""
    if held:
        phi = hold_roll
        phi_dot = 0.0
        if caught:
            # a caught scooter is held until it has rolled to rest (then as at the start)
            caught = abs(v) >= CAUGHT_REST_SPEED_M_S
        elif abs(v) >= a.release_speed_m_s:
            held = False
            released_once = True
    elif released_once and abs(v) < a.catch_below_speed_m_s and abs(phi) < CATCH_MAX_ROLL_RAD:
        held = True
        hold_roll = 0.0
        phi = 0.0
        phi_dot = 0.0
    fell = False
    if abs(phi) >= FALLEN_ROLL_RAD:
        fell = True
        held = False
        phi = math.copysign(FALLEN_ROLL_RAD, phi)
        phi_dot = 0.0
    return phi, phi_dot, held, caught, released_once, hold_roll, fell


def leansteer_fallen_step(
    delta: float, v: float, omega: float, w_set: float, jam: bool, h: float, a: ActuatorValues
) -> tuple[float, float, float]:
    """(δ, v, ω) of a vehicle lying on the ground after h seconds: it slides to a stop, the
    steering still turns (roll rate 0)."""
    dv = min(abs(v), FALLEN_DECEL_M_S2 * h)
    v = v - math.copysign(dv, v)
    if not jam:
        omega = omega + (w_set - omega) * min(1.0, h * a.inv_tau)
        delta = delta + h * omega
    delta, omega = _end_stop(delta, omega, a)
    return delta, v, omega


def store_state(
    states: Any, row: int, x0: float, x1: float, x2: float, x3: float, x4: float, x5: float, x6: float, x7: float
) -> None:
    """A plant's eight states into row ``row`` of the world's ring (``leansteer_advance``, ``segway_advance``)."""
    states[row, 0] = x0
    states[row, 1] = x1
    states[row, 2] = x2
    states[row, 3] = x3
    states[row, 4] = x4
    states[row, 5] = x5
    states[row, 6] = x6
    states[row, 7] = x7


_wheel_speed = _callee(leansteer_wheel_speed)
_store_state = _callee(store_state)
_drive_current = _callee(leansteer_drive_current)
_drive_force = _callee(leansteer_drive_force)
_accel = _callee(leansteer_accel)
_end_stop = _callee(leansteer_end_stop)
_support = _callee(leansteer_support)
_fallen_step = _callee(leansteer_fallen_step)
_leansteer_rk4 = _callee(cast(Any, leansteer_rk4).py_func)
_segway_rk4 = _callee(cast(Any, segway_rk4).py_func)
_leansteer_params = _reader(LeanSteerConstants, 0)
_leansteer_actuators = _reader(LeanSteerActuators, len(LeanSteerConstants._fields))
_segway_params = _reader(SegwayConstants, 0)
_SEGWAY_M_X = len(SegwayConstants._fields)


def leansteer_advance_constants(constants: tuple[float, ...], actuators: tuple[float, ...]) -> np.ndarray:
    """What ``leansteer_advance`` takes as ``c``: the model's constants, then the actuators'."""
    return np.array(constants + actuators, dtype=np.float64)


def segway_advance_constants(constants: tuple[float, ...], m_x: float) -> np.ndarray:
    """What ``segway_advance`` takes as ``c``: the model's constants, then m_x."""
    return np.array((*constants, m_x), dtype=np.float64)


@_kernel
def leansteer_advance(
    x0: float, x1: float, x2: float, x3: float, x4: float, x5: float, x6: float, x7: float,
    n0: int, n1: int, h: float, w_set: float, jam: bool, drive_code: int, drive_value: float, f_side: float,
    release_due: bool, held: bool, caught: bool, released_once: bool, fallen: bool, hold_roll: float,
    states: Any, inputs: Any, c: Any,
) -> tuple[Any, ...]:
    """Physics steps n0 .. n1 - 1 of the lean-steer plant (``LeanSteerPlant.advance``).

    Held over the stretch: the steering set-point ``w_set`` (and ``jam``), the drive law
    (``drive_code``, ``drive_value``), the side force and whether the release time has
    passed. Per step: the release, the drive current and force, then the fallen slide or the
    RK4 step, the end stop and the support; the state after step n and the inputs held over
    it go to row (n + 1) % len of ``states`` and ``inputs``; ``c`` holds the constants
    (``leansteer_advance_constants``). Returns the state, held, caught, released_once,
    fallen, hold_roll, and the last step's motor current and drive force.
    """
    p = _leansteer_params(c)
    a = _leansteer_actuators(c)
    size = states.shape[0]
    jam_f = 1.0 if jam else 0.0
    current = 0.0
    f_drive = 0.0
    for n in range(n0, n1):
        if held and release_due:
            held = False
            released_once = True
        erpm = _wheel_speed(x5, x6, p, a) * a.erpm_per_wheel_rad_s if drive_code == DRIVE_RPM else 0.0
        current = _drive_current(drive_code, drive_value, erpm, x6, a)
        f_drive = _drive_force(current, x6, a)
        if fallen:
            x4 = 0.0
            x5, x6, x7 = _fallen_step(x5, x6, x7, w_set, jam, h, a)
        else:
            accel = _accel(f_drive, x6, a)
            x0, x1, x2, x3, x4, x5, x6, x7 = _leansteer_rk4(
                x0, x1, x2, x3, x4, x5, x6, x7, w_set, jam, accel, f_side, a.inv_tau, h, p
            )
            x5, x7 = _end_stop(x5, x7, a)
            x3, x4, held, caught, released_once, hold_roll, fell = _support(
                x3, x4, x6, held, caught, released_once, hold_roll, a
            )
            if fell:
                fallen = True
        row = (n + 1) % size
        _store_state(states, row, x0, x1, x2, x3, x4, x5, x6, x7)
        inputs[row, 0] = w_set
        inputs[row, 1] = jam_f
        inputs[row, 2] = f_drive
        inputs[row, 3] = f_side
    return x0, x1, x2, x3, x4, x5, x6, x7, held, caught, released_once, fallen, hold_roll, current, f_drive


@_kernel
def segway_advance(
    x0: float, x1: float, x2: float, x3: float, x4: float, x5: float, x6: float, x7: float,
    n0: int, n1: int, h: float, left: float, right: float, f: float, yaw_acc: float,
    release_due: bool, held: bool, fallen: bool, hold_pitch: float, states: Any, inputs: Any, c: Any,
) -> tuple[Any, ...]:
    """Physics steps n0 .. n1 - 1 of the segway (``SegwayPlant.advance``), the wheel torques,
    push force and yaw acceleration held over the stretch. Per step: the release, then the
    fallen slide or the RK4 step with the hand's hold and the fall; rows as in
    ``leansteer_advance``; ``c`` from ``segway_advance_constants``. Returns the state, held
    and fallen."""
    p = _segway_params(c)
    m_x = float(c[_SEGWAY_M_X])
    size = states.shape[0]
    torque = left + right
    for n in range(n0, n1):
        if held and release_due:
            held = False
        if fallen:
            v = x3
            dv = min(abs(v), FALLEN_DECEL_M_S2 * h)
            x3 = v - math.copysign(dv, v)
            x2 += h * x3
            x6 += h * x3 * math.cos(x4)
            x7 += h * x3 * math.sin(x4)
            x5 = 0.0
        else:
            x0, x1, x2, x3, x4, x5, x6, x7 = _segway_rk4(
                x0, x1, x2, x3, x4, x5, x6, x7, torque, yaw_acc, f, held, h, p, m_x
            )
            if held:
                x0 = hold_pitch
                x1 = 0.0
            if abs(x0) >= FALLEN_PITCH_RAD:
                fallen = True
                held = False
                x0 = math.copysign(FALLEN_PITCH_RAD, x0)
                x1 = 0.0
        row = (n + 1) % size
        _store_state(states, row, x0, x1, x2, x3, x4, x5, x6, x7)
        inputs[row, 0] = left
        inputs[row, 1] = right
        inputs[row, 2] = f
    return x0, x1, x2, x3, x4, x5, x6, x7, held, fallen


# -- what the IMU reads of the truth ------------------------------------------------------
ImuConstants: Any = _named_floats(
    "ImuConstants",
    (
        "gyro_lsb", "accel_lsb", "gyro_sigma", "accel_sigma",
        "accel_offset_x", "accel_offset_y", "accel_offset_z",
        "cal_bias_x", "cal_bias_y", "cal_bias_z", "cal_offset_x", "cal_offset_y", "cal_offset_z",
    ),
    "A simulated IMU's constants (``SimImu``): LSB sizes, noise sigmas, its accelerometer offsets, "
    "the configured calibration it subtracts.",
)


def quantize_int16(value: float, lsb: float) -> float:
    """The int16 reading of a value (LSB counts rounded half to even, clipped to the register's
    range) back in SI units; NaN for a value that is not finite (no reading: the driver raises)."""
    q = value / lsb
    if not math.isfinite(q):
        return math.nan
    if q >= 32767.0:
        return 32767 * lsb
    if q <= -32768.0:
        return -32768 * lsb
    return round(q) * lsb


_quantize = _callee(quantize_int16)
_imu_constants = _reader(ImuConstants, 0)


@_kernel
def imu_measure(
    g0: float, g1: float, g2: float, a0: float, a1: float, a2: float,
    z: Any, row: int, walk: float, bias: Any, c: Any,
) -> tuple[float, float, float, float, float, float]:
    """What the simulated LSM9DS1 reads of the true gyro (g, rad/s) and specific force (a, m/s²):
    the gyro bias takes its random-walk step (``walk`` × the normals 6-8 of ``z[row]``, into
    ``bias`` in place), then bias or offset and white noise (normals 0-5) are added, the sum
    quantized to int16 counts and the configured calibration subtracted (``c``: ``ImuConstants``).
    NaN where the truth is not finite."""
    m = _imu_constants(c)
    bias[0] += walk * z[row, 6]
    bias[1] += walk * z[row, 7]
    bias[2] += walk * z[row, 8]
    sg, sa = m.gyro_sigma, m.accel_sigma
    return (
        _quantize(g0 + bias[0] + sg * z[row, 0], m.gyro_lsb) - m.cal_bias_x,
        _quantize(g1 + bias[1] + sg * z[row, 1], m.gyro_lsb) - m.cal_bias_y,
        _quantize(g2 + bias[2] + sg * z[row, 2], m.gyro_lsb) - m.cal_bias_z,
        _quantize(a0 + m.accel_offset_x + sa * z[row, 3], m.accel_lsb) - m.cal_offset_x,
        _quantize(a1 + m.accel_offset_y + sa * z[row, 4], m.accel_lsb) - m.cal_offset_y,
        _quantize(a2 + m.accel_offset_z + sa * z[row, 5], m.accel_lsb) - m.cal_offset_z,
    )


# -- the IMU's truth: the model's kinematics at a sample of the ring ------------------------
_imu_kinematics = _callee(ls.imu_kinematics)
_rear_contact_acceleration = _callee(ls.rear_contact_acceleration)
_body_imu_kinematics = _callee(sg.body_imu_kinematics)
_yaw_acceleration = _callee(sg.yaw_acceleration)
_imu_measure = _callee(cast(Any, imu_measure).py_func)


@_callee
def _leansteer_imu_truth(
    phi: float, phi_dot: float, delta: float, v: float, omega: float, jam: float, f_drive: float, f_side: float,
    still: bool, off_x: float, off_y: float, off_z: float, p: Any, a: Any,
) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    accel = _accel(f_drive, v, a)
    rate = 0.0 if jam else omega
    # leansteer_rates without the planar rates (Ẋ, Ẏ), which the IMU does not see
    steer = _steer(delta, v, rate, accel, p)
    phi_ddot = 0.0 if still else _roll(phi, steer, f_side, p)
    return _imu_kinematics(  # type: ignore[no-any-return]
        phi, phi_dot, phi_ddot, steer[2], steer[3], steer[1], _rear_contact_acceleration(delta, v, rate, accel, p),
        p.lr_m + off_x, off_y, off_z, p.g_m_s2,
    )


@_kernel
def leansteer_imu_truth(
    phi: float, phi_dot: float, delta: float, v: float, omega: float, jam: float, f_drive: float, f_side: float,
    still: bool, off_x: float, off_y: float, off_z: float, c: Any,
) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """True gyro (rad/s) and specific force (m/s²) in body axes of the lean-steer plant
    (``LeanSteerPlant.imu_truth``): the state's φ, φ̇, δ, v, ω and the inputs held over its
    step (jammed 0/1, drive force, side force, N); ``still``: held or fallen (no roll
    acceleration); the IMU's offset (m) from the rear contact's upright frame, ahead of
    ``lr_m``; ``c`` from ``leansteer_advance_constants``. The model's ``imu_kinematics`` and
    ``rear_contact_acceleration``, the same operations as the interpreter's."""
    return _leansteer_imu_truth(  # type: ignore[no-any-return]
        phi, phi_dot, delta, v, omega, jam, f_drive, f_side, still, off_x, off_y, off_z,
        _leansteer_params(c), _leansteer_actuators(c),
    )


@_kernel
def leansteer_imu_read(
    states: Any, inputs: Any, row: int, still: bool, off_x: float, off_y: float, off_z: float,
    z: Any, z_row: int, walk: float, bias: Any, c_imu: Any, c: Any,
) -> tuple[float, float, float, float, float, float]:
    """``imu_measure`` of ``leansteer_imu_truth`` at row ``row`` of the world's ring (``SimImu.read``):
    one call for the truth and the measurement, nothing boxed in between."""
    g, f = _leansteer_imu_truth(
        states[row, 3], states[row, 4], states[row, 5], states[row, 6], states[row, 7],
        inputs[row, 1], inputs[row, 2], inputs[row, 3], still, off_x, off_y, off_z,
        _leansteer_params(c), _leansteer_actuators(c),
    )
    return _imu_measure(g[0], g[1], g[2], f[0], f[1], f[2], z, z_row, walk, bias, c_imu)  # type: ignore[no-any-return]


@_callee
def _segway_imu_truth(
    theta: float, theta_dot: float, vel: float, psi_dot: float, left: float, right: float, f: float,
    held: bool, fallen: bool, height_m: float, p: Any, m_x: float,
) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    theta_ddot, x_ddot = _segway_accelerations(theta, theta_dot, left + right, f, held, p, m_x)
    if fallen:
        theta_ddot = 0.0
    psi_ddot = _yaw_acceleration(left, right, p)
    return _body_imu_kinematics(  # type: ignore[no-any-return]
        theta, theta_dot, theta_ddot, x_ddot, vel, psi_dot, psi_ddot, height_m, p.g
    )


@_kernel
def segway_imu_truth(
    theta: float, theta_dot: float, vel: float, psi_dot: float, left: float, right: float, f: float,
    held: bool, fallen: bool, height_m: float, c: Any,
) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """True gyro (rad/s) and specific force (m/s²) in body axes of the segway (``SegwayPlant.imu_truth``)
    at ``height_m`` above the axle: the state's θ, θ̇, ẋ, ψ̇ and the torques and push held over its
    step; ``held`` and ``fallen`` as the plant is; ``c`` from ``segway_advance_constants``.
    The model's ``body_imu_kinematics``, the same operations as the interpreter's."""
    return _segway_imu_truth(  # type: ignore[no-any-return]
        theta, theta_dot, vel, psi_dot, left, right, f, held, fallen, height_m, _segway_params(c), c[_SEGWAY_M_X]
    )


@_kernel
def segway_imu_read(
    states: Any, inputs: Any, row: int, held: bool, fallen: bool, height_m: float,
    z: Any, z_row: int, walk: float, bias: Any, c_imu: Any, c: Any,
) -> tuple[float, float, float, float, float, float]:
    """``imu_measure`` of ``segway_imu_truth`` at row ``row`` of the world's ring (``SimImu.read``)."""
    g, f = _segway_imu_truth(
        states[row, 0], states[row, 1], states[row, 3], states[row, 5], inputs[row, 0], inputs[row, 1],
        inputs[row, 2], held, fallen, height_m, _segway_params(c), c[_SEGWAY_M_X],
    )
    return _imu_measure(g[0], g[1], g[2], f[0], f[1], f[2], z, z_row, walk, bias, c_imu)  # type: ignore[no-any-return]


@contextmanager
def interpreted() -> Iterator[dict[str, Callable[..., Any]]]:
    """Within: the kernels' own Python source, calling the model's Python functions (for tests
    and the benchmark to compare the compiled step with). Yields the kernels by name. Call no
    compiled kernel inside: one compiled there would see the swapped callees."""
    kernels: dict[str, Any] = {
        "leansteer_rk4": leansteer_rk4, "segway_rk4": segway_rk4, "segway_accelerations": segway_accelerations,
        "leansteer_advance": leansteer_advance, "segway_advance": segway_advance, "imu_measure": imu_measure,
        "leansteer_imu_truth": leansteer_imu_truth, "leansteer_imu_read": leansteer_imu_read,
        "segway_imu_truth": segway_imu_truth, "segway_imu_read": segway_imu_read,
    }
    callees: dict[str, Any] = {
        "_segway_accelerations": _segway_accelerations, "_segway_rhs": _segway_rhs,
        "_wheel_speed": _wheel_speed, "_drive_current": _drive_current, "_drive_force": _drive_force,
        "_accel": _accel, "_end_stop": _end_stop, "_support": _support, "_fallen_step": _fallen_step,
        "_leansteer_rk4": _leansteer_rk4, "_segway_rk4": _segway_rk4,
        "_leansteer_params": _leansteer_params, "_leansteer_actuators": _leansteer_actuators,
        "_segway_params": _segway_params, "_quantize": _quantize, "_imu_constants": _imu_constants,
        "_yaw_acceleration": _yaw_acceleration, "_imu_measure": _imu_measure,
        "_leansteer_imu_truth": _leansteer_imu_truth, "_segway_imu_truth": _segway_imu_truth,
    }
    swap = {
        "_steer": ls.leansteer_steer_terms, "_roll": ls.leansteer_roll_acceleration,
        "_planar": ls.leansteer_planar_rates, "_segway_terms": sg.segway_terms,
        "_imu_kinematics": ls.imu_kinematics, "_rear_contact_acceleration": ls.rear_contact_acceleration,
        "_body_imu_kinematics": sg.body_imu_kinematics,
        **{name: f.py_func for name, f in callees.items()},
    }
    module = globals()
    saved = {name: module[name] for name in swap}
    module.update(swap)
    try:
        yield {name: k.py_func for name, k in kernels.items()}
    finally:
        module.update(saved)


__all__ = [
    "CATCH_MAX_ROLL_RAD",
    "CAUGHT_REST_SPEED_M_S",
    "DRIVE_BRAKE",
    "DRIVE_CURRENT",
    "DRIVE_FIXED",
    "DRIVE_RELEASE",
    "DRIVE_RPM",
    "FALLEN_DECEL_M_S2",
    "FALLEN_PITCH_RAD",
    "FALLEN_ROLL_RAD",
    "ImuConstants",
    "LeanSteerActuators",
    "LeanSteerConstants",
    "SegwayConstants",
    "imu_measure",
    "interpreted",
    "leansteer_accel",
    "leansteer_advance",
    "leansteer_advance_constants",
    "leansteer_constants",
    "leansteer_drive_current",
    "leansteer_drive_force",
    "leansteer_end_stop",
    "leansteer_fallen_step",
    "leansteer_imu_read",
    "leansteer_imu_truth",
    "leansteer_rk4",
    "leansteer_support",
    "leansteer_wheel_speed",
    "quantize_int16",
    "segway_accelerations",
    "segway_advance",
    "segway_advance_constants",
    "segway_constants",
    "segway_imu_read",
    "segway_imu_truth",
    "segway_rk4",
]

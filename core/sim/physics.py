"""The plants' RK4 physics steps, compiled with numba from the model functions of ``core.models``.

``SimWorld`` steps its plant 1000 times per simulated second; in pure Python the RK4 stages
(20 model evaluations, each a handful of ``math`` calls) were the largest share of an
offline run outside the pipeline. Here the same model functions
(``core.models.leansteer.leansteer_steer_terms``, ``leansteer_roll_acceleration``,
``leansteer_planar_rates``; ``core.models.segway.segway_terms``) are compiled by
``numba.njit`` from their own source: nothing of the model is written again. The compiled
code does the same IEEE double operations in the same order (no fast-math), calling the
same libm functions, so a world gives the same numbers, bit for bit, as the Python step
did (tests/core/sim/test_physics.py compares the two on random states).

The model functions read their parameters as attributes (``p._sin_lambda``, ``p.M_B``);
numba cannot take the frozen dataclasses, so the kernels get the same values in a tuple
type whose fields carry those names (``leansteer_constants``, ``segway_constants``).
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
from typing import Any, TypeVar

import numba  # type: ignore[import-untyped]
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
    ("M_W", "M_B", "R", "L", "D", "g", "I_W", "body_pitch_inertia"),
    "The ``SegwayParams`` values ``segway_terms`` reads, ``body_pitch_inertia`` resolved.",
)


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


@contextmanager
def interpreted() -> Iterator[dict[str, Callable[..., Any]]]:
    """Within: the kernels' own Python source, calling the model's Python functions (for tests
    and the benchmark to compare the compiled step with). Yields the kernels by name. Call no
    compiled kernel inside: one compiled there would see the swapped callees."""
    kernels: dict[str, Any] = {
        "leansteer_rk4": leansteer_rk4, "segway_rk4": segway_rk4, "segway_accelerations": segway_accelerations,
    }
    callees: dict[str, Any] = {"_segway_accelerations": _segway_accelerations, "_segway_rhs": _segway_rhs}
    swap = {
        "_steer": ls.leansteer_steer_terms, "_roll": ls.leansteer_roll_acceleration,
        "_planar": ls.leansteer_planar_rates, "_segway_terms": sg.segway_terms,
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
    "LeanSteerConstants",
    "SegwayConstants",
    "interpreted",
    "leansteer_constants",
    "leansteer_rk4",
    "segway_accelerations",
    "segway_constants",
    "segway_rk4",
]

"""Kalman state estimators of both vehicles, as pure step functions on filterpy's equations.

``segway_kf``: the ASAC 2011 pitch filter (accelerometer tilt and gyro rate, with gyro bias).
``escooter_kf``: the Autobike state estimator (X, Y, psi, phi, phi_dot, delta, v).

Each step takes the previous estimate, the measurements that arrived, the input and dt,
and returns a new estimate with its covariance; it never reads a clock, a device or a
file. A measurement that is not finite or has the wrong shape raises
:class:`MeasurementError` (a ``ValueError``) before anything is computed, so the caller's
previous estimate stays valid.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


class MeasurementError(ValueError):
    """A measurement the estimator refuses: wrong shape, NaN or infinity."""


def checked_vector(name: str, value: object, size: int) -> FloatArray:
    """``value`` as a float vector of ``size`` finite numbers, or MeasurementError."""
    if type(value) is tuple and len(value) == size and all(type(v) is float for v in value):
        arr = np.array(value, dtype=np.float64)
        if not all(math.isfinite(v) for v in value):
            raise MeasurementError(f"{name}: not finite: {list(value)}")
        return arr
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise MeasurementError(f"{name}: not a numeric vector ({exc})") from None
    if arr.shape != (size,):
        raise MeasurementError(f"{name}: expected shape ({size},), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise MeasurementError(f"{name}: not finite: {arr.tolist()}")
    return arr


def checked_floats(name: str, value: object, size: int) -> tuple[float, ...]:
    """``checked_vector`` as a tuple of Python floats; a tuple of floats passes without numpy."""
    if type(value) is tuple and len(value) == size:
        for v in value:
            if type(v) is not float:
                break
            if not math.isfinite(v):
                raise MeasurementError(f"{name}: not finite: {list(value)}")
        else:
            return value
    return tuple(float(v) for v in checked_vector(name, value, size))


def checked_scalar(name: str, value: object) -> float:
    """``value`` as one finite float, or MeasurementError."""
    if type(value) is float or type(value) is int:
        out = float(value)
        if not math.isfinite(out):
            raise MeasurementError(f"{name}: not finite: {out}")
        return out
    if isinstance(value, bool):
        raise MeasurementError(f"{name}: expected a number, got a bool")
    arr = np.asarray(value)
    if arr.shape != ():
        raise MeasurementError(f"{name}: expected a scalar, got shape {arr.shape}")
    try:
        out = float(arr)
    except (TypeError, ValueError) as exc:
        raise MeasurementError(f"{name}: not a number ({exc})") from None
    if not np.isfinite(out):
        raise MeasurementError(f"{name}: not finite: {out}")
    return out


def checked_dt(dt_s: float) -> float:
    """A time step must be a positive finite number of seconds."""
    dt = float(dt_s)
    if not math.isfinite(dt) or dt <= 0.0:
        raise ValueError(f"dt_s must be positive and finite, got {dt_s}")
    return dt

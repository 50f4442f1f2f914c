"""Helpers shared by the real drivers: the bring-up check wrapper and finite-value guards."""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable

from core.drivers.base import BaseDriver, DeviceCheck, DriverError, Lifecycle


def run_check(driver: BaseDriver, probe: Callable[[], str]) -> DeviceCheck:
    """Open the driver if needed, run ``probe`` (returns the detail), and close what it opened.

    Never activates the driver, so no actuator can move. Any DriverError or OSError becomes
    ``ok: false`` with its message; ``probe`` may also raise DriverError to report a device
    that answers but answers wrongly.
    """
    opened_here = False
    try:
        if driver.lifecycle == Lifecycle.FAULT:
            return DeviceCheck(role=driver.role, kind=driver.kind, ok=False, detail="driver is in fault")
        if driver.lifecycle in (Lifecycle.CONFIGURED, Lifecycle.CLOSED):
            driver.open()
            opened_here = True
        detail = probe()
        return DeviceCheck(role=driver.role, kind=driver.kind, ok=True, detail=detail)
    except DriverError as exc:
        return DeviceCheck(role=driver.role, kind=driver.kind, ok=False, detail=exc.message)
    except OSError as exc:
        return DeviceCheck(
            role=driver.role, kind=driver.kind, ok=False, detail=f"{type(exc).__name__}: {exc}"
        )
    finally:
        if opened_here:
            with contextlib.suppress(DriverError, OSError):  # the result already says why
                driver.close()


def require_finite(driver: BaseDriver, name: str, value: float) -> float:
    """The value, or a DriverError (and FAULT) for NaN or infinity: a command bug must stop."""
    if not math.isfinite(value):
        driver._fail(f"refused a non-finite {name}: {value!r}")
    return value


def clamp(value: float, low: float, high: float) -> float:
    return low if value < low else high if value > high else value

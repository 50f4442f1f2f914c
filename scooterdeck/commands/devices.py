"""``scooterdeck devices check``: the bring-up test of every configured device (never moves a motor).

For each role in the config it builds the driver (real by kind, simulated for ``sim``),
runs its ``check()`` (which opens the device, asks it what it should answer - firmware
version, WHO_AM_I, a fix or no fix, encoder counts, PWM writable - and closes it again,
without ever activating it), and prints one row per device; ``--json`` prints the list of
``{"role", "kind", "ok", "detail"}``. Exit 0 only if every device is ok, 1 otherwise,
2 when the config itself cannot be used.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
from typing import Any

from core.config import ConfigError, ScooterdeckConfig, load_config
from core.drivers.base import DeviceCheck, Driver, DriverError, DriverSet, Role
from core.drivers.factory import build_real_driver, build_sim_driver_set, configured_roles


def register(sub: Any) -> None:
    devices = sub.add_parser("devices", help="check the configured hardware devices")
    dsub = devices.add_subparsers(dest="devices_command", required=True, metavar="SUBCOMMAND")
    check = dsub.add_parser(
        "check", help="open each configured device and check it answers; exit 1 if any is not ok"
    )
    check.add_argument("--config", required=True, metavar="FILE", help="vehicle config (YAML)")
    check.add_argument("--json", action="store_true", help="machine-readable output")
    check.set_defaults(handler=_check)


def check_devices(config: ScooterdeckConfig) -> list[DeviceCheck]:
    """One DeviceCheck per configured role; a failure in one never stops the others."""
    results: list[DeviceCheck] = []
    sim_set: DriverSet | None = None
    sim_error: str | None = None
    for role, kind in configured_roles(config):
        driver: Driver | None = None
        try:
            if kind == "sim":
                if sim_set is None and sim_error is None:
                    try:
                        sim_set = build_sim_driver_set(config)
                    except Exception as exc:  # the simulator is another package; report, go on
                        sim_error = f"simulator unavailable: {type(exc).__name__}: {exc}"
                if sim_set is None:
                    results.append(DeviceCheck(role=role, kind=kind, ok=False, detail=str(sim_error)))
                    continue
                driver = getattr(sim_set, role)
                if driver is None:
                    results.append(_missing(role, kind))
                    continue
            else:
                driver = build_real_driver(config, role)
            results.append(driver.check())
        except DriverError as exc:
            results.append(DeviceCheck(role=role, kind=kind, ok=False, detail=exc.message))
        except Exception as exc:  # a bring-up tool reports every failure as a row
            results.append(DeviceCheck(role=role, kind=kind, ok=False, detail=f"{type(exc).__name__}: {exc}"))
        finally:
            if driver is not None:
                with contextlib.suppress(Exception):  # the row above already tells what failed
                    driver.close()
    return results


def _missing(role: Role, kind: str) -> DeviceCheck:
    return DeviceCheck(
        role=role, kind=kind, ok=False, detail="the simulator provides no driver for this role"
    )


def _check(args: argparse.Namespace) -> int:
    try:
        config = load_config(args.config)
    except ConfigError as exc:
        if args.json:
            print(
                json.dumps(
                    {"error": str(exc), "problems": [p.model_dump() for p in exc.problems]}, default=str
                )
            )
        else:
            print(f"config error: {exc}", file=sys.stderr)
        return 2
    results = check_devices(config)
    if args.json:
        print(json.dumps([r.model_dump() for r in results], indent=2))
    else:
        print(format_table(results))
    return 0 if results and all(r.ok for r in results) else 1


def format_table(results: list[DeviceCheck]) -> str:
    rows = [("ROLE", "KIND", "OK", "DETAIL")]
    rows += [(r.role, r.kind, "ok" if r.ok else "FAIL", r.detail) for r in results]
    w0 = max(len(r[0]) for r in rows)
    w1 = max(len(r[1]) for r in rows)
    lines = [f"{a:<{w0}}  {b:<{w1}}  {c:<4}  {d}" for a, b, c, d in rows]
    bad = sum(1 for r in results if not r.ok)
    lines.append(f"{len(results) - bad} of {len(results)} devices ok")
    return "\n".join(lines)

"""``scooterdeck com|eig|vmin``: centre of mass by parts, eigenvalues against speed, minimum stable speed."""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import Any

from core.analysis import (
    AnalysisError,
    MassPoint,
    config_centre_of_mass,
    config_min_stable_speed,
    critical_speeds,
    eigenvalues_vs_speed,
    parse_speed_range,
    stability_model,
)
from core.config import ConfigError, ScooterdeckConfig, load_config


def register(sub: Any) -> None:
    com = sub.add_parser(
        "com",
        help="centre of mass by parts (S1 eq. (13)), optionally with added masses",
        description="Centre of mass of the config's parts (vehicle.com_parts, or the benchmark "
        "bicycle's bodies): total mass, a (forward of the rear contact) and h (height).",
    )
    com.add_argument("--config", required=True, metavar="FILE")
    com.add_argument(
        "--add-mass", action="append", default=[], metavar="KG", help="an added mass (kg); pair each with --at"
    )
    com.add_argument(
        "--at", action="append", default=[], metavar="X,Y",
        help="where the added mass sits: forward of the rear contact, height (m)",
    )
    com.add_argument("--json", action="store_true", help="machine-readable output")
    com.set_defaults(handler=_com)

    eig = sub.add_parser(
        "eig",
        help="eigenvalues of the linear model against speed, weave and capsize speeds",
        description="Eigenvalues (1/s) of the benchmark bicycle's Whipple model, or of a lean-steer "
        "vehicle's roll dynamics under its balancing PD, at each speed.",
    )
    eig.add_argument("--config", required=True, metavar="FILE")
    eig.add_argument(
        "--speeds", required=True, metavar="START:STOP:STEP", help="m/s; STOP included when it falls on a step"
    )
    eig.add_argument(
        "--critical-speeds", action="store_true", help="also the weave and capsize speeds within the range"
    )
    eig.add_argument(
        "--open-loop", action="store_true", help="lean-steer: the open loop instead of the balancing PD"
    )
    eig.add_argument("--json", action="store_true", help="machine-readable output")
    eig.set_defaults(handler=_eig)

    vmin = sub.add_parser(
        "vmin",
        help="analytic minimum stable speed sqrt(b g / k2) (S1 eq. (12))",
        description="The speed above which the roll dynamics with steering delta = -k2 phi are stable.",
    )
    vmin.add_argument("--config", required=True, metavar="FILE")
    vmin.add_argument("--k2", required=True, metavar="K", help="steer angle per roll angle (rad/rad)")
    vmin.add_argument("--json", action="store_true", help="machine-readable output")
    vmin.set_defaults(handler=_vmin)


def _error(command: str, message: str) -> int:
    print(f"scooterdeck {command}: error: {message}", file=sys.stderr)
    return 2


def _load(path: str) -> ScooterdeckConfig:
    return load_config(path)


def _number(text: str, what: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"{what} {text!r} is not a number") from None
    if not math.isfinite(value):
        raise ValueError(f"{what} must be finite, got {text!r}")
    return value


def _added_masses(masses: list[str], places: list[str]) -> list[MassPoint]:
    if len(masses) != len(places):
        raise ValueError(
            f"give one --at X,Y for each --add-mass KG (got {len(masses)} masses and {len(places)} places)"
        )
    out = []
    for kg_text, at_text in zip(masses, places, strict=True):
        kg = _number(kg_text, "--add-mass")
        if kg <= 0:
            raise ValueError(f"--add-mass must be positive, got {kg_text}")
        coords = at_text.split(",")
        if len(coords) != 2:
            raise ValueError(f"--at {at_text!r}: expected X,Y in metres, e.g. 0.44,0.45")
        out.append(MassPoint(kg, _number(coords[0], "--at X"), _number(coords[1], "--at Y")))
    return out


def _com(args: argparse.Namespace) -> int:
    try:
        config = _load(args.config)
        added = _added_masses(args.add_mass, args.at)
        result = config_centre_of_mass(config, added)
    except ConfigError as exc:
        return _error("com", str(exc))
    except (AnalysisError, ValueError) as exc:
        return _error("com", str(exc))
    data = {"mass_kg": result.mass_kg, "a_m": result.a_m, "h_m": result.h_m}
    if args.json:
        print(json.dumps(data))
    else:
        print(f"centre of mass of {config.name}" + (f" with {len(added)} added mass(es)" if added else ""))
        print(f"  mass  {result.mass_kg:10.4f} kg")
        print(f"  a     {result.a_m:10.4f} m   (forward of the rear contact)")
        print(f"  h     {result.h_m:10.4f} m   (above the ground)")
    return 0


def _eig(args: argparse.Namespace) -> int:
    try:
        config = _load(args.config)
        speeds = parse_speed_range(args.speeds)
        model = stability_model(config, open_loop=args.open_loop)
    except ConfigError as exc:
        return _error("eig", str(exc))
    except (AnalysisError, ValueError) as exc:
        return _error("eig", str(exc))
    rows = eigenvalues_vs_speed(model, speeds)
    data: dict[str, Any] = {
        "speeds": [
            {"speed_m_s": v, "eigenvalues": [[float(z.real), float(z.imag)] for z in ev]} for v, ev in rows
        ]
    }
    if args.critical_speeds:
        cs = critical_speeds(model, min(speeds), max(speeds))
        data["weave_speed_m_s"] = cs.weave_speed_m_s
        data["capsize_speed_m_s"] = cs.capsize_speed_m_s
    if args.json:
        print(json.dumps(data))
        return 0
    print(f"{config.name}: {model.description}")
    print(f"{'speed (m/s)':>12}  eigenvalues (1/s)")
    for v, ev in rows:
        print(f"{v:12.4f}  " + "   ".join(_complex_text(z) for z in ev))
    if args.critical_speeds:
        print(f"weave speed:   {_speed_text(data['weave_speed_m_s'])}")
        print(f"capsize speed: {_speed_text(data['capsize_speed_m_s'])}")
    return 0


def _complex_text(z: complex) -> str:
    if z.imag == 0.0:
        return f"{z.real:+.6f}"
    return f"{z.real:+.6f} {'+' if z.imag >= 0 else '-'} {abs(z.imag):.6f}i"


def _speed_text(v: float | None) -> str:
    return "none in the range" if v is None else f"{v:.12f} m/s"


def _vmin(args: argparse.Namespace) -> int:
    try:
        config = _load(args.config)
        k2 = _number(args.k2, "--k2")
        v = config_min_stable_speed(config, k2)
    except ConfigError as exc:
        return _error("vmin", str(exc))
    except (AnalysisError, ValueError) as exc:
        return _error("vmin", str(exc))
    if args.json:
        print(json.dumps({"min_stable_speed_m_s": v}))
    else:
        print(f"{config.name}: minimum stable speed at k2 = {k2:g}: {v:.4f} m/s  (sqrt(b g / k2), S1 eq. (12))")
    return 0

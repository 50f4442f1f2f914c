"""``scooterdeck config import-vesc``: VESC Tool's exported XML onto the drive motor's config.

VESC Tool exports the motor settings as ``VESCMOTOR.xml`` (root ``MCConfiguration``) and
the app settings as ``VESCAPP.xml`` (root ``APPConfiguration``), one element per setting,
in the firmware's units (A, V, degC, erpm, m). ``import_vesc`` reads them, maps the
settings scooterdeck uses onto ``motors.drive`` of a base config (``MAPPINGS``), converts
where the conventions differ (the firmware stores the braking and reverse limits as
negative numbers; scooterdeck keeps magnitudes), validates the result as any config, and
says what was mapped, what was left and why. Nothing is written unless the result is a
valid config.
"""

from __future__ import annotations

import math
import os
import tempfile
import xml.etree.ElementTree as ET
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from core.config import (
    ConfigError,
    ConfigProblem,
    ScooterdeckConfig,
    config_to_data,
    dump_yaml,
    load_config,
    parse_config,
)
from core.drivers.vesc import erpm_per_wheel_rad_s

MAX_XML_BYTES = 4 * 1024 * 1024  # VESC Tool's exports are about 10 kB
MOTOR_ROOT = "MCConfiguration"
APP_ROOT = "APPConfiguration"
DRIVE = "motors.drive"


@dataclass(frozen=True)
class Mapping:
    """One VESC setting and the ``motors.drive`` field it becomes."""

    tag: str
    field: str
    unit: str
    convert: Callable[[float], float | int]
    how: str  # what the conversion does, for the report


def _same(x: float) -> float:
    return x


def _magnitude(x: float) -> float:
    return abs(x)


def _integer(x: float) -> int:
    if x != int(x):
        raise ValueError(f"{x:g} is not a whole number")
    return int(x)


MAPPINGS: tuple[Mapping, ...] = (
    Mapping("l_current_max", "max_current_a", "A", _same, "motor current limit"),
    Mapping("l_current_min", "max_brake_current_a", "A", _magnitude,
            "braking motor current: the VESC stores it negative, scooterdeck as a magnitude"),
    Mapping("l_in_current_max", "max_input_current_a", "A", _same, "battery current limit"),
    Mapping("l_in_current_min", "max_regen_input_current_a", "A", _magnitude,
            "regenerative battery current: negative in the VESC, a magnitude here"),
    Mapping("l_max_erpm", "max_erpm", "erpm", _same, "electrical rpm limit"),
    Mapping("l_min_erpm", "max_reverse_erpm", "erpm", _magnitude,
            "reverse electrical rpm limit: negative in the VESC, a magnitude here"),
    Mapping("si_motor_poles", "motor_poles", "1", _integer, "motor poles"),
    Mapping("si_gear_ratio", "gear_ratio", "1", _same, "motor turns per wheel turn"),
    Mapping("si_wheel_diameter", "wheel_diameter_m", "m", _same, "wheel diameter (VESC Tool stores metres)"),
    Mapping("l_battery_cut_start", "battery_cut_start_v", "V", _same, "battery cut-off start"),
    Mapping("l_battery_cut_end", "battery_cut_end_v", "V", _same, "battery cut-off end"),
    Mapping("l_temp_fet_start", "fet_temp_start_c", "degC", _same, "FET temperature limit start"),
    Mapping("l_temp_fet_end", "fet_temp_end_c", "degC", _same, "FET temperature limit end"),
    Mapping("l_temp_motor_start", "motor_temp_start_c", "degC", _same, "motor temperature limit start"),
    Mapping("l_temp_motor_end", "motor_temp_end_c", "degC", _same, "motor temperature limit end"),
)

# Settings scooterdeck reads but does not map, and why (the rest are counted).
LEFT_REASONS: dict[str, str] = {
    "l_abs_current_max": "the VESC's own ABS_OVER_CURRENT fault threshold; it enforces it itself",
    "l_min_vin": "the VESC faults (UNDER_VOLTAGE) below it by itself; the supervisor uses the cut-off start/end",
    "l_max_vin": "the VESC faults (OVER_VOLTAGE) above it by itself",
    "l_watt_max": "power limits are not modelled by scooterdeck",
    "l_watt_min": "power limits are not modelled by scooterdeck",
    "l_max_duty": "duty limits are the VESC's own; scooterdeck commands current, rpm or brake",
    "si_battery_cells": "informational (VESC Tool's battery estimate)",
    "si_battery_ah": "informational (VESC Tool's battery estimate)",
    "m_invert_direction": "applied inside the VESC: scooterdeck expects positive commands to drive forward",
    "motor_type": "motor control is the VESC's own (FOC/BLDC settings are not scooterdeck's)",
    "controller_id": "this VESC's CAN id: set drivers.drive.can_id only when it is reached over CAN",
    "timeout_msec": "the firmware command timeout that releases the motor when commands stop",
    "timeout_brake_current": "brake current the firmware applies on its command timeout",
    "app_to_use": "the VESC's input app; scooterdeck commands it over the serial port",
}


@dataclass(frozen=True)
class Mapped:
    path: str
    value: float | int
    unit: str
    source: str
    source_value: float
    previous: Any
    note: str = ""


@dataclass(frozen=True)
class Left:
    setting: str
    value: str
    reason: str


@dataclass
class ImportResult:
    config: ScooterdeckConfig
    mapped: list[Mapped] = field(default_factory=list)
    left: list[Left] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    ignored: int = 0  # settings of the files neither mapped nor listed in ``left``

    def as_dict(self) -> dict[str, Any]:
        return {
            "mapped": [asdict(m) for m in self.mapped],
            "left": [asdict(x) for x in self.left],
            "warnings": list(self.warnings),
            "ignored_settings": self.ignored,
        }


def _problem(source: str, message: str, path: str = "") -> ConfigError:
    return ConfigError(source, [ConfigProblem(path=path, message=message)])


def read_vesc_xml(path: str | Path, root: str) -> dict[str, str]:
    """The settings of one VESC Tool export (tag -> text); ConfigError when it is not one."""
    p = Path(path)
    try:
        size = p.stat().st_size
        if size > MAX_XML_BYTES:
            raise _problem(str(p), f"file of {size} bytes is too large for a VESC Tool export")
        data = p.read_bytes()
    except OSError as exc:
        raise _problem(str(p), f"cannot read: {exc.strerror}") from None
    if b"<!DOCTYPE" in data or b"<!ENTITY" in data:
        raise _problem(str(p), "XML with a DOCTYPE or entities is not a VESC Tool export")
    try:
        tree = ET.fromstring(data)
    except ET.ParseError as exc:
        raise _problem(str(p), f"not valid XML: {exc}") from None
    if tree.tag != root:
        other = {MOTOR_ROOT: "VESCMOTOR.xml", APP_ROOT: "VESCAPP.xml"}
        hint = f" (this looks like {other[tree.tag]})" if tree.tag in other else ""
        raise _problem(str(p), f"root element <{tree.tag}>, expected <{root}>{hint}")
    return {child.tag: (child.text or "").strip() for child in tree}


def _number(source: str, tag: str, text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise _problem(source, f"<{tag}> is {text!r}, not a number") from None
    if not math.isfinite(value):
        raise _problem(source, f"<{tag}> is {text!r}, not a finite number")
    return value


def import_vesc(
    base: ScooterdeckConfig, motor_xml: str | Path, app_xml: str | Path | None = None
) -> ImportResult:
    """The base config with the VESC Tool export's limits on ``motors.drive``.

    Raises ConfigError (nothing changed) when a file is not a VESC Tool export, a value is
    not a number, the base has no drive motor, or the result is not a valid config.
    """
    src = str(motor_xml)
    motor = read_vesc_xml(motor_xml, MOTOR_ROOT)
    app = read_vesc_xml(app_xml, APP_ROOT) if app_xml is not None else {}
    if base.motors.drive is None:
        raise _problem(src, "the base config has no drive motor (motors.drive): nothing to map onto", "motors.drive")
    if not any(m.tag in motor for m in MAPPINGS):
        raise _problem(src, "none of the motor limits scooterdeck maps are in this file")
    data = config_to_data(base)
    drive: dict[str, Any] = data["motors"]["drive"]
    result = ImportResult(config=base)
    for m in MAPPINGS:
        if m.tag not in motor:
            result.left.append(Left(m.tag, "", f"not in the file: motors.drive.{m.field} keeps {drive[m.field]!r}"))
            continue
        raw = _number(src, m.tag, motor[m.tag])
        try:
            value = m.convert(raw)
        except ValueError as exc:
            raise _problem(src, f"<{m.tag}>: {exc}") from None
        previous = drive[m.field]
        drive[m.field] = value
        result.mapped.append(Mapped(f"{DRIVE}.{m.field}", value, m.unit, m.tag, raw, previous, m.how))
    for tag, reason in LEFT_REASONS.items():
        settings = motor if tag in motor else app
        if tag in settings:
            result.left.append(Left(tag, settings[tag], reason))
    known = {m.tag for m in MAPPINGS} | set(LEFT_REASONS) | {"ConfigVersion"}
    result.ignored = sum(1 for tag in (*motor, *app) if tag not in known)
    try:
        config = parse_config(data, f"{src} on {base.name!r}")
    except ConfigError as exc:
        tags = {f"{DRIVE}.{m.field}": m.tag for m in MAPPINGS}
        raise ConfigError(exc.source, [
            p.model_copy(update={"message": f"{p.message} (from <{tags[p.path]}>)"}) if p.path in tags else p
            for p in exc.problems
        ]) from None
    result.config = config
    result.warnings.extend(_warnings(config, motor, app))
    return result


def _warnings(config: ScooterdeckConfig, motor: dict[str, str], app: dict[str, str]) -> list[str]:
    out: list[str] = []
    d = config.motors.drive
    assert d is not None
    per = erpm_per_wheel_rad_s(d.motor_poles, d.gear_ratio)
    if d.max_erpm is not None:
        wheel = d.max_erpm / per
        if wheel < d.max_wheel_speed_rad_s:
            out.append(
                f"the VESC's erpm limit {d.max_erpm:g} is {wheel:.1f} rad/s of wheel speed, below "
                f"motors.drive.max_wheel_speed_rad_s {d.max_wheel_speed_rad_s:g}: the VESC limits first"
            )
    vehicle_r = getattr(config.vehicle, "r_wheel_m", None)
    diameter = d.wheel_diameter_m
    if diameter is not None and vehicle_r is not None and abs(diameter - 2 * vehicle_r) > 0.01:
        out.append(
            f"the VESC's wheel diameter {diameter:g} m differs from 2 x vehicle.r_wheel_m "
            f"= {2 * vehicle_r:g} m: scooterdeck uses vehicle.r_wheel_m; the VESC uses its own only "
            "for the speed it displays"
        )
    if motor.get("m_invert_direction", "0") not in ("0", ""):
        out.append("this VESC inverts the motor direction: check that a positive current drives forward")
    timeout = app.get("timeout_msec")
    if timeout is not None:
        try:
            ms = float(timeout)
        except ValueError:
            ms = math.nan
        if not ms > 0:
            out.append(
                f"timeout_msec is {timeout}: the firmware's command timeout is off, so the motor is NOT "
                "released when the loop stops sending; set it (1000 ms is the firmware's default)"
            )
        elif ms > 1000:
            out.append(f"timeout_msec is {ms:g} ms: the motor keeps its last command that long after the loop dies")
    return out


def write_config_atomically(config: ScooterdeckConfig, out: str | Path, header: str) -> None:
    """Write the YAML next to its final place, then rename over it (no half-written file)."""
    target = Path(out)
    text = header + dump_yaml(config)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def import_files(
    motor_xml: str | Path, app_xml: str | Path | None, base_path: str | Path, out: str | Path
) -> ImportResult:
    """Load the base, import, validate, and only then write ``out``."""
    base = load_config(base_path)
    result = import_vesc(base, motor_xml, app_xml)
    if not Path(out).parent.is_dir():
        raise _problem(str(out), "the output's directory does not exist")
    sources = ", ".join(str(p) for p in (motor_xml, app_xml) if p is not None)
    header = f"# Imported by `scooterdeck config import-vesc` from {sources} onto {base_path}.\n"
    write_config_atomically(result.config, out, header)
    return result

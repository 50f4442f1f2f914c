"""LabVIEW's ``configuration.xml`` (the Configuration cluster of Autobike's Configuration.VI) onto our config.

The file is LabVIEW's XML flattening of a cluster (``<LVData>``: ``<Cluster>`` with
``<Name>`` and elements ``<DBL>``, ``<I64>``, ``<I32>``, ``<U32>``, ``<Boolean>``,
``<String>``, each with ``<Name>`` and ``<Val>``). ``parse_labview_xml`` gives the values by
path (``Task Periods/IMU (us)``); ``import_labview`` lays them over a base config and
returns the validated result with a report of where each field went, which it could not
place and why, and which contradict each other. Units are converted on the way: periods
in microseconds to seconds, angles in radians to degrees, motor rpm to steer rate.

What the fields mean (Autobike's ``Startup_labview_v2.m`` and manual): the accelerometer
and gyro bias clusters are labelled "(m/s)" but hold m/s^2 and rad/s; "Fork Angle (rad)"
and "lambda" both describe the steer axis, and lambda is the one the estimator's and
controller's equations use; "Wheelbase (m)" sits beside lr and lf, which the equations
use (b = lr + lf); k1, k2, e1_max and Ad/Bd/C/D (``_t``, or ``_tmin``/``_tmax`` with
Vmin/Vmax for a gain schedule over speed) are the trajectory controller's gains and the
discretized roll model of Autobike's MATLAB design, for which our typed config has no field.
"""

from __future__ import annotations

import math
import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from typing import Any

from core.autobike.errors import AutobikeFileError, decode_text
from core.config import ConfigError, ScooterdeckConfig, config_to_data, parse_config

MAX_XML_BYTES = 1024 * 1024
_NS = re.compile(r"^\{[^}]*\}")
_SCALARS = {"DBL", "SGL", "EXT", "I8", "I16", "I32", "I64", "U8", "U16", "U32", "U64", "Boolean", "String"}


def _tag(el: ET.Element) -> str:
    return _NS.sub("", el.tag)


def _child_text(el: ET.Element, name: str) -> str | None:
    for c in el:
        if _tag(c) == name:
            return c.text or ""
    return None


def parse_labview_xml(text: str, source: str = "configuration.xml") -> dict[str, float | bool | str]:
    """Every scalar of the LVData document by its path of cluster names (``A/B``)."""
    if re.search(r"<!(DOCTYPE|ENTITY)", text[:4096], re.IGNORECASE):
        raise AutobikeFileError(source, ["XML with a DOCTYPE or entities is refused"])
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise AutobikeFileError(source, [f"not valid XML: {exc}"]) from None
    if _tag(root) != "LVData":
        raise AutobikeFileError(source, [f"not a LabVIEW data file: the root is <{_tag(root)}>, not <LVData>"])
    out: dict[str, float | bool | str] = {}
    problems: list[str] = []

    def walk(el: ET.Element, prefix: str) -> None:
        for c in el:
            tag = _tag(c)
            if tag == "Cluster":
                name = _child_text(c, "Name") or "?"
                # the top-level cluster is the Configuration itself: paths start below it
                walk(c, name if prefix == "" and name != "Configuration" else (f"{prefix}/{name}" if prefix else ""))
            elif tag in _SCALARS:
                name = _child_text(c, "Name") or "?"
                raw = (_child_text(c, "Val") or "").strip()
                path = f"{prefix}/{name}" if prefix else name
                if tag == "String":
                    out[path] = raw
                elif tag == "Boolean":
                    out[path] = raw not in ("0", "FALSE", "false", "")
                else:
                    try:
                        value = float(raw)
                    except ValueError:
                        problems.append(f"{path}: {raw!r} is not a number")
                        continue
                    if not math.isfinite(value):
                        problems.append(f"{path}: {raw!r} is not finite")
                        continue
                    out[path] = value

    walk(root, "")
    if problems:
        raise AutobikeFileError(source, problems)
    if not out:
        raise AutobikeFileError(source, ["no values in the file (is it Configuration.VI's cluster?)"])
    return out


def parse_labview_bytes(data: bytes, source: str = "configuration.xml") -> dict[str, float | bool | str]:
    return parse_labview_xml(decode_text(data, source, MAX_XML_BYTES), source)


@dataclass(frozen=True)
class Placement:
    """One LabVIEW field put into the config: from what, to where, converted how."""

    labview: str
    labview_value: float
    path: str
    value: float | int
    unit: str
    note: str = ""


@dataclass(frozen=True)
class NotPlaced:
    labview: str
    labview_value: float | bool | str
    reason: str


@dataclass
class LabviewImport:
    """The imported config and the report of every field."""

    config: ScooterdeckConfig
    placed: list[Placement] = field(default_factory=list)
    not_placed: list[NotPlaced] = field(default_factory=list)
    contradictions: list[str] = field(default_factory=list)

    def report(self) -> dict[str, Any]:
        return {
            "name": self.config.name,
            "placed": [p.__dict__ for p in self.placed],
            "not_placed": [n.__dict__ for n in self.not_placed],
            "contradictions": self.contradictions,
        }


_NO_HOME = {
    "k1": "trajectory controller gain of Autobike's design (lateral error); our path_lqr has weights, not gains",
    "k2": "trajectory controller gain of Autobike's design (heading error); our path_lqr has weights, not gains",
    "e1_max": "Autobike's lateral-error saturation of its trajectory controller; no such field in our controller",
    "Vmin": "lower end of Autobike's gain schedule over speed (the _tmin matrices); our controllers are not scheduled",
    "Vmax": "upper end of Autobike's gain schedule over speed (the _tmax matrices); our controllers are not scheduled",
    "Emergency Stop (us)": "our e-stop input is read every control cycle and latched between cycles",
    "Steering Motor Encoder (us)": "our steering encoder is read every control cycle",
    "State Estimator (us)": "our estimator runs in the control cycle (placed from 'Balancing Controller (us)')",
    "Drive Motor (us)": "our drive motor is read and commanded every control cycle",
    "Logging (us)": "our recorder records every message of every topic; it has no logging period",
}
_MATRIX = re.compile(r"^(Ad|Bd|C|D)_t(min|max)?$")


def import_labview(
    values: dict[str, float | bool | str],
    base: ScooterdeckConfig,
    *,
    obtained_at: str | None = None,
    name: str | None = None,
) -> LabviewImport:
    """``values`` (from ``parse_labview_xml``) laid over ``base``; raises ConfigError if the result is invalid."""
    data = config_to_data(base)
    placed: list[Placement] = []
    not_placed: list[NotPlaced] = []
    contradictions: list[str] = []
    used: set[str] = set()
    lean = base.is_lean_steer

    def num(key: str) -> float | None:
        v = values.get(key)
        return float(v) if isinstance(v, float | int) and not isinstance(v, bool) else None

    def put(key: str, path: str, value: float | int, unit: str, note: str = "") -> None:
        node = data
        parts = path.split(".")
        for p in parts[:-1]:
            if node.get(p) is None:
                node[p] = {}
            node = node[p]
        node[parts[-1]] = value
        lv = num(key)
        placed.append(Placement(key, lv if lv is not None else math.nan, path, value, unit, note))
        used.add(key)

    def skip(key: str, reason: str) -> None:
        if key in values:
            not_placed.append(NotPlaced(key, values[key], reason))
            used.add(key)

    # calibration: bias clusters (labelled m/s; the values are m/s^2 and rad/s)
    for axis in "XYZ":
        a = num(f"Accelerometer Bias/{axis} (m/s)")
        if a is not None:
            put(f"Accelerometer Bias/{axis} (m/s)", f"calibration.accel.offset_{axis.lower()}_m_s2", a, "m/s^2",
                "the cluster says m/s; an accelerometer bias is m/s^2")
        g = num(f"Gyroscope Bias/{axis} (m/s)")
        if g is not None:
            put(f"Gyroscope Bias/{axis} (m/s)", f"calibration.gyro.bias_{axis.lower()}_rad_s", g, "rad/s",
                "the cluster says m/s; a gyro bias is rad/s")
    if any(k.startswith("Accelerometer Bias/") for k in used):
        data["calibration"]["accel"]["method"] = "manual"  # typed into Configuration.VI
        data["calibration"]["accel"]["obtained_at"] = obtained_at
    if any(k.startswith("Gyroscope Bias/") for k in used):
        data["calibration"]["gyro"]["method"] = "gyro-calibration"  # measured standing still on the myRIO
        data["calibration"]["gyro"]["obtained_at"] = obtained_at

    # steering motor
    steering = data["motors"].get("steering")
    if lean and steering is not None:
        gear, pulley = num("Steering Motor Gear Ratio"), num("Steering Pully Gear Ratio")
        if gear is not None:
            put("Steering Motor Gear Ratio", "motors.steering.gearbox_ratio", gear, "1")
        if pulley is not None:
            put("Steering Pully Gear Ratio", "motors.steering.pulley_ratio", pulley, "1")
        cpr = num("Steering Encoder CPR")
        if cpr is not None:
            put("Steering Encoder CPR", "motors.steering.encoder_counts_per_rev", round(cpr), "counts/rev",
                "counts per motor revolution, as the encoder's counter delivers them")
        rpm = num("Steering Motor Max RPM")
        if rpm is not None:
            g = gear if gear is not None else float(steering["gearbox_ratio"])
            p = pulley if pulley is not None else float(steering["pulley_ratio"])
            rate = rpm * 2 * math.pi / 60 / (g * p)
            put("Steering Motor Max RPM", "motors.steering.max_steer_rate_rad_s", round(rate, 6), "rad/s",
                f"{rpm:g} rpm at the motor / ({g:g} x {p:g}) at the steering axis")
            if data["drivers"].get("steering", {}).get("kind") == "escon":
                data["drivers"]["steering"]["max_motor_speed_rpm"] = rpm
                placed.append(Placement("Steering Motor Max RPM", rpm, "drivers.steering.max_motor_speed_rpm",
                                        rpm, "rpm"))
        max_steer = num("Max Allowed Steering Angle (rad)")
        if max_steer is not None:
            deg = round(math.degrees(max_steer), 6)
            put("Max Allowed Steering Angle (rad)", "motors.steering.max_steer_angle_deg", deg, "deg",
                "the controller steers no further out than this")
            put("Max Allowed Steering Angle (rad)", "safety.steer_stop_limit_deg", deg, "deg",
                "LabVIEW stops the run when the limit is hit ('Steering angle limit was hit')")
    else:
        for k in ("Steering Motor Gear Ratio", "Steering Pully Gear Ratio", "Steering Encoder CPR",
                  "Steering Motor Max RPM", "Max Allowed Steering Angle (rad)"):
            skip(k, "the base config's vehicle has no steering motor")

    # vehicle geometry: the equations use lr, lf and lambda
    if lean:
        lr, lf, lam = num("lr"), num("lf"), num("lambda")
        if lr is not None:
            put("lr", "vehicle.lr_m", lr, "m")
        if lf is not None:
            put("lf", "vehicle.lf_m", lf, "m")
        wb = num("Wheelbase (m)")
        if wb is not None:
            b = (lr if lr is not None else float(data["vehicle"]["lr_m"])) + (
                lf if lf is not None else float(data["vehicle"]["lf_m"]))
            if abs(wb - b) > 1e-3:
                contradictions.append(
                    f"'Wheelbase (m)' {wb:g} m contradicts lr + lf = {b:.4g} m; the equations use lr and lf "
                    f"(wheelbase = lr + lf), so lr and lf were taken")
                skip("Wheelbase (m)", f"contradicts lr + lf = {b:.4g} m, which the equations use")
            else:
                skip("Wheelbase (m)", "agrees with lr + lf, which are placed")
        if lam is not None:
            put("lambda", "vehicle.lambda_deg", round(math.degrees(lam), 6), "deg", "lambda in rad -> deg")
        fork = num("Fork Angle (rad)")
        if fork is not None:
            if lam is not None and abs(fork - lam) > 1e-3:
                contradictions.append(
                    f"'Fork Angle (rad)' {fork:g} rad ({math.degrees(fork):.1f} deg) contradicts 'lambda' "
                    f"{lam:g} rad ({math.degrees(lam):.1f} deg); the equations use lambda, so lambda was taken")
                skip("Fork Angle (rad)", "contradicts lambda, which the equations use")
            elif lam is None:
                put("Fork Angle (rad)", "vehicle.lambda_deg", round(math.degrees(fork), 6), "deg")
            else:
                skip("Fork Angle (rad)", "agrees with lambda, which is placed")
        r = num("Wheel radius")
        if r is not None:
            put("Wheel radius", "vehicle.r_wheel_m", r, "m", "LabVIEW's speed = 'Speed VESC' x this radius")

    # balancing controller
    kp, kd = num("Balancing Controller/Kp (/s)"), num("Balancing Controller/Kd (1)")
    if lean and data["control"].get("balance") is not None:
        if kp is not None:
            put("Balancing Controller/Kp (/s)", "control.balance.kp", kp, "1/s")
        if kd is not None:
            put("Balancing Controller/Kd (1)", "control.balance.kd", kd, "1")
    else:
        skip("Balancing Controller/Kp (/s)", "the base config has no balancing PD")
        skip("Balancing Controller/Kd (1)", "the base config has no balancing PD")

    # task periods (microseconds)
    periods = {
        "Task Periods/IMU (us)": "tasks.imu_period_s",
        "Task Periods/GNSS (us)": "tasks.gnss_period_s",
        "Task Periods/Balancing Controller (us)": "tasks.control_period_s",
        "Task Periods/Visualization (us)": "tasks.telemetry_period_s",
    }
    for key, path in periods.items():
        us = num(key)
        if us is not None:
            put(key, path, us / 1e6, "s", f"{us:g} us")
    est = num("Task Periods/State Estimator (us)")
    ctl = num("Task Periods/Balancing Controller (us)")
    if est is not None and ctl is not None and est != ctl:
        contradictions.append(
            f"'State Estimator (us)' {est:g} differs from 'Balancing Controller (us)' {ctl:g}: our estimator "
            f"runs in the control cycle, at the controller's period")
    for k in list(values):
        short = k.split("/")[-1]
        if k.startswith("Task Periods/") and k not in used and short in _NO_HOME:
            skip(k, _NO_HOME[short])

    # drive
    drive_gear = num("Drive Motor Gear Ratio")
    if drive_gear is not None:
        if lean and data["motors"].get("drive") is not None and 0 < drive_gear <= 100:
            put("Drive Motor Gear Ratio", "motors.drive.gear_ratio", drive_gear, "1")
        else:
            skip("Drive Motor Gear Ratio",
                 f"{drive_gear:g} is not motor turns per wheel turn of a hub drive (motors.drive.gear_ratio "
                 f"allows up to 100); LabVIEW's own use of it is not documented")

    # no home
    for k in list(values):
        if k in used:
            continue
        if k in _NO_HOME:
            skip(k, _NO_HOME[k])
        elif _MATRIX.match(k):
            skip(k, "Autobike's discretized roll model from its MATLAB design; our estimator and controllers "
                    "derive their models from the vehicle parameters")
        else:
            skip(k, "no field of the config corresponds")
    if name is not None:
        data["name"] = name
    try:
        config = parse_config(data, source="configuration.xml over the base config")
    except ConfigError as exc:
        raise exc from None
    return LabviewImport(config=config, placed=placed, not_placed=not_placed, contradictions=contradictions)


def date_from_folder(name: str) -> str | None:
    """``...-2023-06-02-105059`` (a LabVIEW run folder) as ISO 8601, or None."""
    m = re.search(r"(\d{4})-(\d{2})-(\d{2})-(\d{2})(\d{2})(\d{2})$", name)
    if m is None:
        m2 = re.search(r"(\d{4})-(\d{2})-(\d{2})", name)
        return f"{m2.group(1)}-{m2.group(2)}-{m2.group(3)}" if m2 else None
    y, mo, d, h, mi, s = m.groups()
    return f"{y}-{mo}-{d}T{h}:{mi}:{s}"

"""Import an Autobike LabVIEW log (a run folder or a bare data CSV) as one of our MCAP runs.

A LabVIEW run folder holds ``dataN.csv`` (``core.autobike.data_log``), ``configuration.xml``
(what Configuration.VI held, ``core.autobike.labview_config``) and ``event.log`` (one
``<ms tick> <LEVEL> <text>`` line per event, on the data's ``Time (ms)`` clock). The MCAP
has, on the same topics as our own runs:

- ``/imu``, ``/steering``, ``/drive``, ``/gnss``: the raw sensors mapped with the vehicle's
  sensor mapping (``config.sensors``) and calibration, at their logged times;
- ``/onboard/estimate`` and ``/onboard/controller``: the on-board estimate and controller
  signals in LabVIEW's conventions;
- ``/tf`` (world -> ``onboard/base_link`` from the on-board estimate) and ``/gnss/fix``
  derived as in our recordings; ``event.log`` lines and the
  import's own warnings as ``/log`` (foxglove.Log);
- the config as metadata (``scooterdeck.config``), the LabVIEW configuration and
  ``event.log`` as attachments, and the import's summary (``scooterdeck.import``).

The time base is the log's first row (t = 0 s); the file's epoch is the folder's date and
time when its name carries one (``...-2023-06-02-105059``, taken as UTC), else the data
file's modification time. Everything odd in the log is a warning; input that is not an
Autobike log raises ``AutobikeFileError`` and writes nothing.
"""

from __future__ import annotations

import datetime as dt
import re
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pydantic import BaseModel

from core.autobike.data_log import (
    COL_TIME,
    REQUIRED,
    DataLog,
    read_data_log,
    sensor_messages,
    wheel_speed_scale_from_gnss,
)
from core.autobike.errors import AutobikeFileError
from core.autobike.labview_config import date_from_folder, parse_labview_bytes
from core.autobike.mcap_io import write_run
from core.config import LeanSteerVehicle, ScooterdeckConfig
from core.messages import ControllerInternals
from core.runtime import foxglove

MAX_EVENT_LOG_BYTES = 4 * 1024 * 1024
_EVENT = re.compile(r"^\s*(\d+)\s+(INFO|WARNING|WARN|ERROR|DEBUG|FATAL)\s+(.*)$")
_LEVELS = {
    "DEBUG": foxglove.LogLevel.DEBUG,
    "INFO": foxglove.LogLevel.INFO,
    "WARN": foxglove.LogLevel.WARNING,
    "WARNING": foxglove.LogLevel.WARNING,
    "ERROR": foxglove.LogLevel.ERROR,
    "FATAL": foxglove.LogLevel.FATAL,
}
ONBOARD_FRAME = "onboard/base_link"  # the on-board estimate's pose in /tf (ours is base_link)
SCALE_DISAGREEMENT = 0.2  # warn when GNSS implies a wheel-speed scale 20 % off the configured one


@dataclass(frozen=True)
class LogEvent:
    t_s: float
    level: str
    text: str


@dataclass
class ImportResult:
    """What an import wrote: counts per topic, duration, warnings, the files it read."""

    out: Path
    rows: int
    duration_s: float
    counts: dict[str, int]
    warnings: list[str]
    files: dict[str, str] = field(default_factory=dict)
    events: int = 0

    def as_json(self) -> dict[str, Any]:
        return {
            "out": str(self.out),
            "rows": self.rows,
            "duration_s": self.duration_s,
            "messages": sum(self.counts.values()),
            "counts": dict(sorted(self.counts.items())),
            "events": self.events,
            "files": self.files,
            "warnings": self.warnings,
        }


@dataclass(frozen=True)
class LogFolder:
    """The files of one LabVIEW run: the data CSV and, when present, configuration and events."""

    data: Path
    configuration: Path | None
    events: Path | None
    name: str


def _looks_like_data(path: Path) -> bool:
    try:
        with path.open("r", encoding="utf-8", errors="replace") as f:
            head = f.readline(16384)
    except OSError:
        return False
    return all(c in head for c in REQUIRED)


def find_log_files(path: Path) -> LogFolder:
    """The log's files: ``path`` is a folder (one data CSV in it) or a data CSV itself."""
    p = Path(path)
    if p.is_file():
        folder = p.parent
        cfg, ev = folder / "configuration.xml", folder / "event.log"
        return LogFolder(p, None, None, p.stem) if not cfg.exists() and not ev.exists() else LogFolder(
            p, cfg if cfg.is_file() else None, ev if ev.is_file() else None, folder.name
        )
    if not p.is_dir():
        raise AutobikeFileError(str(p), ["no such file or folder"])
    csvs = sorted(f for f in p.iterdir() if f.is_file() and f.suffix.lower() == ".csv" and _looks_like_data(f))
    if not csvs:
        raise AutobikeFileError(str(p), ["no Autobike data CSV in the folder (a header with Time (ms), ...)"])
    if len(csvs) > 1:
        names = ", ".join(f.name for f in csvs)
        raise AutobikeFileError(str(p), [f"{len(csvs)} data CSVs in the folder ({names}): import one of them"])
    cfg, ev = p / "configuration.xml", p / "event.log"
    return LogFolder(csvs[0], cfg if cfg.is_file() else None, ev if ev.is_file() else None, p.name)


def parse_event_log(text: str, t0_ms: float, warnings: list[str]) -> list[LogEvent]:
    """``<ms> <LEVEL> <text>`` lines on the data's clock, as seconds from the log's first row."""
    out: list[LogEvent] = []
    bad = 0
    for line in text.splitlines():
        if not line.strip():
            continue
        m = _EVENT.match(line)
        if m is None:
            bad += 1
            continue
        out.append(LogEvent((int(m.group(1)) - t0_ms) / 1000.0, m.group(2), m.group(3).strip()))
    if bad:
        warnings.append(f"event.log: {bad} line(s) not of the form '<ms> <LEVEL> <text>', skipped")
    return out


def _epoch_ns(folder: LogFolder) -> int:
    iso = date_from_folder(folder.name)
    if iso is not None:
        try:
            when = dt.datetime.fromisoformat(iso).replace(tzinfo=dt.UTC)
            return int(when.timestamp() * 1e9)
        except ValueError:
            pass
    return int(folder.data.stat().st_mtime * 1e9)


def run_messages(log: DataLog, config: ScooterdeckConfig, events: list[LogEvent], epoch_ns: int,
                 warnings: list[str]) -> Iterator[tuple[str, BaseModel]]:
    """Every message of the imported run in time order (sensors, on-board, log lines)."""
    c = log.columns
    pending = sorted(events, key=lambda e: e.t_s)
    notes = [LogEvent(0.0, "WARNING", f"import: {w}") for w in warnings]
    pending = notes + pending
    i = 0
    rollref = c.get("Rollref")
    err1, err2 = c.get("Error1"), c.get("Error2")
    rate = c.get("Steerrate input (rad/s)")
    for k, sample in enumerate(sensor_messages(log, config)):
        while i < len(pending) and pending[i].t_s <= sample.t_s:
            e = pending[i]
            yield "/log", foxglove.log_line(_LEVELS[e.level], e.text, epoch_ns + round(e.t_s * 1e9),
                                            name="labview" if not e.text.startswith("import:") else "import")
            i += 1
        yield "/imu", sample.imu
        if sample.gnss is not None:
            yield "/gnss", sample.gnss
        yield "/steering", sample.steering
        if sample.drive is not None:
            yield "/drive", sample.drive
        if sample.onboard is not None:
            yield "/onboard/estimate", sample.onboard
            tf = foxglove.pose_transform(sample.onboard, epoch_ns + round(sample.t_s * 1e9), child=ONBOARD_FRAME)
            if tf is not None:
                yield "/tf", tf
        if rollref is not None or rate is not None:
            yield "/onboard/controller", ControllerInternals(
                t_s=sample.t_s,
                controller="labview",
                roll_ref_rad=_finite_or_zero(rollref, k),
                lateral_error_m=_finite_or_zero(err1, k),
                heading_error_rad=_finite_or_zero(err2, k),
                steer_rate_cmd_rad_s=_finite_or_zero(rate, k),
            )
    for e in pending[i:]:
        yield "/log", foxglove.log_line(_LEVELS[e.level], e.text, epoch_ns + round(max(e.t_s, 0.0) * 1e9),
                                        name="labview")


def _finite_or_zero(col: Any, k: int) -> float:
    if col is None:
        return 0.0
    v = float(col[k])
    return v if v == v and abs(v) != float("inf") else 0.0


def import_autobike(path: Path, config: ScooterdeckConfig, out: Path) -> ImportResult:
    """Import a LabVIEW log folder or data CSV into ``out`` (MCAP); see the module docstring."""
    if not isinstance(config.vehicle, LeanSteerVehicle):
        raise AutobikeFileError(str(path), [f"the config is a {config.vehicle.kind}; Autobike logs are lean-steer"])
    folder = find_log_files(Path(path))
    log = read_data_log(folder.data)
    warnings = list(log.warnings)
    files = {"data": folder.data.name}
    attachments: dict[str, bytes] = {}
    extra: dict[str, dict[str, str]] = {}
    if folder.configuration is not None:
        files["configuration"] = folder.configuration.name
        blob = folder.configuration.read_bytes()
        try:
            values = parse_labview_bytes(blob, str(folder.configuration))
        except AutobikeFileError as exc:
            warnings.append(f"configuration.xml not read: {exc}")
        else:
            attachments["configuration.xml"] = blob
            extra["autobike.configuration"] = {k: str(v) for k, v in values.items()}
    events: list[LogEvent] = []
    if folder.events is not None:
        files["events"] = folder.events.name
        blob = folder.events.read_bytes()
        if len(blob) > MAX_EVENT_LOG_BYTES:
            warnings.append(f"event.log is {len(blob)} bytes: not read")
        else:
            text = blob.decode("utf-8", errors="replace")
            events = parse_event_log(text, float(log.col(COL_TIME)[0]), warnings)
            attachments["event.log"] = blob
    scale_radius = wheel_speed_scale_from_gnss(log)
    if scale_radius is not None:
        implied = scale_radius / config.vehicle.r_wheel_m
        configured = config.sensors.wheel_speed_scale
        if abs(implied / configured - 1.0) > SCALE_DISAGREEMENT:
            warnings.append(
                f"GNSS speed implies a wheel-speed scale of {implied:.3f} ({scale_radius:.3f} m per logged rad), "
                f"the config's sensors.wheel_speed_scale is {configured:g}: the wheel-speed column may be wrong in "
                f"this log")
    epoch = _epoch_ns(folder)
    summary = {
        "source": folder.name,
        "rows": str(log.rows),
        "rows_in_file": str(log.rows_in_file),
        "duration_s": f"{log.duration_s:.3f}",
        "warnings": "\n".join(warnings),
        "files": ", ".join(f"{k}={v}" for k, v in files.items()),
    }
    extra["scooterdeck.import"] = summary
    counts = write_run(
        out, config, run_messages(log, config, events, epoch, warnings), epoch_ns=epoch,
        metadata={"source": "autobike-import", "imported_from": folder.name},
        extra_metadata=extra, attachments=attachments,
    )
    return ImportResult(out=Path(out), rows=log.rows, duration_s=log.duration_s, counts=counts.by_topic,
                        warnings=warnings, files=files, events=len(events))

"""The CPU-heavy halves of the Autobike routes, as plain functions of plain data that run in a job worker.

``server.autobike_api`` runs each through ``server.jobs.JobPool`` (in a process of its
own at normal priority); each calls the one implementation in ``core.autobike`` (the same
import and replay the CLI runs) and returns what the route answers with, as plain data:
no ``ServerContext``, no HTTP. Errors are the core's (``AutobikeFileError``,
``ConfigError``, ``RunFileError``, ``ValueError``) plus ``AlreadyImported``.

Each writes only into the work directory it is given, which the route removes whatever
happens (a worker killed mid-job leaves nothing behind); the route moves the result into
the runs directory once the job has answered.

The core modules are imported inside the functions: a worker imports only what its job
needs (a trajectory check never loads the control cycle).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from core.autobike.log_import import ImportResult
    from core.autobike.replay import ReplayResult
    from core.config import FieldChange, ScooterdeckConfig


class AlreadyImported(Exception):
    """The upload's run exists already (same file content and name)."""

    def __init__(self, name: str) -> None:
        self.name = name
        super().__init__(f"this file is already imported as {name!r}")


@dataclass
class LabviewPreview:
    """A configuration.xml laid over a config: the result, the diff and the report."""

    config: ScooterdeckConfig
    changes: list[FieldChange]
    placed: list[dict[str, Any]]
    not_placed: list[dict[str, Any]]
    contradictions: list[str]


@dataclass
class TrajectoryCheck:
    """A checked trajectory CSV: its content id, preview figures and points."""

    tid: str
    preview: dict[str, Any]
    points: list[tuple[float, float]] = field(default_factory=list)


@dataclass
class ImportedLog:
    """A log imported into ``staged`` (in the work directory), to be moved to ``runs_dir / name``."""

    name: str
    staged: Path
    result: ImportResult


def preview_labview(raw: bytes, base: ScooterdeckConfig) -> LabviewPreview:
    """``raw`` (a configuration.xml) over ``base``; raises AutobikeFileError or ConfigError."""
    from core.autobike.labview_config import import_labview, parse_labview_bytes
    from core.config import config_to_data, diff_documents

    values = parse_labview_bytes(raw, "configuration.xml")
    result = import_labview(values, base)
    return LabviewPreview(
        config=result.config,
        changes=diff_documents(config_to_data(base), config_to_data(result.config)),
        placed=[dict(p.__dict__) for p in result.placed],
        not_placed=[dict(n.__dict__) for n in result.not_placed],
        contradictions=list(result.contradictions),
    )


def check_trajectory(raw: bytes, name: str) -> TrajectoryCheck:
    """A trajectorymat CSV checked (AutobikeFileError naming each bad row) and previewed."""
    from core.autobike.trajectory_file import parse_trajectory_bytes
    from core.autobike.upload import content_id

    table = parse_trajectory_bytes(raw, name)
    preview = table.preview()
    preview.pop("points", None)
    return TrajectoryCheck(tid=content_id(raw), preview=preview, points=list(table.points))


def import_log(raw: bytes, filename: str, config: ScooterdeckConfig, work_dir: Path, runs_dir: Path) -> ImportedLog:
    """A zipped LabVIEW run folder or a data CSV imported with ``config`` into ``work_dir``."""
    from core.autobike.log_import import import_autobike
    from core.autobike.upload import content_id, safe_stem, unpack_zip

    if raw[:4] == b"PK\x03\x04":
        folder = unpack_zip(raw, work_dir / "unpacked", filename)
        source = folder
        label = folder.name if folder.name != "unpacked" else filename
    else:
        folder = work_dir / "unpacked"
        folder.mkdir()
        source = folder / (safe_stem(filename, "data") + ".csv")
        source.write_bytes(raw)
        label = filename
    name = f"autobike-{safe_stem(label, 'log')}-{content_id(raw)}"
    if (runs_dir / f"{name}.mcap").exists():
        raise AlreadyImported(name)
    staged = work_dir / f"{name}.mcap"
    return ImportedLog(name=name, staged=staged, result=import_autobike(source, config, staged))


def replay_log(path: Path, config: ScooterdeckConfig, staged: Path) -> ReplayResult:
    """``path`` replayed with ``config`` through the control cycle into ``staged``; its figures.

    The replayed estimates stay here (the route answers with the figures; the run file
    holds the estimates), so the answer that crosses back is small.
    """
    from core.autobike.replay import replay_file

    return replace(replay_file(path, config, staged), estimates=[])

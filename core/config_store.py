"""Versioned, crash-safe store of one vehicle's configuration documents.

Every save is a new numbered version: a file ``v000042.yaml`` holding a small header
(version, time, author, source) and the whole document. A version file is written to a
temporary file, fsynced, then *linked* to its final name (``os.link`` fails if the name
exists, so two writers can never take the same number and a version is never
overwritten), and the directory is fsynced. A process killed at any instant therefore
leaves either no new version or a complete one; stray temporary files are ignored and
swept on the next open. Nothing is ever rewritten in place: a rollback is itself a new
version whose content is the old one's.
"""

from __future__ import annotations

import os
import re
import tempfile
import threading
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, ConfigDict

from core.config import (
    ConfigError,
    ConfigProblem,
    FieldChange,
    ScooterdeckConfig,
    config_to_data,
    diff_documents,
    parse_config,
)

_VERSION_RE = re.compile(r"^v(\d{6,})\.yaml$")
_TMP_PREFIX = ".tmp-"


class VersionInfo(BaseModel):
    """One saved version's header."""

    model_config = ConfigDict(frozen=True)

    version: int
    saved_at: str
    author: str
    source: str
    name: str


class StoreError(Exception):
    """The store cannot do what was asked (unknown version, unreadable directory)."""


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class ConfigStore:
    """All versions of one vehicle's configuration, in one directory."""

    def __init__(self, directory: str | Path) -> None:
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._sweep_temporaries()

    # -- reading ---------------------------------------------------------------------
    def _version_files(self) -> list[tuple[int, Path]]:
        out = []
        for entry in self.directory.iterdir():
            m = _VERSION_RE.match(entry.name)
            if m:
                out.append((int(m.group(1)), entry))
        return sorted(out)

    def _read(self, path: Path) -> tuple[VersionInfo, dict[str, Any]]:
        with path.open(encoding="utf-8") as f:
            data = yaml.safe_load(f)
        if not isinstance(data, dict) or "header" not in data or "config" not in data:
            raise StoreError(f"{path.name}: not a version file")
        return VersionInfo.model_validate(data["header"]), data["config"]

    def versions(self) -> list[VersionInfo]:
        """Every version, oldest first."""
        return [self._read(p)[0] for _, p in self._version_files()]

    def latest_version(self) -> int | None:
        files = self._version_files()
        return files[-1][0] if files else None

    def document(self, version: int) -> dict[str, Any]:
        """The plain document saved as ``version``."""
        path = self.directory / f"v{version:06d}.yaml"
        if not path.exists():
            raise StoreError(f"no version {version}")
        return self._read(path)[1]

    def info(self, version: int) -> VersionInfo:
        path = self.directory / f"v{version:06d}.yaml"
        if not path.exists():
            raise StoreError(f"no version {version}")
        return self._read(path)[0]

    def get(self, version: int) -> ScooterdeckConfig:
        return parse_config(self.document(version), f"version {version}")

    def latest(self) -> tuple[int, ScooterdeckConfig] | None:
        v = self.latest_version()
        return None if v is None else (v, self.get(v))

    def diff(self, a: int, b: int) -> list[FieldChange]:
        return diff_documents(self.document(a), self.document(b))

    # -- writing ---------------------------------------------------------------------
    def save(self, config: ScooterdeckConfig, *, author: str, source: str) -> VersionInfo:
        """Store ``config`` as a new version (atomic; never overwrites an existing version)."""
        document = config_to_data(config)
        with self._lock:
            number = (self.latest_version() or 0) + 1
            while True:
                info = VersionInfo(
                    version=number,
                    saved_at=datetime.now(UTC).isoformat(timespec="milliseconds"),
                    author=author,
                    source=source,
                    name=config.name,
                )
                text = yaml.safe_dump(
                    {"header": info.model_dump(), "config": document}, sort_keys=False, allow_unicode=True
                )
                if self._publish(number, text):
                    return info
                number += 1  # another process took this number first

    def save_document(self, document: Any, *, author: str, source: str) -> VersionInfo:
        """Validate a plain document and save it; raises ConfigError and writes nothing if invalid."""
        return self.save(parse_config(document, "document"), author=author, source=source)

    def rollback(self, version: int, *, author: str) -> VersionInfo:
        """A new version with the content of ``version``."""
        try:
            config = self.get(version)
        except ConfigError as exc:
            raise ConfigError(
                f"version {version}",
                [*exc.problems, ConfigProblem(path="", message="cannot roll back to an invalid version")],
            ) from None
        return self.save(config, author=author, source=f"rollback to version {version}")

    def _publish(self, number: int, text: str) -> bool:
        final = self.directory / f"v{number:06d}.yaml"
        fd, tmp_name = tempfile.mkstemp(prefix=_TMP_PREFIX, dir=self.directory)
        tmp = Path(tmp_name)
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as f:
                f.write(text)
                f.flush()
                os.fsync(f.fileno())
            try:
                os.link(tmp, final)
            except FileExistsError:
                return False
            _fsync_dir(self.directory)
            return True
        finally:
            tmp.unlink(missing_ok=True)

    def _sweep_temporaries(self) -> None:
        # Only old ones: a young temporary may belong to another process saving right now.
        cutoff = datetime.now(UTC).timestamp() - 60.0
        for entry in self.directory.iterdir():
            if entry.name.startswith(_TMP_PREFIX):
                try:
                    if entry.stat().st_mtime < cutoff:
                        entry.unlink()
                except FileNotFoundError:
                    pass

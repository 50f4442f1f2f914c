"""The MCAP recorder: one file per run, crash recovery, and a disk quota.

A run is one ``<data_dir>/<UTC start>-<vehicle>.mcap``. The recorder rotates to a new
file on the supervisor's transition into RUNNING (the run's file starts with it) and on
the transition out of RUNNING/STOPPING (the run's file ends with it, finished and ready
to download), so every run has a file of its own; the time around runs (start-up,
calibration, standing) goes to files of its own too. Each file has zstd chunks, one
channel per recorded topic with a JSON schema generated from its message model
(Foxglove's own schemas and names for ``/tf``, ``/gnss/fix`` and ``/log``), JSON
messages, log and publish times in Unix-epoch nanoseconds. The run's config document
and its version are written first, as an MCAP metadata record (``scooterdeck.config``)
and as an attachment (``config.yaml``); a config changed during the run adds another
metadata record.

Crash safety: the recorder thread closes the open chunk and flushes the file at least
every ``tasks.recorder_flush_period_s`` (at most 1 s) and fsyncs it, so a killed process
loses at most that much. While a file is being written its ``.lock`` file is held with
``flock``; at start-up ``recover_directory`` finds every ``.mcap`` without a footer whose
lock is free (its writer died), copies every complete record of it (each chunk checked
against its CRC) into a new, valid file, adds a ``scooterdeck.recovery`` metadata record,
and puts it in the original's place.

Disk: before it starts and at every flush the recorder deletes the oldest finished runs
while the directory exceeds its quota or the disk's free space falls below a floor; it
never deletes the run being written. If that is not enough, or any write fails (disk
full, directory read-only), recording stops with an event (``on_event``: the runtime
puts it on ``/log`` and ``/supervisor/events``); the loop and the vehicle's control go on.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import fcntl
import io
import json
import os
import re
import shutil
import struct
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from core.config import ScooterdeckConfig, config_to_data, dump_yaml
from core.messages import SupervisorEvent, SupervisorState
from core.runtime.api import RunInfo
from core.runtime.bus import Envelope, Tap
from core.runtime.topics import TOPIC_BY_NAME, schema_of

MCAP_MAGIC = bytes([137, 77, 67, 65, 80, 48, 13, 10])
FOOTER_OPCODE = 0x02
FOOTER_RECORD_LEN = 1 + 8 + 8 + 8 + 4
PROFILE = ""  # the JSON profile of MCAP is the empty profile plus json/jsonschema encodings
LIBRARY = "scooterdeck"
DEFAULT_QUOTA_BYTES = 4 * 1024**3
DEFAULT_MIN_FREE_BYTES = 256 * 1024**2
CHUNK_SIZE_BYTES = 1024 * 1024
RUN_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")

EventSink = Callable[[str, str], None]  # (level "info" | "warning" | "error", text)


# --------------------------------------------------------------------------- names and files


def validate_run_name(name: str) -> str:
    """A run name is a file stem: letters, digits, ``. _ -``, no path; raises ValueError."""
    if not RUN_NAME_RE.match(name) or ".." in name:
        raise ValueError(f"invalid run name {name!r}")
    return name


def run_path(directory: Path, name: str) -> Path:
    """The MCAP file of a run, guaranteed inside ``directory``."""
    validate_run_name(name)
    base = directory.resolve()
    path = (base / f"{name}.mcap").resolve()
    if path.parent != base:
        raise ValueError(f"invalid run name {name!r}")
    return path


def _slug(text: str) -> str:
    s = re.sub(r"[^A-Za-z0-9]+", "-", text).lower()[:40].strip("-")
    return s or "run"


def new_run_name(directory: Path, vehicle: str, now: dt.datetime | None = None) -> str:
    # milliseconds keep the files a session rotates through in name order
    stamp = (now or dt.datetime.now(dt.UTC)).strftime("%Y%m%d-%H%M%S-%f")[:-3]
    base = f"{stamp}-{_slug(vehicle)}"
    name, i = base, 1
    while (directory / f"{name}.mcap").exists():
        i += 1
        name = f"{base}-{i}"
    return name


def has_footer(path: Path) -> bool:
    """True if the file ends with an MCAP footer record and the closing magic."""
    try:
        with path.open("rb") as f:
            f.seek(0, os.SEEK_END)
            size = f.tell()
            if size < len(MCAP_MAGIC) * 2 + FOOTER_RECORD_LEN:
                return False
            f.seek(size - len(MCAP_MAGIC) - FOOTER_RECORD_LEN)
            tail = f.read()
    except OSError:
        return False
    return tail[0] == FOOTER_OPCODE and tail.endswith(MCAP_MAGIC)


def _lock_path(path: Path) -> Path:
    return path.with_name(path.name + ".lock")


def _locked_by_other(path: Path) -> bool:
    """True if another live process holds the run's lock (it is being written)."""
    lock = _lock_path(path)
    if not lock.exists():
        return False
    try:
        fd = os.open(lock, os.O_RDWR)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        return True
    else:
        fcntl.flock(fd, fcntl.LOCK_UN)
        return False
    finally:
        os.close(fd)


# --------------------------------------------------------------------------- recovery


@dataclass(frozen=True)
class RecoveryReport:
    name: str
    original_bytes: int
    recovered_bytes: int
    messages: int
    last_log_time_ns: int | None
    deleted: bool  # nothing was recoverable: the file was removed


class _Prefix(io.RawIOBase):
    """A read-only view of the first ``limit`` bytes of a file."""

    def __init__(self, f: IO[bytes], limit: int) -> None:
        self._f = f
        self._left = limit

    def readable(self) -> bool:
        return True

    def readinto(self, b: Any) -> int:
        n = min(len(b), self._left)
        if n <= 0:
            return 0
        data = self._f.read(n)
        b[: len(data)] = data
        self._left -= len(data)
        return len(data)


def _complete_prefix(f: IO[bytes], size: int) -> int:
    """Offset just past the last complete top-level record (0 if the magic is missing)."""
    f.seek(0)
    if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
        return 0
    pos = len(MCAP_MAGIC)
    while pos + 9 <= size:
        f.seek(pos)
        head = f.read(9)
        if len(head) < 9:
            break
        _, length = struct.unpack("<BQ", head)
        end = pos + 9 + length
        if end > size:
            break
        pos = end
    return pos


def _salvage(path: Path) -> Iterator[Any]:
    """Every record of a truncated file that is complete and whose chunk passes its CRC."""
    size = path.stat().st_size
    with path.open("rb") as f:
        limit = _complete_prefix(f, size)
        if limit == 0:
            return
        f.seek(0)
        reader = StreamReader(io.BufferedReader(_Prefix(f, limit)), validate_crcs=True)
        try:
            yield from reader.records
        except (McapError, struct.error, ValueError, EOFError):
            return  # the end of the complete part, or a damaged chunk: stop there


def recover_file(path: Path) -> RecoveryReport:
    """Rewrite a truncated MCAP into a valid one in its place, marked as recovered."""
    original = path.stat().st_size
    tmp = path.with_name(path.name + ".recovering")
    schemas: dict[int, int] = {}
    channels: dict[int, int] = {}
    messages = 0
    last_time: int | None = None
    profile = PROFILE
    with tmp.open("wb") as out:
        writer = Writer(out, chunk_size=CHUNK_SIZE_BYTES, compression=CompressionType.ZSTD)
        started = False
        for rec in _salvage(path):
            if isinstance(rec, Header):
                profile = rec.profile
                continue
            if not started:
                writer.start(profile=profile, library=LIBRARY)
                started = True
            if isinstance(rec, Schema):
                schemas[rec.id] = writer.register_schema(rec.name, rec.encoding, rec.data)
            elif isinstance(rec, Channel):
                channels[rec.id] = writer.register_channel(
                    rec.topic, rec.message_encoding, schemas.get(rec.schema_id, 0), dict(rec.metadata)
                )
            elif isinstance(rec, Message):
                cid = channels.get(rec.channel_id)
                if cid is None:
                    continue
                writer.add_message(cid, rec.log_time, rec.data, rec.publish_time, rec.sequence)
                messages += 1
                last_time = rec.log_time if last_time is None else max(last_time, rec.log_time)
            elif isinstance(rec, Metadata):
                writer.add_metadata(rec.name, dict(rec.metadata))
            elif isinstance(rec, Attachment):
                writer.add_attachment(rec.create_time, rec.log_time, rec.name, rec.media_type, rec.data)
        if not started:
            writer.start(profile=profile, library=LIBRARY)
        writer.add_metadata(
            "scooterdeck.recovery",
            {
                "recovered": "true",
                "recovered_at": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
                "original_bytes": str(original),
                "messages": str(messages),
                "last_log_time_ns": "" if last_time is None else str(last_time),
            },
        )
        writer.finish()  # type: ignore[no-untyped-call]
        out.flush()
        os.fsync(out.fileno())
    name = path.stem
    if messages == 0:
        tmp.unlink()
        path.unlink()
        _remove_quietly(_lock_path(path))
        return RecoveryReport(name, original, 0, 0, None, deleted=True)
    os.replace(tmp, path)
    _remove_quietly(_lock_path(path))
    return RecoveryReport(name, original, path.stat().st_size, messages, last_time, deleted=False)


def recover_directory(directory: Path) -> list[RecoveryReport]:
    """Recover every truncated run in ``directory`` whose writer is gone."""
    reports: list[RecoveryReport] = []
    if not directory.is_dir():
        return reports
    for stale in directory.glob("*.mcap.recovering"):
        _remove_quietly(stale)
    for path in sorted(directory.glob("*.mcap")):
        if has_footer(path) or _locked_by_other(path):
            continue
        reports.append(recover_file(path))
    return reports


def _remove_quietly(path: Path) -> None:
    with contextlib.suppress(OSError):
        path.unlink()


# --------------------------------------------------------------------------- listing and quota


_info_cache: dict[Path, tuple[tuple[int, float], RunInfo]] = {}


def read_run_info(path: Path, active: bool = False) -> RunInfo:
    """A run's name, start, duration, size, vehicle and whether it was recovered."""
    st = path.stat()
    key = (st.st_size, st.st_mtime)
    cached = _info_cache.get(path)
    if cached is not None and cached[0] == key and not active:
        return cached[1]
    start: str | None = None
    duration: float | None = None
    vehicle: str | None = None
    recovered = False
    if not active and has_footer(path):
        try:
            with path.open("rb") as f:
                reader = make_reader(f)
                summary = reader.get_summary()
                stats = summary.statistics if summary is not None else None
                if stats is not None and stats.message_count:
                    duration = (stats.message_end_time - stats.message_start_time) / 1e9
                for meta in reader.iter_metadata():
                    if meta.name == "scooterdeck.run":
                        start = meta.metadata.get("start_time") or start
                        vehicle = meta.metadata.get("vehicle") or vehicle
                    elif meta.name == "scooterdeck.recovery":
                        recovered = True
        except (McapError, OSError, struct.error, ValueError):
            pass
    info = RunInfo(
        name=path.stem,
        start_time=start,
        duration_s=duration,
        size_bytes=st.st_size,
        vehicle=vehicle,
        recovered=recovered,
        active=active,
    )
    if not active:
        _info_cache[path] = (key, info)
    return info


def list_runs(directory: Path, active: Path | None = None) -> list[RunInfo]:
    """Every run in the directory, newest first."""
    if not directory.is_dir():
        return []
    paths = sorted(directory.glob("*.mcap"), key=lambda p: p.stat().st_mtime, reverse=True)
    return [read_run_info(p, active=(active is not None and p.resolve() == active.resolve())) for p in paths]


def export_path(directory: Path, name: str) -> Path:
    return directory / "exports" / f"{validate_run_name(name)}.csv"


def delete_run_files(directory: Path, name: str) -> None:
    path = run_path(directory, name)
    path.unlink()
    _remove_quietly(_lock_path(path))
    _remove_quietly(export_path(directory, name))
    _info_cache.pop(path, None)


def _directory_bytes(directory: Path) -> int:
    total = 0
    for p in list(directory.glob("*.mcap")) + list((directory / "exports").glob("*.csv")):
        with contextlib.suppress(OSError):
            total += p.stat().st_size
    return total


def enforce_quota(
    directory: Path, quota_bytes: int, min_free_bytes: int, active: Path | None = None
) -> tuple[list[str], str | None]:
    """Delete the oldest finished runs until within quota and free-space floor.

    Returns the deleted run names and, if the limits still cannot be met, why.
    """
    deleted: list[str] = []
    candidates = sorted(
        (p for p in directory.glob("*.mcap") if active is None or p.resolve() != active.resolve()),
        key=lambda p: p.stat().st_mtime,
    )

    def problem() -> str | None:
        used = _directory_bytes(directory)
        if used > quota_bytes:
            return f"recordings use {used / 1e6:.1f} MB, quota {quota_bytes / 1e6:.1f} MB"
        free = shutil.disk_usage(directory).free
        if free < min_free_bytes:
            return f"disk has {free / 1e6:.1f} MB free, floor {min_free_bytes / 1e6:.1f} MB"
        return None

    why = problem()
    while why is not None and candidates:
        victim = candidates.pop(0)
        if _locked_by_other(victim):
            continue
        with contextlib.suppress(OSError):
            delete_run_files(directory, victim.stem)
            deleted.append(victim.stem)
        why = problem()
    return deleted, why


# --------------------------------------------------------------------------- the recorder


@dataclass
class RecorderStats:
    messages: int = 0
    bytes_in: int = 0
    flushes: int = 0
    dropped: int = 0
    busy_s: float = 0.0  # thread CPU time spent writing (s)
    files: int = 0  # files opened: one per run, one per stretch between runs


class Recorder:
    """Writes every recorded topic from a bus tap into one MCAP file on its own thread."""

    def __init__(
        self,
        directory: Path,
        config: ScooterdeckConfig,
        *,
        config_version: int | None,
        epoch_ns: int,
        quota_bytes: int = DEFAULT_QUOTA_BYTES,
        min_free_bytes: int = DEFAULT_MIN_FREE_BYTES,
        flush_period_s: float | None = None,
        fsync: bool = True,
        on_event: EventSink | None = None,
        extra_metadata: dict[str, str] | None = None,
        per_run_files: bool = True,
    ) -> None:
        self.directory = Path(directory)
        # False: one file for the whole session, runs included (an offline run's single file)
        self.per_run_files = per_run_files
        self.config = config
        self.config_version = config_version
        self.epoch_ns = epoch_ns
        self.quota_bytes = quota_bytes
        self.min_free_bytes = min_free_bytes
        self.flush_period_s = min(1.0, flush_period_s or config.tasks.recorder_flush_period_s)
        self.fsync = fsync
        self._on_event = on_event or (lambda level, text: None)
        self.extra_metadata = extra_metadata or {}
        self.stats = RecorderStats()
        self.path: Path | None = None
        self.run_name: str | None = None
        self.paths: list[Path] = []  # every file of this session, oldest first
        self.run_paths: list[Path] = []  # the files that hold a run (begin with RUNNING)
        self.failed: str | None = None
        self._file: IO[bytes] | None = None
        self._lock_fd: int | None = None
        self._writer: Writer | None = None
        self._channels: dict[tuple[str, str], int] = {}
        self._schemas: dict[str, int] = {}
        self._sequence: dict[int, int] = {}
        self._tap: Tap | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._pending_configs: list[tuple[ScooterdeckConfig, int | None]] = []

    @property
    def active(self) -> bool:
        return self._writer is not None and self.failed is None

    # ---------------------------------------------------------------- lifecycle
    def start(self, tap: Tap) -> bool:
        """Open the run's file and start the writer thread; False (and an event) if it cannot."""
        self._tap = tap
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            for report in recover_directory(self.directory):
                if report.deleted:
                    self._event("warning", f"recording {report.name} had nothing recoverable; removed")
                else:
                    self._event("warning", f"recording {report.name} was truncated; recovered "
                                           f"{report.messages} messages")
            deleted, why = enforce_quota(self.directory, self.quota_bytes, self.min_free_bytes)
            for name in deleted:
                self._event("info", f"recording {name} deleted to stay within the disk quota")
            if why is not None:
                raise _NoRoom(why)
            self._open()
        except (OSError, _NoRoom) as exc:
            self._fail(f"recording not started: {_describe(exc)}")
            return False
        self._thread = threading.Thread(target=self._run, name="recorder", daemon=True)
        self._thread.start()
        return True

    def _open(self) -> None:
        name = new_run_name(self.directory, self.config.vehicle.kind)
        path = self.directory / f"{name}.mcap"
        lock_fd = os.open(_lock_path(path), os.O_RDWR | os.O_CREAT, 0o644)
        fcntl.flock(lock_fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        self._lock_fd = lock_fd
        self._file = path.open("xb")
        self.path, self.run_name = path, name
        self.paths.append(path)
        self.stats.files += 1
        writer = Writer(self._file, chunk_size=CHUNK_SIZE_BYTES, compression=CompressionType.ZSTD)
        writer.start(profile=PROFILE, library=LIBRARY)
        self._writer = writer
        now = dt.datetime.now(dt.UTC)
        cfg = self.config
        writer.add_metadata(
            "scooterdeck.run",
            {
                "run_id": name,
                "start_time": now.isoformat(timespec="seconds"),
                "vehicle": cfg.name,
                "vehicle_kind": cfg.vehicle.kind,
                "controller": cfg.control.active,
                "config_version": "" if self.config_version is None else str(self.config_version),
                "epoch_ns": str(self.epoch_ns),
                **self.extra_metadata,
            },
        )
        self._write_config(cfg, self.config_version, "scooterdeck.config")
        writer.add_attachment(
            create_time=time.time_ns(),
            log_time=self.epoch_ns,
            name="config.yaml",
            media_type="application/yaml",
            data=dump_yaml(cfg).encode(),
        )
        self._flush()

    def _write_config(self, config: ScooterdeckConfig, version: int | None, record: str) -> None:
        assert self._writer is not None
        self._writer.add_metadata(
            record,
            {
                "version": "" if version is None else str(version),
                "format_version": str(config.format_version),
                "document": json.dumps(config_to_data(config), separators=(",", ":")),
            },
        )

    def note_config(self, config: ScooterdeckConfig, version: int | None) -> None:
        """A config taken into use: another metadata record now, and the next file's config."""
        self._pending_configs.append((config, version))
        self.config, self.config_version = config, version

    def stop(self, timeout_s: float = 10.0) -> None:
        """Write what is queued, then the footer; the file is complete afterwards."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
        if self._tap is not None:
            self._tap.close()
        if self._writer is not None and self.failed is None:
            try:
                self._drain()
                self._writer.finish()  # type: ignore[no-untyped-call]
                assert self._file is not None
                self._file.flush()
                if self.fsync:
                    os.fsync(self._file.fileno())
            except OSError as exc:
                self._fail(f"recording stopped: {_describe(exc)}")
        self._close_file()

    def _close_file(self) -> None:
        if self._file is not None:
            with contextlib.suppress(OSError):
                self._file.close()
            self._file = None
        if self._lock_fd is not None:
            with contextlib.suppress(OSError):
                fcntl.flock(self._lock_fd, fcntl.LOCK_UN)
                os.close(self._lock_fd)
            if self.path is not None:
                _remove_quietly(_lock_path(self.path))
            self._lock_fd = None
        self._writer = None

    # ---------------------------------------------------------------- the thread
    def _run(self) -> None:
        last_flush = time.monotonic()
        while not self._stop.is_set() and self.failed is None:
            t_cpu = time.thread_time()
            try:
                n = self._drain()
                now = time.monotonic()
                if now - last_flush >= self.flush_period_s:
                    last_flush = now
                    self._flush()
                    self._check_room()
            except (OSError, _NoRoom) as exc:
                self._fail(f"recording stopped: {_describe(exc)}")
                self._close_file()
                return
            self.stats.busy_s += time.thread_time() - t_cpu
            if n == 0:
                self._stop.wait(min(0.02, self.flush_period_s / 4))

    def _drain(self) -> int:
        tap, writer = self._tap, self._writer
        if tap is None or writer is None:
            return 0
        while self._pending_configs:
            config, version = self._pending_configs.pop(0)
            self._write_config(config, version, "scooterdeck.config")
        batch = tap.drain(5000)
        for env in batch:
            edge = _run_edge(env)
            if edge == "begin":
                if self.per_run_files:
                    self._rotate()  # the run's own file starts with its transition to RUNNING
                if self.path is not None and self.path not in self.run_paths:
                    self.run_paths.append(self.path)
            if self._writer is not None:
                self._add(self._writer, env)
            if edge == "end" and self.per_run_files:
                self._rotate()  # and ends with the transition out of the run
        self.stats.dropped = tap.dropped
        return len(batch)

    def _rotate(self) -> None:
        """Finish the current file (footer, fsync, lock released) and open the next one."""
        if self._writer is None or self._file is None:
            return
        self._writer.finish()  # type: ignore[no-untyped-call]
        self._file.flush()
        if self.fsync:
            os.fsync(self._file.fileno())
        self._close_file()
        self._channels.clear()
        self._schemas.clear()
        self._sequence.clear()
        self._open()

    def _add(self, writer: Writer, env: Envelope) -> None:
        spec = TOPIC_BY_NAME.get(env.topic)
        if spec is None or not spec.recorded:
            return
        key = (env.topic, env.model_name)
        cid = self._channels.get(key)
        if cid is None:
            cid = self._register(writer, env)
        data = env.json
        stamp = self.epoch_ns + round(env.t_s * 1e9)
        seq = self._sequence.get(cid, 0)
        self._sequence[cid] = seq + 1
        writer.add_message(cid, max(0, stamp), data, max(0, stamp), seq)
        self.stats.messages += 1
        self.stats.bytes_in += len(data)

    def _register(self, writer: Writer, env: Envelope) -> int:
        spec = TOPIC_BY_NAME[env.topic]
        model = next((m for m in spec.models if m.__name__ == env.model_name), spec.models[0])
        schema_name, schema = schema_of(model)
        sid = self._schemas.get(schema_name)
        if sid is None:
            sid = writer.register_schema(schema_name, "jsonschema", schema)
            self._schemas[schema_name] = sid
        rate = spec.nominal_rate_hz(self.config.tasks)
        cid = writer.register_channel(
            env.topic,
            "json",
            sid,
            {"description": spec.description, "nominal_rate_hz": "" if rate is None else f"{rate:g}"},
        )
        self._channels[(env.topic, env.model_name)] = cid
        return cid

    def _flush(self) -> None:
        if self._writer is None or self._file is None:
            return
        self._writer.flush()  # type: ignore[no-untyped-call]  # closes the open chunk and flushes the file object
        if self.fsync:
            os.fsync(self._file.fileno())
        self.stats.flushes += 1

    def _check_room(self) -> None:
        deleted, why = enforce_quota(self.directory, self.quota_bytes, self.min_free_bytes, active=self.path)
        for name in deleted:
            self._event("info", f"recording {name} deleted to stay within the disk quota")
        if why is not None:
            raise _NoRoom(why)

    # ---------------------------------------------------------------- events
    def _event(self, level: str, text: str) -> None:
        with contextlib.suppress(Exception):
            self._on_event(level, text)

    def _fail(self, reason: str) -> None:
        if self.failed is None:
            self.failed = reason
            self._event("error", reason)


_IN_RUN = (SupervisorState.RUNNING, SupervisorState.STOPPING)


def _run_edge(env: Envelope) -> str | None:
    """'begin' for the transition into RUNNING, 'end' for the one out of a run, else None."""
    if env.topic != "/supervisor/events":
        return None
    event = env.message
    if not isinstance(event, SupervisorEvent):
        return None
    if event.state == SupervisorState.RUNNING and event.previous not in _IN_RUN:
        return "begin"
    if event.previous in _IN_RUN and event.state not in _IN_RUN:
        return "end"
    return None


class _NoRoom(Exception):
    """The quota or the free-space floor cannot be met."""


def _describe(exc: BaseException) -> str:
    if isinstance(exc, OSError):
        return f"{exc.strerror or exc} ({exc.filename})" if exc.filename else f"{exc.strerror or exc}"
    return str(exc)

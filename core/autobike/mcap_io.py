"""Write and read whole runs as MCAP files in the recorder's format (imports and replays).

``write_run`` writes a finished file in one go, as ``core.runtime.recorder`` would have:
the ``scooterdeck.run`` and ``scooterdeck.config`` metadata records, the ``config.yaml``
attachment, one channel per topic of the registry (``core.runtime.topics``) with its
schema, JSON messages stamped epoch + ``t_s``, and the derived Foxglove views (``/tf``,
``/gnss/fix``) through ``topics.derive``. It writes to a hidden file beside the target and
renames it into place at the end, so a failure leaves nothing behind. ``read_run`` gives
back the config and every message of a file written by either.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer
from pydantic import BaseModel, ValidationError

from core.config import ConfigError, ScooterdeckConfig, config_to_data, dump_yaml, parse_config
from core.runtime.recorder import CHUNK_SIZE_BYTES, LIBRARY, PROFILE, SEGMENT_METADATA
from core.runtime.topics import DERIVED_FROM, MODEL_BY_NAME, TOPIC_BY_NAME, derive, encode, schema_of


class RunFileError(ValueError):
    """An MCAP file that cannot be read as a run."""


@dataclass
class RunCounts:
    messages: int = 0
    by_topic: dict[str, int] = field(default_factory=dict)


def write_run(
    out: Path,
    config: ScooterdeckConfig,
    messages: Iterable[tuple[str, BaseModel]],
    *,
    epoch_ns: int,
    metadata: dict[str, str] | None = None,
    extra_metadata: dict[str, dict[str, str]] | None = None,
    attachments: dict[str, bytes] | None = None,
    derive_views: bool = True,
) -> RunCounts:
    """Write every (topic, message) and its Foxglove views to ``out``; atomic (see the module docstring)."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.{os.getpid()}.partial")
    counts = RunCounts()
    try:
        with tmp.open("xb") as f:
            writer = Writer(f, chunk_size=CHUNK_SIZE_BYTES, compression=CompressionType.ZSTD)
            writer.start(profile=PROFILE, library=LIBRARY)
            writer.add_metadata(
                "scooterdeck.run",
                {
                    "run_id": out.stem,
                    "start_time": dt.datetime.fromtimestamp(epoch_ns / 1e9, dt.UTC).isoformat(timespec="seconds"),
                    "vehicle": config.name,
                    "vehicle_kind": config.vehicle.kind,
                    "controller": config.control.active,
                    "config_version": "",
                    "epoch_ns": str(epoch_ns),
                    **(metadata or {}),
                },
            )
            writer.add_metadata(
                "scooterdeck.config",
                {
                    "version": "",
                    "format_version": str(config.format_version),
                    "document": json.dumps(config_to_data(config), separators=(",", ":")),
                },
            )
            writer.add_metadata(SEGMENT_METADATA, {"kind": "run"})  # listed as a run, as the recorder marks its runs
            for name, record in (extra_metadata or {}).items():
                writer.add_metadata(name, record)
            writer.add_attachment(
                create_time=time.time_ns(), log_time=epoch_ns, name="config.yaml",
                media_type="application/yaml", data=dump_yaml(config).encode(),
            )
            for name, blob in (attachments or {}).items():
                writer.add_attachment(
                    create_time=time.time_ns(), log_time=epoch_ns, name=name, media_type="text/plain", data=blob
                )
            channels: dict[tuple[str, str], int] = {}
            schemas: dict[str, int] = {}
            seq: dict[int, int] = {}

            def add(topic: str, message: BaseModel) -> None:
                spec = TOPIC_BY_NAME.get(topic)
                if spec is None:
                    raise KeyError(f"unknown topic {topic!r}")
                model = type(message)
                key = (topic, model.__name__)
                cid = channels.get(key)
                if cid is None:
                    schema_name, schema = schema_of(model)
                    sid = schemas.get(schema_name)
                    if sid is None:
                        sid = writer.register_schema(schema_name, "jsonschema", schema)
                        schemas[schema_name] = sid
                    rate = spec.nominal_rate_hz(config.tasks)
                    cid = writer.register_channel(
                        topic, "json", sid,
                        {"description": spec.description, "nominal_rate_hz": "" if rate is None else f"{rate:g}"},
                    )
                    channels[key] = cid
                stamp = max(0, epoch_ns + round(float(getattr(message, "t_s", 0.0)) * 1e9))
                if hasattr(message, "timestamp"):  # Foxglove types carry their own stamp
                    stamp = int(message.timestamp.to_ns())
                n = seq.get(cid, 0)
                seq[cid] = n + 1
                writer.add_message(cid, stamp, encode(message), stamp, n)
                counts.messages += 1
                counts.by_topic[topic] = counts.by_topic.get(topic, 0) + 1

            for topic, message in messages:
                add(topic, message)
                if derive_views and topic in DERIVED_FROM:
                    for view_topic, view in derive(topic, message, epoch_ns):
                        add(view_topic, view)
            writer.finish()  # type: ignore[no-untyped-call]
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, out)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return counts


@dataclass
class RunFile:
    """A run read back: its config, metadata and messages (topic, message) in log-time order."""

    config: ScooterdeckConfig
    metadata: dict[str, dict[str, str]]
    messages: list[tuple[str, BaseModel]]
    epoch_ns: int

    def topic(self, name: str) -> list[BaseModel]:
        return [m for t, m in self.messages if t == name]


def read_run(path: Path, topics: Iterable[str] | None = None) -> RunFile:
    """Read a run file (ours: recorded, imported or replayed); raises RunFileError."""
    wanted = None if topics is None else set(topics)
    try:
        with Path(path).open("rb") as f:
            reader = make_reader(f)
            metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
            f.seek(0)
            reader = make_reader(f)
            messages: list[tuple[str, BaseModel]] = []
            for schema, channel, message in reader.iter_messages(topics=None if wanted is None else list(wanted)):
                if schema is None or not schema.name.startswith(("scooterdeck.", "foxglove.")):
                    continue
                model = MODEL_BY_NAME.get(schema.name.split(".", 1)[1])
                if model is None:
                    continue
                messages.append((channel.topic, model.model_validate_json(message.data)))
    except (McapError, OSError, ValueError, ValidationError) as exc:
        raise RunFileError(f"{path}: not a readable run file: {exc}") from None
    doc = metadata.get("scooterdeck.config", {}).get("document")
    if doc is None:
        raise RunFileError(f"{path}: no scooterdeck.config metadata (not one of our runs)")
    try:
        config = parse_config(json.loads(doc), source=f"{path} (recorded config)")
    except (ConfigError, json.JSONDecodeError) as exc:
        raise RunFileError(f"{path}: its recorded config does not load: {exc}") from None
    epoch = int(metadata.get("scooterdeck.run", {}).get("epoch_ns", "0") or 0)
    return RunFile(config=config, metadata=metadata, messages=messages, epoch_ns=epoch)


def iter_topics(run: RunFile, names: Iterable[str]) -> Iterator[tuple[str, BaseModel]]:
    keep = set(names)
    return ((t, m) for t, m in run.messages if t in keep)

"""``scooterdeck config import-labview``, ``import autobike`` and ``replay``: Autobike's files in the CLI.

Every command takes ``--json``; bad input exits 2 with one line per problem on stderr and
writes nothing (outputs are written to a hidden file and renamed into place at the end).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

from core.autobike.errors import AutobikeFileError
from core.config import ConfigError, ScooterdeckConfig, config_to_data, diff_documents, dump_yaml, load_config


def register(sub: Any) -> None:
    imp = sub.add_parser("import", help="import other programs' files as our runs")
    isub = imp.add_subparsers(dest="import_command", required=True, metavar="SOURCE")
    ab = isub.add_parser("autobike", help="an Autobike LabVIEW log folder or data CSV -> MCAP run")
    ab.add_argument("path", metavar="PATH", help="a run folder (dataN.csv, configuration.xml, event.log) or a CSV")
    ab.add_argument("--config", required=True, metavar="CONFIG.yaml", help="the vehicle (its sensor mapping)")
    ab.add_argument("--out", required=True, type=Path, metavar="RUN.mcap")
    ab.add_argument("--json", action="store_true", help="machine-readable output")
    ab.set_defaults(handler=_import_autobike)

    rp = sub.add_parser("replay", help="feed a run's sensors through the control cycle again")
    rp.add_argument("run", type=Path, metavar="RUN.mcap")
    rp.add_argument("--config", metavar="CONFIG.yaml", help="default: the run's own config")
    rp.add_argument("--out", required=True, type=Path, metavar="REPLAY.mcap")
    rp.add_argument("--json", action="store_true", help="machine-readable output")
    rp.set_defaults(handler=_replay)


def register_config_import(csub: Any) -> None:
    """``config import-labview`` (added under ``scooterdeck config`` by core.config_cli)."""
    lv = csub.add_parser("import-labview", help="LabVIEW configuration.xml over a base config -> a new config")
    lv.add_argument("xml", metavar="configuration.xml")
    lv.add_argument("--base", required=True, metavar="CONFIG.yaml")
    lv.add_argument("--out", required=True, type=Path, metavar="NEW.yaml")
    lv.add_argument("--name", help="the new config's name (default: the base's)")
    lv.add_argument("--date", help="when the calibration values were obtained (ISO 8601; default: from the folder)")
    lv.add_argument("--json", action="store_true", help="machine-readable output")
    lv.set_defaults(handler=_import_labview)


def _fail(exc: Exception) -> int:
    if isinstance(exc, AutobikeFileError):
        print(f"error: {exc.source}:", file=sys.stderr)
        for p in exc.problems:
            print(f"  {p}", file=sys.stderr)
    elif isinstance(exc, ConfigError):
        print(f"error: {exc.source}:", file=sys.stderr)
        for pr in exc.problems:
            print(f"  {pr.text()}", file=sys.stderr)
    else:
        print(f"error: {exc}", file=sys.stderr)
    return 2


def _load(path: str) -> ScooterdeckConfig | None:
    try:
        return load_config(path)
    except ConfigError as exc:
        _fail(exc)
        return None


def _write_atomic(out: Path, text: str) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.{os.getpid()}.partial")
    try:
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, out)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _import_labview(args: argparse.Namespace) -> int:
    from core.autobike.labview_config import date_from_folder, import_labview, parse_labview_bytes

    base = _load(args.base)
    if base is None:
        return 2
    xml = Path(args.xml)
    try:
        data = xml.read_bytes()
    except OSError as exc:
        print(f"error: {xml}: cannot read: {exc.strerror}", file=sys.stderr)
        return 2
    try:
        values = parse_labview_bytes(data, str(xml))
        result = import_labview(values, base, obtained_at=args.date or date_from_folder(xml.resolve().parent.name),
                                name=args.name)
    except (AutobikeFileError, ConfigError) as exc:
        return _fail(exc)
    header = (
        f"# Imported from LabVIEW {xml.name} over {Path(args.base).name} by scooterdeck config import-labview.\n"
        "# Where each LabVIEW field went, and which could not be placed, is printed by the import (--json).\n"
    )
    _write_atomic(args.out, header + dump_yaml(result.config))
    changes = diff_documents(config_to_data(base), config_to_data(result.config))
    report = {**result.report(), "out": str(args.out), "changes": [c.model_dump() for c in changes]}
    if args.json:
        print(json.dumps(report, indent=2, default=str))
    else:
        print(f"{args.out}: valid ({result.config.name}); {len(result.placed)} fields placed, "
              f"{len(result.not_placed)} not placed")
        for p in result.placed:
            print(f"  {p.labview:42s} -> {p.path} = {p.value:g} {p.unit}" + (f"  ({p.note})" if p.note else ""))
        for n in result.not_placed:
            print(f"  not placed: {n.labview} = {n.labview_value}: {n.reason}")
        for c in result.contradictions:
            print(f"  contradiction: {c}")
    return 0


def _import_autobike(args: argparse.Namespace) -> int:
    from core.autobike.log_import import import_autobike

    config = _load(args.config)
    if config is None:
        return 2
    try:
        result = import_autobike(Path(args.path), config, args.out)
    except (AutobikeFileError, ValueError) as exc:
        return _fail(exc)
    if args.json:
        print(json.dumps(result.as_json(), indent=2))
    else:
        per_topic = ", ".join(f"{k} {v}" for k, v in sorted(result.counts.items()))
        print(f"{args.out}: {result.rows} rows, {result.duration_s:.2f} s, "
              f"{sum(result.counts.values())} messages ({per_topic})")
        for w in result.warnings:
            print(f"  warning: {w}")
    return 0


def _replay(args: argparse.Namespace) -> int:
    from core.autobike.mcap_io import RunFileError, read_run
    from core.autobike.replay import replay_run

    config = None
    if args.config is not None:
        config = _load(args.config)
        if config is None:
            return 2
    try:
        run = read_run(args.run)
    except RunFileError as exc:
        return _fail(exc)
    try:
        result = replay_run(run, config, args.out)
    except ValueError as exc:
        return _fail(exc)
    data = result.as_json()
    if args.json:
        print(json.dumps(data, indent=2))
    else:
        for key, value in data.items():
            if key != "warnings":
                print(f"  {key:28s} {value}")
        for w in result.warnings:
            print(f"  warning: {w}")
    return 0

"""``scooterdeck config validate|schema|diff|import-vesc|import-labview``: check, compare and import configs."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from core.config import ConfigError, config_schema, config_to_data, diff_documents, load_config


def register(sub: Any) -> None:
    config = sub.add_parser("config", help="validate, describe and compare configuration files")
    csub = config.add_subparsers(dest="config_command", required=True, metavar="SUBCOMMAND")

    validate = csub.add_parser("validate", help="check config files; exit 1 if any is invalid")
    validate.add_argument("files", nargs="+", metavar="FILE")
    validate.add_argument("--json", action="store_true", help="machine-readable output")
    validate.set_defaults(handler=_validate)

    schema = csub.add_parser("schema", help="print the JSON schema of a config document")
    schema.set_defaults(handler=_schema)

    diff = csub.add_parser("diff", help="field-by-field difference of two config files")
    diff.add_argument("a", metavar="A")
    diff.add_argument("b", metavar="B")
    diff.add_argument("--json", action="store_true", help="machine-readable output")
    diff.set_defaults(handler=_diff)
    _register_import_vesc(csub)

    from core.autobike_cli import register_config_import  # (logs) config import-labview

    register_config_import(csub)


def _validate(args: argparse.Namespace) -> int:
    results: list[dict[str, Any]] = []
    for path in args.files:
        try:
            config = load_config(path)
        except ConfigError as exc:
            results.append(
                {"file": path, "valid": False, "errors": [p.model_dump() for p in exc.problems]}
            )
        else:
            results.append({"file": path, "valid": True, "name": config.name, "errors": []})
    if args.json:
        print(json.dumps(results, indent=2, default=str))
    else:
        for r in results:
            if r["valid"]:
                print(f"{r['file']}: valid ({r['name']})")
            else:
                print(f"{r['file']}: INVALID")
                for e in r["errors"]:
                    line = f"  {e['path'] or '<document>'}: {e['message']}"
                    if e["value"] is not None:
                        line += f"; got {e['value']!r}"
                    if e["unit"]:
                        line += f"; unit {e['unit']}"
                    if e["allowed"]:
                        line += f"; allowed {e['allowed']}"
                    print(line)
    return 0 if all(r["valid"] for r in results) else 1


def _schema(args: argparse.Namespace) -> int:
    print(json.dumps(config_schema(), indent=2))
    return 0


def _diff(args: argparse.Namespace) -> int:
    try:
        a, b = load_config(args.a), load_config(args.b)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    changes = diff_documents(config_to_data(a), config_to_data(b))
    if args.json:
        print(json.dumps([c.model_dump() for c in changes], indent=2, default=str))
    elif not changes:
        print("no differences")
    else:
        width = max(len(c.path) for c in changes)
        for c in changes:
            print(f"{c.path:<{width}}  {c.a!r} -> {c.b!r}")
    return 0


# --------------------------------------------------------------------------- import-vesc


def _register_import_vesc(csub: Any) -> None:
    imp = csub.add_parser(
        "import-vesc", help="map a VESC Tool export's limits onto the drive motor of a config"
    )
    imp.add_argument("motor_xml", metavar="VESCMOTOR.xml")
    imp.add_argument("app_xml", metavar="VESCAPP.xml", nargs="?", default=None)
    imp.add_argument("--base", required=True, metavar="CONFIG.yaml", help="the config to start from")
    imp.add_argument("--out", required=True, metavar="NEW.yaml", help="where the new config goes")
    imp.add_argument("--json", action="store_true", help="machine-readable output")
    imp.set_defaults(handler=_import_vesc)


def _import_vesc(args: argparse.Namespace) -> int:
    from core.vesc_import import import_files

    try:
        result = import_files(args.motor_xml, args.app_xml, args.base, args.out)
    except ConfigError as exc:
        if args.json:
            print(json.dumps({"ok": False, "source": exc.source, "errors": [p.model_dump() for p in exc.problems]},
                             indent=2, default=str))
        else:
            print(f"error: {exc}; nothing written", file=sys.stderr)
        return 2
    except OSError as exc:
        where = exc.filename or args.out
        print(f"error: cannot write {where}: {exc.strerror or exc}; nothing written", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps({"ok": True, "out": args.out, **result.as_dict()}, indent=2, default=str))
        return 0
    print(f"wrote {args.out} ({result.config.name})")
    print("mapped:")
    for m in result.mapped:
        was = "" if m.previous == m.value else f" (was {m.previous!r})"
        print(f"  {m.path} = {m.value:g} {m.unit}{was}  <- <{m.source}> {m.source_value:g}: {m.note}")
    print("left:")
    for x in result.left:
        shown = f" = {x.value}" if x.value else ""
        print(f"  <{x.setting}>{shown}: {x.reason}")
    print(f"  and {result.ignored} other settings scooterdeck does not use")
    for w in result.warnings:
        print(f"warning: {w}")
    return 0

"""The ``scooterdeck`` command line: one sub-command module per area, each registering itself."""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

# Each module defines ``register(subparsers)`` adding its commands, whose handlers take the
# parsed namespace and return the exit code.
COMMAND_MODULES: tuple[str, ...] = (
    "core.config_cli",
    "core.analysis_cli",
    "core.sim_cli",
    "core.devices_cli",
    "core.run_cli",
    "core.autobike_cli",  # (logs) import autobike, replay
    "server.cli",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="scooterdeck", description="Operator console and tools for self-balancing vehicles."
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        code: int = args.handler(args)
    except KeyboardInterrupt:
        return 130
    return code


if __name__ == "__main__":
    sys.exit(main())

"""The ``scooterdeck`` command line: one sub-command module per area, each registering itself."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from scooterdeck.commands import analysis, autobike, config, devices, run, serve, sim

# Each module defines ``register(subparsers)`` adding its commands, whose handlers take the
# parsed namespace and return the exit code. They import what their commands need when
# those run (the server's FastAPI and uvicorn only for ``serve``), so the CLI stays quick.
COMMAND_MODULES = (config, analysis, sim, devices, run, autobike, serve)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="scooterdeck", description="Operator console and tools for self-balancing vehicles."
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in COMMAND_MODULES:
        module.register(sub)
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

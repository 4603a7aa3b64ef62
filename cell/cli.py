"""The ``cell`` command. Each subcommand lives in its own module exposing ``add_parser(sub)``;
the parser's ``func`` attribute is called with the parsed arguments and returns an exit code.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from .errors import CellError

# Modules that contribute subcommands (and `cell bench <name>` entries via cell.bench).
COMMAND_MODULES = [
    "cell.commands.demo",
    "cell.commands.bench",
    "cell.commands.motion",
    "cell.commands.perception",
    "cell.commands.service",
    "cell.commands.pendant",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="cell", description="LfD grasp-planning cell controller")
    sub = parser.add_subparsers(dest="command", required=True)
    for name in COMMAND_MODULES:
        importlib.import_module(name).add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except CellError as e:
        print(f"error: {e.code}: {e.message}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())

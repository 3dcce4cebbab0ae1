"""The ``curiosity`` command: one entry point, one subcommand per job.

Each package contributes its own subcommands through a ``register(subparsers)`` function in its
``cli`` module, which keeps heavy imports (torch, pybullet) inside the command that needs them so
that ``curiosity --help`` and argument errors stay instant. A command's ``run(args, parser)``
reports bad values with ``parser.error`` (exit status 2, message naming the argument).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence

COMMAND_MODULES = ("sitl.cli", "trainee.cli", "agent.cli", "flight.cli", "flight.console_cli")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="curiosity",
        description="Train a drone's onboard detector in flight, asking the operator sparingly.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name != name:
                raise
            continue
        module.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    return int(args.run(args, args.subparser) or 0)


if __name__ == "__main__":
    sys.exit(main())

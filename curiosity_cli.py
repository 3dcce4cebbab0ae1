"""The ``curiosity`` command: one entry point, one subcommand per job, all listed in
:data:`COMMANDS`.

Each command lives in its package's CLI module as ``add_<name>_arguments(parser)`` and
``run_<name>(args, parser)``. Those modules import only configs and argument types, never
torch or the renderer, so ``curiosity --help`` and argument errors stay instant; the ``run_*``
functions import what their job needs. A command reports a bad value with ``parser.error``
(exit status 2, one line naming the argument).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence
from typing import NamedTuple


class Command(NamedTuple):
    name: str
    module: str
    help: str


COMMANDS = (
    Command("scene", "scenes.cli", "render one procedural orbit scene to a COCO directory"),
    Command("pretrain", "scenes.cli", "pretrain the trainee's base detector on procedural scenes"),
    Command("bench", "scenes.cli", "benchmark a component and print JSON"),
    Command("evaluate", "agent.cli", "compare strategies on the same episodes (tables, plots)"),
    Command("train", "agent.cli", "train the curiosity agent (recurrent double dueling DQN)"),
    Command("sweep", "agent.sweep_cli", "train runs over seeds and settings (Ray), summarised"),
    Command("export", "agent.cli", "export a training checkpoint's policy (the shipped agent)"),
    Command("sitl", "sitl.cli", "run the simulated vehicle, camera, world and operator"),
    Command("fly", "flight.cli", "fly the curiosity orbit mission (MAVSDK); --sitl: a demo"),
    Command("survey", "flight.survey_cli", "fly the orbit once and record every view"),
    Command("console", "flight.console_cli", "serve the operator console in a browser"),
    Command("annotate", "flight.console_cli", "box the subject in a recorded scene's views"),
)
"""Every ``curiosity`` command: its name, the module that implements it, its one-line help."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="curiosity",
        description="Train a drone's onboard detector in flight, asking the operator sparingly.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for command in COMMANDS:
        module = importlib.import_module(command.module)
        p = sub.add_parser(command.name, help=command.help)
        getattr(module, f"add_{command.name}_arguments")(p)
        p.set_defaults(run=getattr(module, f"run_{command.name}"), subparser=p)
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

"""``curiosity console`` and ``curiosity annotate``: the operator's side, in a web browser."""

from __future__ import annotations

import argparse
import asyncio
import logging
import os
from pathlib import Path
from typing import TYPE_CHECKING

from orbit.cli_args import host_port, port
from orbit.protocol import PASSWORD_ENV, SECRET_ENV, USER_ENV

if TYPE_CHECKING:  # heavy imports stay inside the commands (``curiosity --help`` is instant)
    from flight.console import ConsoleConfig
    from flight.operator import OperatorConfig

log = logging.getLogger(__name__)


def add_broker_login_arguments(p: argparse.ArgumentParser) -> None:
    """The broker's username, password and CA file, for every command that talks to it."""
    p.add_argument("--mqtt-user", default=None, help=f"broker username (default: ${USER_ENV})")
    p.add_argument(
        "--mqtt-password",
        default=None,
        help=f"broker password (default: ${PASSWORD_ENV}, which keeps it out of `ps`)",
    )
    p.add_argument("--mqtt-ca", default=None, help="CA file: use TLS")


def operator_login(args: argparse.Namespace) -> dict[str, str | None]:
    """``OperatorConfig`` fields for the broker login and the mission's secret: the command
    line's, else the environment's (``fly --sitl`` sets ``args.operator_secret`` itself)."""
    return {
        "username": args.mqtt_user or os.environ.get(USER_ENV),
        "password": args.mqtt_password or os.environ.get(PASSWORD_ENV),
        "tls_ca_file": args.mqtt_ca,
        "secret": getattr(args, "operator_secret", None) or os.environ.get(SECRET_ENV),
    }


def _broker_args(p: argparse.ArgumentParser) -> None:
    add_broker_login_arguments(p)
    p.add_argument("--host", default="127.0.0.1", help="HTTP bind address of the console")
    p.add_argument("--port", type=port, default=8080, help="HTTP port of the console (0: any)")
    p.add_argument("--operator-name", default="console", help="who answers, for the log")


def add_console_arguments(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Serve a web page that shows the drone's box requests and its current view with the "
        "trainee's detections, and publishes the operator's answers over MQTT."
    )
    p.add_argument("--mqtt", type=host_port, required=True, help="broker HOST:PORT")
    p.add_argument("--mission-id", required=True, help="the mission's topic namespace")
    _broker_args(p)


def add_annotate_arguments(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Ask the operator, through the console, for every view of DIR still marked unannotated, "
        "and record each answer at once (a rerun skips answered views). Without --mqtt it "
        "starts an embedded broker; it exits when every view is answered."
    )
    p.add_argument("directory", type=Path, metavar="DIR", help="scene directory (orbit.coco)")
    p.add_argument("--mqtt", type=host_port, default=None, help="broker HOST:PORT")
    p.add_argument("--mission-id", default="annotate", help="topic namespace")
    p.add_argument("--no-console", action="store_true", help="answer from a console run elsewhere")
    _broker_args(p)


def _operator(args: argparse.Namespace) -> OperatorConfig:
    from flight.operator import OperatorConfig

    return OperatorConfig(
        host=args.mqtt[0], port=args.mqtt[1], mission_id=args.mission_id, **operator_login(args)
    )


def _console_config(args: argparse.Namespace, operator: OperatorConfig | None) -> ConsoleConfig:
    from flight.console import ConsoleConfig
    from flight.operator import OperatorConfig

    return ConsoleConfig(
        operator=operator or OperatorConfig(mission_id=args.mission_id),
        host=args.host,
        port=args.port,
        operator_name=args.operator_name,
    )


def run_console(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from flight.console import Console

    console = Console(_console_config(args, _operator(args)))
    try:
        asyncio.run(console.run())
    except KeyboardInterrupt:
        log.info("console stopped")
    except OSError as exc:
        log.error("cannot serve the console on %s:%d: %s", args.host, args.port, exc)
        return 1
    return 0


def run_annotate(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from flight.annotate import annotate_with_console
    from flight.operator import OperatorError
    from orbit.coco import RecordingError

    if not (args.directory / "annotations.json").is_file():
        parser.error(f"{args.directory} is not a scene directory (no annotations.json)")
    operator = None if args.mqtt is None else _operator(args)
    if args.no_console and operator is None:
        parser.error("--no-console needs --mqtt (the broker a console elsewhere listens to)")
    console = None if args.no_console else _console_config(args, operator)
    try:
        result = asyncio.run(annotate_with_console(args.directory, operator, console))
    except KeyboardInterrupt:
        log.warning("interrupted: the answers given so far are saved; rerun to go on")
        return 130
    except (RecordingError, OperatorError, OSError) as exc:
        log.error("annotate: %s", exc)
        return 1
    log.info(
        "%s: %d views answered (%d boxes), %d were already annotated",
        args.directory,
        result.answered,
        result.boxes,
        result.already,
    )
    return 0

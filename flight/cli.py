"""``curiosity fly`` and ``curiosity survey``: fly the orbit mission, or record the orbit once,
against a vehicle or against a SITL it starts."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import logging
import math
import secrets
import signal
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from agent.idle import IdleConfig
from flight.configs import MissionConfig
from flight.console_cli import add_broker_login_arguments, operator_login
from flight.resume import ResumeError, load_progress, merge_arguments, save_arguments
from flight.sitl_process import SitlStartError
from flight.vehicle_args import (
    add_vehicle_arguments,
    check_vehicle_arguments,
    on_sitl_clock,
    sitl_endpoints,
    sitl_process_config,
    sitl_start_failed,
    vehicle_configs,
)
from orbit.cli_args import (
    add_config_flags,
    config_error,
    given_values,
    host_port,
    non_negative_int,
    positive_int,
)

log = logging.getLogger(__name__)

MISSION_FLAGS = {
    "steps": "--steps",
    "policy": "--policy",
    "checkpoint": "--checkpoint",
    "lap_moves": "--lap-moves",
    "lap_confidence": "--lap-confidence",
    "detector": "--detector",
    "frame_timeout_s": "--frame-timeout",
}
"""MissionConfig fields with a flag of their own (the rest come from the vehicle options, the
operator options, or the run)."""


def add_fly_arguments(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Orbit the subject, train the onboard detector in flight and ask the operator over "
        "MQTT when the policy says so; logs to DIR/flight.rrd and DIR/summary.json. With "
        "--sitl, starts the simulator and a broker on loopback."
    )
    add_vehicle_arguments(p, "fly")
    p.add_argument(
        "--broker",
        choices=("embedded", "mosquitto"),
        default="embedded",
        help="broker --sitl starts",
    )
    p.add_argument(
        "--sitl-operator-silent",
        action="store_true",
        help="with --sitl: the simulated operator never answers (fault demo)",
    )
    p.add_argument(
        "--sitl-operator-hostile",
        default="",
        metavar="V1,V2",
        help="with --sitl: malformed replies the simulated operator sends first",
    )
    p.add_argument(
        "--mqtt",
        type=host_port,
        help="operator broker HOST:PORT (without it, and without --sitl, nobody answers)",
    )
    add_broker_login_arguments(p)
    p.add_argument("--mission-id", default=None, help="operator topic namespace")
    p.add_argument(
        "--operator-timeout",
        type=float,
        default=None,
        help="seconds per request (default 10; 120 with --console: a person answers)",
    )
    p.add_argument(
        "--console",
        type=int,
        default=None,
        metavar="PORT",
        help="serve the operator console on 127.0.0.1:PORT (with --sitl the simulated "
        "operator is then silent: you answer)",
    )
    types = {"steps": positive_int, "lap_moves": non_negative_int}
    add_config_flags(p, MissionConfig, MISSION_FLAGS, types, MISSION_FLAGS)
    p.add_argument(
        "--stop-when-idle",
        type=int,
        default=None,
        metavar="N",
        help="end the orbit after N back-and-forth moves in a row with nothing tracked "
        f"(0: fly every step; default {IdleConfig().moves} for --policy agent, 0 for others)",
    )
    p.add_argument("--eval-space", type=Path, default=None, help="exploration space for AP")
    p.add_argument("--out", type=Path, help="output directory (required unless --resume)")
    p.add_argument(
        "--resume",
        type=Path,
        metavar="DIR",
        help="continue the interrupted flight in DIR (its --out): same options, unless given "
        "again, the trainee and the answers so far, at the view it reached",
    )


def mission_config(args: argparse.Namespace, **overrides: Any) -> MissionConfig:
    from flight.operator import OperatorConfig

    mission_id = args.mission_id or uuid.uuid4().hex[:12]
    operator = None
    if args.mqtt is not None:
        operator = OperatorConfig(
            host=args.mqtt[0],
            port=args.mqtt[1],
            mission_id=mission_id,
            timeout_s=operator_timeout(args),
            **operator_login(args),
        )
    values = dict(
        connect=args.connect,
        camera=args.camera,
        subject=args.subject,
        out=args.out,
        operator=operator,
        eval_space=args.eval_space,
        mission_id=mission_id,
        idle=None if args.stop_when_idle is None else IdleConfig(moves=args.stop_when_idle),
        resume=args.resume is not None,
        **vehicle_configs(args),
        **given_values(args, MISSION_FLAGS),
    )
    values.update(overrides)
    return MissionConfig(**values)


def sitl_mission_config(args: argparse.Namespace, info: dict, **overrides: Any) -> Any:
    """The mission against a running ``curiosity sitl``: its endpoints, its exploration space,
    and arcs flown on its clock."""
    config = mission_config(
        args, **sitl_endpoints(info), eval_space=Path(info["space"]), **overrides
    )
    return on_sitl_clock(config, info)


def fly(config: Any) -> dict[str, Any]:
    """Fly one mission (blocking); returns the summary."""
    from flight.mission import Mission

    return asyncio.run(Mission(config).run())


def fly_sitl(args: argparse.Namespace, broker_kind: str | None = None) -> dict[str, Any]:
    """Start a broker and the simulator, fly against them, stop both."""
    from flight.broker import start_broker
    from flight.sitl_process import running_sitl

    args.mission_id = args.mission_id or uuid.uuid4().hex[:12]
    args.operator_secret = secrets.token_hex(16)  # this mission's: the console and sim share it
    with start_broker(broker_kind or args.broker) as broker:  # type: ignore[attr-defined]
        # The broker admits only its generated user: the runner, the console and the simulator.
        args.mqtt_user, args.mqtt_password = broker.credentials or (None, None)
        sitl_cfg = sitl_process_config(
            args,
            mqtt=(broker.host, broker.port),
            mission_id=args.mission_id,
            space_out=args.out / "space",
            log_path=args.out / "sitl.log",
            operator_silent=args.sitl_operator_silent or args.console is not None,
            operator_hostile=tuple(v for v in args.sitl_operator_hostile.split(",") if v),
            operator_secret=args.operator_secret,
            mqtt_credentials=broker.credentials,
        )
        with running_sitl(sitl_cfg) as sitl, serving_console(args, broker.host, broker.port):
            info = sitl.info
            args.mqtt = (broker.host, broker.port)
            return fly(sitl_mission_config(args, info))


def operator_timeout(args: argparse.Namespace) -> float:
    """--operator-timeout, or its default: a person at the console needs longer than a program."""
    if args.operator_timeout is not None:
        return float(args.operator_timeout)
    return 120.0 if getattr(args, "console", None) is not None else 10.0


@contextlib.contextmanager
def serving_console(args: argparse.Namespace, host: str, port: int) -> Iterator[None]:
    """The operator console on --console PORT against this broker, for the flight's duration."""
    if getattr(args, "console", None) is None:
        yield
        return
    from flight.console import ConsoleConfig, console_thread
    from flight.operator import OperatorConfig

    operator = OperatorConfig(
        host=host, port=port, mission_id=args.mission_id, **operator_login(args)
    )
    with console_thread(ConsoleConfig(operator=operator, port=args.console)) as console:
        log.info("operator console: open %s", console.url)
        yield


def run_fly(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from flight.camera import CameraTimeout, StreamError
    from flight.geofence import GeofenceError
    from flight.operator import OperatorError
    from flight.preflight import MountError
    from flight.vehicle_link import AutopilotTookOver, LinkError

    if args.resume is not None:
        try:
            merge_arguments(args, args.resume)
            load_progress(args.resume)
        except ResumeError as exc:
            parser.error(f"--resume: {exc}")
    elif args.out is None:
        parser.error("--out DIR is required (or --resume DIR)")
    check_fly_arguments(args, parser)
    if not args.sitl:
        missing = [n for n in ("connect", "subject", "camera") if getattr(args, n) is None]
        if missing:
            parser.error(f"without --sitl, --{' and --'.join(missing)} required")
        if args.console is not None and args.mqtt is None:
            parser.error("--console without --sitl needs --mqtt (the broker to serve)")
    if args.console is not None and not 0 <= args.console <= 65535:
        parser.error(f"--console must be a port number, got {args.console}")
    args.mission_id = args.mission_id or uuid.uuid4().hex[:12]
    args.out.mkdir(parents=True, exist_ok=True)
    save_arguments(args.out, args)
    try:
        if args.sitl:
            summary = fly_sitl(args)
        else:
            config = mission_config(args)
            with serving_console(args, *(args.mqtt or ("", 0))):
                summary = fly(config)
    except ResumeError as exc:
        parser.error(f"--resume: {exc}")
    except SitlStartError as exc:
        return sitl_start_failed(exc, parser)
    except (GeofenceError, MountError) as exc:  # refused before arming
        log.error("%s", exc)
        print(f"refused: {exc}")
        return 3
    except AutopilotTookOver as exc:  # its failsafe (battery, geofence) or a pilot
        log.error("%s: the orbit ended (vehicle %s)", exc, _safe_state(args))
        return 7
    except LinkError as exc:
        log.error("vehicle link failed: %s", exc)
        return 4
    except (CameraTimeout, StreamError) as exc:
        log.error("camera failed: %s (vehicle %s)", exc, _safe_state(args))
        return 5
    except OperatorError as exc:
        log.error("operator channel failed: %s (vehicle %s)", exc, _safe_state(args))
        return 6
    except KeyboardInterrupt as exc:
        signum = getattr(exc, "signum", signal.SIGINT)
        log.warning("interrupted (%s): vehicle %s", signal.Signals(signum).name, _safe_state(args))
        return 128 + int(signum)
    keep = {k: summary[k] for k in ("steps", "interactions", "training_rounds", "safe_state")}
    print(json.dumps({"out": str(args.out), **keep, "faults": summary["faults"]}))
    return 0


CONNECTION_SCHEMES = ("udp://", "udpin://", "udpout://", "tcp://", "tcpin://", "tcpout://")
"""MAVSDK connection URLs this runner accepts (``serial://`` as well)."""


def check_fly_arguments(args: argparse.Namespace, parser: argparse.ArgumentParser) -> None:
    """Everything ``fly`` can check before it connects, arms or starts anything, each refusal
    one line naming the option: the numbers, the policy and its checkpoint (loaded here), the
    detector, the evaluation space and the output directory."""
    from agent.policies import make_policy
    from orbit.coco import RecordingError, read_space
    from trainee.factory import DETECTORS

    check_vehicle_arguments(args, parser)
    try:
        cfg = MissionConfig(
            connect="", camera="", subject=(0.0, 0.0, 0.0), out=args.out,
            **given_values(args, MISSION_FLAGS),
        )  # fmt: skip
    except ValueError as exc:
        config_error(parser, exc, MISSION_FLAGS, MISSION_FLAGS)
    if cfg.policy == "oracle":
        parser.error("--policy oracle needs the simulator's future views: not available in flight")
    timeout = args.operator_timeout
    if timeout is not None and not (math.isfinite(timeout) and timeout > 0):
        parser.error(f"--operator-timeout must be > 0 seconds, got {timeout}")
    if args.stop_when_idle is not None:
        try:
            IdleConfig(moves=args.stop_when_idle)
        except ValueError as exc:
            parser.error(f"--stop-when-idle: {exc}")
    if cfg.detector not in DETECTORS:
        parser.error(f"--detector: unknown {cfg.detector!r}; choose from {DETECTORS}")
    if args.connect is not None and not args.connect.startswith((*CONNECTION_SCHEMES, "serial://")):
        parser.error(
            f"--connect {args.connect!r}: expected a MAVSDK URL such as udpin://0.0.0.0:14540"
        )
    if args.mqtt is not None and not 0 < args.mqtt[1] <= 65535:
        parser.error(f"--mqtt: port must be in [1, 65535], got {args.mqtt[1]}")
    if args.out.exists() and not args.out.is_dir():
        parser.error(f"--out {args.out} exists and is not a directory")
    if args.eval_space is not None:
        try:
            read_space(args.eval_space)
        except RecordingError as exc:
            parser.error(f"--eval-space: {exc}")
    try:
        make_policy(cfg.policy, checkpoint=cfg.checkpoint)  # loads (and checks) the weights
    except ValueError as exc:  # CheckpointError is one
        parser.error(f"--policy {cfg.policy}: {exc}")


def _safe_state(args: argparse.Namespace) -> str:
    """The vehicle's last known state, as the mission's summary.json tells it."""
    try:
        summary = json.loads((args.out / "summary.json").read_text())
        return f"{summary['safe_state']} (see {args.out}/summary.json)"
    except (OSError, ValueError, KeyError):
        return f"state unknown ({args.out}/summary.json unreadable)"


__all__ = ["add_fly_arguments", "fly", "fly_sitl", "mission_config", "run_fly"]

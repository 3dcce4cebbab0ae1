"""``curiosity sitl``: the live simulator (vehicle, camera, world, operator) on loopback."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from orbit.cli_args import non_negative_int, positive_int
from scenes.cli import add_look_arguments

log = logging.getLogger(__name__)


def add_sitl_arguments(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Run the kinematic MAVLink vehicle, the simulated MJPEG camera and (with --mqtt-host) "
        "the simulated operator until SIGINT/SIGTERM; prints the connection strings as one "
        "JSON line on stdout."
    )
    p.add_argument("--seed", type=non_negative_int, default=0, help="scene seed")
    p.add_argument("--gcs-port", type=positive_int, default=None, help="ground station UDP port")
    p.add_argument("--camera-port", type=non_negative_int, default=0, help="MJPEG HTTP port")
    p.add_argument(
        "--camera-size",
        type=positive_int,
        default=None,
        metavar="PX",
        help="side of the camera's native frames (default 256; the trainee sees 128 px views)",
    )
    p.add_argument("--mqtt-host", default=None, help="broker for the simulated operator")
    p.add_argument("--mqtt-port", type=positive_int, default=1883)
    p.add_argument("--mission-id", default="mission", help="operator topic namespace")
    p.add_argument("--operator-latency", type=float, default=0.0, help="seconds per answer")
    p.add_argument("--operator-silent", action="store_true", help="never answer (fault tests)")
    p.add_argument(
        "--operator-hostile",
        default="",
        metavar="V1,V2",
        help="malformed replies to send before each real one (fault tests)",
    )
    p.add_argument("--clock-rate", type=float, default=1.0, help="sim seconds per wall second")
    p.add_argument("--space-out", type=Path, default=None, help="write the exploration space")
    p.add_argument("--subject-lat", type=float, default=37.4)
    p.add_argument("--subject-lon", type=float, default=-122.0)
    p.add_argument("--subject-alt", type=float, default=10.0, help="ground AMSL at the subject")
    p.add_argument(
        "--px4",
        default=None,
        metavar="URL",
        help="replace the kinematic vehicle by a real autopilot: the camera renders from the "
        "pose on its ground-station stream (PX4 SITL: udpin:0.0.0.0:14550)",
    )
    p.add_argument(
        "--px4-api",
        default="udpin://0.0.0.0:14540",
        metavar="URL",
        help="with --px4: the MAVSDK URL the runner flies the autopilot on",
    )
    add_look_arguments(
        p,
        "how the world is photographed: flat colours, or varied textures, light, haze and "
        "sensor (the camera keeps the vehicle's pose and lens)",
    )
    p.add_argument(
        "--fixed-camera-pitch",
        type=float,
        default=None,
        metavar="DEG",
        help="simulate a vehicle without a gimbal, its camera fixed at DEG (negative is down)",
    )


def run_sitl(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from sitl.service import SitlConfig, serve

    if not args.clock_rate > 0:
        parser.error("--clock-rate must be > 0")
    if args.camera_size is not None and not 16 <= args.camera_size <= 1024:
        parser.error(f"--camera-size must be in [16, 1024] px, got {args.camera_size}")
    config = SitlConfig(
        seed=args.seed,
        subject_lat=args.subject_lat,
        subject_lon=args.subject_lon,
        subject_alt_amsl=args.subject_alt,
        gcs_port=args.gcs_port,
        camera_port=args.camera_port,
        **({} if args.camera_size is None else {"camera_size": args.camera_size}),
        mqtt_host=args.mqtt_host,
        mqtt_port=args.mqtt_port,
        mission_id=args.mission_id,
        operator_latency_s=args.operator_latency,
        operator_silent=args.operator_silent,
        operator_hostile=tuple(v for v in args.operator_hostile.split(",") if v),
        clock_rate=args.clock_rate,
        space_out=args.space_out,
        fixed_camera_pitch_deg=args.fixed_camera_pitch,
        px4=args.px4,
        px4_api=args.px4_api,
        style=args.style,
        texture_dir=args.texture_dir,
        props=args.props,
    )
    try:
        config.scene_config()
    except ValueError as exc:
        parser.error(str(exc))
    return serve(config)

"""Subcommands of the simulator: ``curiosity scene`` and ``curiosity sitl``."""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

log = logging.getLogger(__name__)


def parse_range(text: str) -> tuple[int, int]:
    """``"12"`` -> (12, 12); ``"10-15"`` -> (10, 15)."""
    try:
        lo, _, hi = text.partition("-")
        bounds = (int(lo), int(hi) if hi else int(lo))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected N or A-B, got {text!r}") from None
    if bounds[0] < 0 or bounds[1] < bounds[0]:
        raise argparse.ArgumentTypeError(f"expected 0 <= A <= B, got {text!r}")
    return bounds


def _int_at_least(text: str, low: int, what: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < low:
        raise argparse.ArgumentTypeError(f"expected a {what} integer, got {value}")
    return value


def non_negative_int(text: str) -> int:
    """argparse type: an integer >= 0."""
    return _int_at_least(text, 0, "non-negative")


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    return _int_at_least(text, 1, "positive")


def register(sub: argparse._SubParsersAction) -> None:
    from sitl.world import SUBJECTS

    p = sub.add_parser(
        "scene",
        help="render one procedural orbit scene to a COCO directory",
        description="Render the 30 orbit views of a procedural scene, with the "
        "subject's ground-truth boxes, as COCO annotations, images and a montage.",
    )
    p.add_argument("--seed", type=non_negative_int, required=True, help="scene seed")
    p.add_argument(
        "--n-obs",
        type=parse_range,
        default=(10, 15),
        metavar="N|A-B",
        help="number of obstacles, or an inclusive range to draw from (default 10-15)",
    )
    p.add_argument(
        "--subject", choices=SUBJECTS, default=None, help="subject kind (default: drawn)"
    )
    p.add_argument(
        "--decoys",
        type=non_negative_int,
        default=0,
        help="objects of the subject's kind in other colours",
    )
    p.add_argument("--size", type=non_negative_int, default=128, help="view side in pixels")
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.set_defaults(run=run_scene, subparser=p)
    register_sitl(sub)


def register_sitl(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "sitl",
        help="run the simulated vehicle, camera, world and operator on loopback",
        description="Run the kinematic MAVLink vehicle, the simulated MJPEG camera and (with "
        "--mqtt-host) the simulated operator until SIGINT/SIGTERM; prints the connection "
        "strings as one JSON line on stdout.",
    )
    p.add_argument("--seed", type=non_negative_int, default=0, help="scene seed")
    p.add_argument("--gcs-port", type=positive_int, default=None, help="ground station UDP port")
    p.add_argument("--camera-port", type=non_negative_int, default=0, help="MJPEG HTTP port")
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
    p.set_defaults(run=run_sitl, subparser=p)


def run_sitl(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from sitl.service import SitlConfig, serve

    if not args.clock_rate > 0:
        parser.error("--clock-rate must be > 0")
    return serve(
        SitlConfig(
            seed=args.seed,
            subject_lat=args.subject_lat,
            subject_lon=args.subject_lon,
            subject_alt_amsl=args.subject_alt,
            gcs_port=args.gcs_port,
            camera_port=args.camera_port,
            mqtt_host=args.mqtt_host,
            mqtt_port=args.mqtt_port,
            mission_id=args.mission_id,
            operator_latency_s=args.operator_latency,
            operator_silent=args.operator_silent,
            operator_hostile=tuple(v for v in args.operator_hostile.split(",") if v),
            clock_rate=args.clock_rate,
            space_out=args.space_out,
        )
    )


def run_scene(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from agent.coco import write_space
    from agent.montage import write_montage
    from sitl.scene import render_space
    from sitl.world import SceneConfig

    try:
        config = SceneConfig(
            subject=args.subject, n_obs=args.n_obs, decoys=args.decoys, image_size=args.size
        )
    except ValueError as exc:
        parser.error(str(exc))
    if args.out.exists() and not args.out.is_dir():
        parser.error(f"--out {args.out} exists and is not a directory")
    start = time.perf_counter()
    space = render_space(config, args.seed)
    elapsed = time.perf_counter() - start
    path = write_space(space, args.out)
    write_montage(space, args.out / "montage.png")
    log.info(
        "scene %d (%s, %d obstacles): %d views in %.2f s, %d with a visible subject",
        args.seed,
        space.metadata["subject"],
        space.metadata["n_obs"],
        space.n_views,
        elapsed,
        int(space.has_subject.sum()),
    )
    print(path)
    return 0

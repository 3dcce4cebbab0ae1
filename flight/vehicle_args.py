"""The options ``curiosity fly`` and ``curiosity survey`` share (the simulator, the vehicle, its
camera, the orbit and the geofence), and the configs they describe."""

from __future__ import annotations

import argparse
import dataclasses
import logging
from typing import Any

from flight.arc import ArcConfig, on_sim_clock
from flight.geofence import Geofence
from flight.preflight import MountConfig
from flight.sitl_process import SitlProcessConfig, SitlStartError
from flight.vehicle_link import LinkConfig
from orbit.cli_args import (
    add_config_flags,
    config_error,
    flag_of,
    given_values,
    non_negative_int,
)
from orbit.geometry import OrbitConfig

log = logging.getLogger(__name__)

LOOK_FLAGS = ("style", "texture_dir", "props")
"""SitlProcessConfig fields that build the simulated world's look (``curiosity sitl`` checks
their values): meaningless without ``--sitl``."""
SITL_FLAGS = ("seed", "clock_rate", "px4", *LOOK_FLAGS)
"""SitlProcessConfig fields: the simulated scene, its clock, a real autopilot instead of the
kinematic vehicle, and the world's look."""
ORBIT_FLAGS = {"distance_m": "--standoff", "elevation_deg": "--elevation"}
"""OrbitConfig fields, by the flags that set them."""
FENCE_FLAGS = {"max_radius_m": "--max-radius", "max_altitude_m": "--max-altitude"}
"""Geofence fields, by the flags that set them."""
MOUNT_FLAGS = {"fixed_pitch_deg": "--camera-pitch"}
"""MountConfig fields, by the flags that set them."""
ARC_FLAGS = {"moves": "--moves", "speed_m_s": "--arc-speed", "accel_m_s2": "--arc-accel"}
"""ArcConfig fields (how orbit moves are flown), by the flags that set them."""


def subject(text: str) -> tuple[float, float, float]:
    try:
        lat, lon, alt = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LAT,LON,ALT_AMSL, got {text!r}") from None
    if not (-90 <= lat <= 90 and -180 <= lon <= 180):
        raise argparse.ArgumentTypeError(f"latitude/longitude out of range in {text!r}")
    return lat, lon, alt


def add_vehicle_arguments(p: argparse.ArgumentParser, what: str) -> None:
    """Options ``fly`` and ``survey`` share: the simulator, the vehicle, its camera, the orbit
    and the geofence (``what`` names the command's job in the help texts)."""
    p.add_argument("--sitl", action="store_true", help=f"start the simulator and {what} it")
    add_config_flags(p, SitlProcessConfig, SITL_FLAGS, {"seed": non_negative_int})
    p.add_argument("--connect", help="MAVSDK URL, e.g. udpin://0.0.0.0:14540")
    p.add_argument("--subject", type=subject, help="orbit centre LAT,LON,ALT_AMSL")
    p.add_argument("--camera", help="MJPEG URL (http://), RTSP URL, video file or USB index")
    add_config_flags(p, OrbitConfig, ORBIT_FLAGS, flags=ORBIT_FLAGS)
    add_config_flags(p, Geofence, FENCE_FLAGS, flags=FENCE_FLAGS)
    add_config_flags(p, MountConfig, MOUNT_FLAGS, flags=MOUNT_FLAGS)
    add_config_flags(p, ArcConfig, ARC_FLAGS, flags=ARC_FLAGS)


def sitl_endpoints(info: dict) -> dict[str, Any]:
    """Vehicle URL, camera URL and subject of a running ``curiosity sitl``, from the JSON line
    it printed: what a flight against it needs instead of --connect, --camera and --subject."""
    return {"connect": info["mavlink"], "camera": info["camera"], "subject": tuple(info["subject"])}


def on_sitl_clock(config: Any, info: dict) -> Any:
    """A mission or survey config whose arcs are flown on the clock of the ``curiosity sitl``
    that printed ``info`` (the setpoints stream in wall time; a kinematic vehicle at 8x must
    get 8x faster arcs to fly them as a real one flies them in real time)."""
    arc = on_sim_clock(config.link.arc, float(info.get("clock_rate", 1.0)))
    return dataclasses.replace(config, link=dataclasses.replace(config.link, arc=arc))


def vehicle_configs(args: argparse.Namespace) -> dict[str, Any]:
    """The orbit (--standoff, --elevation), the geofence (--max-radius, --max-altitude), the
    camera mount (--camera-pitch) and the link with its orbit moves (--moves, --arc-*)."""
    return {
        "orbit": OrbitConfig(**given_values(args, ORBIT_FLAGS)),
        "fence": Geofence(**given_values(args, FENCE_FLAGS)),
        "mount": MountConfig(**given_values(args, MOUNT_FLAGS)),
        "link": LinkConfig(arc=ArcConfig(**given_values(args, ARC_FLAGS))),
    }


def sitl_process_config(args: argparse.Namespace, **values: Any) -> SitlProcessConfig:
    """The simulator to start (--seed, --clock-rate), with ``values`` for the other fields; a
    --camera-pitch flight gets a simulated vehicle whose camera is fixed at that pitch."""
    fixed = getattr(args, "fixed_pitch_deg", None)
    return SitlProcessConfig(
        **given_values(args, SITL_FLAGS), fixed_camera_pitch_deg=fixed, **values
    )


def sitl_start_failed(exc: SitlStartError, parser: argparse.ArgumentParser) -> int:
    """The exit status of a flight whose simulator did not start: one that refused its options
    (a bad --style, --texture-dir or --props) is a bad option, refused in one line (2); one that
    died or hung otherwise is a vehicle that never came up (4)."""
    if exc.status == 2:
        parser.error(f"the simulator refused its options: {exc}")
    log.error("the simulator did not start: %s", exc)
    return 4


def check_vehicle_arguments(args: argparse.Namespace, parser: argparse.ArgumentParser) -> None:
    """Refuse, naming the flag, an orbit, a geofence or a simulator its config refuses."""
    for names, flags, build in (
        (ORBIT_FLAGS, ORBIT_FLAGS, OrbitConfig),
        (FENCE_FLAGS, FENCE_FLAGS, Geofence),
        (MOUNT_FLAGS, MOUNT_FLAGS, MountConfig),
        (ARC_FLAGS, ARC_FLAGS, ArcConfig),
        (SITL_FLAGS, None, SitlProcessConfig),
    ):
        try:
            build(**given_values(args, names))
        except ValueError as exc:
            config_error(parser, exc, names, flags)
    if not args.sitl and (look := given_values(args, LOOK_FLAGS)):
        flags = " and ".join(flag_of(n) for n in look)
        parser.error(f"{flags}: the simulated world's look needs --sitl")
    try:  # a fixed camera must look where the orbit does
        configs = vehicle_configs(args)
        configs["mount"].check(configs["orbit"].gimbal_pitch_deg)
    except ValueError as exc:
        config_error(parser, exc, MOUNT_FLAGS, MOUNT_FLAGS)

"""The options ``curiosity fly`` and ``curiosity survey`` share (the simulator, the vehicle, its
camera, the orbit and the geofence), and the configs they describe."""

from __future__ import annotations

import argparse
from typing import Any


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
    p.add_argument("--seed", type=int, default=0, help="SITL scene seed")
    p.add_argument("--clock-rate", type=float, default=5.0, help="SITL sim seconds per wall s")
    p.add_argument("--connect", help="MAVSDK URL, e.g. udpin://0.0.0.0:14540")
    p.add_argument("--subject", type=subject, help="orbit centre LAT,LON,ALT_AMSL")
    p.add_argument("--camera", help="MJPEG URL (http://), RTSP URL, video file or USB index")
    p.add_argument("--standoff", type=float, default=60.0, help="line-of-sight distance d (m)")
    p.add_argument("--elevation", type=float, default=30.0, help="elevation theta (deg)")
    p.add_argument("--max-radius", type=float, default=300.0, help="geofence radius from home")
    p.add_argument("--max-altitude", type=float, default=120.0, help="geofence height")


def sitl_endpoints(info: dict) -> dict[str, Any]:
    """Vehicle URL, camera URL and subject of a running ``curiosity sitl``, from the JSON line
    it printed: what a flight against it needs instead of --connect, --camera and --subject."""
    return {"connect": info["mavlink"], "camera": info["camera"], "subject": tuple(info["subject"])}


def orbit_and_fence(args: argparse.Namespace) -> dict[str, Any]:
    """The orbit (--standoff, --elevation) and geofence (--max-radius, --max-altitude)."""
    from flight.geofence import Geofence
    from orbit.geometry import OrbitConfig

    return {
        "orbit": OrbitConfig(distance_m=args.standoff, elevation_deg=args.elevation),
        "fence": Geofence(max_radius_m=args.max_radius, max_altitude_m=args.max_altitude),
    }

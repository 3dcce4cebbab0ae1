"""Orbit geometry on the Earth and the pre-flight geofence.

The orbit (orbit.geometry) is defined in a local ENU frame centred on the subject; here its points
become geodetic waypoints with pymap3d, and the geofence checks every point against a maximum
horizontal distance and height from home before the vehicle is armed.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
import pymap3d

from orbit.geometry import OrbitConfig

log = logging.getLogger(__name__)


class GeofenceError(ValueError):
    """The planned orbit leaves the allowed volume: the mission is refused before arming."""


@dataclass(frozen=True)
class Geofence:
    """The volume the vehicle may fly in, relative to home."""

    max_radius_m: float = 300.0
    """Largest horizontal distance from home of any orbit point."""
    max_altitude_m: float = 120.0
    """Largest height above home of any orbit point (120 m: a common legal ceiling)."""
    min_altitude_m: float = 5.0
    """Smallest height above home of any orbit point (clear of people and obstacles)."""

    def __post_init__(self) -> None:
        # Comparisons with NaN are all false: a NaN limit would pass every check, so the
        # limits themselves are checked first (fail closed).
        values = (self.max_radius_m, self.max_altitude_m, self.min_altitude_m)
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f"max_radius_m and the altitudes must be finite, got {values}")
        if not self.max_radius_m > 0:
            raise ValueError(f"max_radius_m must be > 0, got {self.max_radius_m}")
        if not 0 <= self.min_altitude_m < self.max_altitude_m:
            raise ValueError(
                f"max_altitude_m must be > min_altitude_m >= 0, got {self.max_altitude_m} "
                f"and {self.min_altitude_m}"
            )


def heading_error_deg(a: float, b: float) -> float:
    """The angle between two compass headings, in [0, 180]."""
    return abs((a - b + 180.0) % 360.0 - 180.0)


@dataclass(frozen=True)
class Waypoint:
    """One orbit point as a goto target."""

    view: int
    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    yaw_deg: float
    """Compass heading that points the nose at the subject."""


@dataclass(frozen=True)
class GeoOrbit:
    """The orbit around a subject at (lat, lon, alt AMSL)."""

    subject_lat: float
    subject_lon: float
    subject_alt_amsl: float
    orbit: OrbitConfig

    def enu(self, view: int) -> np.ndarray:
        """Camera position of ``view`` in the subject's ENU frame."""
        return self.orbit.camera_position(view)

    def waypoint(self, view: int) -> Waypoint:
        e, n, u = self.enu(view)
        lat, lon, alt = pymap3d.enu2geodetic(
            e, n, u, self.subject_lat, self.subject_lon, self.subject_alt_amsl
        )
        return Waypoint(
            view, float(lat), float(lon), float(alt), self.orbit.yaw_to_centre_deg(view)
        )

    def to_enu(self, lat: float, lon: float, alt: float) -> np.ndarray:
        """A geodetic position in the subject's ENU frame."""
        e, n, u = pymap3d.geodetic2enu(
            lat, lon, alt, self.subject_lat, self.subject_lon, self.subject_alt_amsl
        )
        return np.array([e, n, u], dtype=np.float64)

    def bearing_to_subject_deg(self, lat: float, lon: float) -> float:
        """Compass heading from (lat, lon) to the subject."""
        e, n, _ = self.to_enu(lat, lon, self.subject_alt_amsl)
        return math.degrees(math.atan2(-e, -n)) % 360.0

    def where(
        self, view: int, lat: float, lon: float, alt: float, heading_deg: float
    ) -> dict[str, float]:
        """A vehicle pose at ``view`` in the subject's frame: radius, height, heading error
        (to the subject's bearing) and distance to the view's orbit point."""
        e, n, u = self.to_enu(lat, lon, alt)
        bearing = self.bearing_to_subject_deg(lat, lon)
        return {
            "view": view,
            "east_m": float(e),
            "north_m": float(n),
            "radius_m": float(math.hypot(e, n)),
            "height_m": float(u),
            "heading_deg": heading_deg,
            "heading_error_deg": heading_error_deg(heading_deg, bearing),
            "distance_m": float(math.dist((e, n, u), self.enu(view))),
        }


def check_geofence(orbit: GeoOrbit, home: tuple[float, float, float], fence: Geofence) -> None:
    """Raise :class:`GeofenceError` naming the first orbit point outside ``fence``."""
    for view in range(orbit.orbit.n_views):
        wp = orbit.waypoint(view)
        e, n, u = pymap3d.geodetic2enu(wp.lat_deg, wp.lon_deg, wp.alt_amsl_m, *home)
        horizontal = math.hypot(e, n)
        if horizontal > fence.max_radius_m:
            raise GeofenceError(
                f"geofence: orbit view {view} is {horizontal:.1f} m from home, more than the "
                f"maximum radius {fence.max_radius_m:.1f} m"
            )
        if not fence.min_altitude_m <= u <= fence.max_altitude_m:
            raise GeofenceError(
                f"geofence: orbit view {view} is {u:.1f} m above home, outside "
                f"[{fence.min_altitude_m:.1f}, {fence.max_altitude_m:.1f}] m"
            )
    log.info("geofence ok: %d orbit points within %s", orbit.orbit.n_views, fence)

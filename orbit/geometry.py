"""Orbit geometry: the one place that knows where view ``i`` is.

The drone flies a circle around the subject at a fixed elevation angle ``theta`` and line-of-sight
distance ``d``: horizontal radius ``d cos(theta)``, height ``d sin(theta)`` above the orbit centre.
The circle is discretised into ``n_views`` points ``360 / n_views`` degrees apart and the camera
always looks at the orbit centre. Everything that renders, flies or evaluates views goes through
this module so that simulation and flight agree on what "view 7" means.

Frame: local ENU (x east, y north, z up) in metres, centred on the nominal subject position.
Azimuth ``alpha`` is the angle of the drone as seen from the centre, measured counter-clockwise
from east, so "move left" (``alpha += delta``) is counter-clockwise seen from above.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class OrbitConfig:
    """Shape of the orbit and of the camera on it (defaults: the paper's)."""

    n_views: int = 30
    """Discrete points on the circle; 30 gives the paper's 12 degree spacing."""
    elevation_deg: float = 30.0
    """Angle of the line of sight above the horizontal (theta)."""
    distance_m: float = 60.0
    """Line-of-sight distance from the orbit centre to the camera (d)."""
    fov_deg: float = 37.2
    """Square field of view of the camera (GoPro Hero 4 narrow, cropped square)."""

    def __post_init__(self) -> None:
        if self.n_views < 2:
            raise ValueError(f"OrbitConfig.n_views must be >= 2, got {self.n_views}")
        if not 0.0 < self.elevation_deg < 90.0:
            raise ValueError(
                f"OrbitConfig.elevation_deg must be in (0, 90), got {self.elevation_deg}"
            )
        if not self.distance_m > 0.0:
            raise ValueError(f"OrbitConfig.distance_m must be > 0, got {self.distance_m}")
        if not 0.0 < self.fov_deg < 180.0:
            raise ValueError(f"OrbitConfig.fov_deg must be in (0, 180), got {self.fov_deg}")

    @property
    def step_deg(self) -> float:
        """Azimuth between neighbouring views (delta alpha)."""
        return 360.0 / self.n_views

    @property
    def radius_m(self) -> float:
        """Horizontal radius of the circle, d cos(theta)."""
        return self.distance_m * math.cos(math.radians(self.elevation_deg))

    @property
    def height_m(self) -> float:
        """Height of the camera above the orbit centre, d sin(theta)."""
        return self.distance_m * math.sin(math.radians(self.elevation_deg))

    def azimuth_deg(self, view: int) -> float:
        """Azimuth of a view index, in [0, 360)."""
        return (view % self.n_views) * self.step_deg

    def azimuths_deg(self) -> np.ndarray:
        """Azimuths of all views, in view order."""
        return np.arange(self.n_views, dtype=np.float64) * self.step_deg

    def view_index(self, azimuth_deg: float) -> int:
        """Nearest view index of an azimuth in degrees (any real value, wrapped)."""
        return round((azimuth_deg % 360.0) / self.step_deg) % self.n_views

    def ring_distance(self, a: int, b: int) -> int:
        """Moves between two views the short way round (0 to ``n_views // 2``)."""
        d = (a - b) % self.n_views
        return min(d, self.n_views - d)

    def neighbour(self, view: int, steps: int) -> int:
        """View reached by ``steps`` moves; positive is left (counter-clockwise)."""
        return (view + steps) % self.n_views

    def camera_position(self, view: int, centre: np.ndarray | None = None) -> np.ndarray:
        """ENU position of the camera at ``view`` around ``centre`` (default: origin)."""
        centre = np.zeros(3) if centre is None else np.asarray(centre, dtype=np.float64)
        a = math.radians(self.azimuth_deg(view))
        offset = np.array([self.radius_m * math.cos(a), self.radius_m * math.sin(a), self.height_m])
        return centre + offset

    def camera_positions(self, centre: np.ndarray | None = None) -> np.ndarray:
        """ENU positions of all views, shape (n_views, 3)."""
        return np.stack([self.camera_position(v, centre) for v in range(self.n_views)])

    def yaw_to_centre_deg(self, view: int) -> float:
        """Compass heading (0 north, 90 east, clockwise) that points the nose at the centre."""
        # The camera sits at azimuth alpha (ENU, from east, CCW) and looks back along -offset.
        a = math.radians(self.azimuth_deg(view))
        east, north = -math.cos(a), -math.sin(a)
        return math.degrees(math.atan2(east, north)) % 360.0

    @property
    def gimbal_pitch_deg(self) -> float:
        """Gimbal pitch that aims the camera at the centre (negative is down)."""
        return -self.elevation_deg


def look_at_direction(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Unit vector from ``eye`` to ``target``."""
    d = np.asarray(target, dtype=np.float64) - np.asarray(eye, dtype=np.float64)
    n = float(np.linalg.norm(d))
    if n == 0.0:
        raise ValueError("eye and target coincide")
    return d / n

"""Orbit geometry: where each view is and where its camera points."""

import math

import numpy as np
import pytest

from orbit.geometry import OrbitConfig, look_at_direction


def test_paper_defaults() -> None:
    orbit = OrbitConfig()
    assert orbit.n_views == 30
    assert orbit.step_deg == pytest.approx(12.0)
    assert orbit.radius_m == pytest.approx(60.0 * math.cos(math.radians(30.0)))
    assert orbit.height_m == pytest.approx(30.0)


def test_every_camera_is_at_distance_d_and_elevation_theta() -> None:
    orbit = OrbitConfig(distance_m=45.0, elevation_deg=35.0)
    centre = np.array([3.0, -2.0, 1.5])
    for v, pos in enumerate(orbit.camera_positions(centre)):
        rel = pos - centre
        assert np.linalg.norm(rel) == pytest.approx(45.0)
        elevation = math.degrees(math.atan2(rel[2], math.hypot(rel[0], rel[1])))
        assert elevation == pytest.approx(35.0)
        azimuth = math.degrees(math.atan2(rel[1], rel[0])) % 360.0
        assert azimuth == pytest.approx(orbit.azimuth_deg(v))


def test_neighbouring_views_are_delta_alpha_apart_and_wrap() -> None:
    orbit = OrbitConfig()
    az = orbit.azimuths_deg()
    assert np.allclose(np.diff(az), 12.0)
    assert orbit.neighbour(29, 1) == 0 and orbit.neighbour(0, -1) == 29
    assert orbit.azimuth_deg(30) == orbit.azimuth_deg(0)
    for v in range(30):
        assert orbit.view_index(orbit.azimuth_deg(v)) == v
        assert orbit.view_index(orbit.azimuth_deg(v) + 5.9) == v
        assert orbit.view_index(orbit.azimuth_deg(v) - 360.0) == v
        # The moves between two views, the short way round, match stepping one view at a time.
        for k in range(-15, 16):
            assert orbit.ring_distance(v, orbit.neighbour(v, k)) == abs(k)


def test_heading_points_the_nose_at_the_centre() -> None:
    orbit = OrbitConfig()
    # View 0 is east of the centre, so the drone faces west; view 15 (west) faces east.
    assert orbit.yaw_to_centre_deg(0) == pytest.approx(270.0)
    assert orbit.yaw_to_centre_deg(orbit.view_index(180.0)) == pytest.approx(90.0)
    assert OrbitConfig(n_views=4).yaw_to_centre_deg(1) == pytest.approx(180.0)  # north: south
    for v in range(orbit.n_views):
        pos = orbit.camera_position(v)
        d = look_at_direction(pos, np.zeros(3))
        heading = math.degrees(math.atan2(d[0], d[1])) % 360.0
        assert heading == pytest.approx(orbit.yaw_to_centre_deg(v))
        pitch = math.degrees(math.asin(d[2]))
        assert pitch == pytest.approx(orbit.gimbal_pitch_deg)


@pytest.mark.parametrize(
    "kwargs", [{"n_views": 1}, {"elevation_deg": 90.0}, {"distance_m": 0.0}, {"fov_deg": 0.0}]
)
def test_bad_orbit_is_rejected_with_the_field_named(kwargs: dict) -> None:
    with pytest.raises(ValueError, match=next(iter(kwargs))):
        OrbitConfig(**kwargs)

"""Orbit arcs: the setpoint profile's bounds, its smooth retargeting, and the ring setpoint."""

from __future__ import annotations

import math

import numpy as np
import pytest

from flight.arc import ArcConfig, ArcProfile, on_sim_clock, ring_setpoint
from orbit.geometry import OrbitConfig

ORBIT = OrbitConfig()
DT = 0.04


def trace(profile: ArcProfile, seconds: float) -> np.ndarray:
    """(phi, omega) after each 25 Hz step."""
    rows = []
    for _ in range(round(seconds / DT)):
        profile.step(DT)
        rows.append((profile.phi, profile.omega))
    return np.array(rows)


def test_a_move_stays_within_its_bounds_and_rests_on_the_view() -> None:
    cfg = ArcConfig()
    r = ORBIT.radius_m
    p = ArcProfile(r, cfg, 0.0)
    p.set_target(math.radians(ORBIT.step_deg))
    rows = trace(p, 6.0)
    speed = np.abs(rows[:, 1]) * r
    accel = np.abs(np.diff(np.concatenate([[0.0], rows[:, 1]]))) * r / DT
    assert speed.max() <= cfg.speed_m_s + 1e-9 and accel.max() <= cfg.accel_m_s2 + 1e-6
    assert (rows[:, 0] - p.target).max() * r <= 0.01  # overshoot, metres
    assert p.at_rest and p.phi == p.target
    rest = int(np.argmax((rows[:, 0] == p.target) & (rows[:, 1] == 0.0)))
    # A 10.9 m arc at 5 m/s^2 from rest to rest: 2 * sqrt(10.9 / 5) = 2.95 s at best.
    assert 2.9 <= (rest + 1) * DT <= 3.3


def test_a_second_move_the_same_way_never_stops_in_between() -> None:
    p = ArcProfile(ORBIT.radius_m, ArcConfig(), 0.0)
    step = math.radians(ORBIT.step_deg)
    p.set_target(step)
    first = trace(p, 1.6)  # not yet at the first view
    p.set_target(2 * step)
    second = trace(p, 6.0)
    rows = np.concatenate([first, second])
    omegas = rows[:, 1]
    far = (2 * step - rows[:, 0]) * ORBIT.radius_m > 0.05
    assert (omegas[far] > 0).all()  # no stop until (5 cm from) the second view
    assert np.abs(np.diff(omegas)).max() * ORBIT.radius_m <= 5.0 * DT + 1e-6  # no jump
    assert p.phi == pytest.approx(2 * step)


def test_targets_go_the_short_way_round() -> None:
    p = ArcProfile(ORBIT.radius_m, ArcConfig(), math.radians(354.0))
    p.set_target(math.radians(6.0))  # 12 deg ahead across 0, not 348 deg back
    trace(p, 6.0)
    assert math.degrees(p.phi) == pytest.approx(366.0)


def test_the_ring_setpoint_is_on_the_ring_tangent_and_facing_the_subject() -> None:
    for view in (0, 7, 22):
        phi = math.radians(ORBIT.azimuth_deg(view))
        pos, vel, heading = ring_setpoint(ORBIT, phi, 0.1)
        assert pos == pytest.approx(ORBIT.camera_position(view))
        assert heading == pytest.approx(ORBIT.yaw_to_centre_deg(view))
        assert float(np.dot(pos[:2], vel[:2])) == pytest.approx(0.0, abs=1e-9)
        assert np.linalg.norm(vel) == pytest.approx(0.1 * ORBIT.radius_m)


def test_arcs_on_a_fast_simulator_clock_and_bad_configs() -> None:
    fast = on_sim_clock(ArcConfig(), 8.0)
    assert (fast.speed_m_s, fast.accel_m_s2) == (64.0, 320.0)
    for bad in ({"moves": "teleport"}, {"speed_m_s": 0.0}, {"accel_m_s2": math.nan},
                {"gate_m": -1.0}):  # fmt: skip
        with pytest.raises(ValueError, match=next(iter(bad))):
            ArcConfig(**bad)

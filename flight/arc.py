"""Orbit moves flown as arcs: a setpoint that slides along the ring without stopping at views.

A goto (DO_REPOSITION) flies a straight chord and the autopilot brakes to a stop at every
point, which costs PX4 about 6 s per 12-degree view. Here the runner streams offboard
setpoints instead: a point on the ring at angle ``phi`` with the ring's tangent velocity as
feed-forward and the heading at the subject. ``phi`` follows the target view's angle under a
time-optimal bound on speed and acceleration along the arc (:class:`ArcProfile`), so a move
starts from whatever the setpoint was doing (a second move the same way never stops in
between), and it ends, for the frame, as soon as the vehicle is within the arrival gate of
its view; the setpoint goes on to rest there.

Frames: angles are ENU azimuths around the subject in radians (0 east, counter-clockwise,
as :class:`orbit.geometry.OrbitConfig`); setpoints are the autopilot's local NED.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from orbit.geometry import OrbitConfig


@dataclass(frozen=True)
class ArcConfig:
    """How orbit moves are flown (:mod:`flight.orbit_moves`) and how fast the arcs are."""

    moves: str = "arc"
    """arc: offboard setpoints along the ring, no stop at views; goto: reposition to each
    point and wait for a stop (autopilots without offboard)."""
    speed_m_s: float = 8.0
    """Top speed along the ring; PX4's offboard position control allows up to MPC_XY_VEL_MAX
    (12 m/s on a stock airframe)."""
    accel_m_s2: float = 5.0
    """Acceleration along the ring, up and down (a quad tilts about 27 deg for 5 m/s^2)."""
    rate_hz: float = 25.0
    """Setpoints per second (PX4 leaves offboard below 2 Hz)."""
    gate_m: float = 1.0
    """A move ends, and the view's frame is taken, once the vehicle is this close (3D) to the
    view's point; the setpoint goes on to rest there."""
    gate_deg: float = 3.0
    """... and its heading this close to the subject's bearing."""

    def __post_init__(self) -> None:
        if self.moves not in MOVES:
            raise ValueError(f"moves must be one of {', '.join(MOVES)}, got {self.moves!r}")
        for name in ("speed_m_s", "accel_m_s2", "rate_hz", "gate_m", "gate_deg"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be > 0, got {value}")


MOVES = ("arc", "goto")
"""How orbit moves can be flown (ArcConfig.moves)."""
SUBSTEP_S = 0.001
"""Integration step of :meth:`ArcProfile.step`."""
SETTLE_M = 0.005
"""A setpoint this close to its target (and ten times this in m/s) snaps to rest on it."""


def on_sim_clock(config: ArcConfig, clock_rate: float) -> ArcConfig:
    """The same arcs, in sim time, for a simulator running ``clock_rate`` times faster than the
    wall (the runner streams setpoints on the wall clock)."""
    return dataclasses.replace(
        config,
        speed_m_s=config.speed_m_s * clock_rate,
        accel_m_s2=config.accel_m_s2 * clock_rate**2,
    )


def wrap_pi(angle: float) -> float:
    """An angle in radians wrapped to [-pi, pi)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


class ArcProfile:
    """A setpoint angle ``phi`` and its rate ``omega`` that track a target angle in (nearly)
    minimum time: the rate is steered toward the fastest one from which the remaining angle
    can still be braked, ``sqrt(2 a |e|)``, capped at the top speed, changing by at most
    ``a dt`` per step. Changing the target mid-way (the next move) is smooth."""

    def __init__(self, radius_m: float, config: ArcConfig, phi: float) -> None:
        if not radius_m > 0.0:
            raise ValueError(f"radius_m must be > 0, got {radius_m}")
        self.radius_m = radius_m
        self.omega_max = config.speed_m_s / radius_m
        self.alpha_max = config.accel_m_s2 / radius_m
        self._settle_phi = SETTLE_M / radius_m
        self._settle_omega = 10.0 * SETTLE_M / radius_m
        self.phi = phi
        self.omega = 0.0
        self.target = phi

    def set_target(self, phi: float) -> None:
        """Aim at ``phi``, the short way round from the current setpoint."""
        self.target = self.phi + wrap_pi(phi - self.phi)

    @property
    def at_rest(self) -> bool:
        return self.phi == self.target and self.omega == 0.0

    def step(self, dt: float) -> None:
        """Advance the setpoint by ``dt`` seconds (integrated in 1 ms substeps, fine enough
        that the braking curve lands on the target without overshoot)."""
        n = max(1, math.ceil(dt / SUBSTEP_S))
        h = dt / n
        a_h = self.alpha_max * h
        for _ in range(n):
            error = self.target - self.phi
            if abs(error) <= self._settle_phi and abs(self.omega) <= self._settle_omega:
                self.phi, self.omega = self.target, 0.0  # 5 mm and 5 cm/s from rest
                return
            brake = math.sqrt(2.0 * self.alpha_max * abs(error))
            wanted = math.copysign(min(self.omega_max, brake), error)
            omega = self.omega + max(-a_h, min(a_h, wanted - self.omega))
            self.phi += 0.5 * (self.omega + omega) * h
            self.omega = omega


def ring_setpoint(
    orbit: OrbitConfig, phi: float, omega: float
) -> tuple[np.ndarray, np.ndarray, float]:
    """The orbit point at azimuth ``phi`` (rad) in the subject's ENU frame, its velocity
    (m/s, ENU) at angular rate ``omega``, and the compass heading at the subject (deg)."""
    r, h = orbit.radius_m, orbit.height_m
    c, s = math.cos(phi), math.sin(phi)
    position = np.array([r * c, r * s, h])
    velocity = np.array([-r * s * omega, r * c * omega, 0.0])
    heading = math.degrees(math.atan2(-c, -s)) % 360.0
    return position, velocity, heading

"""How the vehicle goes from one orbit view to the next: arcs in offboard mode, or gotos.

:func:`orbit_moves` opens a mover at the view the vehicle hovers at; ``await
mover.move_to(view)`` returns once the vehicle is within the arrival gate of the new view.

- ``arc`` (the default, :mod:`flight.arc`): the runner streams offboard setpoints along the ring
  (position, tangent velocity feed-forward, heading at the subject) and the move ends at the
  gate, without waiting for a stop. On PX4 SITL a 12-degree move at 60 m standoff takes a
  median 2.6 s, against 6-7 s for a goto (docs/px4.md).
- ``goto``: DO_REPOSITION to each point and wait for the tighter goto tolerances: for
  autopilots without an offboard mode, and the reference the arcs are measured against.

Either way the autopilot stays in charge of safety: when it leaves offboard by itself (its
battery or geofence failsafe, a pilot taking over) the move raises :class:`AutopilotTookOver`,
and the mission ends without fighting it.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections.abc import AsyncIterator
from typing import Protocol

import pymap3d
from mavsdk.asyncio.plugins.offboard import OffboardError, PositionNedYaw, VelocityNedYaw
from mavsdk.asyncio.plugins.telemetry import FlightMode

from flight.arc import ArcConfig, ArcProfile, ring_setpoint
from flight.geofence import GeoOrbit
from flight.vehicle_link import AutopilotTookOver, LinkError, Pose, VehicleLink

log = logging.getLogger(__name__)

STOPPED_M_S = 0.3
"""Ground speed below which the vehicle counts as stopped (a hovering PX4 SITL: about 0.1)."""


class Mover(Protocol):
    """Flies the vehicle from view to view of one orbit."""

    moves: str
    """"arc" or "goto"."""

    async def move_to(self, view: int) -> Pose:
        """Fly to ``view``; returns the pose at which the move counts as arrived."""
        ...

    async def stopped_at(self, view: int) -> Pose:
        """Wait until the vehicle has come to rest at ``view``, within the link's goto
        tolerances (a survey's frame: no motion at all)."""
        ...

    async def on_station(self, view: int) -> Pose:
        """Wait until the vehicle is within the arrival gate of ``view`` (before a frame: a
        hovering autopilot wanders, PX4 SITL by up to a metre)."""
        ...


class GotoMoves:
    """DO_REPOSITION to each point, waiting for the link's goto tolerances."""

    moves = "goto"

    def __init__(self, link: VehicleLink, geo: GeoOrbit, config: ArcConfig) -> None:
        self.link, self.geo, self.config = link, geo, config

    async def move_to(self, view: int) -> Pose:
        return await self.link.goto_and_wait(self.geo.waypoint(view))

    async def on_station(self, view: int) -> Pose:
        cfg = self.config
        return await self.link.wait_near(self.geo.waypoint(view), cfg.gate_m, cfg.gate_deg)

    async def stopped_at(self, view: int) -> Pose:
        return await self.link.goto_and_wait(self.geo.waypoint(view))


class ArcMoves:
    """Offboard setpoints along the ring (see the module docstring); run :meth:`stream` as a
    task while the mover is in use."""

    moves = "arc"

    def __init__(self, link: VehicleLink, geo: GeoOrbit, view: int, config: ArcConfig,
                 origin: tuple[float, float, float]) -> None:  # fmt: skip
        self.link, self.geo, self.config = link, geo, config
        self.origin = origin
        """The autopilot's local NED origin (lat, lon, alt AMSL)."""
        orbit = geo.orbit
        self.profile = ArcProfile(orbit.radius_m, config, math.radians(orbit.azimuth_deg(view)))

    def setpoint(self) -> tuple[PositionNedYaw, VelocityNedYaw]:
        """The profile's current point on the ring as a local NED setpoint."""
        pos, vel, yaw = ring_setpoint(self.geo.orbit, self.profile.phi, self.profile.omega)
        lat, lon, alt = pymap3d.enu2geodetic(
            *pos, self.geo.subject_lat, self.geo.subject_lon, self.geo.subject_alt_amsl
        )
        n, e, d = pymap3d.geodetic2ned(lat, lon, alt, *self.origin)
        # The subject's ENU and the origin's NED differ by a rotation of a few microradians
        # at these distances: the velocity is carried over without it.
        return (PositionNedYaw(float(n), float(e), float(d), yaw),
                VelocityNedYaw(float(vel[1]), float(vel[0]), float(-vel[2]), yaw))  # fmt: skip

    async def send(self) -> None:
        await self.link.offboard.set_position_velocity_ned(*self.setpoint())

    async def stream(self) -> None:
        """Advance the profile and send its setpoint at ``rate_hz`` (until cancelled). It never
        raises: a setpoint that cannot be sent is the link's fault, which the mission's waits
        notice (LinkLost), and the autopilot's offboard-loss failsafe covers the gap."""
        dt = 1.0 / self.config.rate_hz
        due = time.monotonic()
        failing = False
        while True:
            self.profile.step(dt)
            try:
                await self.send()
                failing = False
            except OffboardError as exc:
                if not failing:
                    log.warning("offboard setpoint not sent: %r", exc)
                failing = True
            due += dt
            await asyncio.sleep(max(0.0, due - time.monotonic()))

    def _in_offboard(self) -> bool:
        """True while the autopilot is in offboard (or has not said otherwise yet); raises
        :class:`AutopilotTookOver` once it has left it by itself."""
        mode = self.link.flight_mode
        if mode is not None and mode != FlightMode.OFFBOARD:
            raise AutopilotTookOver(f"the autopilot left offboard for {mode.name}")
        return True

    async def move_to(self, view: int) -> Pose:
        self.profile.set_target(math.radians(self.geo.orbit.azimuth_deg(view)))
        return await self.on_station(view)

    async def on_station(self, view: int) -> Pose:
        cfg, wp = self.config, self.geo.waypoint(view)
        return await self.link.wait_near(wp, cfg.gate_m, cfg.gate_deg, self._in_offboard)

    async def stopped_at(self, view: int) -> Pose:
        await self.move_to(view)
        cfg, wp = self.link.config, self.geo.waypoint(view)

        def resting() -> bool:
            return (
                self._in_offboard() and self.profile.at_rest and self.link.speed_m_s <= STOPPED_M_S
            )

        return await self.link.wait_near(
            wp, cfg.arrival_tolerance_m, cfg.heading_tolerance_deg, resting, "a stop"
        )


@contextlib.asynccontextmanager
async def orbit_moves(link: VehicleLink, geo: GeoOrbit, view: int,
                      config: ArcConfig) -> AsyncIterator[Mover]:  # fmt: skip
    """A mover for an orbit whose vehicle hovers at ``view``. Arcs switch the autopilot to
    offboard here and back to Hold on the way out (also on errors and cancellation); an
    autopilot that refuses offboard is flown with gotos, and the log says so."""
    mover = None if config.moves == "goto" else await _arc_mover(link, geo, view, config)
    if mover is None:
        yield GotoMoves(link, geo, config)
        return
    # A plain task, not a TaskGroup: on Python 3.11 a TaskGroup wraps the body's own errors
    # (LinkLost, AutopilotTookOver) in an ExceptionGroup, and the stream never raises anyway.
    streaming = asyncio.create_task(mover.stream(), name="offboard setpoints")
    try:
        refused = await _enter_offboard(link)
        if refused is not None:
            log.warning("offboard refused (%s): orbit moves by goto", refused)
            streaming.cancel()
            yield GotoMoves(link, geo, config)
            return
        log.info("orbit moves: arcs at up to %g m/s", config.speed_m_s)
        try:
            yield mover
        finally:
            if link.flight_mode == FlightMode.OFFBOARD:  # never override a failsafe
                with contextlib.suppress(LinkError):
                    await link.hold()  # stay put while the setpoints stop
    finally:
        streaming.cancel()  # not awaited: that could swallow a cancellation of the flight


async def _arc_mover(
    link: VehicleLink, geo: GeoOrbit, view: int, config: ArcConfig
) -> ArcMoves | None:
    """The arc mover with its first setpoint sent (PX4 takes offboard only once setpoints
    stream); None, logged, when the autopilot has no local origin to give them in."""
    try:
        origin = await link.local_origin()
    except LinkError as exc:
        log.warning("no local origin (%s): orbit moves by goto", exc)
        return None
    mover = ArcMoves(link, geo, view, config, origin)
    await mover.send()
    return mover


async def _enter_offboard(link: VehicleLink) -> LinkError | None:
    """Switch to offboard once a few setpoints went out, and wait until telemetry says so
    (before a move checks the mode); the refusal, if any."""
    try:
        await asyncio.sleep(0.2)
        await link.start_offboard()
        await link.wait_until(
            lambda: link.flight_mode == FlightMode.OFFBOARD,
            link.config.command_timeout_s,
            "offboard mode",
        )
    except LinkError as exc:
        return exc
    return None

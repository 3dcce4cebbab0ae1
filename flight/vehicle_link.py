"""The vehicle through MAVSDK 4.1: connect, health, arm, take off, goto-and-wait, gimbal, land.

Linear steps in the style of MAVSDK's examples, each with an explicit timeout. Telemetry is
cached by :meth:`VehicleLink.watch` (run it as a task in the mission's TaskGroup): the latest
position, heading, armed and landed state, and when the last position arrived, so that every
wait notices a lost link (:class:`LinkLost`) instead of hanging.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field
from typing import Any, TypeVar

import pymap3d
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync, ActionError
from mavsdk.asyncio.plugins.geofence import (
    GeofenceAsync,
)
from mavsdk.asyncio.plugins.gimbal import (
    GimbalAsync,
    GimbalMode,
    SendMode,
)
from mavsdk.asyncio.plugins.offboard import OffboardAsync, OffboardError
from mavsdk.asyncio.plugins.param import ParamAsync
from mavsdk.asyncio.plugins.telemetry import (
    FlightMode,
    LandedState,
    StatusTextType,
    TelemetryAsync,
    TelemetryError,
)

from flight.arc import ArcConfig
from flight.geofence import Waypoint, heading_error_deg

log = logging.getLogger(__name__)
T = TypeVar("T")


MAX_MESSAGES = 50
"""Autopilot STATUSTEXT warnings kept for the summary."""
AUTOPILOT_RETURNS = (FlightMode.RETURN_TO_LAUNCH, FlightMode.LAND)
"""Flight modes in which the autopilot is bringing the vehicle down by itself."""


class LinkError(RuntimeError):
    """The vehicle could not be reached, is not healthy, or refused a command."""


class LinkLost(LinkError):  # noqa: N818 - what the mission experiences
    """No telemetry for longer than ``LinkConfig.link_timeout_s``."""


@dataclass(frozen=True)
class LinkConfig:
    """Timeouts and tolerances of the vehicle link (wall seconds, metres, degrees)."""

    connect_timeout_s: float = 10.0
    """To discover the autopilot on the connection."""
    health_timeout_s: float = 45.0
    """For global position, home and armable. PX4 takes 15-20 s to count a ground station as
    back after its link-loss failsafe landed the vehicle, and refuses to arm until then."""
    command_timeout_s: float = 5.0
    """For one command's acknowledgement."""
    takeoff_timeout_s: float = 60.0
    goto_timeout_s: float = 60.0
    land_timeout_s: float = 120.0
    """For RTL and landing until disarmed on the ground."""
    link_timeout_s: float = 3.0
    """No position for this long means the link is lost."""
    arrival_tolerance_m: float = 0.5
    """3D distance to a waypoint that counts as arrived."""
    heading_tolerance_deg: float = 2.0
    """Heading error to a waypoint's yaw that counts as arrived."""
    takeoff_altitude_m: float = 10.0
    close_timeout_s: float = 10.0
    """On close, how long to wait for MAVSDK calls still running in their threads."""
    gimbal_probe_s: float = 10.0
    """How long to wait for a gimbal manager to announce itself before arming (MAVSDK lists
    PX4's about 5 s after connecting)."""
    failsafe_grace_s: float = 15.0
    """After the autopilot took over, how long to wait for its own return or landing before
    the runner commands one."""
    arc: ArcConfig = field(default_factory=ArcConfig)
    """How orbit moves are flown: offboard arcs, or gotos (flight.orbit_moves)."""


class AutopilotTookOver(LinkError):  # noqa: N818 - what the mission experiences
    """The autopilot left the mode the runner flies in by itself (a failsafe, or a pilot)."""


@dataclass(frozen=True)
class Pose:
    """The latest telemetry."""

    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    rel_alt_m: float
    heading_deg: float
    received_at: float


async def first(stream: AsyncIterator[T], pred: Callable[[T], bool], timeout: float) -> T:
    """The first item of a MAVSDK stream satisfying ``pred``, closing the stream after."""

    async def scan() -> T:
        async for item in stream:
            if pred(item):
                return item
        raise LinkError("telemetry stream ended")

    try:
        async with asyncio.timeout(timeout):
            return await scan()
    finally:
        await stream.aclose()  # type: ignore[attr-defined]


class VehicleLink:
    """One MAVSDK connection to one autopilot (use ``async with``)."""

    def __init__(self, url: str, config: LinkConfig | None = None) -> None:
        self.url = url
        self.config = config or LinkConfig()
        self._drone: Any = None
        self._handle: Any = None
        self.telemetry: Any = None
        self.action: Any = None
        self.param: Any = None
        self.gimbal: Any = None
        self.offboard: Any = None
        self.geofence: Any = None
        self.gimbal_id: int | None = None
        self.fixed_camera = False
        self.pose: Pose | None = None
        self.armed = False
        self.landed: Any = None
        self.flight_mode: FlightMode | None = None
        self.speed_m_s = math.nan
        """The latest ground speed (3D), from the velocity telemetry."""
        self.messages: list[str] = []
        """The autopilot's warnings and worse (STATUSTEXT), the first MAX_MESSAGES."""
        self.home: tuple[float, float, float] | None = None
        self._inflight: set[asyncio.Future[Any]] = set()

    async def __aenter__(self) -> VehicleLink:
        await self.connect()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def connect(self) -> None:
        """Discover the autopilot at ``url``; raises :class:`LinkError` on timeout."""
        cfg = self.config
        self._drone = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        self._handle = await self._drone.add_any_connection(self.url)
        system = await self._drone.first_autopilot(timeout_s=cfg.connect_timeout_s)
        if system is None:
            raise LinkError(f"no autopilot on {self.url} within {cfg.connect_timeout_s:g} s")
        self.telemetry, self.action = TelemetryAsync(system), ActionAsync(system)
        self.param = ParamAsync(system)
        self.gimbal = GimbalAsync(system)
        self.offboard = OffboardAsync(system)
        self.geofence = GeofenceAsync(system)
        log.info("connected to the autopilot on %s", self.url)

    async def close(self) -> None:
        drone, self._drone = self._drone, None
        if drone is None:
            return
        if self._inflight:  # a blocking MAVSDK call still in its thread: let it finish first
            await asyncio.wait(self._inflight, timeout=self.config.close_timeout_s)
        with contextlib.suppress(Exception):
            await drone.remove_connection(self._handle)
        drone.destroy()

    # --- telemetry ---

    async def watch(self) -> None:
        """Keep :attr:`pose`, :attr:`armed` and :attr:`landed` current (runs until cancelled)."""
        tel = self.telemetry
        heading = math.nan

        def on_heading(h: Any) -> None:
            nonlocal heading
            heading = h.heading_deg

        def on_position(p: Any) -> None:
            self.pose = Pose(
                p.latitude_deg,
                p.longitude_deg,
                p.absolute_altitude_m,
                p.relative_altitude_m,
                heading,
                time.monotonic(),
            )

        def on_armed(a: Any) -> None:
            self.armed = bool(a)

        def on_landed(s: Any) -> None:
            self.landed = s

        def on_velocity(v: Any) -> None:
            self.speed_m_s = math.hypot(v.north_m_s, v.east_m_s, v.down_m_s)

        def on_text(t: Any) -> None:
            if t.type >= StatusTextType.WARNING and len(self.messages) < MAX_MESSAGES:
                self.messages.append(f"{t.type.name}: {t.text}")

        def on_mode(m: Any) -> None:
            if m != self.flight_mode:
                log.info("flight mode %s", getattr(m, "name", m))
            self.flight_mode = m

        async def follow(stream: Any, on_item: Callable[[Any], None]) -> None:
            try:
                async for item in stream:
                    on_item(item)
            finally:
                await stream.aclose()

        async with asyncio.TaskGroup() as tg:
            tg.create_task(follow(tel.subscribe_heading(), on_heading))
            tg.create_task(follow(tel.subscribe_position(), on_position))
            tg.create_task(follow(tel.subscribe_armed(), on_armed))
            tg.create_task(follow(tel.subscribe_landed_state(), on_landed))
            tg.create_task(follow(tel.subscribe_flight_mode(), on_mode))
            tg.create_task(follow(tel.subscribe_velocity_ned(), on_velocity))
            tg.create_task(follow(tel.subscribe_status_text(), on_text))

    def fresh_pose(self) -> Pose:
        """The latest pose; raises :class:`LinkLost` if it is older than ``link_timeout_s``."""
        pose = self.pose
        age = math.inf if pose is None else time.monotonic() - pose.received_at
        if pose is None or age > self.config.link_timeout_s:
            raise LinkLost(f"no telemetry for {age:.1f} s (limit {self.config.link_timeout_s} s)")
        return pose

    async def wait_until(self, pred: Callable[[], bool], timeout: float, what: str) -> None:
        """Poll the cache until ``pred()``; :class:`LinkLost` or :class:`LinkError` on timeout,
        saying where the vehicle was then (so that a field log shows why it never got there)."""
        try:
            async with asyncio.timeout(timeout):
                while True:
                    self.fresh_pose()
                    if pred():
                        return
                    await asyncio.sleep(0.02)
        except TimeoutError:
            raise LinkError(
                f"timed out after {timeout:g} s waiting for {what} ({self.describe()})"
            ) from None

    def describe(self) -> str:
        """The vehicle's state in a few words: altitude, armed, mode, landed state."""
        p = self.pose
        where = f"at {p.rel_alt_m:.1f} m" if p is not None else "no position"
        mode = self.flight_mode.name if self.flight_mode is not None else "mode unknown"
        landed = self.landed.name if self.landed is not None else "landed state unknown"
        return f"{where}, {'armed' if self.armed else 'disarmed'}, {mode}, {landed}"

    # --- pre-flight and flight ---

    async def wait_healthy(self) -> tuple[float, float, float]:
        """Wait for global position, home and armable; returns home (lat, lon, alt AMSL)."""
        cfg = self.config
        try:
            await first(
                self.telemetry.subscribe_health(),
                lambda h: h.is_global_position_ok and h.is_home_position_ok and h.is_armable,
                cfg.health_timeout_s,
            )
            home = await first(
                self.telemetry.subscribe_home(), lambda _: True, cfg.health_timeout_s
            )
        except TimeoutError:
            raise LinkError(f"vehicle not healthy within {cfg.health_timeout_s:g} s") from None
        self.home = (home.latitude_deg, home.longitude_deg, home.absolute_altitude_m)
        log.info("vehicle healthy; home %.7f %.7f %.1f m AMSL", *self.home)
        return self.home

    async def blocking(self, call: Any) -> Any:
        """Await a MAVSDK call that blocks a worker thread, within ``command_timeout_s``; the
        task is kept so that close() waits for it rather than destroying the library under it."""
        task = asyncio.ensure_future(call)
        self._inflight.add(task)
        task.add_done_callback(self._inflight.discard)
        task.add_done_callback(lambda t: t.cancelled() or t.exception())  # retrieved: no warning
        async with asyncio.timeout(self.config.command_timeout_s):
            return await asyncio.shield(task)

    async def _command(self, name: str, *args: Any, retries: int = 0) -> None:
        """Send one command and await its ack; ``retries`` more tries after an ack timeout
        (only for idempotent commands: goto, hold, return)."""
        for attempt in range(retries + 1):
            try:
                await self._command_once(name, *args)
                return
            except LinkError as exc:
                if attempt == retries or "TIMEOUT" not in str(exc).upper():
                    raise
                log.warning("%s: %s; retrying", name, exc)

    async def _command_once(self, name: str, *args: Any) -> None:
        try:
            await self.blocking(getattr(self.action, name)(*args))
        except ActionError as exc:
            raise LinkError(f"{name} refused: {exc}") from exc
        except TimeoutError:
            raise LinkError(
                f"{name}: no acknowledgement in {self.config.command_timeout_s} s (timeout)"
            ) from None

    async def arm_and_takeoff(self) -> None:
        cfg = self.config
        await self._command("set_takeoff_altitude", cfg.takeoff_altitude_m)
        await self._command("arm")
        await self.wait_until(lambda: self.armed, cfg.command_timeout_s, "armed")
        await self._command("takeoff")
        target = cfg.takeoff_altitude_m - 0.5
        await self.wait_until(
            lambda: self.fresh_pose().rel_alt_m >= target,
            cfg.takeoff_timeout_s,
            f"takeoff to {cfg.takeoff_altitude_m:g} m",
        )
        log.info("took off to %.1f m", cfg.takeoff_altitude_m)

    def error_to(self, wp: Waypoint) -> tuple[float, float]:
        """(3D distance m, heading error deg) from the latest pose to ``wp``."""
        p = self.fresh_pose()
        e, n, u = pymap3d.geodetic2enu(
            p.lat_deg, p.lon_deg, p.alt_amsl_m, wp.lat_deg, wp.lon_deg, wp.alt_amsl_m
        )
        return math.hypot(e, n, u), heading_error_deg(p.heading_deg, wp.yaw_deg)

    async def goto_and_wait(self, wp: Waypoint) -> Pose:
        """Fly to ``wp`` and wait for arrival within the tolerances; returns the arrival pose."""
        cfg = self.config
        await self._command(
            "goto_location", wp.lat_deg, wp.lon_deg, wp.alt_amsl_m, wp.yaw_deg, retries=1
        )
        return await self.wait_near(wp, cfg.arrival_tolerance_m, cfg.heading_tolerance_deg)

    async def wait_near(
        self,
        wp: Waypoint,
        distance_m: float,
        heading_deg: float,
        also: Callable[[], bool] = lambda: True,
        what: str = "arrival",
    ) -> Pose:
        """Wait (up to ``goto_timeout_s``) until the vehicle is within ``distance_m`` (3D) and
        ``heading_deg`` of ``wp`` and ``also()`` holds (it may raise to end the wait);
        returns the pose then."""

        def near() -> bool:
            dist, dyaw = self.error_to(wp)
            return also() and dist <= distance_m and dyaw <= heading_deg

        await self.wait_until(near, self.config.goto_timeout_s, f"{what} at view {wp.view}")
        return self.fresh_pose()

    async def local_origin(self) -> tuple[float, float, float]:
        """The autopilot's local NED origin (lat, lon, alt AMSL): where offboard positions are
        measured from."""
        try:
            origin = await self.blocking(self.telemetry.get_gps_global_origin())
        except (TelemetryError, TimeoutError) as exc:
            raise LinkError(f"no GPS global origin: {exc!r}") from None
        return origin.latitude_deg, origin.longitude_deg, float(origin.altitude_m)

    async def start_offboard(self) -> None:
        """Switch to offboard (setpoints must already stream)."""
        try:
            await self.blocking(self.offboard.start())
        except (OffboardError, TimeoutError) as exc:
            raise LinkError(f"offboard refused: {exc!r}") from None

    async def hold(self) -> None:
        """Hold position (leaves offboard)."""
        await self._command("hold", retries=1)

    async def set_gimbal_pitch(self, pitch_deg: float) -> None:
        """Point the gimbal (after :meth:`prepare_camera`); nothing to do for a fixed camera."""
        cfg = self.config
        if self.fixed_camera:
            return
        if self.gimbal_id is None:
            raise RuntimeError("set_gimbal_pitch before prepare_camera")
        async with asyncio.timeout(cfg.command_timeout_s):
            await self.gimbal.set_angles(
                self.gimbal_id, 0.0, pitch_deg, 0.0, GimbalMode.YAW_FOLLOW, SendMode.ONCE
            )

    async def return_and_land(self) -> None:
        """Return to launch and wait until landed and disarmed."""
        await self._command("return_to_launch", retries=1)
        await self.wait_landed()

    async def wait_landed(self) -> None:
        """Wait until landed and disarmed (RTL or landing under way)."""
        await self.wait_until(
            lambda: not self.armed and self.landed == LandedState.ON_GROUND,
            self.config.land_timeout_s,
            "landed and disarmed",
        )
        log.info("landed and disarmed")

    async def make_safe(self, defer: bool = False) -> str:
        """Best effort from a ``finally``: hold, then return and land; returns what happened.
        ``defer``: the autopilot took over (:class:`AutopilotTookOver`); give its failsafe
        ``failsafe_grace_s`` to start a return or landing (PX4 holds a few seconds first) and
        leave that alone, and only if none starts bring the vehicle home as usual."""
        if self.action is None:
            return "not connected"
        if not self.armed and self.landed in (None, LandedState.ON_GROUND):
            return "on ground"
        try:
            self.fresh_pose()
        except LinkLost as exc:  # commands cannot arrive: the vehicle's own failsafe acts
            log.error("link lost (%s): the vehicle's failsafe holds, returns and lands", exc)
            return f"failsafe (link lost: {exc})"
        if defer:
            with contextlib.suppress(LinkError):
                await self.wait_until(
                    lambda: self.flight_mode in AUTOPILOT_RETURNS,
                    self.config.failsafe_grace_s,
                    "the autopilot's return or landing",
                )
        try:
            if self.flight_mode in AUTOPILOT_RETURNS:  # its own failsafe: let it finish
                await self.wait_landed()
                return f"landed by the autopilot ({self.flight_mode.name})"
            with contextlib.suppress(LinkError):
                await self._command("hold")
            await self.return_and_land()
            return "returned and landed"
        except LinkError as exc:
            log.error("could not bring the vehicle home: %s (its failsafe takes over)", exc)
            return f"failsafe ({exc})"

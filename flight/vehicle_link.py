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
from dataclasses import dataclass
from typing import Any, TypeVar

import pymap3d
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync, ActionError
from mavsdk.asyncio.plugins.gimbal import (
    ControlMode,
    GimbalAsync,
    GimbalError,
    GimbalMode,
    SendMode,
)
from mavsdk.asyncio.plugins.param import ParamAsync, ParamError
from mavsdk.asyncio.plugins.telemetry import LandedState, TelemetryAsync

from flight.geofence import Waypoint

log = logging.getLogger(__name__)
T = TypeVar("T")


LINK_LOSS_PARAM = "NAV_DLL_ACT"
"""PX4's action on losing the ground-station data link (0: none)."""
LINK_LOSS_RETURN = 2
"""``NAV_DLL_ACT`` value for Return mode."""


class LinkError(RuntimeError):
    """The vehicle could not be reached, is not healthy, or refused a command."""


class LinkLost(LinkError):  # noqa: N818 - what the mission experiences
    """No telemetry for longer than ``LinkConfig.link_timeout_s``."""


@dataclass(frozen=True)
class LinkConfig:
    """Timeouts and tolerances of the vehicle link (wall seconds, metres, degrees)."""

    connect_timeout_s: float = 10.0
    """To discover the autopilot on the connection."""
    health_timeout_s: float = 15.0
    """For global position, home and armable."""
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


class MountError(RuntimeError):
    """The camera cannot be pointed at the orbit's line of sight: refused before arming."""


@dataclass(frozen=True)
class MountConfig:
    """How the camera is pointed: by a gimbal the runner drives, or fixed to the airframe."""

    fixed_pitch_deg: float | None = None
    """A fixed camera's pitch in degrees, negative down (no gimbal, or one the runner may not
    drive); none: find the autopilot's gimbal manager, take control and drive it."""
    tolerance_deg: float = 5.0
    """How far a fixed camera's pitch may be from the orbit's line of sight (-elevation)."""

    def __post_init__(self) -> None:
        pitch = self.fixed_pitch_deg
        if pitch is not None and not (math.isfinite(pitch) and -90.0 <= pitch <= 90.0):
            raise ValueError(f"fixed_pitch_deg must be in [-90, 90], got {pitch}")
        if not (math.isfinite(self.tolerance_deg) and self.tolerance_deg >= 0.0):
            raise ValueError(f"tolerance_deg must be >= 0, got {self.tolerance_deg}")

    def check(self, line_of_sight_deg: float) -> None:
        """Refuse a fixed camera that would not look along the orbit's line of sight (the
        gimbal pitch the orbit wants; yaw alone cannot make up a difference in pitch)."""
        pitch = self.fixed_pitch_deg
        if pitch is not None and abs(pitch - line_of_sight_deg) > self.tolerance_deg:
            raise ValueError(
                f"fixed_pitch_deg {pitch:g}: the orbit looks at its subject {line_of_sight_deg:g}"
                f" deg from the horizon, and a camera fixed at {pitch:g} deg would miss it by"
                f" {abs(pitch - line_of_sight_deg):g} deg (at most {self.tolerance_deg:g});"
                f" fly the orbit at --elevation {-pitch:g}, or on a gimbal"
            )


@dataclass(frozen=True)
class Pose:
    """The latest telemetry."""

    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    rel_alt_m: float
    heading_deg: float
    received_at: float


def heading_error_deg(a: float, b: float) -> float:
    return abs((a - b + 180.0) % 360.0 - 180.0)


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
        self._gimbal_id: int | None = None
        self._fixed_camera = False
        self.pose: Pose | None = None
        self.armed = False
        self.landed: Any = None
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

    def fresh_pose(self) -> Pose:
        """The latest pose; raises :class:`LinkLost` if it is older than ``link_timeout_s``."""
        pose = self.pose
        age = math.inf if pose is None else time.monotonic() - pose.received_at
        if pose is None or age > self.config.link_timeout_s:
            raise LinkLost(f"no telemetry for {age:.1f} s (limit {self.config.link_timeout_s} s)")
        return pose

    async def _until(self, pred: Callable[[], bool], timeout: float, what: str) -> None:
        """Poll the cache until ``pred()``; :class:`LinkLost` or :class:`LinkError` on timeout."""
        try:
            async with asyncio.timeout(timeout):
                while True:
                    self.fresh_pose()
                    if pred():
                        return
                    await asyncio.sleep(0.02)
        except TimeoutError:
            raise LinkError(f"timed out after {timeout:g} s waiting for {what}") from None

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

    async def ensure_link_loss_return(self) -> str:
        """Before arming: make sure the autopilot comes home by itself if this runner dies or
        its link drops. PX4 ships with its data-link-loss failsafe off (``NAV_DLL_ACT`` 0, as in
        its SITL); the runner then sets it to Return (2) and says so. Another action the
        owner chose is left alone, and an autopilot without the parameter (the kinematic
        vehicle, whose failsafe is built in) keeps its own. Returns what applies."""
        try:
            action = await self._blocking(self.param.get_param_int(LINK_LOSS_PARAM))
        except (ParamError, TimeoutError) as exc:
            return f"the autopilot's own (no {LINK_LOSS_PARAM}: {exc})"
        if action != 0:
            return f"{LINK_LOSS_PARAM} {action}, as set on the autopilot"
        try:
            await self._blocking(self.param.set_param_int(LINK_LOSS_PARAM, LINK_LOSS_RETURN))
        except (ParamError, TimeoutError) as exc:
            log.warning("could not turn on the link-loss failsafe: %s", exc)
            return f"none: {LINK_LOSS_PARAM} 0 and not settable ({exc})"
        log.warning(
            "the autopilot's data-link-loss failsafe was off (%s 0): set to Return (%d), so "
            "that the vehicle comes home if the runner dies",
            LINK_LOSS_PARAM,
            LINK_LOSS_RETURN,
        )
        return f"Return ({LINK_LOSS_PARAM} set from 0 to {LINK_LOSS_RETURN} by the runner)"

    async def _blocking(self, call: Any) -> Any:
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
            await self._blocking(getattr(self.action, name)(*args))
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
        await self._until(lambda: self.armed, cfg.command_timeout_s, "armed")
        await self._command("takeoff")
        target = cfg.takeoff_altitude_m - 0.5
        await self._until(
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

        def arrived() -> bool:
            dist, dyaw = self.error_to(wp)
            return dist <= cfg.arrival_tolerance_m and dyaw <= cfg.heading_tolerance_deg

        await self._until(arrived, cfg.goto_timeout_s, f"arrival at view {wp.view}")
        return self.fresh_pose()

    async def prepare_camera(self, mount: MountConfig) -> str:
        """Before arming: decide how the camera will be pointed, and say how (for the summary
        and the recording). A fixed camera is pointed with yaw alone; otherwise the gimbal
        manager must announce itself within ``gimbal_probe_s`` and grant the runner control
        (MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE: PX4 denies angles from a sender without it).
        Raises :class:`MountError` when neither works."""
        cfg = self.config
        if mount.fixed_pitch_deg is not None:
            self._fixed_camera = True
            return f"fixed camera at {mount.fixed_pitch_deg:g} deg, pointed with yaw alone"
        try:
            found = await first(
                self.gimbal.subscribe_gimbal_list(),
                lambda g: len(g.gimbals) > 0,
                cfg.gimbal_probe_s,
            )
        except TimeoutError:
            raise MountError(
                f"no gimbal manager answered within {cfg.gimbal_probe_s:g} s: for a camera "
                "fixed to the airframe (or on a gimbal the runner may not drive) give "
                "--camera-pitch DEG"
            ) from None
        gimbal_id = found.gimbals[0].gimbal_id
        try:
            async with asyncio.timeout(cfg.command_timeout_s):
                await self.gimbal.take_control(gimbal_id, ControlMode.PRIMARY)
        except (TimeoutError, GimbalError) as exc:
            raise MountError(f"the gimbal manager did not give control: {exc!r}") from None
        self._gimbal_id = gimbal_id
        return f"gimbal {gimbal_id}, driven by the runner"

    async def set_gimbal_pitch(self, pitch_deg: float) -> None:
        """Point the gimbal (after :meth:`prepare_camera`); nothing to do for a fixed camera."""
        cfg = self.config
        if self._fixed_camera:
            return
        if self._gimbal_id is None:
            raise MountError("set_gimbal_pitch before prepare_camera")
        async with asyncio.timeout(cfg.command_timeout_s):
            await self.gimbal.set_angles(
                self._gimbal_id, 0.0, pitch_deg, 0.0, GimbalMode.YAW_FOLLOW, SendMode.ONCE
            )

    async def return_and_land(self) -> None:
        """Return to launch and wait until landed and disarmed."""
        cfg = self.config
        await self._command("return_to_launch", retries=1)
        await self._until(
            lambda: not self.armed and self.landed == LandedState.ON_GROUND,
            cfg.land_timeout_s,
            "landed and disarmed",
        )
        log.info("landed and disarmed")

    async def make_safe(self) -> str:
        """Best effort from a ``finally``: hold, then return and land; returns what happened."""
        if self.action is None:
            return "not connected"
        if not self.armed and self.landed in (None, LandedState.ON_GROUND):
            return "on ground"
        try:
            self.fresh_pose()
        except LinkLost as exc:  # commands cannot arrive: the vehicle's own failsafe acts
            log.error("link lost (%s): the vehicle's failsafe holds, returns and lands", exc)
            return f"failsafe (link lost: {exc})"
        try:
            with contextlib.suppress(LinkError):
                await self._command("hold")
            await self.return_and_land()
            return "returned and landed"
        except LinkError as exc:
            log.error("could not bring the vehicle home: %s (its failsafe takes over)", exc)
            return f"failsafe ({exc})"

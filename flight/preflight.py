"""Before arming: how the camera is pointed, and the autopilot's own safety nets turned on.

The runner checks the geofence and the camera's line of sight itself, and it brings the
vehicle home from a ``finally``; these make the autopilot able to do the same without it: the
fence uploaded to it, its data-link-loss failsafe set to Return. Each returns one line saying
what applies, for the summary and the recording.
"""

from __future__ import annotations

import asyncio
import logging
import math
from dataclasses import dataclass
from typing import NamedTuple

from mavsdk.asyncio.plugins.geofence import Circle, FenceType, GeofenceData, GeofenceError, Point
from mavsdk.asyncio.plugins.gimbal import ControlMode, GimbalError
from mavsdk.asyncio.plugins.param import ParamError

from flight.geofence import Geofence, GeoOrbit, check_geofence
from flight.vehicle_link import VehicleLink, first

log = logging.getLogger(__name__)

LINK_LOSS_PARAM = "NAV_DLL_ACT"
"""PX4's action on losing the ground-station data link (0: none)."""
LINK_LOSS_RETURN = 2
"""``NAV_DLL_ACT`` value for Return mode."""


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


async def ensure_link_loss_return(link: VehicleLink) -> str:
    """Before arming: make sure the autopilot comes home by itself if this runner dies or
    its link drops. PX4 ships with its data-link-loss failsafe off (``NAV_DLL_ACT`` 0, as in
    its SITL); the runner then sets it to Return (2) and says so. Another action the
    owner chose is left alone, and an autopilot without the parameter (the kinematic
    vehicle, whose failsafe is built in) keeps its own. Returns what applies."""
    try:
        action = await link.blocking(link.param.get_param_int(LINK_LOSS_PARAM))
    except (ParamError, TimeoutError) as exc:
        return f"the autopilot's own (no {LINK_LOSS_PARAM}: {exc})"
    if action != 0:
        return f"{LINK_LOSS_PARAM} {action}, as set on the autopilot"
    try:
        await link.blocking(link.param.set_param_int(LINK_LOSS_PARAM, LINK_LOSS_RETURN))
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


async def upload_geofence(link: VehicleLink, radius_m: float) -> str:
    """Before arming: give the autopilot the fence as well, an inclusion circle of
    ``radius_m`` around home, so that its own geofence failsafe acts should the runner's
    pre-flight check ever be wrong or its link die. Returns what happened (an autopilot
    that does not take fences keeps the runner's check alone)."""
    assert link.home is not None, "upload_geofence after wait_healthy"
    centre = Point(link.home[0], link.home[1])
    data = GeofenceData([], [Circle(centre, float(radius_m), FenceType.INCLUSION)])
    try:
        await link.blocking(link.geofence.upload_geofence(data))
    except (GeofenceError, TimeoutError) as exc:
        log.warning("the autopilot did not take the geofence: %r", exc)
        return f"not uploaded ({exc!r}): the pre-flight check alone"
    return f"inclusion circle of {radius_m:g} m around home, uploaded"


async def prepare_camera(link: VehicleLink, mount: MountConfig) -> str:
    """Before arming: decide how the camera will be pointed, and say how (for the summary
    and the recording). A fixed camera is pointed with yaw alone; otherwise the gimbal
    manager must announce itself within ``gimbal_probe_s`` and grant the runner control
    (MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE: PX4 denies angles from a sender without it).
    Raises :class:`MountError` when neither works."""
    cfg = link.config
    if mount.fixed_pitch_deg is not None:
        link.fixed_camera = True
        return f"fixed camera at {mount.fixed_pitch_deg:g} deg, pointed with yaw alone"
    try:
        found = await first(
            link.gimbal.subscribe_gimbal_list(),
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
            await link.gimbal.take_control(gimbal_id, ControlMode.PRIMARY)
    except (TimeoutError, GimbalError) as exc:
        raise MountError(f"the gimbal manager did not give control: {exc!r}") from None
    link.gimbal_id = gimbal_id
    return f"gimbal {gimbal_id}, driven by the runner"


class Prepared(NamedTuple):
    """What :func:`prepare` found and set, one line each (for the summary)."""

    camera_mount: str
    autopilot_fence: str
    link_loss_failsafe: str


async def prepare(
    link: VehicleLink,
    geo: GeoOrbit,
    home: tuple[float, float, float],
    fence: Geofence,
    mount: MountConfig,
) -> Prepared:
    """Everything before arming, in order: the orbit inside the fence (GeofenceError), the
    fence on the autopilot, the camera's pointing (MountError), the link-loss failsafe."""
    check_geofence(geo, home, fence)
    autopilot_fence = await upload_geofence(link, fence.max_radius_m)
    camera_mount = await prepare_camera(link, mount)
    log.info("camera: %s", camera_mount)
    return Prepared(camera_mount, autopilot_fence, await ensure_link_loss_return(link))

"""``curiosity sitl``: the simulated vehicle, camera, world and operator on loopback, standalone.

The world's ENU origin is the subject's ground position; the vehicle's home lies ``home_offset_m``
south of it on the same flat ground. What a runner needs to fly it is printed as one JSON line
on stdout (MAVLink URL, MJPEG URL, the orbit centre as lat, lon, alt AMSL, and the exploration
space directory when one was written); the service then runs until SIGINT or SIGTERM.

The orbit centre reported as ``subject`` is the scene's perturbed aim point (the centre the
exploration space's views circle), so views flown around it match the space used for AP.

With ``px4`` set, a real autopilot (PX4 SITL) replaces the kinematic vehicle: the camera renders
from the pose it reports (:mod:`sitl.px4_pose`), the world is placed ``home_offset_m`` north
of its home, and the runner is told to fly it on ``px4_api``.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import signal
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pymap3d

from orbit.geometry import OrbitConfig
from orbit.protocol import PASSWORD_ENV, SECRET_ENV, USER_ENV
from scenes.scene import on_orbit, render_space
from scenes.world import SceneConfig, generate_scene
from sitl.camera import NATIVE_SIZE, SimCamera, SimCameraConfig
from sitl.mavlink_vehicle import MavlinkVehicle
from sitl.operator import SimulatedOperator, SimulatedOperatorConfig
from sitl.px4_pose import AutopilotPoseSource
from sitl.vehicle import VehicleConfig

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SitlConfig:
    """One standalone simulation."""

    seed: int = 0
    """Scene seed (the same seed draws the same world as ``curiosity scene``)."""
    subject_lat: float = 37.4
    subject_lon: float = -122.0
    subject_alt_amsl: float = 10.0
    """Ground altitude at the subject (the ground is flat: home is at the same height)."""
    home_offset_m: float = 80.0
    """Distance of the vehicle's home south of the subject."""
    gcs_port: int | None = None
    """UDP port the ground station listens on (None: a free one)."""
    camera_port: int = 0
    """HTTP port of the MJPEG stream (0: a free one)."""
    camera_size: int = NATIVE_SIZE
    """Side of the camera's native frames (and of the exploration space written, in pixels
    of those frames); readers downsample to the trainee's view."""
    camera_fps: float = 10.0
    mqtt_host: str | None = None
    """Broker of the simulated operator; None runs no operator."""
    mqtt_port: int = 1883
    mission_id: str = "mission"
    operator_latency_s: float = 0.0
    operator_silent: bool = False
    """Connect the operator but never answer (refusal rate 1): for fault tests."""
    operator_hostile: tuple[str, ...] = ()
    """Malformed replies (sitl.operator.HOSTILE_VARIANTS) sent before each real one."""
    clock_rate: float = 1.0
    """Sim seconds per wall second."""
    gcs_timeout_s: float = 3.0
    """Wall seconds without a ground-station heartbeat before the failsafe."""
    space_out: Path | None = None
    """Write the scene's exploration space (orbit.coco format) here, for AP in the runner."""
    fixed_camera_pitch_deg: float | None = None
    """None: the camera is on a gimbal the vehicle manages; a number: no gimbal, the camera
    fixed at this pitch (negative is down)."""
    px4: str | None = None
    """pymavlink URL of a real autopilot's ground-station stream, which replaces the kinematic
    vehicle (PX4 SITL: ``udpin:0.0.0.0:14550``); None: the kinematic vehicle."""
    px4_api: str = "udpin://0.0.0.0:14540"
    """The MAVSDK URL a runner flies that autopilot on (reported as ``mavlink``)."""
    px4_timeout_s: float = 60.0
    """How long to wait for the autopilot's home position."""
    style: str = "flat"
    """How the world is photographed, as ``SceneConfig.style``. With "varied" the camera keeps
    the vehicle's pose and its own lens; the look brings textures, light, haze, blur, noise
    and JPEG (``scenes.scene.on_orbit``)."""
    texture_dir: str | None = None
    """With the varied or mixed style, photographs to cut textures from (SceneConfig's)."""
    props: tuple[int, int] = (0, 0)
    """Range of props (pybullet's textured models), as ``SceneConfig.props``."""

    def scene_config(self) -> SceneConfig:
        """The world's SceneConfig (ValueError, naming the field, if it refuses these)."""
        return SceneConfig(
            image_size=self.camera_size,
            style=self.style,
            texture_dir=self.texture_dir,
            props=self.props,
        )


def home_position(config: SitlConfig) -> tuple[float, float, float]:
    """Geodetic home: ``home_offset_m`` south of the subject, on the ground."""
    lat, lon, alt = pymap3d.enu2geodetic(
        0.0,
        -config.home_offset_m,
        0.0,
        config.subject_lat,
        config.subject_lon,
        config.subject_alt_amsl,
    )
    return float(lat), float(lon), float(alt)


class SitlService:
    """Starts the parts in :meth:`start`, stops them in :meth:`stop` (threads; the operator is
    an asyncio task run by :meth:`run`)."""

    def __init__(self, config: SitlConfig) -> None:
        self.config = config
        self.scene_config = config.scene_config()
        self.scene = on_orbit(generate_scene(self.scene_config, config.seed), OrbitConfig())
        self.vehicle: MavlinkVehicle | None = None
        self.autopilot: AutopilotPoseSource | None = None
        pose_source: Callable[[], Any]
        if config.px4 is None:
            self.subject = (config.subject_lat, config.subject_lon, config.subject_alt_amsl)
            self.home = home_position(config)
            self.vehicle_config = VehicleConfig(
                home_lat_deg=self.home[0],
                home_lon_deg=self.home[1],
                home_alt_amsl_m=self.home[2],
                clock_rate=config.clock_rate,
                gcs_timeout_s=config.gcs_timeout_s,
                fixed_camera_pitch_deg=config.fixed_camera_pitch_deg,
            )
            self.vehicle = MavlinkVehicle(self.vehicle_config, gcs_port=config.gcs_port)
            pose_source, self.mavlink_url = self.vehicle.pose, self.vehicle.connection_url
        else:
            self.autopilot = AutopilotPoseSource(config.px4, config.fixed_camera_pitch_deg)
            self.home = self.autopilot.start(config.px4_timeout_s)
            lat, lon, _ = pymap3d.enu2geodetic(0.0, config.home_offset_m, 0.0, *self.home)
            self.subject = (float(lat), float(lon), self.home[2])  # flat ground at home's height
            pose_source, self.mavlink_url = self.autopilot.pose, config.px4_api
        cam_cfg = SimCameraConfig(
            origin_lat=self.subject[0],
            origin_lon=self.subject[1],
            origin_alt_amsl=self.subject[2],
            size=config.camera_size,
            fps=config.camera_fps,
            port=config.camera_port,
        )
        self.camera = SimCamera(self.scene, cam_cfg, pose_source)

    def orbit_centre(self) -> tuple[float, float, float]:
        """Geodetic position of the scene's orbit centre (what the runner flies around)."""
        c = self.scene.centre
        lat, lon, alt = pymap3d.enu2geodetic(c[0], c[1], c[2], *self.subject)
        return float(lat), float(lon), float(alt)

    def write_space(self) -> Path | None:
        """Render the exploration space of this scene into ``space_out`` (if asked)."""
        if self.config.space_out is None:
            return None
        from orbit.coco import write_space

        space = render_space(self.scene_config, self.config.seed, self.scene)
        write_space(space, self.config.space_out)
        return self.config.space_out

    def start(self) -> dict[str, Any]:
        """Start vehicle and camera; returns the connection strings."""
        space = self.write_space()
        if self.vehicle is not None:
            self.vehicle.start()
        self.camera.start()
        info = {
            "mavlink": self.mavlink_url,
            "camera": self.camera.stream_url,
            "subject": list(self.orbit_centre()),
            "home": list(self.home),
            "space": None if space is None else str(space),
            "mission_id": self.config.mission_id,
            "clock_rate": 1.0 if self.config.px4 else self.config.clock_rate,
            "world": self.scene.metadata(),  # what the camera photographs: kinds, props, look
        }
        log.info("sitl seed %d running: %s", self.config.seed, info)
        return info

    def stop(self) -> None:
        self.camera.stop()
        if self.vehicle is not None:
            self.vehicle.stop()
        if self.autopilot is not None:
            self.autopilot.stop()

    async def run(self, stop: asyncio.Event) -> None:
        """Run the simulated operator (if a broker is given) until ``stop`` is set."""
        cfg = self.config
        if cfg.mqtt_host is None:
            await stop.wait()
            return
        op_cfg = SimulatedOperatorConfig(
            host=cfg.mqtt_host,
            port=cfg.mqtt_port,
            mission_id=cfg.mission_id,
            latency_s=cfg.operator_latency_s,
            refusal_rate=1.0 if cfg.operator_silent else 0.0,
            seed=cfg.seed,
            hostile=cfg.operator_hostile,
            secret=os.environ.get(SECRET_ENV),
            username=os.environ.get(USER_ENV),
            password=os.environ.get(PASSWORD_ENV),
        )
        async with SimulatedOperator(op_cfg, self.camera.truth):
            await stop.wait()


async def _serve(service: SitlService) -> None:
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    await service.run(stop)


def serve(config: SitlConfig) -> int:
    """Start everything, print the JSON line, run until a signal; the CLI's body."""
    service = SitlService(config)
    try:
        info = service.start()
        sys.stdout.write(json.dumps(info) + "\n")
        sys.stdout.flush()
        asyncio.run(_serve(service))
    finally:
        with contextlib.suppress(Exception):
            service.stop()
    log.info("sitl stopped")
    return 0

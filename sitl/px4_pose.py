"""The simulated camera's pose from a real autopilot: PX4 SITL (or any MAVLink autopilot) in
place of the project's kinematic vehicle.

A listener on the autopilot's ground-station stream (PX4 SITL sends it to 127.0.0.1:14550)
keeps the latest position (GLOBAL_POSITION_INT), heading (ATTITUDE's yaw), camera angles
(MOUNT_ORIENTATION, which PX4's gimbal module reports at 10 Hz) and home (HOME_POSITION).
It only listens: it sends nothing, so PX4 never counts it as a ground station whose loss
would trigger a failsafe. Without a gimbal on the autopilot, the camera is fixed at
``fixed_pitch_deg``.

The flight runner talks to the same autopilot on its own link (MAVSDK on the API port), so
the camera renders exactly what the vehicle's reported pose would see, and the simulated
operator answers from the truth of those frames.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass
from typing import Any

from pymavlink import mavutil

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class AutopilotPose:
    """What the camera needs (sitl.camera.VehiclePose), from the autopilot's telemetry."""

    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    yaw_deg: float
    """Compass heading of the nose, [0, 360)."""
    gimbal_pitch_deg: float
    """Camera pitch, negative is down."""
    gimbal_yaw_deg: float
    """Camera yaw relative to the nose, positive clockwise."""


class AutopilotPoseSource:
    """Reads ``url`` (a pymavlink URL such as ``udpin:0.0.0.0:14550``) in a daemon thread;
    :meth:`pose` is safe to call from the camera's render thread."""

    def __init__(self, url: str, fixed_pitch_deg: float | None = None) -> None:
        self.url = url
        self.home: tuple[float, float, float] | None = None
        """Geodetic home (lat, lon, alt AMSL) once the autopilot has reported it."""
        self._lock = threading.Lock()
        self._position: tuple[float, float, float] | None = None
        self._yaw_deg = 0.0
        self._mount = (fixed_pitch_deg or 0.0, 0.0)
        self._stop = threading.Event()
        self._conn: Any = mavutil.mavlink_connection(url, source_system=254)
        self._thread = threading.Thread(target=self._run, name="autopilot-pose", daemon=True)

    def start(self, timeout_s: float = 60.0) -> tuple[float, float, float]:
        """Start listening; returns home once it and a position are known (else TimeoutError)."""
        self._thread.start()
        deadline = time.monotonic() + timeout_s
        while (home := self.home) is None or self._position is None:
            if time.monotonic() > deadline:
                self.stop()
                raise TimeoutError(f"no home position from the autopilot on {self.url}")
            time.sleep(0.05)
        log.info("autopilot on %s: home %s", self.url, home)
        return home

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5.0)
        self._conn.close()

    def pose(self) -> AutopilotPose:
        with self._lock:
            if self._position is None:
                raise RuntimeError("no position from the autopilot yet")
            lat, lon, alt = self._position
            pitch, yaw = self._mount
            return AutopilotPose(lat, lon, alt, self._yaw_deg, pitch, yaw)

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self._conn.recv_match(blocking=True, timeout=0.2)
            except (OSError, ValueError) as exc:  # a malformed datagram costs one message
                log.debug("autopilot stream: %s", exc)
                continue
            if msg is not None:
                self._take(msg)

    def _take(self, msg: Any) -> None:
        kind = msg.get_type()
        with self._lock:
            if kind == "GLOBAL_POSITION_INT":
                self._position = (msg.lat / 1e7, msg.lon / 1e7, msg.alt / 1e3)
            elif kind == "ATTITUDE" and math.isfinite(msg.yaw):
                self._yaw_deg = math.degrees(msg.yaw) % 360.0
            elif kind == "MOUNT_ORIENTATION" and math.isfinite(msg.pitch):
                # MAVLink's pitch is positive up, the camera's negative down: the same sign.
                yaw = msg.yaw if math.isfinite(msg.yaw) else 0.0
                self._mount = (float(msg.pitch), float(yaw))
            elif kind == "HOME_POSITION":
                self.home = (msg.latitude / 1e7, msg.longitude / 1e7, msg.altitude / 1e3)


__all__ = ["AutopilotPose", "AutopilotPoseSource"]

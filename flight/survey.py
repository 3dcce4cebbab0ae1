"""The survey flight: fly the whole orbit once and record every view, for offline episodes.

The paper validated on real imagery by flying each scene's orbit once, recording the 30 views,
then replaying episodes offline from them (``curiosity evaluate --scenes``). This is the flight
side of that protocol, written like MAVSDK's mission examples: linear steps, each awaited with a
timeout, and a ``finally`` that brings the vehicle to a safe state whatever happened.

1. connect and wait for health (home known);
2. refuse an orbit outside the geofence, and a camera that streams nothing, before arming;
3. arm, take off, point the gimbal at -theta;
4. per view: fly to the orbit point (nose at the subject), set the gimbal, let the vehicle and
   gimbal settle, take the first frame received after that, and record where the vehicle was;
5. write the orbit as a scene directory (orbit.coco) of the camera's native frames, at its own
   resolution and aspect (the operator labels them, and the boxes are stored, in their pixels;
   readers that need the trainee's views make them with ``orbit.space.square_resized``), every
   view ``annotated: false``, so that nobody mistakes "not yet looked at" for "no subject"
   before the operator has answered;
6. return and land.

``DIR/survey.json`` is written on success and on failure (views flown, faults, the final
vehicle state). The simulator is reached only over MAVLink and HTTP: this module never imports
``sitl``.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from dataclasses import asdict
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from flight.camera import CameraSource, Frame, camera_source
from flight.configs import SurveyConfig
from flight.geofence import GeoOrbit, Waypoint, heading_error_deg
from flight.orbit_moves import Mover, orbit_moves
from flight.preflight import prepare
from flight.vehicle_link import AutopilotTookOver, Pose, VehicleLink
from orbit.coco import ANNOTATIONS, write_space
from orbit.durable import write_json_atomic
from orbit.space import ExplorationSpace

log = logging.getLogger(__name__)

SUMMARY = "survey.json"
PARTIAL = "partial"


class SurveyError(RuntimeError):
    """The survey cannot produce a usable recording (e.g. the camera changed resolution)."""


def _now_utc() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


class _Survey:
    """State of one survey; :meth:`run` flies it, :meth:`summary` is what survey.json holds."""

    def __init__(self, config: SurveyConfig) -> None:
        self.config = config
        self.geo = GeoOrbit(*config.subject, config.orbit)
        self.frames: list[Frame] = []
        self.views: list[dict[str, Any]] = []
        """Per view: frame id, measured pose and its errors (also the COCO image extras)."""
        self.faults: list[str] = []
        self.safe_state = "not flown"
        self.camera_mount: str | None = None  # how the camera is pointed, once known
        self.orbit_moves: str | None = None  # "arc" or "goto", once flying the orbit
        self.autopilot_fence: str | None = None  # the geofence's copy on the autopilot
        self.link_loss_failsafe: str | None = None  # what the autopilot does if we vanish
        self.final: dict[str, Any] | None = None
        self.home: tuple[float, float, float] | None = None
        self.started = _now_utc()

    def _measure(self, view: int, wp: Waypoint, pose: Pose, frame: Frame) -> dict[str, Any]:
        """Where the vehicle actually was when the frame came, in the subject's frame."""
        enu = self.geo.to_enu(pose.lat_deg, pose.lon_deg, pose.alt_amsl_m)
        azimuth = math.degrees(math.atan2(enu[1], enu[0])) % 360.0
        nominal = self.config.orbit.azimuth_deg(view)
        return {
            "view": view,
            "frame_id": frame.frame_id,
            "frame_timestamp": frame.timestamp,
            "measured_azimuth_deg": round(azimuth, 4),
            "azimuth_error_deg": round(heading_error_deg(azimuth, nominal), 4),
            "position_error_m": round(float(np.linalg.norm(enu - self.geo.enu(view))), 4),
            "heading_error_deg": round(heading_error_deg(pose.heading_deg, wp.yaw_deg), 4),
            "radius_m": round(math.hypot(enu[0], enu[1]), 4),
            "height_m": round(float(enu[2]), 4),
            "vehicle": {
                "lat_deg": pose.lat_deg,
                "lon_deg": pose.lon_deg,
                "alt_amsl_m": pose.alt_amsl_m,
                "heading_deg": pose.heading_deg,
            },
        }

    async def _capture(self, link: VehicleLink, mover: Mover, cam: CameraSource, view: int) -> None:
        """Fly to ``view`` and keep the first frame received after the vehicle settled there.

        Only a frame that arrived after the settle is taken: one already buffered may have been
        shot in transit (blurred, or from the previous view), which would poison every episode
        replayed from the recording."""
        cfg = self.config
        wp = self.geo.waypoint(view)
        await mover.stopped_at(view)
        await link.set_gimbal_pitch(cfg.orbit.gimbal_pitch_deg)
        await asyncio.sleep(cfg.settle_s)
        frame = await cam.frame(newer_than=time.time(), timeout=cfg.frame_timeout_s)
        pose = link.fresh_pose()
        if self.frames and frame.image.shape != self.frames[0].image.shape:
            raise SurveyError(
                f"camera {cfg.camera}: view {view} is {frame.image.shape[1]}x"
                f"{frame.image.shape[0]}, earlier views {self.frames[0].image.shape[1]}x"
                f"{self.frames[0].image.shape[0]}"
            )
        self.frames.append(frame)
        self.views.append(self._measure(view, wp, pose, frame))
        v = self.views[-1]
        log.info(
            "view %d: frame %d at azimuth %.2f deg (nominal %.1f), position error %.2f m",
            view,
            frame.frame_id,
            v["measured_azimuth_deg"],
            cfg.orbit.azimuth_deg(view),
            v["position_error_m"],
        )

    def metadata(self) -> dict[str, Any]:
        """The survey's facts, for the COCO ``info`` and survey.json."""
        cfg, errors = self.config, [v["position_error_m"] for v in self.views]
        return {
            "kind": "survey",
            "survey_id": cfg.survey_id,
            "subject": {
                "lat_deg": cfg.subject[0],
                "lon_deg": cfg.subject[1],
                "alt_amsl_m": cfg.subject[2],
            },
            "standoff_m": cfg.orbit.distance_m,
            "elevation_deg": cfg.orbit.elevation_deg,
            "orbit": asdict(cfg.orbit),
            "home": None if self.home is None else list(self.home),
            "connect": cfg.connect,
            "camera": cfg.camera,
            "settle_s": cfg.settle_s,
            "started_utc": self.started,
            "finished_utc": _now_utc(),
            "views": len(self.views),
            "max_position_error_m": max(errors) if errors else None,
            "max_azimuth_error_deg": max(
                (v["azimuth_error_deg"] for v in self.views), default=None
            ),
        }

    def write_scene(self) -> Path:
        """The orbit as a scene directory, every view waiting for the operator's answer."""
        n = len(self.frames)
        space = ExplorationSpace(
            views=np.stack([f.image for f in self.frames]),
            boxes=np.full((n, 4), np.nan),
            azimuths_deg=self.config.orbit.azimuths_deg()[:n],
            visible_fraction=np.full(n, np.nan),
            metadata=self.metadata(),
        )
        extras = [{k: v for k, v in view.items() if k != "view"} for view in self.views]
        path = write_space(space, self.config.out, annotated=False, extras=extras)
        log.info("survey of %d views written to %s", n, path)
        return path

    def write_partial(self) -> Path | None:
        """After a failure: the frames captured so far as PARTIAL/view_NN.png (not a scene:
        too few views), so that a flight cut short still leaves what it saw."""
        if not self.frames:
            return None
        partial = Path(self.config.out) / PARTIAL
        partial.mkdir(parents=True, exist_ok=True)
        for view, frame in zip(self.views, self.frames, strict=True):
            bgr = cv2.cvtColor(frame.image, cv2.COLOR_RGB2BGR)
            cv2.imwrite(str(partial / f"view_{view['view']:02d}.png"), bgr)
        log.warning("%d views captured before the failure kept in %s", len(self.frames), partial)
        return partial

    async def _fly(self, link: VehicleLink) -> None:
        cfg = self.config
        self.home = await link.wait_healthy()
        prepared = await prepare(link, self.geo, self.home, cfg.fence, cfg.mount)
        self.camera_mount, self.autopilot_fence, self.link_loss_failsafe = prepared
        async with camera_source(cfg.camera) as cam:
            first = await cam.frame(timeout=cfg.frame_timeout_s)  # pre-flight: it streams
            log.info("camera %s streams %dx%d", cfg.camera, *first.image.shape[1::-1])
            await link.arm_and_takeoff()
            await link.set_gimbal_pitch(cfg.orbit.gimbal_pitch_deg)
            await link.goto_and_wait(self.geo.waypoint(0))  # transit to the first view
            async with orbit_moves(link, self.geo, 0, cfg.link.arc) as mover:
                self.orbit_moves = mover.moves
                for view in range(cfg.orbit.n_views):
                    await self._capture(link, mover, cam, view)
        self.write_scene()
        self.safe_state = "survey complete"
        await link.return_and_land()
        self.safe_state = "returned and landed"

    async def run(self) -> None:
        link = VehicleLink(self.config.connect, self.config.link)
        try:  # not ``async with``: a failed connect must still release MAVSDK
            await link.connect()
            # A plain task, not a TaskGroup: the survey's own exceptions then reach the caller
            # unwrapped, and a dead telemetry stream still shows as LinkLost in every wait.
            watcher = asyncio.create_task(link.watch(), name="telemetry")
            took_over = False
            try:
                await self._fly(link)
            except AutopilotTookOver:
                took_over = True
                raise
            finally:
                if self.safe_state != "returned and landed":
                    self.safe_state = await asyncio.shield(link.make_safe(took_over))
                self.final = {"armed": link.armed, "landed": getattr(link.landed, "name", None)}
                watcher.cancel()
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await watcher
        finally:
            await link.close()

    def summary(self) -> dict[str, Any]:
        return {
            **self.metadata(),
            "out": str(self.config.out),
            "fence": asdict(self.config.fence),
            "per_view": self.views,
            "faults": self.faults,
            "safe_state": self.safe_state,
            "camera_mount": self.camera_mount,
            "orbit_moves": self.orbit_moves,
            "autopilot_fence": self.autopilot_fence,
            "link_loss_failsafe": self.link_loss_failsafe,
            "final": self.final,
        }


async def survey(config: SurveyConfig) -> dict[str, Any]:
    """Fly the orbit once and record it under ``config.out``; returns the summary.

    Raises what stopped it (flight.geofence.GeofenceError before arming, flight.vehicle_link
    LinkError, flight.camera.CameraTimeout, SurveyError) after the vehicle was made safe;
    ``out/survey.json`` says how far it got either way, and the frames of a survey cut short
    are kept in ``out/partial``.
    """
    out = Path(config.out)
    if (out / ANNOTATIONS).exists():
        raise FileExistsError(f"{out / ANNOTATIONS} exists: a survey is there already")
    out.mkdir(parents=True, exist_ok=True)
    state = _Survey(config)
    t0 = time.perf_counter()
    try:
        await state.run()
    except BaseException as exc:
        state.faults.append(f"{type(exc).__name__}: {exc}")
        if not (out / ANNOTATIONS).exists():
            state.write_partial()
        log.error("survey stopped: %s: %s (vehicle: %s)", type(exc).__name__, exc, state.safe_state)
        raise
    finally:
        summary = {**state.summary(), "wall_s": round(time.perf_counter() - t0, 3)}
        write_json_atomic(out / SUMMARY, summary, indent=1, default=str)
    return summary


__all__ = ["SUMMARY", "SurveyConfig", "SurveyError", "survey"]

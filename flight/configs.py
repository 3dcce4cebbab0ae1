"""What one flight is: :class:`MissionConfig` (``fly``) and :class:`SurveyConfig` (``survey``),
in a module of their own so that the commands generate their flags and ``--help`` from these
dataclasses without loading the runners, their camera, recording and trainee
(:mod:`flight.mission`, :mod:`flight.survey`)."""

from __future__ import annotations

import math
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from agent.idle import IdleConfig, LapGuard
from flight.geofence import Geofence
from flight.preflight import MountConfig
from flight.vehicle_link import LinkConfig
from orbit.geometry import OrbitConfig

if TYPE_CHECKING:
    from flight.operator import OperatorConfig


@dataclass(frozen=True)
class MissionConfig:
    """One flight."""

    connect: str
    """MAVSDK connection URL, e.g. ``udpin://127.0.0.1:14540``."""
    camera: str
    """Camera source: an ``http://`` MJPEG stream, an ``rtsp://`` URL, a video file or a USB
    index (see flight.camera.camera_source)."""
    subject: tuple[float, float, float]
    """Orbit centre: latitude, longitude (deg), altitude AMSL (m)."""
    out: Path
    """Directory for flight.rrd, annotations/ and summary.json."""
    orbit: OrbitConfig = field(default_factory=OrbitConfig)
    steps: int = 12
    """Agent steps T: one action (stay, ask, left, right) each."""
    policy: str = "agent"
    """Who chooses each action: agent, orbit, jumpN, random, histT or uncertainty."""
    checkpoint: str | None = None
    """The agent's checkpoint file; none means the shipped agent."""
    lap_moves: int = LapGuard.moves
    """The learned agent's lap guard, as ``LapGuard.moves``: before any box it asks once it
    has moved this many times in a row with nothing tracked (0: never). A default flight of 12
    steps is too short for it to fire."""
    lap_confidence: float = LapGuard.confidence
    """The learned agent's lap guard, as ``LapGuard.confidence``: after a box, it asks after
    an idle lap only where the detector's best confidence is below this (0: never)."""
    detector: str = "fast"
    """The onboard trainee: fast, naive or ssd300."""
    start_view: int = 0
    """Orbit view the mission starts at (views are 360/n_views degrees apart)."""
    operator: OperatorConfig | None = None
    """None: no operator; requests then count as unanswered."""
    eval_space: Path | None = None
    """An exploration space (orbit.coco) of this orbit: gives ground truth and AP to the log."""
    fence: Geofence = field(default_factory=Geofence)
    idle: IdleConfig | None = None
    """When the policy counts as idle (back-and-forth moves with nothing tracked), which ends
    the orbit early: the drone returns and lands instead of spending battery on moves that
    train nothing. None: ``IdleConfig()`` for the learned agent, whose end-of-episode pattern
    this is, and never for other policies (the random baseline goes back and forth by chance
    and asks again afterwards). ``IdleConfig(moves=0)`` flies every step."""
    link: LinkConfig = field(default_factory=LinkConfig)
    """Timeouts and arrival tolerances of the vehicle link."""
    mount: MountConfig = field(default_factory=MountConfig)
    """How the camera is pointed: a gimbal found and driven, or a fixed camera."""
    frame_timeout_s: float = 5.0
    """Seconds the camera may stall (no new frame) before the orbit ends: the grace period."""
    resume: bool = False
    """Continue the interrupted flight whose progress is in ``out`` (flight.resume)."""
    mission_id: str = field(default_factory=lambda: uuid.uuid4().hex[:12])

    def __post_init__(self) -> None:
        if self.steps < 1:
            raise ValueError(f"steps must be >= 1, got {self.steps}")
        if not (math.isfinite(self.frame_timeout_s) and self.frame_timeout_s > 0):
            raise ValueError(f"frame_timeout_s must be > 0, got {self.frame_timeout_s}")
        self.mount.check(self.orbit.gimbal_pitch_deg)
        self.lap_guard()  # ValueError naming lap_moves or lap_confidence

    def lap_guard(self) -> LapGuard:
        """The learned agent's lap guard."""
        return LapGuard(moves=self.lap_moves, confidence=self.lap_confidence)


@dataclass(frozen=True)
class SurveyConfig:
    """One survey flight."""

    connect: str
    """MAVSDK connection URL of the vehicle, e.g. ``udpin://0.0.0.0:14540``."""
    camera: str
    """Camera source: an ``http://`` MJPEG stream, else anything ``cv2.VideoCapture`` opens
    (``rtsp://`` URL, video file, or a USB index given as digits)."""
    subject: tuple[float, float, float]
    """Orbit centre: latitude, longitude (deg), altitude AMSL (m)."""
    out: Path
    """Scene directory to create: annotations.json, images/, survey.json. Must not hold a
    survey already (its operator answers would be lost)."""
    orbit: OrbitConfig = field(default_factory=OrbitConfig)
    """Views, elevation theta and standoff d (defaults: the paper's 30 views, 30 deg, 60 m)."""
    fence: Geofence = field(default_factory=Geofence)
    """Every orbit point must lie inside it, checked against home before arming."""
    link: LinkConfig = field(default_factory=LinkConfig)
    """Timeouts and arrival tolerances of the vehicle link."""
    mount: MountConfig = field(default_factory=MountConfig)
    """How the camera is pointed: a gimbal found and driven, or a fixed camera."""
    settle_s: float = 1.0
    """Wall seconds to wait after arrival and the gimbal command before taking the frame, so
    that the vehicle has stopped swaying and the gimbal reached its pitch (no motion blur)."""
    frame_timeout_s: float = 5.0
    """Wall seconds to wait for a frame newer than the settle; also the pre-flight check."""
    survey_id: str = field(default_factory=lambda: uuid.uuid4().hex[:12])
    """Names this recording in its metadata (a scene may be surveyed more than once)."""

    def __post_init__(self) -> None:
        if not self.settle_s >= 0.0:
            raise ValueError(f"settle_s must be >= 0, got {self.settle_s}")
        if not (math.isfinite(self.frame_timeout_s) and self.frame_timeout_s > 0.0):
            raise ValueError(f"frame_timeout_s must be > 0, got {self.frame_timeout_s}")
        self.mount.check(self.orbit.gimbal_pitch_deg)

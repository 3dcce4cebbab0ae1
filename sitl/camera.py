"""The simulated vehicle's camera: renders the world from the vehicle's pose and serves MJPEG
over HTTP, as a real drone's video link would (the flight side reads it like a real camera).

Each frame carries an increasing ``X-Frame-Id``, so the simulated operator can look up the true
subject box of exactly the frame the flight runner asked about (:meth:`SimCamera.truth`). The
world's ENU origin is the subject's geodetic position; poses arrive geodetic, as MAVLink gives
them, and are converted with pymap3d. The camera looks along compass heading
``yaw_deg + gimbal_yaw_deg`` at elevation ``gimbal_pitch_deg``, with no roll.
"""

from __future__ import annotations

import http.server
import logging
import math
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import pymap3d

from orbit.geometry import OrbitConfig
from orbit.jpeg import encode_jpeg
from scenes.render import Renderer, shoot, subject_box
from scenes.world import Scene, SceneConfig

log = logging.getLogger(__name__)

_SCENE_DEFAULTS = SceneConfig()
_MAX_PITCH_DEG = 89.9
"""Renderer.render uses a fixed world-up vector, which is the no-roll camera up for any pitch
short of straight down; clamping keeps the view matrix defined at the nadir."""
BOUNDARY = "curiosityframe"
NATIVE_SIZE = 256
"""Default frame side: larger than the trainee's 128 px, as a real camera's frame is, so the
flight's native-frame path (label the frame, train on its view) is the one every SITL flight
takes. Rendering and encoding one frame takes about 9 ms at 128 px, 32 ms at 256, 48 ms at 320
and 122 ms at 512 (one core, seed 1): 512 cannot keep the 10 fps stream, and 256 leaves two
thirds of a core to the runner and the trainee on a small laptop and downsamples exactly 2:1."""


class VehiclePose(Protocol):
    """What the camera needs from the vehicle (``sitl.vehicle`` or any stand-in).

    ``yaw_deg`` is the nose's compass heading (0 north, 90 east), ``gimbal_pitch_deg`` negative
    down, ``gimbal_yaw_deg`` relative to the nose, clockwise. The position may also be spelled
    ``lat_deg``, ``lon_deg``, ``alt_amsl_m`` (sitl.vehicle.VehiclePose's names).
    """

    @property
    def lat(self) -> float: ...
    @property
    def lon(self) -> float: ...
    @property
    def alt_amsl(self) -> float: ...
    @property
    def yaw_deg(self) -> float: ...
    @property
    def gimbal_pitch_deg(self) -> float: ...
    @property
    def gimbal_yaw_deg(self) -> float: ...


def _geodetic(pose: object) -> tuple[float, float, float]:
    """(lat, lon, alt AMSL) under either spelling of the attribute names."""
    names = (("lat", "lat_deg"), ("lon", "lon_deg"), ("alt_amsl", "alt_amsl_m"))
    lat, lon, alt = (
        float(getattr(pose, a) if hasattr(pose, a) else getattr(pose, b)) for a, b in names
    )
    return lat, lon, alt


@dataclass(frozen=True)
class SimCameraConfig:
    """Where the world sits on the Earth and how the camera renders and serves it."""

    origin_lat: float
    """Geodetic latitude of the subject (the ENU origin), degrees."""
    origin_lon: float
    origin_alt_amsl: float
    """Altitude AMSL of the ground at the subject, metres."""
    size: int = NATIVE_SIZE
    """Square image side in pixels: the camera's native frame, which the operator labels and
    truth boxes are in; the flight side downsamples it to the trainee's 128 px view."""
    fov_deg: float = OrbitConfig().fov_deg
    fps: float = 10.0
    """Background render rate; the stream carries each rendered frame once."""
    jpeg_quality: int = 90
    host: str = "127.0.0.1"
    port: int = 0
    """0 picks a free port (tests run in parallel)."""
    truth_capacity: int = 512
    """Frames whose ground truth is kept: enough for an operator's answer to arrive late."""
    hidden_threshold: float = _SCENE_DEFAULTS.hidden_threshold
    """Visible fraction below which a frame has no true box, as in ``scenes.scene``."""
    min_box_px: float = _SCENE_DEFAULTS.min_box_px

    def __post_init__(self) -> None:
        if not 16 <= self.size <= 2048:
            raise ValueError(f"size must be in [16, 2048], got {self.size}")
        if not 0.0 < self.fps <= 60.0:
            raise ValueError(f"fps must be in (0, 60], got {self.fps}")
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be in [1, 100], got {self.jpeg_quality}")
        if self.truth_capacity < 1:
            raise ValueError(f"truth_capacity must be >= 1, got {self.truth_capacity}")


@dataclass(frozen=True)
class FrameTruth:
    """What the simulator knows about one frame; ``box`` is what an operator would draw."""

    frame_id: int
    timestamp: float
    box: tuple[float, float, float, float] | None
    """Subject box x0 y0 x1 y1 in pixels, None when hidden (below the thresholds) or unseen."""
    visible_fraction: float
    raw_box: tuple[float, float, float, float] | None
    """Box of the subject's visible pixels whatever the thresholds say (None if no pixel)."""
    eye_enu: tuple[float, float, float]


@dataclass(frozen=True)
class SimFrame:
    """One rendered frame: the pixels, their JPEG and the truth."""

    frame_id: int
    timestamp: float
    image: np.ndarray = field(repr=False)
    """(size, size, 3) uint8 RGB."""
    jpeg: bytes = field(repr=False)
    truth: FrameTruth


def view_direction(heading_deg: float, pitch_deg: float) -> np.ndarray:
    """Unit ENU vector of a camera at compass ``heading_deg`` and elevation ``pitch_deg``."""
    h, p = math.radians(heading_deg), math.radians(pitch_deg)
    return np.array([math.sin(h) * math.cos(p), math.cos(h) * math.cos(p), math.sin(p)])


def camera_up(heading_deg: float, pitch_deg: float) -> np.ndarray:
    """The no-roll up vector of that camera (what Renderer.render's world-up implies)."""
    h, p = math.radians(heading_deg), math.radians(pitch_deg)
    return np.array([-math.sin(h) * math.sin(p), -math.cos(h) * math.sin(p), math.cos(p)])


def pose_to_view(
    pose: VehiclePose, config: SimCameraConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Eye (ENU m), view direction and up vector of the camera on ``pose``."""
    origin = (config.origin_lat, config.origin_lon, config.origin_alt_amsl)
    east, north, up = pymap3d.geodetic2enu(*_geodetic(pose), *origin)
    eye = np.array([east, north, up], dtype=np.float64)
    heading = pose.yaw_deg + pose.gimbal_yaw_deg
    pitch = max(-_MAX_PITCH_DEG, min(_MAX_PITCH_DEG, pose.gimbal_pitch_deg))
    return eye, view_direction(heading, pitch), camera_up(heading, pitch)


def _box(row: np.ndarray) -> tuple[float, float, float, float] | None:
    x0, y0, x1, y1 = (float(v) for v in row)
    return None if math.isnan(x0) else (x0, y0, x1, y1)


class SimCamera:
    """Renders ``scene`` from ``pose_source()`` at ``config.fps`` and serves it over HTTP.

    Rendering happens in one background thread (pybullet clients are not safe to share); the
    HTTP server runs in its own threads and only ever sends already-encoded JPEGs.
    """

    def __init__(
        self, scene: Scene, config: SimCameraConfig, pose_source: Callable[[], VehiclePose]
    ) -> None:
        self.scene = scene
        self.config = config
        self._pose_source = pose_source
        self._full, self._alone = Renderer(), Renderer()
        self._full.load(scene)
        self._alone.load(scene, subject_only=True)
        self._render_lock = threading.Lock()
        self._cond = threading.Condition()
        self._latest: SimFrame | None = None
        self._next_id = 1
        self._truths: OrderedDict[int, FrameTruth] = OrderedDict()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._server: http.server.ThreadingHTTPServer | None = None
        self._server_thread: threading.Thread | None = None

    def render_once(self) -> SimFrame:
        """Render, encode and publish one frame from the current pose; returns it."""
        with self._render_lock:  # one frame at a time: ids, timestamps and "latest" stay in order
            return self._render()

    def _render(self) -> SimFrame:
        timestamp = time.time()
        eye, direction, _ = pose_to_view(self._pose_source(), self.config)
        target, fov, size = eye + 100.0 * direction, self.config.fov_deg, self.config.size
        image, boxes, fraction = shoot(
            self._full,
            self._alone,
            eye,
            target,
            fov,
            size,
            len(self.scene.objects),
            frame=self._next_id,  # a varied look's sensor noise differs frame to frame
        )
        raw = _box(boxes[0])
        box = subject_box(boxes, fraction, self.config.hidden_threshold, self.config.min_box_px)
        shown = None if box is None else _box(box)
        jpeg = encode_jpeg(image, self.config.jpeg_quality)
        with self._cond:
            fid, self._next_id = self._next_id, self._next_id + 1
            eye_t = (float(eye[0]), float(eye[1]), float(eye[2]))
            truth = FrameTruth(fid, timestamp, shown, fraction, raw, eye_t)
            self._truths[fid] = truth
            while len(self._truths) > self.config.truth_capacity:
                self._truths.popitem(last=False)
            self._latest = SimFrame(fid, timestamp, image, jpeg, truth)
            self._cond.notify_all()
            return self._latest

    def _render_loop(self) -> None:
        period = 1.0 / self.config.fps
        next_t, failures = time.monotonic(), 0
        while not self._stop.is_set():
            try:
                self.render_once()
            except Exception:  # a bad pose must not kill the video link; log (sparsely), go on
                failures += 1
                if failures in (1, 10) or failures % 100 == 0:
                    log.exception("sim camera: render failed (%d times)", failures)
            next_t += period
            delay = next_t - time.monotonic()
            if delay < 0:  # fell behind (busy CPU): drop the backlog rather than burst
                next_t = time.monotonic()
                delay = 0.0
            self._stop.wait(delay)

    def truth(self, frame_id: int) -> tuple[float, float, float, float] | None:
        """True subject box of frame ``frame_id``; None if hidden or the frame is unknown/old."""
        info = self.frame_truth(frame_id)
        return None if info is None else info.box

    def frame_truth(self, frame_id: int) -> FrameTruth | None:
        """Everything known about ``frame_id``, or None if never rendered or already evicted."""
        with self._cond:
            return self._truths.get(frame_id)

    @property
    def latest(self) -> SimFrame | None:
        with self._cond:
            return self._latest

    def wait_frame(self, after_id: int, timeout: float) -> SimFrame | None:
        """The latest frame once its id exceeds ``after_id``, or None after ``timeout`` s."""

        def fresh() -> bool:
            return self._latest is not None and self._latest.frame_id > after_id

        with self._cond:
            self._cond.wait_for(lambda: fresh() or self._stop.is_set(), timeout)
            return self._latest if fresh() else None

    @property
    def port(self) -> int:
        if self._server is None:
            raise RuntimeError("SimCamera not started")
        return int(self._server.server_address[1])

    @property
    def url(self) -> str:
        """Base URL, e.g. ``http://127.0.0.1:PORT``."""
        return f"http://{self.config.host}:{self.port}"

    @property
    def stream_url(self) -> str:
        return f"{self.url}/stream.mjpg"

    def start(self, *, render: bool = True) -> SimCamera:
        """Start the HTTP server and (unless ``render`` is False) the render thread."""
        if self._server is not None:
            return self
        self._stop.clear()
        self._server = http.server.ThreadingHTTPServer(
            (self.config.host, self.config.port), _handler_for(self)
        )
        self._server.daemon_threads = True
        self._server_thread = _spawn(self._server.serve_forever, "sim-camera-http")
        if render:
            self._thread = _spawn(self._render_loop, "sim-camera-render")
        log.info(
            "sim camera: %s, %.1f fps, %d px", self.stream_url, self.config.fps, self.config.size
        )
        return self

    def stop(self) -> None:
        """Stop rendering and serving; open streams end."""
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
            self._server = None
        for thread in (self._thread, self._server_thread):
            if thread is not None:
                thread.join(timeout=5.0)
        self._thread = self._server_thread = None

    def close(self) -> None:
        """Stop and release the renderers."""
        self.stop()
        with self._render_lock:
            self._full.close()
            self._alone.close()

    def __enter__(self) -> SimCamera:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()


def _spawn(target: Callable[[], None], name: str) -> threading.Thread:
    thread = threading.Thread(target=target, name=name, daemon=True)
    thread.start()
    return thread


def _part_headers(frame: SimFrame) -> list[tuple[str, str]]:
    return [
        ("Content-Type", "image/jpeg"),
        ("Content-Length", str(len(frame.jpeg))),
        ("X-Frame-Id", str(frame.frame_id)),
        ("X-Timestamp", f"{frame.timestamp:.6f}"),
    ]


def _handler_for(camera: SimCamera) -> type[http.server.BaseHTTPRequestHandler]:
    """A request handler class bound to ``camera`` (http.server wants a class)."""

    class Handler(http.server.BaseHTTPRequestHandler):
        server_version = "CuriositySimCamera/1"

        def log_message(self, format: str, *args: object) -> None:
            log.debug("sim camera http: " + format, *args)

        def do_GET(self) -> None:
            path = self.path.split("?", 1)[0]
            try:
                if path == "/stream.mjpg":
                    self._stream()
                elif path == "/frame.jpg":
                    self._single()
                else:
                    self.send_error(404, "try /stream.mjpg or /frame.jpg")
            except (BrokenPipeError, ConnectionResetError):
                log.debug("sim camera: client %s went away", self.client_address)

        def _single(self) -> None:
            frame = camera.wait_frame(0, timeout=2.0)
            if frame is None:
                self.send_error(503, "no frame rendered yet")
                return
            self.send_response(200)
            for name, value in _part_headers(frame):
                self.send_header(name, value)
            self.send_header("Cache-Control", "no-cache")
            self.end_headers()
            self.wfile.write(frame.jpeg)

        def _stream(self) -> None:
            self.send_response(200)
            self.send_header("Content-Type", f"multipart/x-mixed-replace; boundary={BOUNDARY}")
            self.send_header("Cache-Control", "no-cache")
            self.end_headers()
            last = 0
            while not camera.stopping:
                frame = camera.wait_frame(last, timeout=0.5)
                if frame is None:
                    continue
                last = frame.frame_id
                head = "".join(f"{k}: {v}\r\n" for k, v in _part_headers(frame))
                self.wfile.write(f"--{BOUNDARY}\r\n{head}\r\n".encode("ascii"))
                self.wfile.write(frame.jpeg)
                self.wfile.write(b"\r\n")
                self.wfile.flush()

    return Handler

"""The SITL camera served over HTTP and read by the flight side's camera clients.

One module-scoped SimCamera renders a jitter-free scene; the flight side reads it with
MjpegCamera exactly as it would a real camera. Every await is bounded by a timeout.
"""

from __future__ import annotations

import asyncio
import subprocess
import sys
import time
import urllib.request
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pymap3d
import pytest

from flight.broker import free_port
from flight.camera import CameraTimeout, Frame, MjpegCamera, OpenCVCamera
from scenes.scene import RenderedOrbit, on_orbit, render_space
from scenes.world import SceneConfig, generate_scene
from sitl.camera import SimCamera, SimCameraConfig, camera_up, pose_to_view, view_direction
from tests.support.aio import run
from tests.support.data import solid_jpeg
from tests.support.rendering import Rendered

ORIGIN = (47.3977, 8.5456, 488.0)  # subject's lat, lon, ground altitude AMSL
SCENE_CONFIG = SceneConfig(centre_jitter_m=0.0, n_obs=(6, 6))
SEED = 5


@dataclass
class Pose:
    """A stand-in vehicle pose, spelled the way sitl.vehicle.VehiclePose spells it."""

    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    yaw_deg: float
    gimbal_pitch_deg: float = -30.0
    gimbal_yaw_deg: float = 0.0


def orbit_pose(view: int, centre: tuple[float, float, float]) -> Pose:
    orbit = SCENE_CONFIG.orbit
    east, north, up = orbit.camera_position(view, np.asarray(centre))
    lat, lon, alt = pymap3d.enu2geodetic(east, north, up, *ORIGIN)
    return Pose(
        float(lat), float(lon), float(alt), orbit.yaw_to_centre_deg(view), orbit.gimbal_pitch_deg
    )


@pytest.fixture(scope="module")
def orbit(rendered: Rendered) -> RenderedOrbit:
    return rendered.orbit(SCENE_CONFIG, SEED)


@pytest.fixture(scope="module")
def sim(orbit: RenderedOrbit) -> Iterator[tuple[SimCamera, dict[str, Pose]]]:
    holder = {"pose": orbit_pose(0, orbit.scene.centre)}
    config = SimCameraConfig(*ORIGIN, size=SCENE_CONFIG.image_size, fps=20.0, port=0)
    camera = SimCamera(orbit.scene, config, lambda: holder["pose"]).start()
    yield camera, holder
    camera.close()


def test_view_vectors() -> None:
    assert view_direction(90.0, 0.0) == pytest.approx([1.0, 0.0, 0.0], abs=1e-12)  # east
    d, u = view_direction(200.0, -30.0), camera_up(200.0, -30.0)
    assert float(d @ u) == pytest.approx(0.0, abs=1e-12) and u[2] > 0
    eye, d, _ = pose_to_view(orbit_pose(0, (0, 0, 0)), SimCameraConfig(*ORIGIN))
    assert eye == pytest.approx(SCENE_CONFIG.orbit.camera_position(0), abs=1e-3)
    assert d == pytest.approx(-eye / np.linalg.norm(eye), abs=1e-6)


def test_matches_the_scene_render_of_each_view(sim: tuple, orbit: RenderedOrbit) -> None:
    camera, holder = sim
    size = SCENE_CONFIG.image_size
    for view in (0, 8, 19):
        holder["pose"] = orbit_pose(view, orbit.scene.centre)
        frame = camera.render_once()
        diff = np.abs(frame.image.astype(int) - orbit.space.views[view].astype(int))
        assert diff.mean() < 1.0, view  # the same geometry: the same picture
        expected = orbit.space.boxes[view]
        if np.isnan(expected[0]):
            assert camera.truth(frame.frame_id) is None
            continue
        assert camera.truth(frame.frame_id) == pytest.approx(tuple(expected), abs=1.0)
        x0, y0, x1, y1 = expected
        assert abs((x0 + x1) / 2 - size / 2) < 0.15 * size  # aimed at it: near the centre
        assert abs((y0 + y1) / 2 - size / 2) < 0.15 * size


def test_stream_frames_fresh_and_truth(sim: tuple, orbit: RenderedOrbit) -> None:
    camera, holder = sim
    holder["pose"] = orbit_pose(3, orbit.scene.centre)

    async def body() -> list[Frame]:
        async with MjpegCamera(camera.stream_url) as client:
            frames = [await client.frame(timeout=3.0)]
            for _ in range(4):
                frames.append(await client.frame(newer_than=frames[-1].received_at, timeout=2.0))
            asked = time.time()
            fresh = await client.frame(newer_than=asked, timeout=2.0)
            assert fresh.received_at > asked
            return [*frames, fresh]

    frames = run(body())
    ids = [f.frame_id for f in frames]
    assert ids == sorted(set(ids))  # strictly increasing
    last = frames[-1]
    assert last.image.shape == (128, 128, 3) and last.jpeg is not None
    assert last.timestamp <= last.received_at
    assert np.abs(last.image.astype(int) - orbit.space.views[3].astype(int)).mean() < 4.0  # JPEG
    truth = camera.truth(last.frame_id)
    assert truth == pytest.approx(tuple(orbit.space.boxes[3]), abs=1.0)
    assert camera.truth(10**9) is None


def test_a_varied_world_is_seen_on_the_flown_orbit_with_fresh_sensor_noise() -> None:
    """``curiosity sitl --style varied``: the look's textures and sensor, the vehicle's own
    pose and lens. The space the simulator writes for AP (on_orbit) must box the subject where
    the live camera sees it, though the look drew another elevation, standoff and lens."""
    config = SceneConfig(centre_jitter_m=0.0, n_obs=(6, 6), style="varied", props=(2, 2))
    drawn = generate_scene(config, SEED)
    assert drawn.look is not None and abs(drawn.look.elevation_deg - 30.0) > 1.0
    scene = on_orbit(drawn, config.orbit)
    space = render_space(config, SEED, scene)
    assert space.metadata["orbit"]["elevation_deg"] == config.orbit.elevation_deg
    holder = {"pose": orbit_pose(4, scene.centre)}
    camera = SimCamera(scene, SimCameraConfig(*ORIGIN, size=128), lambda: holder["pose"])
    try:
        first, second = camera.render_once(), camera.render_once()
        assert camera.truth(first.frame_id) == pytest.approx(tuple(space.boxes[4]), abs=1.0)
        # The same pose, the next frame: the noise is drawn again (a still picture is not).
        assert scene.look.noise == 0 or not np.array_equal(first.image, second.image)
        assert np.abs(first.image.astype(int) - space.views[4].astype(int)).mean() < 10.0
    finally:
        camera.close()


def test_sitl_refuses_a_bad_world_in_one_line(tmp_path: Path) -> None:
    run = subprocess.run(
        [sys.executable, "-m", "curiosity_cli", "sitl", "--texture-dir", str(tmp_path)],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert run.returncode == 2 and "texture_dir" in run.stderr
    assert "Traceback" not in run.stderr


def test_frame_jpg_endpoint(sim: tuple) -> None:
    camera, _ = sim
    with urllib.request.urlopen(f"{camera.url}/frame.jpg", timeout=5) as reply:
        headers, body = reply.headers, reply.read()
    assert headers["Content-Type"] == "image/jpeg"
    assert int(headers["Content-Length"]) == len(body) and int(headers["X-Frame-Id"]) >= 1
    assert float(headers["X-Timestamp"]) <= time.time()
    assert cv2.imdecode(np.frombuffer(body, np.uint8), cv2.IMREAD_COLOR).shape == (128, 128, 3)


def test_timeout_raises_camera_timeout() -> None:
    async def body() -> None:
        url = f"http://127.0.0.1:{free_port()}/stream.mjpg"  # nothing listens there
        async with MjpegCamera(url, reconnect_delay=0.05) as client:
            with pytest.raises(CameraTimeout, match="no frame"):
                await client.frame(timeout=0.3)

    run(body())


def test_malformed_parts_are_skipped_and_stream_reconnects() -> None:
    good = solid_jpeg(200, 16, 24)
    part = b"--bnd\r\nContent-Type: image/jpeg\r\n"
    first = [
        b"HTTP/1.0 200 OK\r\nContent-Type: multipart/x-mixed-replace; boundary=--bnd\r\n\r\n",
        b"preamble junk\r\n",
        part + b"no colon in this header\r\n\r\n" + good + b"\r\n",
        part + b"Content-Length: 9\r\nX-Frame-Id: 5\r\n\r\nnot jpeg!\r\n",
        part + b"X-Frame-Id: 6\r\n\r\n" + good + b"\r\n",  # no length: runs to the delimiter
        part + b"Content-Length: %d\r\nX-Frame-Id: x7\r\n\r\n" % len(good) + good + b"\r\n",
        part + b"Content-Length: %d\r\nX-Frame-Id: 8\r\nX-Timestamp: 12.5\r\n\r\n" % len(good),
        good + b"\r\n",
    ]
    second = [first[0], part + b"Content-Length: %d\r\nX-Frame-Id: 1\r\n\r\n" % len(good) + good]
    sessions = iter([first, second])

    async def serve(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            await reader.readuntil(b"\r\n\r\n")
            for chunk in next(sessions, []):
                writer.write(chunk)
                await writer.drain()
            await asyncio.sleep(0.3)  # let the client read it all before the connection drops
        finally:
            writer.close()

    async def body() -> None:
        server = await asyncio.start_server(serve, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        async with server, MjpegCamera(f"http://127.0.0.1:{port}/", reconnect_delay=0.05) as c:
            deadline = time.monotonic() + 5.0
            while (c.latest is None or c.latest.frame_id != 8) and time.monotonic() < deadline:
                await c.frame(newer_than=c.latest.received_at if c.latest else 0.0, timeout=5.0)
            assert c.latest is not None and c.latest.frame_id == 8
            assert c.latest.timestamp == 12.5
            assert c.latest.image.shape == (16, 24, 3)
            assert c.frames_skipped == 2  # the bad header and the non-JPEG body
            assert c.frames_received == 3  # ids 6, a local id (bad "x7"), 8
            after_first = c.latest.received_at
            reconnected = await c.frame(newer_than=after_first, timeout=5.0)
            assert reconnected.frame_id == 1 and c.connections == 2

    run(body())


def test_opencv_camera_reads_a_video_file(tmp_path: Path) -> None:
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (32, 24))
    assert writer.isOpened()
    for _ in range(5):
        frame = np.zeros((24, 32, 3), np.uint8)
        frame[:, :, 2] = 255  # red in OpenCV's BGR
        writer.write(frame)
    writer.release()

    async def body() -> list[Frame]:
        async with OpenCVCamera(str(path), fps=100.0) as camera:
            frames = [await camera.frame(timeout=5.0)]
            for _ in range(7):  # more than the file holds: it loops
                frames.append(await camera.frame(newer_than=frames[-1].received_at, timeout=3.0))
            return frames

    frames = run(body())
    ids = [f.frame_id for f in frames]
    assert ids == sorted(set(ids))
    image = frames[-1].image
    assert image.shape == (24, 32, 3)
    assert image[..., 0].mean() > 200 and image[..., 2].mean() < 50  # RGB order
    assert cv2.imdecode(np.frombuffer(frames[0].jpeg_bytes(), np.uint8), 1).shape == (24, 32, 3)

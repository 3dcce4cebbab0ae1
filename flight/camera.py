"""Camera sources for the ground laptop: the same code reads the SITL camera and a real one.

Sources keep only the latest frame: the flight runner never wants a backlog but "the first frame
after the vehicle settled", which ``frame(newer_than=...)`` gives (``time.time()`` here). Frames
are decoded off the event loop, so a large frame never stalls MAVLink or MQTT handling.

:class:`MjpegCamera` reads ``multipart/x-mixed-replace`` over HTTP (the SITL ``/stream.mjpg`` or
an IP camera), using ``X-Frame-Id``/``X-Timestamp`` part headers where present (the SITL
operator's truth is keyed by them); malformed parts are skipped, dropped streams reconnected.
:class:`OpenCVCamera` wraps ``cv2.VideoCapture`` (RTSP, USB index, video file) in a thread.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import threading
import time
from dataclasses import dataclass, field
from typing import Self, TypeVar
from urllib.parse import urlsplit

import cv2
import numpy as np

from orbit.jpeg import encode_jpeg

log = logging.getLogger(__name__)

_N = TypeVar("_N", int, float)

MAX_PART_BYTES = 32 * 1024 * 1024
"""A part larger than this is malformed (a 4K JPEG is ~2 MB); refusing it bounds memory."""


class CameraTimeout(TimeoutError):  # noqa: N818 (the name the flight runner uses)
    """No fresh enough frame arrived in time (camera down, link dropped, or vehicle too slow)."""


class StreamError(Exception):
    """The HTTP response is not a usable MJPEG stream (wrong status or content type)."""


@dataclass(frozen=True)
class Frame:
    """One decoded frame as the ground laptop received it."""

    image: np.ndarray = field(repr=False)
    """(H, W, 3) uint8 RGB."""
    frame_id: int
    """The source's frame id (X-Frame-Id) or a local counter where the source has none."""
    timestamp: float
    """Capture time by the source's clock (X-Timestamp), else ``received_at``."""
    received_at: float
    """``time.time()`` on this machine when the frame was complete."""
    jpeg: bytes | None = field(default=None, repr=False)
    """The JPEG as received (logged to Rerun as is), None for sources that give raw pixels."""

    def jpeg_bytes(self, quality: int = 90) -> bytes:
        """The JPEG of this frame: the received bytes, or a fresh encoding of raw pixels."""
        if self.jpeg is not None:
            return self.jpeg
        return encode_jpeg(self.image, quality)


def decode_jpeg(data: bytes) -> np.ndarray | None:
    """RGB pixels of a JPEG, or None if it does not decode."""
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None or bgr.ndim != 3:
        return None
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


class _LatestFrameSource:
    """Holds the newest frame and lets coroutines wait for one newer than a given time."""

    def __init__(self, name: str) -> None:
        self.name = name
        self._frame: Frame | None = None
        self._new = asyncio.Event()
        self.frames_received = 0
        self.frames_skipped = 0
        """Malformed parts or undecodable images, logged and dropped."""

    async def start(self) -> Self:
        raise NotImplementedError

    async def close(self) -> None:
        raise NotImplementedError

    async def __aenter__(self) -> Self:
        return await self.start()

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    @property
    def latest(self) -> Frame | None:
        """The newest frame, however old (None before the first)."""
        return self._frame

    def _publish(self, frame: Frame) -> None:
        """Replace the latest frame and wake every waiter (must run on the event loop)."""
        self._frame = frame
        self.frames_received += 1
        new, self._new = self._new, asyncio.Event()
        new.set()

    def _skip(self, why: str) -> None:
        self.frames_skipped += 1
        log.warning("camera %s: skipped %s (%d so far)", self.name, why, self.frames_skipped)

    async def frame(self, newer_than: float = 0.0, timeout: float = 5.0) -> Frame:
        """The latest frame once one was received after ``newer_than`` (``time.time()``).

        Raises CameraTimeout after ``timeout`` seconds without such a frame.
        """
        try:
            async with asyncio.timeout(timeout):
                while self._frame is None or self._frame.received_at <= newer_than:
                    await self._new.wait()
        except TimeoutError:
            last = self._frame
            age = "none yet" if last is None else f"last {time.time() - last.received_at:.2f} s ago"
            raise CameraTimeout(
                f"camera {self.name}: no frame received after t={newer_than:.3f} within "
                f"{timeout:.2f} s ({age})"
            ) from None
        return self._frame


def _parse_headers(lines: list[bytes]) -> dict[str, str]:
    headers: dict[str, str] = {}
    for raw in lines:
        name, sep, value = raw.decode("latin-1").partition(":")
        if not sep:
            raise ValueError(f"bad header line {raw[:60]!r}")
        headers[name.strip().lower()] = value.strip()
    return headers


def _boundary(content_type: str) -> bytes:
    """The multipart boundary of a Content-Type header (some cameras prefix it with --)."""
    kind, _, params = content_type.partition(";")
    if kind.strip().lower() != "multipart/x-mixed-replace":
        raise StreamError(f"not an MJPEG stream: Content-Type {content_type!r}")
    for param in params.split(";"):
        key, _, value = param.strip().partition("=")
        if key.lower() == "boundary" and value:
            value = value.strip('"')
            return (value[2:] if value.startswith("--") else value).encode("latin-1")
    raise StreamError(f"no boundary in Content-Type {content_type!r}")


def _number(kind: type[_N], text: str | None, default: _N, source: str) -> _N:
    """A numeric part header, or ``default`` when it is absent or does not parse (logged)."""
    if text is None:
        return default
    try:
        return kind(text)
    except ValueError:
        log.warning("camera %s: bad numeric header %r; using %r", source, text[:40], default)
        return default


class MjpegCamera(_LatestFrameSource):
    """An asyncio MJPEG-over-HTTP client that keeps the latest frame (use ``async with``)."""

    def __init__(
        self,
        url: str,
        *,
        connect_timeout: float = 3.0,
        read_timeout: float = 5.0,
        reconnect_delay: float = 0.25,
        max_reconnect_delay: float = 3.0,
    ) -> None:
        super().__init__(url)
        parts = urlsplit(url)
        if parts.scheme != "http" or not parts.hostname:
            raise ValueError(f"MjpegCamera needs an http:// URL, got {url!r}")
        self.url = url
        self._host = parts.hostname
        self._port = parts.port or 80
        self._path = (parts.path or "/") + (f"?{parts.query}" if parts.query else "")
        self._connect_timeout = connect_timeout
        self._read_timeout = read_timeout
        self._reconnect_delay = reconnect_delay
        self._max_reconnect_delay = max_reconnect_delay
        self._task: asyncio.Task[None] | None = None
        self._local_id = 0
        self.connected = False
        self.connections = 0

    async def start(self) -> Self:
        if self._task is None:
            self._task = asyncio.create_task(self._run(), name=f"mjpeg {self.url}")
        return self

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None
        self.connected = False

    async def _run(self) -> None:
        delay = self._reconnect_delay
        while True:
            before = self.frames_received
            try:
                await self._session()
                log.warning("camera %s: stream ended", self.url)
            except (OSError, EOFError, ValueError, StreamError, asyncio.LimitOverrunError) as exc:
                log.warning("camera %s: %s: %s", self.url, type(exc).__name__, exc)
            self.connected = False
            if self.frames_received > before:
                delay = self._reconnect_delay  # it worked for a while: retry promptly
            log.info("camera %s: reconnecting in %.2f s", self.url, delay)
            await asyncio.sleep(delay)
            delay = min(2.0 * delay, self._max_reconnect_delay)

    async def _session(self) -> None:
        async with asyncio.timeout(self._connect_timeout):
            reader, writer = await asyncio.open_connection(
                self._host, self._port, limit=MAX_PART_BYTES
            )
        try:
            # HTTP/1.0: no chunked transfer encoding to undo, the server closes when done.
            request = f"GET {self._path} HTTP/1.0\r\nHost: {self._host}:{self._port}\r\n\r\n"
            writer.write(request.encode("latin-1"))
            await writer.drain()
            status = await self._line(reader)
            fields = status.split(None, 2)
            if len(fields) < 2 or not fields[0].startswith(b"HTTP/") or fields[1] != b"200":
                raise StreamError(f"bad response {status[:80]!r}")
            boundary = _boundary(
                _parse_headers(await self._header_block(reader)).get("content-type", "")
            )
            self.connected = True
            self.connections += 1
            log.info("camera %s: connected", self.url)
            delimiter_read = False
            while True:
                delimiter_read = await self._part(reader, boundary, delimiter_read)
        finally:
            writer.close()
            with contextlib.suppress(OSError, TimeoutError):
                async with asyncio.timeout(1.0):
                    await writer.wait_closed()

    async def _line(self, reader: asyncio.StreamReader) -> bytes:
        async with asyncio.timeout(self._read_timeout):
            line = await reader.readline()
        if not line:
            raise EOFError("connection closed")
        return line.rstrip(b"\r\n")

    async def _header_block(self, reader: asyncio.StreamReader) -> list[bytes]:
        lines = []
        while line := await self._line(reader):
            lines.append(line)
            if len(lines) > 64:
                raise ValueError("more than 64 header lines")
        return lines

    async def _part(
        self, reader: asyncio.StreamReader, boundary: bytes, delimiter_read: bool
    ) -> bool:
        """Read one part and publish its frame; returns whether the next delimiter was eaten."""
        delimiter = b"--" + boundary
        while not delimiter_read:  # skip anything up to the delimiter line (resynchronises)
            line = (await self._line(reader)).strip()
            if line == delimiter:
                break
            if line == delimiter + b"--":
                raise EOFError("stream closed by its final boundary")
            if line:
                log.debug("camera %s: %d bytes between parts", self.url, len(line))
        try:
            headers = _parse_headers(await self._header_block(reader))
        except ValueError as exc:
            self._skip(str(exc))
            return False
        length_text = headers.get("content-length", "")
        length = int(length_text) if length_text.isdigit() else 0
        eaten = False
        async with asyncio.timeout(self._read_timeout):
            if 0 < length <= MAX_PART_BYTES:
                data = await reader.readexactly(length)
            else:  # no usable length: the body runs to the next delimiter
                log.debug("camera %s: no usable Content-Length %r", self.url, length_text[:20])
                data = (await reader.readuntil(b"\r\n" + delimiter))[: -len(delimiter) - 2]
                rest = (await reader.readline()).strip()
                if rest == b"--":
                    raise EOFError("stream closed by its final boundary")
                eaten = True
        received_at = time.time()
        image = await asyncio.to_thread(decode_jpeg, data)
        if image is None:
            self._skip(f"{len(data)} bytes that do not decode as JPEG")
            return eaten
        self._local_id += 1
        frame_id = _number(int, headers.get("x-frame-id"), self._local_id, self.url)
        timestamp = _number(float, headers.get("x-timestamp"), received_at, self.url)
        self._publish(Frame(image, frame_id, timestamp, received_at, data))
        return eaten


class OpenCVCamera(_LatestFrameSource):
    """A ``cv2.VideoCapture`` source (RTSP URL, USB index, video file) read in a thread.

    A file plays at its own frame rate (or ``fps``) and loops unless ``loop_file`` is False, so a
    recorded orbit can stand in for a live camera; a live source that fails is reopened.
    """

    def __init__(
        self,
        source: int | str,
        *,
        fps: float | None = None,
        loop_file: bool = True,
        reopen_delay: float = 1.0,
    ) -> None:
        super().__init__(str(source))
        self.source = source
        self._fps = fps
        self._loop_file = loop_file
        self._reopen_delay = reopen_delay
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None

    async def start(self) -> Self:
        if self._thread is None:
            self._loop = asyncio.get_running_loop()
            self._stop.clear()
            self._thread = threading.Thread(
                target=self._worker, name=f"opencv-camera {self.name}", daemon=True
            )
            self._thread.start()
        return self

    async def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            await asyncio.to_thread(self._thread.join, 5.0)
            self._thread = None

    def _hand_over(self, frame: Frame) -> None:
        if self._loop is not None:
            with contextlib.suppress(RuntimeError):  # the loop has closed: nobody is waiting
                self._loop.call_soon_threadsafe(self._publish, frame)

    def _worker(self) -> None:
        is_file = isinstance(self.source, str) and os.path.isfile(self.source)
        next_id = 0
        while not self._stop.is_set():
            cap = cv2.VideoCapture(self.source)
            if not cap.isOpened():
                log.warning("camera %s: cannot open; retrying", self.name)
                self._stop.wait(self._reopen_delay)
                continue
            with contextlib.suppress(cv2.error):
                cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)  # live sources: latest frame, not a queue
            fps = self._fps or (cap.get(cv2.CAP_PROP_FPS) if is_file else 0.0) or 0.0
            period = 1.0 / fps if is_file and fps > 0 else 0.0
            next_t = time.monotonic()
            failures = 0
            while not self._stop.is_set():
                ok, bgr = cap.read()
                if not ok or bgr is None:
                    failures += 1
                    if is_file and self._loop_file and failures == 1:
                        cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
                        continue
                    break
                failures = 0
                now = time.time()
                next_id += 1
                self._hand_over(
                    Frame(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), next_id, now, now, None)
                )
                if period:
                    next_t += period
                    self._stop.wait(max(0.0, next_t - time.monotonic()))
            cap.release()
            if is_file and not self._loop_file:
                log.info("camera %s: end of file", self.name)
                return
            if not self._stop.is_set():
                log.warning("camera %s: read failed; reopening", self.name)
                self._stop.wait(self._reopen_delay)


CameraSource = MjpegCamera | OpenCVCamera


def camera_source(url: str) -> CameraSource:
    """The frame source for a camera URL (``http://``: MJPEG; else cv2.VideoCapture's: an
    ``rtsp://`` URL, a video file, or a USB camera index given as digits)."""
    if url.startswith("http://"):
        return MjpegCamera(url)
    return OpenCVCamera(int(url) if url.isdigit() else url)

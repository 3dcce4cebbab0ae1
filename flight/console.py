"""The operator console: a web page where a person answers the drone's box requests.

The drone and the operator share only MQTT (docs/operator_protocol.md); a person needs a screen.
:class:`Console` is a small asyncio server that bridges the two: it serves one static page
(``console_page.html``, vanilla JS, nothing fetched from anywhere) and a WebSocket on ``/ws``
(``websockets``), and it holds one MQTT connection (aiomqtt) that

* forwards every request and status message to every open page, and keeps the requests still
  waiting so that a page opened late (or reloaded) gets the whole queue; the page shows each
  request's image, the camera's native frame, at its own resolution, and boxes are drawn and
  sent in its pixels;
* checks each answer a page sends with the drone's own rules (:func:`orbit.protocol.parse_reply`
  and :func:`orbit.protocol.reply_box`), so a person learns at once why an answer was refused
  instead of the drone dropping it silently, then publishes it on ``<prefix>reply``. An answer
  that was refused or could not be published stays in the queue: nothing is lost.

Browser -> server messages are exactly protocol replies (the JSON the drone expects). Server ->
browser messages are ``{"type": ...}`` objects: ``hello``, ``request``, ``status``, ``answered``,
``withdrawn`` (expired, or answered by another operator) and ``refused`` (with the reason).
The server binds 127.0.0.1 by default and refuses cross-origin WebSockets, so another web site
open in the operator's browser cannot answer for them.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Iterator
from concurrent.futures import Future
from dataclasses import dataclass, field
from http import HTTPStatus
from importlib import resources
from typing import Any
from urllib.parse import urlsplit

import aiomqtt
from websockets.asyncio.server import ServerConnection, broadcast, serve
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response

from flight.operator import OperatorConfig
from orbit.mqtt_session import Session
from orbit.protocol import (
    PROTOCOL_VERSION,
    REJECT_UNKNOWN,
    RecentIds,
    ReplyError,
    parse_message,
    parse_reply,
    reply_box,
    signed,
)

log = logging.getLogger(__name__)

PAGE = "console_page.html"
LOOPBACK_NAMES = frozenset({"127.0.0.1", "localhost", "::1"})


@dataclass(frozen=True)
class ConsoleConfig:
    """Where the console listens and which broker and mission it serves."""

    operator: OperatorConfig = field(default_factory=OperatorConfig)
    """Broker, credentials and mission (hence topics), exactly as the drone's channel has them."""
    host: str = "127.0.0.1"
    """HTTP/WebSocket bind address: loopback unless the operator's screen is another machine."""
    port: int = 8080
    """HTTP port; 0 picks a free one (see :attr:`Console.url`)."""
    operator_name: str = "console"
    """``operator`` of a reply whose page gave no name (kept in the annotation log)."""
    max_pending: int = 256
    """Requests kept for late pages; the oldest is dropped beyond (a drone waits far less)."""
    max_pending_bytes: int = 64 * 1024 * 1024
    """Bound on the requests' images kept together; the oldest are dropped beyond."""
    send_timeout_s: float = 5.0
    """Bound on one MQTT publish or WebSocket send."""
    reconnect_s: float = 2.0
    """Wait before reconnecting to a broker that went away."""
    max_message_bytes: int = 65536
    """Largest WebSocket message a page may send (a reply is well under 1 KB)."""

    def __post_init__(self) -> None:
        if not 0 <= self.port <= 65535:
            raise ValueError(f"port must be in [0, 65535], got {self.port}")
        if (
            min(self.max_pending, self.max_pending_bytes) < 1
            or min(self.send_timeout_s, self.reconnect_s) <= 0
        ):
            raise ValueError(
                "max_pending, max_pending_bytes, send_timeout_s and reconnect_s must be positive"
            )


@dataclass
class _Waiting:
    request: dict[str, Any]
    deadline: float | None  # monotonic; from the request's timeout_s, None if it has none


class _PeerGoneFilter(logging.Filter):
    """websockets logs a connection that closes mid-handshake (a half-open socket, a port
    scan, a browser giving up) as an ERROR with a traceback; it is the peer's doing and
    harmless, so it becomes one INFO line naming what happened."""

    def filter(self, record: logging.LogRecord) -> bool:
        exc = record.exc_info[1] if record.exc_info else None
        gone = (EOFError, ConnectionError, TimeoutError)
        if any(isinstance(e, gone) for e in (exc, getattr(exc, "__cause__", None))):
            record.msg = f"{record.getMessage()}: the peer went away ({exc!r})"
            record.args, record.exc_info, record.exc_text = None, None, None
            record.levelno, record.levelname = logging.INFO, "INFO"
        return True


def _dumps(kind: str, **fields: Any) -> str:
    return json.dumps({"type": kind, **fields})


class Console:
    """The bridge between the MQTT operator topics and the pages; :meth:`run` serves until
    cancelled. :attr:`published` lists the replies sent, :attr:`refused` ``(reason, answer)``."""

    def __init__(self, config: ConsoleConfig) -> None:
        self.config = config
        self.url: str | None = None
        self.published: list[dict[str, Any]] = []
        self.refused: list[tuple[str, str]] = []
        self._page = resources.files("flight").joinpath(PAGE).read_text("utf-8")
        self._waiting: OrderedDict[str, _Waiting] = OrderedDict()
        # Answered or expired: a copy that comes later is not shown again (QoS 1 delivers at
        # least once, so a broker may hand over a request twice).
        self._finished = RecentIds()
        self._status: str | None = None
        self._pages: set[ServerConnection] = set()
        self._client: aiomqtt.Client | None = None
        self._ready = asyncio.Event()

    @property
    def pending(self) -> list[str]:
        """Ids of the requests waiting for an answer, oldest first."""
        return list(self._waiting)

    async def wait_ready(self, timeout_s: float = 10.0) -> str:
        """Wait until the page is served and MQTT is subscribed; returns the URL."""
        async with asyncio.timeout(timeout_s):
            await self._ready.wait()
        assert self.url is not None
        return self.url

    async def run(self) -> None:
        """Serve the page and bridge MQTT until cancelled."""
        cfg = self.config
        http_log = logging.getLogger(f"{__name__}.http")
        if http_log.level == logging.NOTSET:  # websockets logs each page load as "rejected"
            http_log.setLevel(logging.WARNING)
        if not any(isinstance(f, _PeerGoneFilter) for f in http_log.filters):
            http_log.addFilter(_PeerGoneFilter())
        async with serve(
            self._page_session,
            cfg.host,
            cfg.port,
            process_request=self._http,
            max_size=cfg.max_message_bytes,
            logger=http_log,
        ) as server:
            port = next(iter(server.sockets)).getsockname()[1]
            self.url = f"http://{cfg.host}:{port}/"
            log.info("operator console for mission %s at %s", cfg.operator.mission_id, self.url)
            async with asyncio.TaskGroup() as tg:
                tg.create_task(self._mqtt(), name="console-mqtt")
                tg.create_task(self._expire(), name="console-expiry")

    # --- HTTP and the pages ---

    def _http(self, connection: ServerConnection, request: Request) -> Response | None:
        path = urlsplit(request.path).path
        host = urlsplit("//" + request.headers.get("Host", "")).hostname
        if self.config.host in LOOPBACK_NAMES and host not in LOOPBACK_NAMES:
            # A loopback console is only ever opened by a loopback name: any other Host is a
            # DNS-rebinding page, whose Origin would match its own Host.
            log.warning("refused a request for host %r", host)
            return connection.respond(HTTPStatus.FORBIDDEN, "unexpected Host\n")
        if path == "/ws":
            origin = request.headers.get("Origin")
            if origin is not None and urlsplit(origin).netloc != request.headers.get("Host"):
                log.warning("refused a WebSocket from origin %s", origin)
                return connection.respond(HTTPStatus.FORBIDDEN, "cross-origin WebSocket\n")
            return None  # the WebSocket handshake goes on
        if path == "/favicon.ico":
            return connection.respond(HTTPStatus.NO_CONTENT, "")
        if path not in ("/", "/index.html"):
            return connection.respond(HTTPStatus.NOT_FOUND, "not found\n")
        response = connection.respond(HTTPStatus.OK, self._page)
        del response.headers["Content-Type"]
        response.headers["Content-Type"] = "text/html; charset=utf-8"
        response.headers["Cache-Control"] = "no-store"
        return response

    def _hello(self) -> str:
        cfg = self.config
        return _dumps(
            "hello",
            mission_id=cfg.operator.mission_id,
            prefix=cfg.operator.topic_prefix,
            operator=cfg.operator_name,
            broker=self._client is not None,
        )

    def _request_message(self, waiting: _Waiting) -> str:
        left = None if waiting.deadline is None else max(0.0, waiting.deadline - time.monotonic())
        return _dumps("request", request=waiting.request, expires_in_s=left)

    async def _send(self, page: ServerConnection, text: str) -> None:
        async with asyncio.timeout(self.config.send_timeout_s):
            await page.send(text)

    async def _page_session(self, page: ServerConnection) -> None:
        self._pages.add(page)
        log.info("console page connected (%d open)", len(self._pages))
        try:
            await self._send(page, self._hello())
            if self._status is not None:
                await self._send(page, self._status)
            for waiting in list(self._waiting.values()):
                await self._send(page, self._request_message(waiting))
            async for text in page:
                await self._answer(page, text.encode() if isinstance(text, str) else text)
        except (ConnectionClosed, TimeoutError) as exc:
            log.info("console page went away: %s", exc)
        finally:
            self._pages.discard(page)

    def _broadcast(self, text: str) -> None:
        broadcast(self._pages, text)

    async def _answer(self, page: ServerConnection, raw: bytes) -> None:
        """Check a page's answer with the drone's rules, then publish it; tell the page why not."""
        request_id = None
        try:
            doc = parse_reply(raw)
            request_id = doc["request_id"]
            waiting = self._waiting.get(request_id)
            if waiting is None:
                raise ReplyError(f"{REJECT_UNKNOWN}: {request_id} (answered, expired or unknown)")
            request = waiting.request
            box = reply_box(doc, request["width"], request["height"])
            reply = {
                "version": PROTOCOL_VERSION,
                "request_id": request_id,
                "visible": doc["visible"],
                "box": None if box is None else [round(float(v), 2) for v in box],
                "operator": doc.get("operator") or self.config.operator_name,
            }
            reply = signed(reply, self.config.operator.secret)
            client = self._client
            if client is None:
                raise ReplyError("not sent: no broker connection (the answer is kept; try again)")
            # Off the waiting list before it is sent: the broker's echo of this very reply may
            # arrive before the publish returns, and must not read as "answered by another".
            del self._waiting[request_id]
            try:
                await client.publish(
                    self.config.operator.reply_topic,
                    json.dumps(reply),
                    qos=self.config.operator.qos,
                    timeout=self.config.send_timeout_s,
                )
            except (aiomqtt.MqttError, TimeoutError) as exc:
                self._waiting.setdefault(request_id, waiting)  # still asked: try again
                raise ReplyError(f"not sent: {exc} (the answer is kept; try again)") from exc
        except Exception as exc:  # ReplyError, or a fault of ours: the page hears either way
            reason = str(exc) if isinstance(exc, ReplyError) else f"not handled ({exc!r})"
            if not isinstance(exc, ReplyError):
                log.exception("console: an answer could not be handled")
            excerpt = raw[:160].decode("utf-8", errors="replace")
            self.refused.append((reason, excerpt))
            log.warning("console refused an answer: %s; %r", reason, excerpt)
            await self._send(page, _dumps("refused", request_id=request_id, reason=reason))
            return
        self._finished.add(request_id)
        self.published.append(reply)
        log.info("answer to %s published (%s)", request_id, "box" if box is not None else "none")
        self._broadcast(_dumps("answered", request_id=request_id, reply=reply))

    # --- MQTT ---

    async def _mqtt(self) -> None:
        """Stay subscribed to the mission's topics, across broker outages (the page shows
        whether the broker is there)."""
        op = self.config.operator

        async def connected(client: aiomqtt.Client) -> None:
            self._client = client
            self._ready.set()
            self._broadcast(self._hello())
            log.info("console subscribed to %s on %s:%d", op.topic_prefix, op.host, op.port)

        def disconnected() -> None:
            self._client = None
            self._broadcast(self._hello())

        session = Session(
            "console",
            op.client,
            [(op.request_topic, op.qos), (op.reply_topic, op.qos), (op.status_topic, 0)],
            self._on_mqtt,
            on_connect=connected,
            on_disconnect=disconnected,
            timeout_s=op.connect_timeout_s,
            first_delay_s=self.config.reconnect_s,
            max_delay_s=self.config.reconnect_s,
        )
        try:
            await session.run()
        finally:
            await session.close()

    def _on_mqtt(self, topic: str, payload: bytes) -> None:
        """One broker message; whatever it holds, it is handled or ignored, never raised."""
        try:
            doc = parse_message(payload)
        except ValueError as exc:
            log.warning("console: ignoring a message on %s (%s)", topic, exc)
            return
        try:
            self._dispatch(topic, doc)
        except Exception:  # a fault of ours must not let a message end the MQTT task
            log.exception("console: a message on %s could not be handled", topic)

    def _dispatch(self, topic: str, doc: dict[str, Any]) -> None:
        op = self.config.operator
        if topic == op.request_topic:
            self._on_request(doc)
        elif topic == op.status_topic:
            self._status = _dumps("status", status=doc)
            self._broadcast(self._status)
        elif topic == op.reply_topic:
            self._on_reply(doc)

    def _on_request(self, doc: dict[str, Any]) -> None:
        ok = isinstance(doc.get("request_id"), str) and isinstance(doc.get("image_jpeg_b64"), str)
        size = doc.get("width"), doc.get("height")
        if not ok or not all(type(v) is int and v > 0 for v in size):
            log.warning("console: ignoring a malformed request %r", str(doc)[:160])
            return
        if doc["request_id"] in self._finished:
            log.info(
                "console: request %s came again, answered or expired; not shown", doc["request_id"]
            )
            return
        timeout = doc.get("timeout_s")
        deadline = None
        if type(timeout) in (int, float) and timeout > 0:
            deadline = time.monotonic() + float(timeout)
        waiting = _Waiting(doc, deadline)
        self._waiting[doc["request_id"]] = waiting
        while len(self._waiting) > self.config.max_pending or (
            len(self._waiting) > 1 and self._waiting_bytes() > self.config.max_pending_bytes
        ):
            dropped, _ = self._waiting.popitem(last=False)
            self._broadcast(_dumps("withdrawn", request_id=dropped, reason="too many waiting"))
        log.info("request %s (step %s) for the operator", doc["request_id"], doc.get("step"))
        self._broadcast(self._request_message(waiting))

    def _waiting_bytes(self) -> int:
        return sum(len(w.request["image_jpeg_b64"]) for w in self._waiting.values())

    def _on_reply(self, doc: dict[str, Any]) -> None:
        """Another operator (or this console) answered: take the request off every page."""
        request_id = doc.get("request_id")
        if isinstance(request_id, str) and self._waiting.pop(request_id, None) is not None:
            self._finished.add(request_id)
            who = doc.get("operator") if isinstance(doc.get("operator"), str) else "someone"
            reason = f"answered by {who}"
            self._broadcast(_dumps("withdrawn", request_id=request_id, reason=reason))

    async def _expire(self) -> None:
        """Drop requests the drone no longer waits for (it would refuse the answer as late)."""
        while True:
            await asyncio.sleep(0.5)
            now = time.monotonic()
            for request_id, waiting in list(self._waiting.items()):
                if waiting.deadline is not None and now > waiting.deadline:
                    del self._waiting[request_id]
                    self._finished.add(request_id)
                    reason = "expired: the drone stopped waiting"
                    self._broadcast(_dumps("withdrawn", request_id=request_id, reason=reason))


async def _serve_until(console: Console, started: Future[Any], stop: asyncio.Event) -> None:
    try:
        async with asyncio.TaskGroup() as tg:
            task = tg.create_task(console.run(), name="console")
            await console.wait_ready()
            started.set_result(asyncio.get_running_loop())
            await stop.wait()
            task.cancel()
    except BaseException as exc:
        if not started.done():
            started.set_exception(exc)
        raise


@contextlib.contextmanager
def console_thread(config: ConsoleConfig, ready_timeout_s: float = 15.0) -> Iterator[Console]:
    """Run a console on its own event loop in a thread, for synchronous callers (``fly``).

    Its own loop keeps the page responsive while the mission's loop is busy, and the mission
    code needs no change: the console talks to it only over the broker.
    """
    console = Console(config)
    started: Future[Any] = Future()
    stop_holder: list[asyncio.Event] = []

    def main() -> None:
        async def body() -> None:
            stop_holder.append(asyncio.Event())
            await _serve_until(console, started, stop_holder[0])

        try:
            asyncio.run(body())
        except BaseException:  # before the start the caller gets it through ``started``
            if started.done() and started.exception() is None:
                log.exception("the operator console stopped")

    thread = threading.Thread(target=main, name="operator-console", daemon=True)
    thread.start()
    try:
        loop = started.result(timeout=ready_timeout_s)
    except TimeoutError:
        raise TimeoutError(f"the console did not start in {ready_timeout_s:g} s") from None
    try:
        yield console
    finally:
        loop.call_soon_threadsafe(stop_holder[0].set)
        thread.join(timeout=ready_timeout_s)

"""The runner's side of the operator channel: ask a human for the subject's box over MQTT.

When the curiosity policy decides to query, the drone publishes the current camera frame, at its
native resolution (not the trainee's view of it), as a JPEG on ``<prefix>request`` and waits for
one answer on ``<prefix>reply`` (see docs/operator_protocol.md). The operator is remote and
fallible, and the link is shared, so everything that arrives is distrusted: a reply is returned
only if it parses, names a request that is still waiting, and carries a box that
:func:`trainee.boxes.validate_box` accepts for that request's image size. Anything else is
logged, kept in :attr:`OperatorChannel.rejected`, and never reaches the trainee, because one bad
label would poison the online detector. A silent operator costs at most ``timeout_s``: the
flight goes on without the label (:class:`OperatorTimeout`). A broker outage costs no more: the
channel reconnects with backoff, subscribes again and re-publishes the requests still waiting
(:class:`orbit.mqtt_session.Session`).

The correlation id travels in the payload, not in MQTT 5 properties, so the channel also works
with MQTT 3.1.1 brokers such as amqtt.
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import json
import logging
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Self

import aiomqtt
import numpy as np

from orbit.jpeg import encode_jpeg
from orbit.mqtt_session import NODELAY, Session
from orbit.protocol import (  # noqa: F401 - the protocol's names stay importable from here
    PROTOCOL_VERSION,
    REJECT_AUTH,
    REJECT_BOX,
    REJECT_DUPLICATE,
    REJECT_FIELD,
    REJECT_JSON,
    REJECT_LATE,
    REJECT_UNKNOWN,
    SECRET_ENV,
    RecentIds,
    ReplyError,
    check_signature,
    parse_reply,
    reply_box,
    status_message,
)
from trainee.detector import Detections

log = logging.getLogger(__name__)

EXCERPT_CHARS = 160
"""Characters of a rejected reply kept in the log."""
REJECTED_SAMPLES = 100
"""Rejected replies kept (and logged at WARNING) in full; later ones are only counted, so a
flood of hostile messages costs neither memory nor log space."""
STATUS_TIMEOUT_S = 1.0  # a status is stale by the next step; never hold the flight up for one


class OperatorError(RuntimeError):
    """The channel cannot serve requests (not connected, or the broker connection was lost)."""


class OperatorTimeout(TimeoutError):  # noqa: N818 - named for what the caller experiences
    """No valid reply arrived in time; the request is abandoned and a later reply is rejected."""

    def __init__(self, request_id: str, timeout_s: float) -> None:
        super().__init__(f"operator gave no valid reply to {request_id} within {timeout_s:g} s")
        self.request_id = request_id
        self.timeout_s = timeout_s


@dataclass(frozen=True)
class OperatorConfig:
    """How to reach the broker and which mission's topics to use.

    ``prefix`` defaults to ``curiosity/<mission_id>/``. TLS is on when ``tls_ca_file`` is set
    (``tls_cert_file``/``tls_key_file`` add a client certificate).
    """

    host: str = "127.0.0.1"
    port: int = 1883
    mission_id: str = "mission"
    prefix: str | None = None
    qos: int = 1
    timeout_s: float = 30.0
    connect_timeout_s: float = 5.0
    username: str | None = None
    password: str | None = None
    tls_ca_file: Path | str | None = None
    tls_cert_file: Path | str | None = None
    tls_key_file: Path | str | None = None
    client_id: str | None = None
    jpeg_quality: int = 90
    keepalive_s: int = 30
    secret: str | None = field(default=None, repr=False)
    """The mission's shared secret: replies must be signed with it (``orbit.protocol.
    reply_mac``), so a client on the broker without it cannot train the drone. None accepts
    unsigned replies (say so at start)."""

    def __post_init__(self) -> None:
        if self.qos not in (0, 1, 2):
            raise ValueError(f"qos must be 0, 1 or 2, got {self.qos}")
        if not self.timeout_s > 0:
            raise ValueError(f"timeout_s must be positive, got {self.timeout_s}")
        if any(c in self.topic_prefix for c in "+#"):
            raise ValueError(f"topic prefix {self.topic_prefix!r} must not contain wildcards")
        if (self.tls_cert_file is None) != (self.tls_key_file is None):
            raise ValueError("tls_cert_file and tls_key_file go together")

    @property
    def topic_prefix(self) -> str:
        prefix = self.prefix if self.prefix is not None else f"curiosity/{self.mission_id}/"
        return prefix if prefix.endswith("/") else prefix + "/"

    @property
    def request_topic(self) -> str:
        return self.topic_prefix + "request"

    @property
    def reply_topic(self) -> str:
        return self.topic_prefix + "reply"

    @property
    def status_topic(self) -> str:
        return self.topic_prefix + "status"

    def tls_params(self) -> aiomqtt.TLSParameters | None:
        """aiomqtt's TLS settings, or None for plain TCP."""
        if self.tls_ca_file is None:
            return None
        cert, key = (None if p is None else str(p) for p in (self.tls_cert_file, self.tls_key_file))
        return aiomqtt.TLSParameters(ca_certs=str(self.tls_ca_file), certfile=cert, keyfile=key)

    def client(self) -> aiomqtt.Client:
        """An unconnected aiomqtt client with TCP_NODELAY and these credentials."""
        identifier = self.client_id or f"curiosity-flight-{uuid.uuid4().hex[:12]}"
        return aiomqtt.Client(
            self.host,
            self.port,
            username=self.username,
            password=self.password,
            identifier=identifier,
            tls_params=self.tls_params(),
            socket_options=NODELAY,
            timeout=self.connect_timeout_s,
            keepalive=self.keepalive_s,
            logger=logging.getLogger(f"{__name__}.mqtt"),
        )


@dataclass(frozen=True, eq=False)
class OperatorAnswer:
    """One accepted reply; ``box`` is validated and clipped (x0, y0, x1, y1), None if invisible."""

    request_id: str
    visible: bool
    box: np.ndarray | None
    latency_s: float
    step: int = 0
    azimuth_deg: float = 0.0
    frame_id: int = 0
    width: int = 0
    height: int = 0
    operator: str | None = None


@dataclass
class _Pending:
    future: asyncio.Future[OperatorAnswer]
    request: dict[str, Any]  # step, azimuth_deg, frame_id, width, height: copied to the answer
    message: str  # the request as published: published again after a reconnect
    started: float = field(default_factory=time.monotonic)


def _excerpt(payload: bytes) -> str:
    text = payload[:EXCERPT_CHARS].decode("utf-8", errors="replace")
    return text + ("..." if len(payload) > EXCERPT_CHARS else "")


REPUBLISH_AFTER_S = (1.0, 2.0, 4.0)
"""After a reconnect, waiting requests are sent again after these pauses (7 s in all, longer
than the 5 s longest backoff of the other side's reconnection)."""


class OperatorChannel:
    """An MQTT connection that sends view requests and matches the operator's replies.

    Use as ``async with OperatorChannel(config) as channel: answer = await channel.request(...)``.
    Several requests may be in flight at once. :attr:`rejected` lists ``(reason, excerpt)`` for
    the first :data:`REJECTED_SAMPLES` replies that were not used and :attr:`rejected_count`
    counts them all; :attr:`accepted` counts those that were used.
    """

    def __init__(self, config: OperatorConfig) -> None:
        self.config = config
        self.rejected: list[tuple[str, str]] = []
        self.rejected_count = 0
        self.accepted = 0
        self._session = Session(
            "operator channel",
            config.client,
            [(config.reply_topic, config.qos)],
            lambda _topic, payload: self.handle_reply(payload),
            on_connect=self._republish,
            timeout_s=config.connect_timeout_s,
        )
        self._reader: asyncio.Task[None] | None = None
        self._pending: dict[str, _Pending] = {}
        self._finished = RecentIds()  # id -> "late" | "answered"
        self._catch_up: asyncio.Task[None] | None = None  # re-sends after a reconnect
        self._closed = False

    async def __aenter__(self) -> Self:
        """Connect (a broker that cannot be reached now is an :class:`OperatorError`: the
        pre-flight check); later outages are ridden through, see :class:`Session`."""
        try:
            client = await self._session.connect()
        except aiomqtt.MqttError as exc:
            raise OperatorError(
                f"cannot connect to {self.config.host}:{self.config.port}: {exc}"
            ) from exc
        self._reader = asyncio.create_task(self._session.run(), name="operator-replies")
        log.info("operator channel on %s (mission %s)", self.config.topic_prefix, client.identifier)
        if self.config.secret is None:
            log.warning(
                "operator replies are not authenticated: anyone who can publish on the broker "
                "can answer (set %s, as the console does)",
                SECRET_ENV,
            )
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        self._closed = True
        if self._catch_up is not None:
            self._catch_up.cancel()
        if self._reader is not None:
            self._reader.cancel()
            with contextlib.suppress(asyncio.CancelledError, aiomqtt.MqttError):
                await asyncio.wait_for(self._reader, timeout=self.config.connect_timeout_s)
        self._fail_pending(OperatorError("operator channel closed"))
        await self._session.close()

    @property
    def outages(self) -> int:
        """Broker connections lost (and re-established, while the channel was open)."""
        return self._session.outages

    async def _republish(self, client: aiomqtt.Client) -> None:
        """After a reconnect: the requests still waiting go out again, now and a few more times
        over the next seconds (:data:`REPUBLISH_AFTER_S`). The operator lost the broker too and
        may come back later than the drone: a copy sent before it has subscribed again is lost
        (the restarted broker keeps no sessions). The console's page and the simulated
        operator show each request id once; a second reply to one is a duplicate.

        The first connection has nothing to catch up on: re-sending then would only copy each
        request asked in the next 7 s, even one answered a moment before."""
        if self._session.outages == 0:
            return
        await self._publish_waiting(client)
        if self._catch_up is not None:
            self._catch_up.cancel()
        self._catch_up = asyncio.create_task(self._publish_again(client), name="republish")

    async def _publish_again(self, client: aiomqtt.Client) -> None:
        for delay in REPUBLISH_AFTER_S:
            await asyncio.sleep(delay)
            if self._session.client is not client or not self._pending:
                return
            with contextlib.suppress(aiomqtt.MqttError):
                await self._publish_waiting(client)

    async def _publish_waiting(self, client: aiomqtt.Client) -> None:
        for pending in list(self._pending.values()):
            if not pending.future.done():
                topic, qos = self.config.request_topic, self.config.qos
                await client.publish(topic, pending.message, qos=qos)

    @property
    def pending(self) -> int:
        """Requests still waiting for a reply."""
        return len(self._pending)

    async def request(
        self,
        image_rgb: np.ndarray,
        step: int,
        azimuth_deg: float,
        frame_id: int,
        *,
        timeout_s: float | None = None,
    ) -> OperatorAnswer:
        """Publish one view and wait for its first valid reply.

        Raises :class:`OperatorTimeout` after ``timeout_s`` (default ``config.timeout_s``) and
        :class:`OperatorError` if the channel is closed or the broker connection is lost.
        """
        if self._closed or self._reader is None:
            raise OperatorError("operator channel not open")
        jpeg = encode_jpeg(image_rgb, self.config.jpeg_quality)
        height, width = image_rgb.shape[:2]
        request_id = str(uuid.uuid4())
        message = {
            "version": PROTOCOL_VERSION,
            "request_id": request_id,
            "mission_id": self.config.mission_id,
            "step": int(step),
            "azimuth_deg": float(azimuth_deg),
            "frame_id": int(frame_id),
            "width": int(width),
            "height": int(height),
            "image_jpeg_b64": base64.b64encode(jpeg).decode("ascii"),
            "sent_at": time.time(),
            "timeout_s": float(self.config.timeout_s if timeout_s is None else timeout_s),
        }
        fields = ("step", "azimuth_deg", "frame_id", "width", "height")
        text = json.dumps(message)
        pending = _Pending(
            asyncio.get_running_loop().create_future(), {k: message[k] for k in fields}, text
        )
        self._pending[request_id] = pending  # before publishing: a reply may beat the PUBACK
        timeout = self.config.timeout_s if timeout_s is None else timeout_s
        try:
            async with asyncio.timeout(timeout):
                client = self._session.client
                if client is None:
                    log.warning("operator request %s waits for the broker to return", request_id)
                else:
                    try:
                        await client.publish(self.config.request_topic, text, qos=self.config.qos)
                    except aiomqtt.MqttError as exc:  # the reconnect publishes it again
                        log.warning("operator request %s not sent yet: %s", request_id, exc)
                return await pending.future
        except TimeoutError:
            log.warning(
                "operator request %s (step %d) timed out after %g s", request_id, step, timeout
            )
            raise OperatorTimeout(request_id, timeout) from None
        finally:
            # Timed out, cancelled or failed: a reply that still comes is late, not unknown.
            if request_id not in self._finished:
                self._finish(request_id, "late")

    async def publish_status(
        self,
        image_rgb: np.ndarray,
        step: int,
        azimuth_deg: float,
        detections: Detections,
        *,
        interactions: int,
        training_rounds: int,
        ap: float | None,
    ) -> bool:
        """Publish the step's status (QoS 0) for the operator console; False if it failed.

        Best effort by design: the console is a window on the flight, not part of it, so a
        failure is logged and never raised into the mission.
        """
        try:
            client = self._session.client
            if client is None:
                raise OperatorError("not connected")
            message = status_message(
                self.config.mission_id,
                image_rgb,
                step,
                azimuth_deg,
                detections.boxes,
                detections.scores,
                interactions=interactions,
                training_rounds=training_rounds,
                ap=ap,
            )
            async with asyncio.timeout(STATUS_TIMEOUT_S):
                await client.publish(self.config.status_topic, json.dumps(message), qos=0)
        except Exception as exc:  # anything at all: the flight must go on
            log.warning("status for step %d not published: %s", step, exc)
            return False
        return True

    def _finish(self, request_id: str, how: str) -> None:
        self._pending.pop(request_id, None)
        self._finished.add(request_id, how)

    def _reject(self, reason: str, payload: bytes) -> None:
        self.rejected_count += 1
        if len(self.rejected) < REJECTED_SAMPLES:
            excerpt = _excerpt(payload)
            self.rejected.append((reason, excerpt))
            log.warning("rejected operator reply: %s; payload %r", reason, excerpt)
        elif self.rejected_count % 1000 == 0:
            log.warning("%d operator replies rejected so far", self.rejected_count)

    def handle_reply(self, payload: bytes) -> OperatorAnswer | None:
        """Validate one reply and resolve its request; returns the answer, or None if rejected."""
        received = time.monotonic()
        try:
            doc = parse_reply(payload)
            check_signature(doc, self.config.secret)
            request_id = doc["request_id"]
            pending = self._pending.get(request_id)
            if pending is None or pending.future.done():
                how = self._finished.get(request_id)
                if how == "late":
                    raise ReplyError(f"{REJECT_LATE}: request {request_id} had timed out")
                if how == "answered" or pending is not None:
                    raise ReplyError(f"{REJECT_DUPLICATE}: request {request_id} already answered")
                raise ReplyError(f"{REJECT_UNKNOWN}: {request_id}")
            box = reply_box(doc, pending.request["width"], pending.request["height"])
        except ReplyError as exc:
            self._reject(str(exc), payload)
            return None
        except Exception as exc:  # a fault of ours must not let a payload end the reader
            log.exception("operator reply handling failed")
            self._reject(f"{REJECT_JSON}: unhandled {type(exc).__name__}", payload)
            return None
        answer = OperatorAnswer(
            request_id=request_id,
            visible=bool(doc["visible"]),
            box=box,
            latency_s=received - pending.started,
            operator=doc.get("operator"),
            **pending.request,
        )
        pending.future.set_result(answer)
        self._finish(request_id, "answered")
        self.accepted += 1
        return answer

    def _fail_pending(self, error: BaseException) -> None:
        for pending in self._pending.values():
            if not pending.future.done():
                pending.future.set_exception(error)

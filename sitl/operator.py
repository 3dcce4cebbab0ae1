"""A simulated human operator: answers the drone's box requests over MQTT from ground truth.

It stands in for the person at the ground station in SITL runs and tests, so the flight side is
exercised over a real broker exactly as in the field (docs/operator_protocol.md). It looks the
true subject box up by the request's ``frame_id`` with a ``truth`` callable (the simulated camera
keeps the box of every frame it rendered), and can be made imperfect like a person: slow
(``latency_s``), imprecise (seeded Gaussian ``noise_px``), absent (``refusal_rate``), or, for
tests of the flight side's defences, hostile (malformed replies before the real one).

``sitl`` must not import ``flight``; the two sides share only the documented protocol.
"""

from __future__ import annotations

import asyncio
import base64
import json
import logging
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Self

import aiomqtt
import cv2
import numpy as np

from orbit.mqtt_session import NODELAY, Session
from orbit.protocol import PROTOCOL_VERSION, RecentIds, signed

log = logging.getLogger(__name__)


Truth = Callable[[int], Sequence[float] | np.ndarray | None]
"""``truth(frame_id)``: the subject's true (x0, y0, x1, y1) in that frame; None if not visible."""

HOSTILE_VARIANTS = (
    "unknown_id",
    "bad_json",
    "not_object",
    "wrong_version",
    "wrong_types",
    "nan",
    "infinite",
    "outside",
    "negative_size",
    "missing_box",
    "box_when_invisible",
    "deep_nesting",
    "long_number",
    "huge_number",
    "bad_operator",
    "duplicate",
)
"""Malformed replies a hostile operator sends; all but ``duplicate`` go before the real reply.
``deep_nesting``, ``long_number`` and ``huge_number`` are the payloads that once raised
RecursionError, ValueError and OverflowError inside the parser and silenced the channel."""


@dataclass(frozen=True)
class SimulatedOperatorConfig:
    """Broker, topics and behaviour of the simulated operator (topics as the flight side's)."""

    host: str = "127.0.0.1"
    port: int = 1883
    mission_id: str = "mission"
    prefix: str | None = None
    qos: int = 1
    username: str | None = None
    password: str | None = None
    tls_ca_file: str | None = None
    client_id: str | None = None
    name: str = "simulated"
    secret: str | None = field(default=None, repr=False)
    """The mission's secret: its (valid) replies are signed with it."""
    latency_s: float = 0.0
    noise_px: float = 0.0
    refusal_rate: float = 0.0
    seed: int = 0
    hostile: tuple[str, ...] = ()
    check_image: bool = True
    connect_timeout_s: float = 5.0

    def __post_init__(self) -> None:
        unknown = set(self.hostile) - set(HOSTILE_VARIANTS)
        if unknown:
            raise ValueError(f"unknown hostile variants {sorted(unknown)}")
        if not 0.0 <= self.refusal_rate <= 1.0:
            raise ValueError(f"refusal_rate must be in [0, 1], got {self.refusal_rate}")
        if self.latency_s < 0 or self.noise_px < 0:
            raise ValueError("latency_s and noise_px must not be negative")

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


class SimulatedOperator:
    """Answers requests from ``truth`` until the ``async with`` block ends.

    Counters say what it did: :attr:`requests` (frame ids seen), :attr:`replies_sent` (valid
    replies), :attr:`hostile_sent`, :attr:`refused`, :attr:`bad_requests`.
    """

    def __init__(self, config: SimulatedOperatorConfig, truth: Truth) -> None:
        self.config = config
        self.truth = truth
        self.requests: list[int] = []
        self.replies_sent = 0
        self.hostile_sent = 0
        self.refused = 0
        self.bad_requests = 0
        # Request ids already taken up: one the drone sends again is answered once, as a person
        # at the console (whose page shows each request once) would.
        self._seen = RecentIds()
        self._rng = np.random.default_rng(config.seed)
        self._session = Session(
            "simulated operator",
            self._make_client,
            [(config.request_topic, config.qos)],
            self._on_request,
            timeout_s=config.connect_timeout_s,
        )
        self._reader: asyncio.Task[None] | None = None
        self._tasks: set[asyncio.Task[None]] = set()

    def _make_client(self) -> aiomqtt.Client:
        cfg = self.config
        tls = None if cfg.tls_ca_file is None else aiomqtt.TLSParameters(ca_certs=cfg.tls_ca_file)
        return aiomqtt.Client(
            cfg.host,
            cfg.port,
            username=cfg.username,
            password=cfg.password,
            identifier=cfg.client_id or f"curiosity-sim-operator-{uuid.uuid4().hex[:12]}",
            tls_params=tls,
            socket_options=NODELAY,
            timeout=cfg.connect_timeout_s,
            logger=logging.getLogger(f"{__name__}.mqtt"),
        )

    async def __aenter__(self) -> Self:
        # Subscribed (SUBACK received) before returning, so no request sent after is missed;
        # after a broker outage it reconnects and subscribes again by itself.
        await self._session.connect()
        self._reader = asyncio.create_task(self._session.run(), name="sim-operator")
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        for task in [self._reader, *self._tasks]:
            if task is not None:
                task.cancel()
        tasks = [t for t in [self._reader, *self._tasks] if t is not None]
        if tasks:
            await asyncio.wait(tasks, timeout=self.config.connect_timeout_s)
        await self._session.close()

    def _on_request(self, _topic: str, payload: bytes) -> None:
        request = self._parse_request(payload)
        if request is None:
            return
        # One task per request: a slow answer must not hold up the next request.
        task = asyncio.create_task(self._answer(request))
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    def _parse_request(self, payload: bytes) -> dict[str, Any] | None:
        """The request if it is well formed (as a person could read it); None otherwise."""
        try:
            req = json.loads(payload)
            ok = (
                isinstance(req, dict)
                and req.get("version") == PROTOCOL_VERSION
                and isinstance(req.get("request_id"), str)
                and all(type(req.get(k)) is int for k in ("frame_id", "width", "height", "step"))
            )
            if ok and self.config.check_image:
                jpeg = base64.b64decode(req["image_jpeg_b64"], validate=True)
                image = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
                ok = image is not None and image.shape[:2] == (req["height"], req["width"])
        except (ValueError, TypeError, KeyError) as exc:
            log.warning("simulated operator: unreadable request (%s)", exc)
            ok = False
        if not ok:
            self.bad_requests += 1
            log.warning("simulated operator: ignoring malformed request %r", payload[:120])
            return None
        if req["request_id"] in self._seen:  # a copy the drone sent again after an outage
            return None
        self._seen.add(req["request_id"])
        self.requests.append(req["frame_id"])
        return req

    def _true_box(self, req: dict[str, Any]) -> list[float] | None:
        truth = self.truth(req["frame_id"])
        if truth is None:
            return None
        box = np.asarray(truth, dtype=np.float64).reshape(4)
        if self.config.noise_px > 0:
            noisy = box + self._rng.normal(0.0, self.config.noise_px, 4)
            noisy = np.clip(noisy, 0.0, [req["width"], req["height"], req["width"], req["height"]])
            if noisy[2] - noisy[0] >= 2.0 and noisy[3] - noisy[1] >= 2.0:
                box = noisy
        return [round(float(v), 2) for v in box]

    async def _publish(self, payload: str | bytes) -> None:
        client = self._session.client
        if client is None:
            raise aiomqtt.MqttError("no broker connection")
        await client.publish(
            self.config.reply_topic,
            payload,
            qos=self.config.qos,
            timeout=self.config.connect_timeout_s,
        )

    async def _answer(self, req: dict[str, Any]) -> None:
        try:
            if self.config.latency_s > 0:
                await asyncio.sleep(self.config.latency_s)
            if self._rng.random() < self.config.refusal_rate:
                self.refused += 1
                log.info("simulated operator refuses request %s", req["request_id"])
                return
            try:
                box = self._true_box(req)
            except Exception:
                log.exception("simulated operator: no truth for frame %s", req["frame_id"])
                return
            reply = {
                "version": PROTOCOL_VERSION,
                "request_id": req["request_id"],
                "visible": box is not None,
                "box": box,
                "operator": self.config.name,
            }
            valid = json.dumps(signed(reply, self.config.secret))
            for variant in self.config.hostile:
                if variant != "duplicate":
                    await self._publish(hostile_payload(variant, req))
                    self.hostile_sent += 1
            await self._publish(valid)
            self.replies_sent += 1
            if "duplicate" in self.config.hostile:
                await self._publish(valid)
                self.hostile_sent += 1
        except aiomqtt.MqttError as exc:
            log.error("simulated operator could not reply to %s: %s", req["request_id"], exc)


def hostile_payload(variant: str, req: dict[str, Any]) -> bytes:
    """A malformed reply to ``req`` of the given kind (see :data:`HOSTILE_VARIANTS`)."""
    rid, w, h = req["request_id"], req["width"], req["height"]
    good = {"version": PROTOCOL_VERSION, "request_id": rid, "visible": True, "operator": "hostile"}
    box = [w * 0.25, h * 0.25, w * 0.75, h * 0.75]
    docs: dict[str, Any] = {
        "unknown_id": {**good, "request_id": str(uuid.uuid4()), "box": box},
        "wrong_version": {**good, "version": 99, "box": box},
        "wrong_types": {**good, "visible": "yes", "box": [str(v) for v in box]},
        "outside": {**good, "box": [w + 10.0, h + 10.0, w + 60.0, h + 60.0]},
        "negative_size": {**good, "box": [box[2], box[1], box[0], box[3]]},
        "missing_box": good,
        "box_when_invisible": {**good, "visible": False, "box": box},
        "bad_operator": {**good, "box": box, "operator": "a\x00b" + "x" * 100},
        "duplicate": {**good, "box": box},
    }
    if variant == "bad_json":
        return b'{"version": 1, "request_id": "' + rid.encode() + b'", "visible": tr'
    if variant == "not_object":
        return json.dumps([rid, True, box]).encode()
    if variant == "nan":  # json.dumps writes the non-standard literal NaN
        return json.dumps({**good, "box": [float("nan"), box[1], box[2], box[3]]}).encode()
    if variant == "deep_nesting":  # within the size cap, far past the depth cap
        return json.dumps({**good, "box": None})[:-6].encode() + b"[" * 1500 + b"]" * 1500 + b"}"
    if variant == "long_number":  # past Python's 4,300-digit int limit once the size allowed it
        return json.dumps({**good, "box": box[:3]})[:-2].encode() + b", " + b"9" * 3000 + b"]}"
    if variant == "huge_number":  # 10**400: an int too large for a float
        return json.dumps({**good, "box": [*box[:3], 10**400]}).encode()
    if variant == "infinite":
        return json.dumps({**good, "box": box[:3]})[:-2].encode() + b", 1e999]}"
    return json.dumps(docs[variant]).encode()

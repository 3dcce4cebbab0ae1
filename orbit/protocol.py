"""The messages of docs/operator_protocol.md, and the checks a reply must pass before training.

Kept apart from the MQTT plumbing because two parties apply the same rules: the drone's
:class:`flight.operator.OperatorChannel` (the final judge: nothing reaches the trainee unless it
passes here) and the operator console (:mod:`flight.console`), which checks a human's answer
before publishing it so the person sees the reason at once instead of a silent drop on board.
One implementation means the console can never accept what the drone would refuse.
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import json
import math
import time
from collections import OrderedDict
from collections.abc import Sequence
from typing import Any

import numpy as np

from orbit.bounded_json import JSONLimitError, loads
from orbit.jpeg import encode_jpeg
from trainee.boxes import BoxError, validate_box

PROTOCOL_VERSION = 1
MAX_REPLY_BYTES = 4096
"""A reply is a few short fields; anything longer is refused before it is decoded."""
MAX_REPLY_DEPTH = 2
"""A reply is an object holding one list (the box)."""
MAX_TEXT_CHARS = 64
"""Longest request_id (a UUID has 36) and operator name."""
MAX_MESSAGE_BYTES = 8 * 1024 * 1024
"""Longest request or status message (they carry a JPEG view) the console reads."""
MAX_MESSAGE_DEPTH = 4
"""Requests and status messages nest no deeper than a list of detection lists."""
STATUS_MAX_DETECTIONS = 20
"""The strongest detections carried by a status message (the page draws them; more is clutter)."""

# Reasons a reply is rejected; each rejection's text starts with one of these.
REJECT_JSON = "malformed JSON"
REJECT_FIELD = "bad field"
REJECT_UNKNOWN = "unknown request_id"
REJECT_LATE = "late reply"
REJECT_DUPLICATE = "duplicate reply"
REJECT_BOX = "bad box"
REJECT_AUTH = "not signed"

SECRET_ENV = "CURIOSITY_OPERATOR_SECRET"
"""The environment variable through which the mission's secret reaches the console and the
simulated operator (never a command-line argument: those are visible to every user)."""
USER_ENV = "CURIOSITY_MQTT_USER"
PASSWORD_ENV = "CURIOSITY_MQTT_PASSWORD"
"""The broker's username and password, when the command line does not give them; the way
``fly --sitl`` hands its broker's generated credentials to the simulated operator."""
SIGNED_FIELDS = ("version", "request_id", "visible", "box", "operator")


class ReplyError(ValueError):
    """A reply that is not answered with; ``str()`` starts with one of the ``REJECT_*`` reasons."""


def _text(doc: dict[str, Any], key: str, shortest: int = 0) -> bool:
    """Whether ``doc[key]`` is a short printable string that encodes as UTF-8 (no NUL, no
    control characters, no lone surrogates)."""
    value = doc.get(key)
    if not isinstance(value, str) or not shortest <= len(value) <= MAX_TEXT_CHARS:
        return False
    if not value.isprintable():
        return False
    try:
        value.encode("utf-8")
    except UnicodeEncodeError:
        return False
    return True


def parse_reply(payload: bytes) -> dict[str, Any]:
    """Decode a reply and check its types; raises :class:`ReplyError`, and nothing else, for
    any payload. The box is checked later, against the size of the image it refers to
    (:func:`reply_box`)."""
    try:
        doc = loads(payload, max_bytes=MAX_REPLY_BYTES, max_depth=MAX_REPLY_DEPTH)
    except JSONLimitError as exc:
        raise ReplyError(f"{REJECT_JSON}: {exc}") from exc
    if not isinstance(doc, dict):
        raise ReplyError(f"{REJECT_JSON}: top level is {type(doc).__name__}, not an object")
    version = doc.get("version")
    if type(version) is not int or version != PROTOCOL_VERSION:
        raise ReplyError(f"{REJECT_FIELD}: version must be {PROTOCOL_VERSION}, got {version!r}")
    if not _text(doc, "request_id", shortest=1):
        raise ReplyError(f"{REJECT_FIELD}: request_id must be a string of 1-{MAX_TEXT_CHARS}")
    if not isinstance(doc.get("visible"), bool):
        raise ReplyError(f"{REJECT_FIELD}: visible must be true or false")
    if doc.get("operator") is not None and not _text(doc, "operator"):
        raise ReplyError(f"{REJECT_FIELD}: operator must be printable text of {MAX_TEXT_CHARS}")
    box = doc.get("box")
    if doc["visible"]:
        if box is None:
            raise ReplyError(f"{REJECT_BOX}: visible is true but there is no box")
        numbers = isinstance(box, list) and len(box) == 4
        if not numbers or not all(type(v) in (int, float) for v in box):
            raise ReplyError(f"{REJECT_BOX}: box must be a list of four numbers, got {box!r}")
        if not all(math.isfinite(v) for v in box):
            raise ReplyError(f"{REJECT_BOX}: non-finite coordinate in {box!r}")
    elif box is not None:
        raise ReplyError(f"{REJECT_BOX}: visible is false but a box was given")
    return doc


def reply_mac(doc: dict[str, Any], secret: str) -> str:
    """The reply's signature: HMAC-SHA256 under the mission's secret over its fields in a
    canonical JSON form (sorted keys, no spaces), so that only a party holding the secret can
    train the drone, whoever else can publish on the broker."""
    body = {k: doc.get(k) for k in SIGNED_FIELDS}
    canonical = json.dumps(body, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hmac.new(secret.encode(), canonical.encode(), hashlib.sha256).hexdigest()


RECENT_IDS = 4096
"""Request ids each party keeps after it is done with them: enough to tell a copy or a late
reply from an unknown id, bounded so that a flood of ids costs no more memory."""


class RecentIds:
    """The last :data:`RECENT_IDS` request ids a party finished with, each with a note (such as
    "late" or "answered"); the oldest is forgotten first."""

    def __init__(self, keep: int = RECENT_IDS) -> None:
        self._keep = keep
        self._ids: OrderedDict[str, str] = OrderedDict()

    def add(self, request_id: str, note: str = "") -> None:
        self._ids[request_id] = note
        while len(self._ids) > self._keep:
            self._ids.popitem(last=False)

    def get(self, request_id: str) -> str | None:
        """The note of ``request_id``, None if it is not (or no longer) kept."""
        return self._ids.get(request_id)

    def __contains__(self, request_id: object) -> bool:
        return request_id in self._ids


def signed(reply: dict[str, Any], secret: str | None) -> dict[str, Any]:
    """``reply`` with its ``mac`` when there is a secret (unchanged without one)."""
    return reply if secret is None else {**reply, "mac": reply_mac(reply, secret)}


def check_signature(doc: dict[str, Any], secret: str | None) -> None:
    """Raise :class:`ReplyError` (``not signed``) unless the parsed reply carries the right
    ``mac``; without a secret every reply passes."""
    if secret is None:
        return
    mac = doc.get("mac")
    if not isinstance(mac, str) or not hmac.compare_digest(mac, reply_mac(doc, secret)):
        raise ReplyError(f"{REJECT_AUTH}: no valid signature for this mission")


def parse_message(payload: bytes) -> dict[str, Any]:
    """Decode a request, status or reply as the console reads it off the broker: a protocol
    version 1 object within :data:`MAX_MESSAGE_BYTES`; raises ValueError naming the fault."""
    doc = loads(payload, max_bytes=MAX_MESSAGE_BYTES, max_depth=MAX_MESSAGE_DEPTH)
    if not isinstance(doc, dict) or doc.get("version") != PROTOCOL_VERSION:
        raise ValueError(f"not a protocol version {PROTOCOL_VERSION} object")
    return doc


def reply_box(doc: dict[str, Any], width: int, height: int) -> np.ndarray | None:
    """The validated, clipped box of a parsed reply for a ``width`` x ``height`` request image;
    None when the subject is not visible. Raises :class:`ReplyError` (``bad box``)."""
    if not doc["visible"]:
        return None
    try:
        return validate_box(doc["box"], width, height)
    except BoxError as exc:
        raise ReplyError(f"{REJECT_BOX}: {exc}") from exc


def status_message(
    mission_id: str,
    image_rgb: np.ndarray,
    step: int,
    azimuth_deg: float,
    boxes: np.ndarray,
    scores: np.ndarray,
    *,
    interactions: int,
    training_rounds: int,
    ap: float | None,
    quality: int = 80,
) -> dict[str, Any]:
    """The per-step status message (``<prefix>status``): what the drone sees and has learnt."""
    height, width = image_rgb.shape[:2]
    order = np.argsort(-np.asarray(scores, dtype=np.float64), kind="stable")
    dets: Sequence[list[float]] = [
        [round(float(v), 2) for v in boxes[i]] + [round(float(scores[i]), 4)]
        for i in order[:STATUS_MAX_DETECTIONS]
    ]
    return {
        "version": PROTOCOL_VERSION,
        "mission_id": mission_id,
        "step": int(step),
        "azimuth_deg": float(azimuth_deg),
        "interactions": int(interactions),
        "training_rounds": int(training_rounds),
        "ap": None if ap is None or not math.isfinite(ap) else float(ap),
        "detections": list(dets),
        "width": int(width),
        "height": int(height),
        "image_jpeg_b64": base64.b64encode(encode_jpeg(image_rgb, quality)).decode("ascii"),
        "sent_at": time.time(),
    }

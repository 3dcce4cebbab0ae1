"""The messages of docs/operator_protocol.md, and the checks a reply must pass before training.

Kept apart from the MQTT plumbing because two parties apply the same rules: the drone's
:class:`flight.operator.OperatorChannel` (the final judge: nothing reaches the trainee unless it
passes here) and the operator console (:mod:`flight.console`), which checks a human's answer
before publishing it so the person sees the reason at once instead of a silent drop on board.
One implementation means the console can never accept what the drone would refuse.
"""

from __future__ import annotations

import base64
import json
import math
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from orbit.jpeg import encode_jpeg
from trainee.boxes import BoxError, validate_box

PROTOCOL_VERSION = 1
STATUS_MAX_DETECTIONS = 20
"""The strongest detections carried by a status message (the page draws them; more is clutter)."""

# Reasons a reply is rejected; each rejection's text starts with one of these.
REJECT_JSON = "malformed JSON"
REJECT_FIELD = "bad field"
REJECT_UNKNOWN = "unknown request_id"
REJECT_LATE = "late reply"
REJECT_DUPLICATE = "duplicate reply"
REJECT_BOX = "bad box"


class ReplyError(ValueError):
    """A reply that is not answered with; ``str()`` starts with one of the ``REJECT_*`` reasons."""


def _reject_constant(name: str) -> float:
    raise ReplyError(f"{REJECT_JSON}: non-standard constant {name}")


def parse_reply(payload: bytes) -> dict[str, Any]:
    """Decode a reply and check its types; raises :class:`ReplyError`. The box is checked later,
    against the size of the image it refers to (:func:`reply_box`)."""
    try:
        doc = json.loads(payload.decode("utf-8"), parse_constant=_reject_constant)
    except UnicodeDecodeError as exc:
        raise ReplyError(f"{REJECT_JSON}: not UTF-8 ({exc.reason})") from exc
    except json.JSONDecodeError as exc:
        raise ReplyError(f"{REJECT_JSON}: {exc}") from exc
    if not isinstance(doc, dict):
        raise ReplyError(f"{REJECT_JSON}: top level is {type(doc).__name__}, not an object")
    version = doc.get("version")
    if type(version) is not int or version != PROTOCOL_VERSION:
        raise ReplyError(f"{REJECT_FIELD}: version must be {PROTOCOL_VERSION}, got {version!r}")
    if not isinstance(doc.get("request_id"), str):
        raise ReplyError(f"{REJECT_FIELD}: request_id must be a string")
    if not isinstance(doc.get("visible"), bool):
        raise ReplyError(f"{REJECT_FIELD}: visible must be true or false")
    operator = doc.get("operator")
    if operator is not None and not isinstance(operator, str):
        raise ReplyError(f"{REJECT_FIELD}: operator must be a string")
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

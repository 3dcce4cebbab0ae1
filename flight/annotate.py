"""``curiosity annotate``: a person boxes the subject in every view of a recorded orbit.

A survey flight writes its views with ``"annotated": false`` (orbit/coco.py) because "no box"
must mean "the operator saw no subject", never "nobody looked yet". This asks the operator for
each such view through the same :class:`flight.operator.OperatorChannel` the drone uses in
flight (so the answer passes the same checks, and any operator client, the console or another,
can answer), one view at a time, and records each answer the moment it arrives with
:func:`orbit.coco.set_annotation` (validated, atomic). An interrupted session loses nothing
answered, and a rerun asks only for the views still unannotated.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from flight.console import Console, ConsoleConfig
from flight.operator import OperatorChannel, OperatorConfig, OperatorTimeout
from orbit.coco import RecordingError, read_document, set_annotation, unannotated

log = logging.getLogger(__name__)

ASK_TIMEOUT_S = 3600.0
"""How long one request waits before it is sent again (a person may step away; the console
drops requests the drone side stopped waiting for, so a fresh one keeps the page truthful)."""


@dataclass(frozen=True)
class AnnotateResult:
    """What one session did: views answered now, views already annotated before it."""

    answered: int
    already: int
    boxes: int
    """Of ``answered``, how many had a box (the rest: "not visible")."""


def _view(directory: Path, image: dict) -> np.ndarray:
    """The view of a COCO image record as RGB, checked against the size the record states."""
    path = directory / str(image.get("file_name"))
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise RecordingError(f"{path}: missing or unreadable view")
    size = (image.get("width"), image.get("height"))
    if size != (bgr.shape[1], bgr.shape[0]):
        raise RecordingError(f"{path}: is {bgr.shape[1]}x{bgr.shape[0]}, the record says {size}")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


async def annotate(
    directory: Path, operator: OperatorConfig, ask_timeout_s: float = ASK_TIMEOUT_S
) -> AnnotateResult:
    """Ask for every unannotated view of ``directory`` and record each answer at once."""
    directory = Path(directory)
    doc = read_document(directory)
    images = [img for img in doc.get("images", []) if isinstance(img, dict)]
    todo = unannotated(doc)
    already = len(images) - len(todo)
    log.info("%s: %d views to annotate, %d already done", directory, len(todo), already)
    answered = boxes = 0
    index = {id(img): k for k, img in enumerate(images)}
    async with OperatorChannel(operator) as channel:
        for image in todo:
            view = _view(directory, image)
            k = index[id(image)]
            frame_id = image.get("frame_id")
            frame_id = frame_id if type(frame_id) is int else k
            azimuth = float(image.get("azimuth_deg", 0.0))
            while True:
                try:
                    answer = await channel.request(
                        view, k, azimuth, frame_id, timeout_s=ask_timeout_s
                    )
                    break
                except OperatorTimeout:
                    log.info("view %d still unanswered after %g s; asking again", k, ask_timeout_s)
            set_annotation(directory, int(image["id"]), answer.box, answer.operator)
            answered += 1
            boxes += answer.box is not None
            log.info(
                "view %d (%d/%d): %s",
                k,
                answered,
                len(todo),
                answer.box if answer.visible else "none",
            )
    return AnnotateResult(answered, already, boxes)


async def annotate_with_console(
    directory: Path,
    operator: OperatorConfig | None,
    console: ConsoleConfig | None,
    ask_timeout_s: float = ASK_TIMEOUT_S,
) -> AnnotateResult:
    """:func:`annotate`, with an embedded broker when ``operator`` is None and the console
    serving it when ``console`` is given (its ``operator`` is replaced by the broker used)."""
    with contextlib.ExitStack() as stack:
        if operator is None:
            from flight.broker import start_broker

            broker = stack.enter_context(start_broker("embedded"))
            username, password = broker.credentials or (None, None)
            operator = OperatorConfig(
                host=broker.host,
                port=broker.port,
                mission_id="annotate",
                username=username,
                password=password,
            )
        if console is None:
            return await annotate(directory, operator, ask_timeout_s)
        server = Console(replace(console, operator=operator))
        try:
            async with asyncio.TaskGroup() as tg:
                serving = tg.create_task(server.run(), name="console")
                url = await server.wait_ready()
                log.info("open %s to annotate %s", url, directory)
                try:
                    return await annotate(directory, operator, ask_timeout_s)
                finally:
                    serving.cancel()
        except BaseExceptionGroup as group:  # raise what happened, not the TaskGroup's wrapper
            raise group.exceptions[0] from group

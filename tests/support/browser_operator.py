"""A scripted person at the operator console: answers every box request in a real browser.

It drives Debian's chromium with Playwright exactly as a person would: it waits for the next
request in the queue, drags the subject's box on the request canvas (or presses "Not visible"),
and sends it. The answers come from a truth space looked up by the request's azimuth, which is
how the field workflow is tested end to end against the simulator (survey, annotate in the
console, evaluate), and how ``docs/experiments/scripts/field_demo.py`` annotates its recorded
scenes.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from orbit.space import ExplorationSpace

CHROMIUM = "/usr/bin/chromium"


def open_console(page: Any, url: str, timeout_s: float = 60.0) -> None:
    """Load the page, retrying while the console is still starting."""
    from playwright.sync_api import Error

    deadline = time.monotonic() + timeout_s
    while True:
        try:
            page.goto(url, timeout=5000)
            page.wait_for_selector("#link.ok", timeout=5000)
            return
        except Error:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.5)


def drag_box(page: Any, box: np.ndarray, width: int, height: int) -> None:
    """Drag ``box`` (pixels of the request image) on the request canvas, whatever its scale."""
    bb = page.locator("#request-canvas").bounding_box()
    sx, sy = bb["width"] / width, bb["height"] / height
    page.mouse.move(bb["x"] + box[0] * sx, bb["y"] + box[1] * sy)
    page.mouse.down()
    page.mouse.move(bb["x"] + box[2] * sx, bb["y"] + box[3] * sy, steps=4)
    page.mouse.up()


def truth_at(truth: ExplorationSpace, azimuth_deg: float) -> np.ndarray | None:
    """The truth box of the view nearest ``azimuth_deg``."""
    gap = np.abs((truth.azimuths_deg - azimuth_deg + 180.0) % 360.0 - 180.0)
    return truth.box(int(np.argmin(gap)))


def answer_requests(
    page: Any, truth: ExplorationSpace, finished: Callable[[], bool], timeout_s: float = 120.0
) -> int:
    """Answer each request as it comes until ``finished()``; returns how many were answered.
    TimeoutError if none comes for ``timeout_s`` (a bound on the wait for each, not on all)."""
    answered, last = 0, None
    deadline = time.monotonic() + timeout_s
    while not finished():
        if time.monotonic() > deadline:
            shown = page.evaluate("[current && current.request.request_id, queue.length]")
            raise TimeoutError(
                f"answered {answered} requests (the last {last}); no other came in {timeout_s} s;"
                f" the page shows {shown[0]} with {shown[1]} waiting"
            )
        request = page.evaluate("current && image ? current.request : null")
        if request is None or request["request_id"] == last:
            time.sleep(0.05)
            continue
        box = truth_at(truth, float(request["azimuth_deg"]))
        if box is None:
            page.click("#not-visible")
        else:
            drag_box(page, box, int(request["width"]), int(request["height"]))
            page.click("#send-box")
        last, answered = request["request_id"], answered + 1
        deadline = time.monotonic() + timeout_s
    return answered


__all__ = ["CHROMIUM", "answer_requests", "drag_box", "open_console", "truth_at"]

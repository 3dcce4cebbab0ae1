"""Checks on a tracked box before :class:`trainee.tracker.Tracker` hands it out as a label.

A tracker's own confidence does not say whether it still follows the subject: on a SITL survey
KCF kept a "live" track for 190 steps after it had drifted off the subject, and every one of
them trained the detector on the wrong box. These checks compare each new box with what the
operator labelled, so a drifting track ends (one more question to the operator) instead of
poisoning the training set. Each is cheap (tens of microseconds on a 128 px view); the
thresholds live in :class:`trainee.tracker.TrackerConfig`, where their measurements are.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from trainee.boxes import Box, areas, intersection_matrix

APPEARANCES = ("hist", "hsv", "patch", "none")
"""Appearance descriptors: ``hist`` a hue-saturation histogram (turns, scale changes and uniform
brightness changes leave it alone), ``hsv`` the same with 4 brightness bins (a 15% darker view
already moves many pixels across a bin edge), ``patch`` a normalised grey 16 px patch (keeps
layout, so a turning subject drifts from it), ``none`` no appearance check."""

_HS_BINS, _HS_RANGES = [16, 8], [0, 180, 0, 256]
_HSV_BINS, _HSV_RANGES = [8, 4, 4], [0, 180, 0, 256, 0, 256]
_PATCH = 16


def crop(view: np.ndarray, box: Box) -> np.ndarray | None:
    """The pixels of ``box`` (clipped to the view), or None when less than a pixel is left."""
    h, w = view.shape[:2]
    x0, y0 = max(0, math.floor(box[0])), max(0, math.floor(box[1]))
    x1, y1 = min(w, math.ceil(box[2])), min(h, math.ceil(box[3]))
    if x1 - x0 < 1 or y1 - y0 < 1:
        return None
    return view[y0:y1, x0:x1]


def describe(view: np.ndarray, box: Box, kind: str) -> np.ndarray | None:
    """The appearance descriptor of ``box``'s content in the RGB ``view`` (None: no check)."""
    if kind == "none":
        return None
    patch = crop(view, box)
    if patch is None:
        return np.zeros(1, np.float32)
    if kind in ("hist", "hsv"):
        hsv = cv2.cvtColor(np.ascontiguousarray(patch), cv2.COLOR_RGB2HSV)
        if kind == "hist":
            hist = cv2.calcHist([hsv], [0, 1], None, _HS_BINS, _HS_RANGES)
        else:
            hist = cv2.calcHist([hsv], [0, 1, 2], None, _HSV_BINS, _HSV_RANGES)
        return hist.ravel().astype(np.float32)
    grey = cv2.cvtColor(np.ascontiguousarray(patch), cv2.COLOR_RGB2GRAY)
    small = cv2.resize(grey, (_PATCH, _PATCH), interpolation=cv2.INTER_AREA).astype(np.float32)
    return small.ravel()


def similarity(a: np.ndarray | None, b: np.ndarray | None) -> float:
    """Pearson correlation of two descriptors of one kind, in [-1, 1]; 1.0 when there is no check.

    Correlation (not a plain dot product) so that a uniform brightness change, as when the
    drone turns towards the sun, does not count as a different subject. A flat descriptor (a
    uniform patch) correlates with nothing: 0.
    """
    if a is None or b is None:
        return 1.0
    if a.shape != b.shape:
        return 0.0
    da, db = a - a.mean(), b - b.mean()
    norm = float(np.sqrt(float(np.dot(da, da)) * float(np.dot(db, db))))
    return float(np.dot(da, db)) / norm if norm > 1e-9 else 0.0


def size_of(box: Box) -> tuple[float, float]:
    """(scale, aspect) of a box: the square root of its area and its width over height."""
    w, h = float(box[2] - box[0]), float(box[3] - box[1])
    return math.sqrt(max(w * h, 1e-9)), w / max(h, 1e-9)


def ratio(a: float, b: float) -> float:
    """How many times the larger of two positive numbers is the smaller (>= 1)."""
    return max(a, b) / max(min(a, b), 1e-9)


def shape_change(
    new: Box, previous: Box, initial: Box, max_step: float, max_total: float
) -> str | None:
    """Why ``new``'s size or aspect is implausible (None: it is plausible).

    Between views 12 degrees apart a subject's scale and aspect change little; a box that
    suddenly grows or flattens has latched onto something else or onto background texture
    around the subject. Since the operator's box the change may add up, but only so far.
    """
    s, a = size_of(new)
    for label, (s0, a0), limit in (
        ("in one update", size_of(previous), max_step),
        ("since the operator's box", size_of(initial), max_total),
    ):
        if ratio(s, s0) > limit:
            return f"box scale changed {ratio(s, s0):.2f}x {label} (limit {limit})"
        if ratio(a, a0) > limit:
            return f"box aspect changed {ratio(a, a0):.2f}x {label} (limit {limit})"
    return None


def part_of_detection(
    box: Box,
    boxes: np.ndarray,
    scores: np.ndarray,
    min_score: float,
    cover: float,
    scale: float,
    offset: float,
) -> str | None:
    """Why ``box`` looks like a part of a detected subject (None: it does not).

    It does when a detection scoring at least ``min_score`` covers at least ``cover`` of its
    area, is more than ``scale`` times its scale, and has its centre at least ``offset`` of
    its own width or height (the larger share) away from the box's centre. The offset tells a
    part, which lies to one side of the whole, from a detection that is only loose round the
    same subject and centred on it.
    """
    if not math.isfinite(scale) or len(scores) == 0:
        return None
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    keep = np.asarray(scores) >= min_score
    if not keep.any():
        return None
    boxes = boxes[keep]
    area = max(float(areas(box)[0]), 1e-9)
    covered = intersection_matrix(box, boxes)[0] / area
    grown = np.sqrt(areas(boxes) / area)
    off = off_centre(box, boxes)
    hit = (covered >= cover) & (grown > scale) & (off >= offset)
    if not hit.any():
        return None
    i = int(np.flatnonzero(hit)[0])
    return (
        f"box is {covered[i]:.0%} inside a detection {grown[i]:.1f}x its scale, "
        f"{off[i]:.2f} of its size off its centre (a part of the subject; limits {scale}, "
        f"{offset})"
    )


def off_centre(box: Box, boxes: np.ndarray) -> np.ndarray:
    """How far ``box``'s centre lies from each of ``boxes``' (K, 4) centres, as a share of that
    box's width or height, whichever share is larger: (K,)."""
    box = np.asarray(box, dtype=np.float64).reshape(4)
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    size = np.maximum(boxes[:, 2:] - boxes[:, :2], 1e-9)
    gap = np.abs((box[:2] + box[2:]) - (boxes[:, :2] + boxes[:, 2:])) / 2.0
    return (gap / size).max(axis=1)

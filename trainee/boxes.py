"""Axis-aligned boxes in pixel coordinates, ``(x0, y0, x1, y1)`` with ``x1 > x0`` and ``y1 > y0``.

Every label that reaches a training round passes through :func:`validate_box`, because a single
NaN or inverted box from an operator or a drifting tracker would poison the online detector.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

Box = np.ndarray
"""A float64 array of shape (4,): x0, y0, x1, y1 in pixels."""


class BoxError(ValueError):
    """A box that must not be trained on; the message says what is wrong with it."""


def validate_box(
    box: Sequence[float] | np.ndarray, width: int, height: int, *, tolerance: float = 1.0
) -> Box:
    """Return ``box`` as a float array, or raise :class:`BoxError` naming the problem.

    A box may overhang the image by ``tolerance`` pixels (rounding in annotation tools); it is
    then clipped. A box of zero or negative size, one with NaN or infinite coordinates, or one
    outside the image is rejected.
    """
    try:
        values = [float(v) for v in box]
    except (TypeError, ValueError, OverflowError) as exc:
        raise BoxError(f"box must be four numbers, got {str(box)[:80]}") from exc
    if len(values) != 4:
        raise BoxError(f"box must have four coordinates (x0, y0, x1, y1), got {len(values)}")
    if not all(math.isfinite(v) for v in values):
        raise BoxError(f"box has a non-finite coordinate: {values}")
    x0, y0, x1, y1 = values
    if x1 <= x0 or y1 <= y0:
        raise BoxError(f"box has non-positive size: {values}")
    if x0 < -tolerance or y0 < -tolerance or x1 > width + tolerance or y1 > height + tolerance:
        raise BoxError(f"box {values} lies outside the {width}x{height} image")
    clipped = np.array([max(x0, 0.0), max(y0, 0.0), min(x1, float(width)), min(y1, float(height))])
    if clipped[2] - clipped[0] < 1.0 or clipped[3] - clipped[1] < 1.0:
        raise BoxError(f"box {values} is smaller than one pixel inside the image")
    return clipped


def areas(boxes: np.ndarray) -> np.ndarray:
    """Areas of boxes (N, 4) x0 y0 x1 y1: shape (N,)."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    return (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])


def intersection_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise intersection areas of boxes ``a`` (N, 4) and ``b`` (M, 4): shape (N, M)."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 4)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 4)
    ix0 = np.maximum(a[:, None, 0], b[None, :, 0])
    iy0 = np.maximum(a[:, None, 1], b[None, :, 1])
    ix1 = np.minimum(a[:, None, 2], b[None, :, 2])
    iy1 = np.minimum(a[:, None, 3], b[None, :, 3])
    return np.clip(ix1 - ix0, 0.0, None) * np.clip(iy1 - iy0, 0.0, None)


def iou_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise IoU of boxes ``a`` (N, 4) and ``b`` (M, 4): shape (N, M)."""
    inter = intersection_matrix(a, b)
    union = areas(a)[:, None] + areas(b)[None, :] - inter
    return np.where(union > 0.0, inter / np.where(union > 0.0, union, 1.0), 0.0)


def iou(a: Sequence[float] | np.ndarray, b: Sequence[float] | np.ndarray) -> float:
    """IoU of two single boxes."""
    return float(iou_matrix(np.asarray(a), np.asarray(b))[0, 0])


def xyxy_to_xywh(box: np.ndarray) -> list[float]:
    """COCO's ``[x, y, width, height]`` from ``(x0, y0, x1, y1)``."""
    x0, y0, x1, y1 = (float(v) for v in box)
    return [x0, y0, x1 - x0, y1 - y0]


def xywh_to_xyxy(bbox: Sequence[float]) -> np.ndarray:
    """``(x0, y0, x1, y1)`` from COCO's ``[x, y, width, height]``."""
    x, y, w, h = (float(v) for v in bbox)
    return np.array([x, y, x + w, y + h])

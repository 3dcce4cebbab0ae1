"""PASCAL VOC average precision of a single-class, single-instance detector over an exploration
space (all the views of one episode).

The environment scores the trainee after every step, 30 views with about ten detections each, so
the evaluation is vectorised in numpy rather than looping over detections (REFERENCE: 0.1-1 ms
this way against 14-80 ms for torchmetrics). Each view holds at most one ground-truth box, which
makes the VOC greedy matching simple: in descending score order the first detection of a view
that overlaps its box enough is the true positive, and every other detection is a false positive.

Conventions, shared by :func:`precision_recall` and :func:`average_precision`:

* ``gt_boxes`` has one row per view, ``(x0, y0, x1, y1)`` in pixels; an all-NaN row means the
  subject is not in that view, so all of that view's detections are false positives.
* Detections of all views are pooled and sorted by score, descending; ties keep the pooled order
  (view by view, each view's detections in their given order), so results are deterministic.
* A detection is a true positive when its IoU with its view's still-unmatched box is
  ``>= iou_threshold`` (the VOC devkit uses ``>``; with continuous scores the difference only
  matters at exact ties of IoU). IoU is computed on continuous coordinates, without the devkit's
  ``+1`` pixel convention, as :func:`trainee.boxes.iou_matrix` does.
* AP is the area under the precision-recall curve with VOC2010+ "all points" interpolation: the
  precision envelope is made monotone (each precision replaced by the largest precision at equal
  or higher recall) and integrated over the recall steps.
* No subject in any view: AP is 1.0 when there are no detections (nothing to find, nothing
  wrongly found) and 0.0 when there are any. Subjects present but no detections: AP is 0.0.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from trainee.boxes import iou_matrix
from trainee.detector import Detections


class PrecisionRecall(NamedTuple):
    """The ranked outcome of pooled detections, in descending score order."""

    precision: np.ndarray
    """(D,) precision after each of the D ranked detections."""
    recall: np.ndarray
    """(D,) recall after each ranked detection (all zeros when there is no ground truth)."""
    true_positive: np.ndarray
    """(D,) bool: whether each ranked detection matched its view's box."""
    n_ground_truth: int
    """Number of views that contain the subject."""


def _paired_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of ``a[i]`` with ``b[i]`` for (D, 4) arrays: the diagonal of
    :func:`trainee.boxes.iou_matrix`, without the D x N matrix that would cost ~10x the time."""
    iw = np.minimum(a[:, 2], b[:, 2]) - np.maximum(a[:, 0], b[:, 0])
    ih = np.minimum(a[:, 3], b[:, 3]) - np.maximum(a[:, 1], b[:, 1])
    inter = np.maximum(iw, 0.0) * np.maximum(ih, 0.0)
    union = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1]) + (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    union -= inter
    return np.where(union > 0.0, inter / np.where(union > 0.0, union, 1.0), 0.0)


def _ground_truth_mask(gt_boxes: np.ndarray, n_views: int) -> tuple[np.ndarray, np.ndarray]:
    """Return ``gt_boxes`` as (N, 4) float64 and a mask of the views that contain the subject.

    A partly-NaN row is rejected rather than read as "no subject", because it is more likely a
    bug upstream (a half-written box) than a deliberate marker.
    """
    gt = np.asarray(gt_boxes, dtype=np.float64)
    if gt.shape != (n_views, 4):
        raise ValueError(
            f"gt_boxes must have shape ({n_views}, 4), one row per view; got {gt.shape}"
        )
    nan = np.isnan(gt)
    present = ~nan.any(axis=1)
    if not np.array_equal(nan.all(axis=1), ~present):
        raise ValueError("a gt_boxes row must be all NaN (no subject) or all finite")
    return gt, present


def precision_recall(
    detections: Sequence[Detections], gt_boxes: np.ndarray, iou_threshold: float = 0.5
) -> PrecisionRecall:
    """Rank all views' detections by score and mark each as a true or false positive.

    See the module docstring for the matching conventions. ``detections[i]`` belongs to the view
    whose ground truth is ``gt_boxes[i]``.
    """
    gt, present = _ground_truth_mask(gt_boxes, len(detections))
    n_gt = int(present.sum())
    # Detections guarantees (K, 4) boxes and (K,) scores, so no per-view conversion is needed.
    scores = np.concatenate([d.scores for d in detections] or [np.zeros(0)])
    n_det = scores.shape[0]
    if n_det == 0:
        empty = np.zeros(0)
        return PrecisionRecall(empty, empty, np.zeros(0, dtype=bool), n_gt)
    boxes = np.concatenate([d.boxes for d in detections]).astype(np.float64, copy=False)
    view = np.repeat(np.arange(len(detections)), [d.scores.shape[0] for d in detections])

    order = np.argsort(-scores, kind="stable")
    boxes, view = boxes[order], view[order]

    true_positive = np.zeros(n_det, dtype=bool)
    if n_gt > 0:
        # IoU of each detection with its own view's box; views without a subject never hit
        # (their NaN box already gives IoU 0; the mask makes that explicit).
        hit = present[view] & (_paired_iou(boxes, gt[view]) >= iou_threshold)
        # Greedy VOC matching with one box per view: only a view's first hit in rank order counts.
        hit_rank = np.flatnonzero(hit)
        _, first = np.unique(view[hit_rank], return_index=True)
        true_positive[hit_rank[first]] = True

    tp = np.cumsum(true_positive)
    precision = tp / np.arange(1, n_det + 1)
    recall = tp / n_gt if n_gt > 0 else np.zeros(n_det)
    return PrecisionRecall(precision, recall, true_positive, n_gt)


def voc_ap(precision: np.ndarray, recall: np.ndarray) -> float:
    """Area under a ranked precision-recall curve, VOC2010+ "all points" interpolation.

    Recall is padded with 0 and 1 and precision with 0 at both ends, as in the devkit's
    ``VOCap``; the precision envelope is the running maximum from the high-recall end.
    """
    mrec = np.concatenate(([0.0], recall, [1.0]))
    mpre = np.concatenate(([0.0], precision, [0.0]))
    mpre = np.maximum.accumulate(mpre[::-1])[::-1]
    step = np.flatnonzero(mrec[1:] != mrec[:-1])
    return float(np.sum((mrec[step + 1] - mrec[step]) * mpre[step + 1]))


def average_precision(
    detections: Sequence[Detections], gt_boxes: np.ndarray, iou_threshold: float = 0.5
) -> float:
    """VOC AP at ``iou_threshold`` of ``detections`` (one per view) against ``gt_boxes``.

    This is the trainee's P_t in the paper: how well the current detector finds the subject over
    the whole exploration space. Edge cases follow the module docstring: no subject anywhere
    gives 1.0 without detections and 0.0 with any; a subject but no detections gives 0.0.
    """
    pr = precision_recall(detections, gt_boxes, iou_threshold)
    if pr.n_ground_truth == 0:
        return 0.0 if pr.precision.size else 1.0
    if pr.precision.size == 0:
        return 0.0
    return voc_ap(pr.precision, pr.recall)


def multi_object_ap(
    detections: Sequence[Detections], gt_boxes: Sequence[np.ndarray], iou_threshold: float = 0.5
) -> float:
    """VOC AP of class-agnostic detections against images with any number of objects each
    (``gt_boxes[i]``, (k, 4)): how well a base model finds "any object" in photos such as
    COCO's. Greedy matching in descending score order, each true box matched at most once;
    the same all-points interpolation as :func:`voc_ap`. No true box anywhere gives 0.0."""
    n_gt = sum(len(g) for g in gt_boxes)
    records = []  # (score, image, detection index)
    for i, d in enumerate(detections):
        records += [(float(s), i, j) for j, s in enumerate(d.scores)]
    if n_gt == 0 or not records:
        return 0.0
    records.sort(key=lambda r: -r[0])
    ious = [
        iou_matrix(d.boxes, np.asarray(g, dtype=np.float64).reshape(-1, 4))
        for d, g in zip(detections, gt_boxes, strict=True)
    ]
    taken = [np.zeros(len(g), dtype=bool) for g in gt_boxes]
    hits = np.zeros(len(records), dtype=bool)
    for r, (_, i, j) in enumerate(records):
        if not len(gt_boxes[i]):
            continue
        row = np.where(taken[i], -1.0, ious[i][j])
        best = int(np.argmax(row))
        if row[best] >= iou_threshold:
            taken[i][best] = hits[r] = True
    tp = np.cumsum(hits)
    return voc_ap(tp / np.arange(1, len(records) + 1), tp / n_gt)

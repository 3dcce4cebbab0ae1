"""Tests of VOC average precision, against hand arithmetic and a loop-based devkit reference."""

from __future__ import annotations

import math

import numpy as np
import pytest

from trainee.boxes import iou_matrix
from trainee.detector import Detections
from trainee.metrics import _paired_iou, average_precision, precision_recall, voc_ap

NO_SUBJECT = [math.nan] * 4


def dets(boxes: list[list[float]], scores: list[float]) -> Detections:
    return Detections(np.asarray(boxes, dtype=np.float64).reshape(-1, 4), np.asarray(scores, float))


# --- an independent reference, following the PASCAL VOC devkit (VOCevaldet.m, VOCap.m) ----------


def _reference_iou(a: list[float], b: list[float]) -> float:
    iw = min(a[2], b[2]) - max(a[0], b[0])
    ih = min(a[3], b[3]) - max(a[1], b[1])
    if iw <= 0 or ih <= 0:
        return 0.0
    inter = iw * ih
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def reference_ap(detections: list[Detections], gt: list[list[float]], thr: float = 0.5) -> float:
    """Loop-based VOC AP: pool, sort by confidence, greedy-match, cumulate, VOCap."""
    gt_present = [not any(math.isnan(v) for v in g) for g in gt]
    npos = sum(gt_present)
    pooled = []
    for view, d in enumerate(detections):
        for box, score in zip(d.boxes.tolist(), d.scores.tolist(), strict=True):
            pooled.append((score, view, box))
    pooled = sorted(pooled, key=lambda t: -t[0])  # sorted() is stable, like argsort(kind=stable)
    if npos == 0:
        return 0.0 if pooled else 1.0
    if not pooled:
        return 0.0
    detected = [False] * len(gt)
    tp, fp = [], []
    for _, view, box in pooled:
        ovmax = _reference_iou(box, gt[view]) if gt_present[view] else -math.inf
        if ovmax >= thr and not detected[view]:
            detected[view] = True
            tp.append(1)
            fp.append(0)
        else:
            tp.append(0)
            fp.append(1)
    ctp = cfp = 0
    rec, prec = [], []
    for t, f in zip(tp, fp, strict=True):
        ctp += t
        cfp += f
        rec.append(ctp / npos)
        prec.append(ctp / (ctp + cfp))
    mrec = [0.0, *rec, 1.0]
    mpre = [0.0, *prec, 0.0]
    for i in range(len(mpre) - 2, -1, -1):
        mpre[i] = max(mpre[i], mpre[i + 1])
    return sum(
        (mrec[i] - mrec[i - 1]) * mpre[i] for i in range(1, len(mrec)) if mrec[i] != mrec[i - 1]
    )


# --- hand-computed ------------------------------------------------------------------------


def test_hand_computed_case() -> None:
    # View 0: subject [0,0,10,10]; view 1: subject [20,20,40,40]; view 2: no subject.
    #   score 0.9 view 0 [0,0,10,10]    IoU 1.0                        -> TP
    #   score 0.8 view 1 [30,30,50,50]  inter 10*10=100, union 400+400-100=700, IoU 0.14 -> FP
    #   score 0.7 view 2 [0,0,5,5]      no subject                     -> FP
    #   score 0.6 view 0 [0,0,10,10]    duplicate of the matched box   -> FP
    #   score 0.5 view 1 [20,20,40,38]  inter 360, union 400, IoU 0.9  -> TP
    # Cumulative TP 1,1,1,1,2 and FP 0,1,2,3,3 with 2 subjects:
    #   recall    0.5, 0.5, 0.5,  0.5,  1.0
    #   precision 1.0, 0.5, 0.333, 0.25, 0.4
    # Envelope (max to the right): 1.0, 0.5, 0.4, 0.4, 0.4.
    # AP = (0.5 - 0) * 1.0 + (1.0 - 0.5) * 0.4 = 0.5 + 0.2 = 0.7.
    detections = [
        dets([[0, 0, 10, 10], [0, 0, 10, 10]], [0.9, 0.6]),
        dets([[30, 30, 50, 50], [20, 20, 40, 38]], [0.8, 0.5]),
        dets([[0, 0, 5, 5]], [0.7]),
    ]
    gt = np.array([[0, 0, 10, 10], [20, 20, 40, 40], NO_SUBJECT])
    pr = precision_recall(detections, gt)
    np.testing.assert_array_equal(pr.true_positive, [True, False, False, False, True])
    np.testing.assert_allclose(pr.recall, [0.5, 0.5, 0.5, 0.5, 1.0])
    np.testing.assert_allclose(pr.precision, [1.0, 0.5, 1 / 3, 0.25, 0.4])
    assert pr.n_ground_truth == 2
    assert average_precision(detections, gt) == pytest.approx(0.7)
    assert reference_ap(detections, gt.tolist()) == pytest.approx(0.7)


# --- edge cases --------------------------------------------------------------------------------


def test_no_detections_with_subject_is_zero() -> None:
    gt = np.array([[0, 0, 10, 10], NO_SUBJECT])
    assert average_precision([Detections.empty(), Detections.empty()], gt) == 0.0


def test_no_subject_anywhere() -> None:
    gt = np.array([NO_SUBJECT, NO_SUBJECT])
    assert average_precision([Detections.empty(), Detections.empty()], gt) == 1.0
    assert average_precision([dets([[0, 0, 5, 5]], [0.1]), Detections.empty()], gt) == 0.0


def test_empty_space() -> None:
    assert average_precision([], np.zeros((0, 4))) == 1.0


def test_perfect_detections() -> None:
    gt = np.array([[0, 0, 10, 10], [5, 5, 30, 40], NO_SUBJECT, [1, 2, 3, 4]])
    detections = [dets([g], [0.5 + 0.1 * i]) for i, g in enumerate(gt[[0, 1]])]
    detections += [Detections.empty(), dets([gt[3]], [0.2])]
    assert average_precision(detections, gt) == pytest.approx(1.0)


def test_duplicates_are_false_positives() -> None:
    gt = np.array([[0, 0, 10, 10], [20, 20, 30, 30]])
    # Ranked: TP (view 0), duplicate FP (view 0), TP (view 1): precision 1, 0.5, 0.667.
    # AP = 0.5 * 1 + 0.5 * 0.667.
    detections = [
        dets([[0, 0, 10, 10], [0, 0, 10, 9]], [0.9, 0.8]),
        dets([[20, 20, 30, 30]], [0.7]),
    ]
    pr = precision_recall(detections, gt)
    np.testing.assert_array_equal(pr.true_positive, [True, False, True])
    assert average_precision(detections, gt) == pytest.approx(0.5 + 0.5 * 2 / 3)


def test_low_scored_better_box_does_not_replace_matched_one() -> None:
    # Greedy by score: the first hit is the TP even when a later detection overlaps better.
    gt = np.array([[0, 0, 10, 10]])
    pr = precision_recall([dets([[0, 0, 10, 7], [0, 0, 10, 10]], [0.9, 0.1])], gt)
    np.testing.assert_array_equal(pr.true_positive, [True, False])


def test_detections_on_views_without_subject_only_lower_precision() -> None:
    gt = np.array([[0, 0, 10, 10], NO_SUBJECT])
    clean = [dets([[0, 0, 10, 10]], [0.5]), Detections.empty()]
    assert average_precision(clean, gt) == 1.0
    # A higher-scored detection where there is no subject: precision 0, then 0.5 at recall 1.
    noisy = [dets([[0, 0, 10, 10]], [0.5]), dets([[0, 0, 10, 10]], [0.9])]
    assert average_precision(noisy, gt) == pytest.approx(0.5)
    # Ranked below the true positive it costs nothing (VOC's recall steps stop at 1).
    noisy_low = [dets([[0, 0, 10, 10]], [0.5]), dets([[0, 0, 10, 10]], [0.1])]
    assert average_precision(noisy_low, gt) == pytest.approx(1.0)


def test_iou_threshold_is_inclusive() -> None:
    gt = np.array([[0, 0, 10, 10]])
    half = [dets([[0, 0, 10, 5]], [0.9])]  # IoU exactly 0.5
    assert average_precision(half, gt) == 1.0
    assert average_precision(half, gt, iou_threshold=0.51) == 0.0


def test_score_ties_keep_view_order() -> None:
    gt = np.array([[0, 0, 10, 10], NO_SUBJECT])
    first_is_tp = [dets([[0, 0, 10, 10]], [0.5]), dets([[0, 0, 1, 1]], [0.5])]
    assert average_precision(first_is_tp, gt) == 1.0
    gt_swapped = np.array([NO_SUBJECT, [0, 0, 10, 10]])
    first_is_fp = [dets([[0, 0, 1, 1]], [0.5]), dets([[0, 0, 10, 10]], [0.5])]
    assert average_precision(first_is_fp, gt_swapped) == pytest.approx(0.5)


def test_bad_ground_truth_shape_and_partial_nan_rejected() -> None:
    with pytest.raises(ValueError, match="shape"):
        average_precision([Detections.empty()], np.zeros((2, 4)))
    with pytest.raises(ValueError, match="NaN"):
        average_precision([Detections.empty()], np.array([[0, 0, math.nan, 10]]))


def test_voc_ap_of_a_single_step() -> None:
    assert voc_ap(np.array([1.0]), np.array([0.25])) == pytest.approx(0.25)


# --- against the reference -----------------------------------------------------------------------


def _random_case(rng: np.random.Generator) -> tuple[list[Detections], np.ndarray]:
    n_views = int(rng.integers(1, 31))
    gt = np.full((n_views, 4), math.nan)
    detections = []
    for v in range(n_views):
        has_subject = rng.random() < 0.7
        if has_subject:
            x0, y0 = rng.uniform(0, 100, 2)
            w, h = rng.uniform(5, 40, 2)
            gt[v] = [x0, y0, x0 + w, y0 + h]
        k = int(rng.integers(0, 13))
        boxes = []
        for _ in range(k):
            if has_subject and rng.random() < 0.5:
                jitter = rng.normal(0, 0.15, 4) * np.array([w, h, w, h])  # near the subject
                b = gt[v] + jitter
                b[2:] = np.maximum(b[2:], b[:2] + 1)
            else:
                bx0, by0 = rng.uniform(0, 120, 2)
                b = np.array([bx0, by0, bx0 + rng.uniform(2, 40), by0 + rng.uniform(2, 40)])
            boxes.append(b)
        # Coarse scores create ties, which both implementations must break the same way.
        scores = np.round(rng.random(k), int(rng.integers(1, 4)))
        order = np.argsort(-scores, kind="stable")
        detections.append(Detections(np.asarray(boxes).reshape(-1, 4)[order], scores[order]))
    return detections, gt


def test_matches_reference_on_random_cases() -> None:
    rng = np.random.default_rng(20190107)
    for case in range(300):
        detections, gt = _random_case(rng)
        threshold = float(rng.choice([0.3, 0.5, 0.7]))
        expected = reference_ap(detections, gt.tolist(), threshold)
        got = average_precision(detections, gt, threshold)
        assert got == pytest.approx(expected, abs=1e-12), f"case {case}"


def test_paired_iou_is_the_diagonal_of_iou_matrix() -> None:
    rng = np.random.default_rng(3)
    a = rng.uniform(0, 50, (40, 4))
    a[:, 2:] += a[:, :2]
    b = a + rng.normal(0, 10, (40, 4))
    b[::7] = math.nan
    np.testing.assert_allclose(_paired_iou(a, b), np.diag(iou_matrix(a, b)))

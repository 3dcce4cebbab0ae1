"""Tests of the box tracker: its failure rules on synthetic 128 px scenes, its backends and label
checks on rendered orbits and the real photo ring."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from trainee.boxes import BoxError, iou
from trainee.track_checks import off_centre
from trainee.tracker import KINDS, Tracker, TrackerConfig

SIZE = 128


@pytest.fixture(scope="module", autouse=True)
def _single_thread() -> None:
    cv2.setNumThreads(1)


def background(seed: int = 0) -> np.ndarray:
    """Blurred colour noise: texture for the correlation filter to reject."""
    rng = np.random.default_rng(seed)
    coarse = cv2.resize(rng.integers(0, 256, (16, 16, 3), dtype=np.uint8), (SIZE, SIZE))
    fine = cv2.GaussianBlur(rng.integers(60, 200, (SIZE, SIZE, 3), dtype=np.uint8), (5, 5), 0)
    return (coarse // 2 + fine // 2).astype(np.uint8)


def subject(side: int) -> np.ndarray:
    """A red square with a yellow disc and a blue corner (RGB)."""
    patch = np.empty((side, side, 3), np.uint8)
    patch[:] = (220, 40, 40)
    cv2.circle(patch, (side // 2, side // 2), max(1, side // 4), (240, 230, 30), -1)
    patch[: side // 4, : side // 3] = (30, 60, 220)
    return patch


def scene(x: int, y: int, side: int, *, show: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """The view with the subject's top-left corner at (x, y), cut by the image edge, and its
    true box clipped to the image."""
    view = background()
    x0, y0, x1, y1 = max(x, 0), max(y, 0), min(x + side, SIZE), min(y + side, SIZE)
    if show and x1 > x0 and y1 > y0:
        view[y0:y1, x0:x1] = subject(side)[y0 - y : y1 - y, x0 - x : x1 - x]
    return view, np.array([x0, y0, x1, y1], dtype=float)


def occlude(view: np.ndarray, box: np.ndarray, margin: int = 15) -> np.ndarray:
    """Cover ``box`` and a margin with a grey checkerboard, unlike subject and background."""
    out = view.copy()
    x0, y0 = (max(0, int(v) - margin) for v in box[:2])
    x1, y1 = (min(SIZE, int(v) + margin) for v in box[2:])
    yy, xx = np.mgrid[y0:y1, x0:x1]
    out[y0:y1, x0:x1] = (((xx // 4 + yy // 4) % 2) * 160 + 40)[..., None].astype(np.uint8)
    return out


def start(side: int, x: int = 30, y: int = 30, **config: float | str) -> Tracker:
    tracker = Tracker(TrackerConfig(**config))
    view, box = scene(x, y, side)
    tracker.init(view, box)
    assert tracker.active
    np.testing.assert_allclose(tracker.box, box)
    return tracker


@pytest.mark.parametrize("side", [8, 15, 24, 35, 50])
def test_tracks_a_moving_subject(side: int) -> None:
    tracker = start(side)
    ious = []
    for k in range(1, 11):
        view, truth = scene(30 + 3 * k, 30 + 2 * k, side)
        box = tracker.update(view)
        assert box is not None, f"lost at frame {k}: {tracker.failure}"
        ious.append(iou(box, truth))
    assert min(ious) > 0.5, ious
    assert np.mean(ious) > 0.8, ious
    assert tracker.active


def test_kcf_keeps_the_operator_box_size_and_sub_pixel_position() -> None:
    tracker = Tracker(TrackerConfig(kind="kcf"))
    view, _ = scene(40, 40, 20)
    tracker.init(view, [40.3, 39.8, 60.6, 60.1])
    box = tracker.update(scene(42, 41, 20)[0])
    assert box is not None
    np.testing.assert_allclose(box[2:] - box[:2], [20.3, 20.3])


@pytest.mark.parametrize("kind", KINDS)
def test_reports_occlusion_and_stays_failed(kind: str) -> None:
    tracker = start(24, kind=kind)
    for k in range(1, 4):
        assert tracker.update(scene(30 + 2 * k, 30 + k, 24)[0]) is not None
    view, truth = scene(38, 34, 24)
    assert tracker.update(occlude(view, truth)) is None
    assert not tracker.active
    assert tracker.box is None
    assert tracker.failure
    # The subject reappears, but a lost track is not re-acquired without a new init.
    assert tracker.update(scene(40, 35, 24)[0]) is None
    assert tracker.update(scene(40, 35, 24)[0]) is None
    view, truth = scene(40, 35, 24)
    tracker.init(view, truth)
    assert tracker.update(scene(42, 36, 24)[0]) is not None


@pytest.mark.parametrize("side", [15, 40])
def test_reports_a_subject_that_disappears(side: int) -> None:
    tracker = start(side)
    assert tracker.update(scene(32, 31, side)[0]) is not None
    assert tracker.update(scene(32, 31, side, show=False)[0]) is None
    assert not tracker.active


@pytest.mark.parametrize("detect_thresh", [0.2, 0.0])
def test_fails_before_the_box_leaves_the_image(detect_thresh: float) -> None:
    # At 0.2 KCF's response gives out first; at 0.0 only the visible-fraction guard stops it.
    side = 20
    tracker = start(side, x=90, y=50, kind="kcf", detect_thresh=detect_thresh)
    for x in range(94, 140, 4):
        view, truth = scene(x, 50, side)
        box = tracker.update(view)
        if box is None:
            break
        assert 0.0 <= box[0] < box[2] <= SIZE and 0.0 <= box[1] < box[3] <= SIZE
        assert iou(box, truth) > 0.5
    else:
        pytest.fail("kept tracking a subject that left the image")
    assert x + side / 2 <= SIZE + 4  # stopped about when half the subject was out
    if detect_thresh == 0.0:
        assert tracker.failure and "inside the image" in tracker.failure


def test_follows_a_subject_that_changes_appearance() -> None:
    # The orbiting drone sees the subject turn and its lighting change: the default t_tr must
    # not mistake that for occlusion.
    side = 24
    tracker = start(side, max_updates=15)
    for k in range(1, 16):
        view, truth = scene(30 + 2 * k, 30 + k, side)
        patch = subject(side)
        turn = cv2.getRotationMatrix2D((side / 2, side / 2), 12 * k, 1 - 0.02 * k)
        patch = cv2.warpAffine(patch, turn, (side, side), borderValue=(220, 40, 40))
        patch = (patch * (1 - 0.03 * k)).astype(np.uint8)
        x0, y0 = int(truth[0]), int(truth[1])
        view[y0 : y0 + side, x0 : x0 + side] = patch
        box = tracker.update(view)
        assert box is not None, f"lost at frame {k}: {tracker.failure}"
        assert iou(box, truth) > 0.5


def test_a_jump_guard_stops_a_relock() -> None:
    # With a tiny max_jump, an ordinary move of 3 px counts as a jump.
    tracker = start(24, max_jump=0.01)
    assert tracker.update(scene(33, 30, 24)[0]) is None
    assert tracker.failure and "jumped" in tracker.failure


@pytest.mark.parametrize(
    "box",
    [
        [math.nan, 10, 30, 30],
        [10, 10, math.inf, 30],
        [30, 10, 10, 30],  # negative width
        [10, 30, 30, 30],  # zero height
        [140, 10, 160, 30],  # right of the image
        [-50, -50, -20, -20],  # above and left of it
        [10, 10, 30],
    ],
)
def test_rejects_malformed_boxes(box: list[float]) -> None:
    tracker = start(24)
    with pytest.raises(BoxError):
        tracker.init(scene(30, 30, 24)[0], box)
    assert tracker.active  # a rejected label leaves the earlier track alone


def test_update_without_a_track_returns_none() -> None:
    tracker = Tracker()
    assert not tracker.active
    assert tracker.box is None
    assert tracker.update(scene(30, 30, 24)[0]) is None
    tracker = start(24)
    tracker.reset()
    assert not tracker.active
    assert tracker.update(scene(30, 30, 24)[0]) is None


def test_a_box_too_small_to_track_leaves_the_tracker_inactive() -> None:
    tracker = Tracker()
    tracker.init(scene(30, 30, 24)[0], [30, 30, 33, 60])
    assert not tracker.active
    assert tracker.failure and "min_box_size" in tracker.failure
    assert tracker.update(scene(30, 30, 24)[0]) is None


def test_rejects_bad_views() -> None:
    tracker = start(24)
    with pytest.raises(ValueError, match="uint8"):
        tracker.update(scene(30, 30, 24)[0].astype(np.float32))
    with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
        tracker.update(np.zeros((SIZE, SIZE), np.uint8))
    with pytest.raises(ValueError, match="track began"):
        tracker.update(np.zeros((64, 64, 3), np.uint8))


@pytest.mark.parametrize(
    "config",
    [
        {"detect_thresh": 1.5},
        {"interp_factor": 0.0},
        {"min_box_size": 0.5},
        {"min_box_size": 20.0, "min_template_size": 10.0},
        {"max_upscale": 0},
        {"max_jump": 0.0},
        {"min_visible_fraction": 0.0},
        {"kind": "mosse"},
        {"psr_threshold": -0.1},
        {"nano_min_score": 1.5},
        {"max_updates": 0},
        {"appearance": "hog"},
        {"min_appearance": 1.5},
        {"max_scale_step": 0.9},
        {"max_scale_step": 2.0, "max_scale_total": 1.5},
        {"part_min_score": 1.5},
        {"part_cover": 0.0},
        {"part_max_scale": 0.5},
        {"part_offset": 0.5},
    ],
)
def test_config_validation(config: dict[str, object]) -> None:
    with pytest.raises(ValueError):
        TrackerConfig(**config)


# --- Backends and label checks on rendered orbits and the real photo ring ---------------------

RING = Path("/work/shared/data/rings/dino_ring")


@pytest.fixture(scope="module")
def orbit() -> tuple[np.ndarray, np.ndarray]:
    """A rendered orbit's views and subject boxes (NaN rows: subject not visible)."""
    from scenes.scene import render_orbit
    from scenes.world import SceneConfig

    space = render_orbit(SceneConfig(), 7001).space
    return space.views, space.boxes


@pytest.fixture(scope="module")
def ring() -> tuple[np.ndarray, np.ndarray]:
    """The real photo ring at the trainee's 128 px."""
    if not RING.is_dir():
        pytest.skip(f"{RING} is not on this machine")
    from orbit.coco import read_space
    from orbit.space import square_resized

    space = square_resized(read_space(RING), 128)
    return space.views, space.boxes


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("source", ["orbit", "ring"])
def test_each_backend_follows_a_box_to_the_next_view(
    kind: str, source: str, request: pytest.FixtureRequest
) -> None:
    views, boxes = request.getfixturevalue(source)
    tracker = Tracker(TrackerConfig(kind=kind))
    tracker.init(views[1], boxes[1])
    box = tracker.update(views[2])
    assert box is not None, tracker.failure
    assert iou(box, boxes[2]) > 0.5
    assert tracker.active


@pytest.mark.parametrize("kind", ["csrt", "nano"])
def test_scaling_backends_follow_a_shrinking_subject(
    kind: str, ring: tuple[np.ndarray, np.ndarray]
) -> None:
    # The drone backing off: the view zoomed out about its centre, 6% a step. KCF keeps the
    # operator's size; CSRT and Nano must shrink the box with the subject.
    views, boxes = ring
    tracker = Tracker(TrackerConfig(kind=kind))
    tracker.init(views[0], boxes[0])
    for k in range(1, 6):
        zoom = 0.94**k
        warp = cv2.getRotationMatrix2D((SIZE / 2, SIZE / 2), 0.0, zoom)
        view = cv2.warpAffine(views[0], warp, (SIZE, SIZE))
        truth = (boxes[0] - SIZE / 2) * zoom + SIZE / 2
        box = tracker.update(view)
        assert box is not None, f"lost at step {k}: {tracker.failure}"
    assert iou(box, truth) > 0.6
    assert (box[2] - box[0]) < 0.9 * (boxes[0][2] - boxes[0][0])


def blanked(view: np.ndarray, box: np.ndarray) -> np.ndarray:
    """``view`` with the subject's box painted over in the colour of the ground around it."""
    out = view.copy()
    x0, y0, x1, y1 = (round(float(v)) for v in box)
    around = np.concatenate([view[max(0, y0 - 8) : y0, x0:x1], view[y1 : y1 + 8, x0:x1]])
    out[y0:y1, x0:x1] = np.median(around.reshape(-1, 3), axis=0).astype(np.uint8)
    return out


def test_appearance_check_ends_a_track_moved_off_the_subject(
    orbit: tuple[np.ndarray, np.ndarray],
) -> None:
    views, boxes = orbit
    gone = blanked(views[1], boxes[1])
    # With its own score threshold off, Nano hands out a box on the empty ground...
    unchecked = Tracker(TrackerConfig(kind="nano", nano_min_score=0.0, appearance="none"))
    unchecked.init(views[0], boxes[0])
    assert unchecked.update(gone) is not None
    # ...which the appearance check refuses, and the track stays ended.
    tracker = Tracker(TrackerConfig(kind="nano", nano_min_score=0.0, appearance="hist"))
    tracker.init(views[0], boxes[0])
    assert tracker.update(views[1]) is not None
    tracker.init(views[0], boxes[0])
    assert tracker.update(gone) is None
    assert not tracker.active
    assert tracker.failure and "unlike the operator's box" in tracker.failure
    assert tracker.update(views[1]) is None
    # The default settings refuse it too.
    default = Tracker()
    default.init(views[0], boxes[0])
    assert default.update(gone) is None


@pytest.mark.parametrize("kind", KINDS)
def test_max_updates_ends_a_track(kind: str, ring: tuple[np.ndarray, np.ndarray]) -> None:
    views, boxes = ring
    tracker = Tracker(TrackerConfig(kind=kind, max_updates=3))
    tracker.init(views[0], boxes[0])
    for k in range(1, 4):
        box = tracker.update(views[k])
        assert box is not None, tracker.failure
        assert iou(box, boxes[k]) > 0.5
    assert tracker.update(views[4]) is None
    assert tracker.failure and "max_updates" in tracker.failure
    tracker.init(views[4], boxes[4])  # a new operator box starts the count again
    assert tracker.update(views[5]) is not None


@pytest.mark.parametrize("count_stays", [False, True])
def test_stays_use_up_a_track_only_when_counted(
    count_stays: bool, ring: tuple[np.ndarray, np.ndarray]
) -> None:
    views, boxes = ring
    tracker = Tracker(TrackerConfig(max_updates=3, count_stays=count_stays))
    tracker.init(views[0], boxes[0])
    # A hover: ten new frames of the operator's view. Every check runs on each of them.
    for _ in range(10):
        if tracker.update(views[0], moved=False) is None:
            break
    if count_stays:
        assert tracker.failure and "max_updates" in tracker.failure
        return
    assert tracker.active and tracker.age == 0.0, tracker.failure
    for k in range(1, 4):  # still a lap's worth (here 3) of moves to carry the box
        assert tracker.update(views[k]) is not None, tracker.failure
        assert tracker.age == pytest.approx(k / 3)
    assert tracker.update(views[4]) is None


def test_shape_check_ends_a_track_whose_box_changes_size(
    ring: tuple[np.ndarray, np.ndarray],
) -> None:
    views, boxes = ring
    tracker = Tracker(TrackerConfig(kind="nano", max_scale_step=1.0, max_scale_total=1.0))
    tracker.init(views[0], boxes[0])
    for k in range(1, 6):
        if tracker.update(views[k]) is None:
            break
    assert tracker.failure and ("scale changed" in tracker.failure or "aspect" in tracker.failure)


def test_missing_nano_model_names_the_file(tmp_path: Path) -> None:
    missing = tmp_path / "nanotrackv2_backbone_sim.onnx"
    with pytest.raises(FileNotFoundError, match=str(missing)):
        Tracker(TrackerConfig(kind="nano", nano_backbone=missing))
    Tracker(TrackerConfig(kind="kcf", nano_backbone=missing))  # only Nano reads the files


def test_a_reused_nano_tracker_matches_a_fresh_one(orbit: tuple[np.ndarray, np.ndarray]) -> None:
    # Tracker keeps one Nano network across labels; a new label must not inherit the old track.
    views, boxes = orbit
    reused = Tracker(TrackerConfig(kind="nano"))
    reused.init(views[5], boxes[5])
    for k in range(6, 9):
        reused.update(views[k])
    reused.init(views[1], boxes[1])
    fresh = Tracker(TrackerConfig(kind="nano"))
    fresh.init(views[1], boxes[1])
    for k in range(2, 5):
        a, b = reused.update(views[k]), fresh.update(views[k])
        assert (a is None) == (b is None)
        if a is not None and b is not None:
            np.testing.assert_allclose(a, b)


def test_vet_ends_a_track_on_a_part_of_a_detected_subject(
    ring: tuple[np.ndarray, np.ndarray],
) -> None:
    # The hazard it guards against: the operator boxes the visible part of a half-hidden
    # subject, and the tracker carries that small box onto views where the subject is whole.
    # The shipped detector sees the whole dinosaur on the ring's next view.
    from trainee.factory import make_detector

    views, boxes = ring
    detector = make_detector("fast")
    detector.reset(seed=0)
    detector.prepare(views[:2])
    seen = detector.detect([1])[0]
    assert len(seen) and seen.scores[0] >= 0.5 and iou(seen.boxes[0], boxes[1]) > 0.5
    x0, y0, x1, y1 = boxes[0]
    part = np.array([(x0 + x1) / 2, (y0 + y1) / 2, x1, y1])  # the lower right quarter
    for box, ends in ((part, True), (boxes[0], False)):
        tracker = Tracker()
        tracker.init(views[0], box)
        assert tracker.update(views[1]) is not None, tracker.failure
        reason = tracker.vet(seen.boxes, seen.scores)
        assert (reason is not None) == ends and tracker.active != ends
        if ends:
            assert tracker.failure == reason and "a part of the subject" in reason
            assert tracker.update(views[1]) is None  # ended like any failed track
    # An unsure detection, or the check turned off, leaves the part's track alone.
    for config, scores in (
        (TrackerConfig(), seen.scores * 0 + 0.4),
        (TrackerConfig(part_max_scale=math.inf), seen.scores),
    ):
        tracker = Tracker(config)
        tracker.init(views[0], part)
        assert tracker.update(views[1]) is not None
        assert tracker.vet(seen.boxes, scores) is None and tracker.active


def test_off_centre_is_the_larger_share_of_the_detection_s_size() -> None:
    detections = np.array([[0.0, 0.0, 40.0, 20.0], [10.0, 0.0, 50.0, 20.0]])
    centred, left_half, top_half = [10, 5, 30, 15], [0, 0, 20, 20], [10, 0, 30, 10]
    np.testing.assert_allclose(off_centre(np.array(centred), detections), [0.0, 0.25])
    np.testing.assert_allclose(off_centre(np.array(left_half), detections), [0.25, 0.5])
    np.testing.assert_allclose(off_centre(np.array(top_half), detections), [0.25, 0.25])


def test_vet_keeps_a_track_whose_detection_is_only_inflated_round_it(
    ring: tuple[np.ndarray, np.ndarray],
) -> None:
    # After many stays on one view the detector grows confident while its boxes keep the size
    # prior's inflation (on the drone-scale ring 1.5-1.7x the operator's box, centred on it).
    # That is the whole subject, not a part: the track goes on, unless part_offset is 0.
    views, boxes = ring
    tracker = Tracker()
    tracker.init(views[0], boxes[0])
    held = tracker.update(views[1])
    assert held is not None, tracker.failure
    centre, half = (held[:2] + held[2:]) / 2, (held[2:] - held[:2]) / 2
    inflated = np.concatenate([centre - 1.7 * half, centre + 1.7 * half])[None]
    shifted = inflated + np.array([1, 0, 1, 0]) * 0.6 * half[0]  # 0.18 of its width off
    score = np.array([0.9])
    assert tracker.vet(inflated, score) is None and tracker.active
    for config, detection in (
        (TrackerConfig(), shifted),
        (TrackerConfig(part_offset=0.0), inflated),
    ):
        tracker = Tracker(config)
        tracker.init(views[0], boxes[0])
        assert tracker.update(views[1]) is not None
        reason = tracker.vet(detection, score)
        assert reason is not None and "a part of the subject" in reason and not tracker.active

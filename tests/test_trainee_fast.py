"""The fast (cached-feature) and naive CenterNet trainees, trained for real on rendered scenes."""

import dataclasses

import numpy as np
import pytest
import torch

from scenes.world import SceneConfig
from tests.support.rendering import Rendered
from trainee.boxes import BoxError, iou_matrix
from trainee.detector import Detector
from trainee.fast import CenterNetConfig, CenterNetDetector, _Event, _Replay
from trainee.metrics import average_precision
from trainee.weights import WeightsError

SEEDS = (101, 202, 303)  # evaluation-range seeds: never used in pretraining


@pytest.fixture(scope="module")
def spaces(rendered: Rendered):
    return [rendered.space(SceneConfig(), s) for s in SEEDS]


@pytest.fixture(scope="module")
def detector() -> CenterNetDetector:
    torch.set_num_threads(2)
    return CenterNetDetector()


def ap(det: CenterNetDetector, space) -> float:
    return average_precision(det.detect(range(space.n_views)), space.boxes)


def train_orbit(det: CenterNetDetector, space, rounds: int) -> None:
    for i in range(rounds):
        v = i % space.n_views
        det.training_round(v, space.box(v))


def test_it_is_a_detector(detector: CenterNetDetector) -> None:
    assert isinstance(detector, Detector)


def test_rounds_on_the_true_boxes_raise_ap_substantially(detector, spaces) -> None:
    gains = []
    for seed, space in zip(SEEDS, spaces, strict=True):
        detector.reset(seed)
        detector.prepare(space.views)
        before = ap(detector, space)
        train_orbit(detector, space, 60)
        gains.append(ap(detector, space) - before)
    # The base model is a generic objectness detector (P_0 ~ 0.1); two laps of true labels
    # take it to ~0.9. Each scene must gain a lot, not just on average.
    assert min(gains) > 0.3, gains
    assert np.mean(gains) > 0.45, gains


def test_training_on_a_wrong_box_lowers_ap(detector, spaces, rendered: Rendered) -> None:
    space = spaces[0]
    orbit = rendered.orbit(SceneConfig(), SEEDS[0])
    detector.reset(1)
    detector.prepare(space.views)
    train_orbit(detector, space, 30)
    trained = ap(detector, space)
    # Label an obstacle as the subject on every view where one is visible, once per view, so
    # that no true label is left in the per-view replay.
    obstacles = [
        [
            orbit.object_boxes[v, k]
            for k in range(1, len(orbit.scene.objects))
            if not np.isnan(orbit.object_boxes[v, k, 0])
            and orbit.object_boxes[v, k, 2] - orbit.object_boxes[v, k, 0] >= 6
        ]
        for v in range(30)
    ]
    wrong = [(v, boxes[0]) for v, boxes in enumerate(obstacles) if boxes]
    assert len(wrong) >= 20
    for _ in range(2):
        for v, box in wrong:
            detector.training_round(v, box)
    assert ap(detector, space) < trained - 0.2


def test_negative_rounds_suppress_detections(detector, spaces) -> None:
    space = spaces[1]
    detector.reset(2)
    detector.prepare(space.views)
    before = sum(d.scores.sum() for d in detector.detect(range(30)))
    for v in range(30):
        detector.training_round(v, None)
    after = sum(d.scores.sum() for d in detector.detect(range(30)))
    assert after < 0.7 * before  # the output layer alone: no box yet, so the hidden layer waits


def test_hidden_layer_waits_for_probe_steps_with_a_box(spaces) -> None:
    """LP-FT: rounds without a box, then the first ``probe_steps`` steps with one, leave the
    hidden layer as it was; the step after them moves it."""
    space = spaces[0]
    det = CenterNetDetector(CenterNetConfig(probe_steps=6, steps_per_round=2))
    det.reset(0)
    det.prepare(space.views)
    hidden = det.head.hidden.weight.detach().clone()
    output = det.head.heatmap.weight.detach().clone()
    det.training_round(1, None)
    labelled = next(v for v in range(30) if not np.isnan(space.boxes[v, 0]))
    for _ in range(3):
        det.training_round(labelled, space.boxes[labelled])
    assert torch.equal(det.head.hidden.weight, hidden)
    assert not torch.equal(det.head.heatmap.weight, output)
    det.training_round(labelled, space.boxes[labelled])
    assert not torch.equal(det.head.hidden.weight, hidden)


def test_same_seed_same_training(detector, spaces) -> None:
    space = spaces[2]
    curves = []
    for _ in range(2):
        detector.reset(7)
        detector.prepare(space.views)
        curve = []
        for v in (0, 5, 5, 9, 20):
            detector.training_round(v, space.box(v))
            curve.append(ap(detector, space))
        curves.append(curve)
    assert curves[0] == curves[1]


@pytest.mark.slow
def test_per_view_replay_keeps_the_labels_through_many_rounds_elsewhere(spaces) -> None:
    """Five labelled views, then 40 "no subject" rounds on one obstructed view (a drone that
    stays and asks there): a replay of the last 16 events holds only those negatives and the
    subject fades everywhere; one event per view keeps replaying the five labels."""
    final = {}
    for keep, size in (("recent", 16), ("per_view", 30)):
        det = CenterNetDetector(CenterNetConfig(replay_keep=keep, replay_size=size))
        final[keep] = []
        for seed, space in zip(SEEDS, spaces, strict=True):
            det.reset(seed)
            det.prepare(space.views)
            for v in range(0, 30, 6):
                det.training_round(v, space.box(v))
            for _ in range(40):
                det.training_round(3, None)
            final[keep].append(ap(det, space))
    assert min(final["per_view"]) > 0.7, final
    # real-image base model, hidden layer held for 20 boxed steps: mean 0.88 against 0.18
    # (0.93 against 0.64 with it free from the first box; the render-only one faded further)
    assert np.mean(final["per_view"]) > np.mean(final["recent"]) + 0.2, final


def branch(det: CenterNetDetector, box: bool) -> list[torch.Tensor]:
    """A copy of one branch of the head (the box-size one, or the heatmap's)."""
    return [t.clone() for t in det.head.branch(box)]


def test_box_branch_waits_for_enough_views_with_boxes(spaces) -> None:
    """The heatmap branch learns from the first label; the box branch keeps the pretrained
    weights until the replay holds boxes on ``box_views`` views ("not visible" answers do not
    count), then learns too."""
    space = spaces[0]
    visible = [v for v in range(30) if space.box(v) is not None]
    hidden = next(v for v in range(30) if space.box(v) is None)
    det = CenterNetDetector(CenterNetConfig(box_views=3))
    det.reset(3)
    det.prepare(space.views)
    box0, heat0 = branch(det, box=True), branch(det, box=False)

    def moved(now: list[torch.Tensor], then: list[torch.Tensor]) -> float:
        return max(float((a - b).abs().max()) for a, b in zip(now, then, strict=True))

    for v in (visible[0], hidden, visible[1], visible[1]):
        det.training_round(v, space.box(v))
        assert moved(branch(det, box=True), box0) == 0.0
    assert moved(branch(det, box=False), heat0) > 1e-3
    det.training_round(visible[2], space.box(visible[2]))
    assert moved(branch(det, box=True), box0) > 1e-4


def subject_iou(det: CenterNetDetector, space, views) -> float:
    """Mean IoU with the subject's box of the best detection centred on it, over ``views``
    where the subject is visible and some detection is centred on it: how well boxes fit."""
    fits = []
    for v, d in zip(views, det.detect(list(views)), strict=True):
        g = space.box(v)
        if g is None or not len(d.boxes):
            continue
        c = (d.boxes[:, :2] + d.boxes[:, 2:]) / 2
        on = (c[:, 0] > g[0]) & (c[:, 0] < g[2]) & (c[:, 1] > g[1]) & (c[:, 1] < g[3])
        if on.any():
            fits.append(float(iou_matrix(d.boxes[on], g[None]).max()))
    return float(np.mean(fits))


@pytest.mark.slow
def test_sizes_learnt_from_one_view_fit_the_other_views_worse(spaces) -> None:
    """One labelled view and 60 rounds on it (the sparse labelling the agent is for): a box
    branch trained on those rounds fits that view's size, and on the other 29 views its
    boxes on the subject overlap the truth less than the pretrained size regression's."""
    fit = {}
    for needed in (0, CenterNetConfig().box_views):
        det = CenterNetDetector(CenterNetConfig(box_views=needed))
        fit[needed] = []
        for seed, space in zip(SEEDS, spaces, strict=True):
            det.reset(seed)
            det.prepare(space.views)
            view = next(v for v in range(30) if space.box(v) is not None)
            for _ in range(60):
                det.training_round(view, space.box(view))
            fit[needed].append(subject_iou(det, space, [v for v in range(30) if v != view]))
    assert np.mean(fit[CenterNetConfig().box_views]) > np.mean(fit[0]) + 0.03, fit


def scaled(space, factor: float):
    """``space`` with every subject box scaled by ``factor`` about its centre (clipped): the
    boxes of an operator who draws them looser (or tighter) than the base model would."""
    boxes = space.boxes.copy()
    centre, half = (boxes[:, :2] + boxes[:, 2:]) / 2, (boxes[:, 2:] - boxes[:, :2]) / 2 * factor
    side = space.views.shape[1]
    boxes = np.clip(np.concatenate([centre - half, centre + half], axis=1), 0, side)
    return dataclasses.replace(space, boxes=boxes)


@pytest.mark.slow
def test_one_box_sets_the_scale_of_every_detection(spaces) -> None:
    """An operator whose boxes are 1.6x the subject's tight box: after one label (20 rounds on
    it) the detections on the other views take that scale (``size_from_label``), where the
    base sizes alone stay at the tight scale and mostly miss IoU 0.5."""
    fit = {}
    for follow in (True, False):
        det = CenterNetDetector(CenterNetConfig(size_from_label=follow))
        fit[follow] = []
        for seed, space in zip(SEEDS, spaces, strict=True):
            loose = scaled(space, 1.6)
            det.reset(seed)
            det.prepare(space.views)
            view = next(v for v in range(30) if loose.box(v) is not None)
            for _ in range(20):
                det.training_round(view, loose.box(view))
            fit[follow].append(subject_iou(det, loose, [v for v in range(30) if v != view]))
    assert all(a > b + 0.05 for a, b in zip(fit[True], fit[False], strict=True)), fit
    assert np.mean(fit[True]) > 0.6, fit


@pytest.mark.slow
def test_the_size_prior_fits_the_subject_better_than_the_head_branch(spaces) -> None:
    """Sizes held (one labelled view, 60 rounds on it; and two laps of labels with
    ``box_views`` above the number of views): the size prior's boxes on the subject overlap the
    truth more than the head's own pretrained box branch's, on every scene."""
    for labelled in ("one view", "all round"):
        fit = {}
        for prior in (True, False):
            det = CenterNetDetector(CenterNetConfig(box_views=31, size_prior=prior))
            fit[prior] = []
            for seed, space in zip(SEEDS, spaces, strict=True):
                det.reset(seed)
                det.prepare(space.views)
                if labelled == "one view":
                    view = next(v for v in range(30) if space.box(v) is not None)
                    for _ in range(60):
                        det.training_round(view, space.box(view))
                else:
                    train_orbit(det, space, 60)
                fit[prior].append(subject_iou(det, space, range(30)))
        assert all(a > b for a, b in zip(fit[True], fit[False], strict=True)), (labelled, fit)


def test_replay_keeps_the_latest_event_of_each_recent_view() -> None:
    def event(tag: float) -> _Event:
        return _Event(torch.full((1, 1), tag), [np.zeros((0, 4))])

    per_view, recent = _Replay(4, per_view=True), _Replay(4, per_view=False)
    for i, view in enumerate((0, 0, 1, 0, 2)):
        per_view.add(view, event(i))
        recent.add(view, event(i))
    # view 0's latest event (3) replaced its earlier two and moved behind view 1's
    assert [float(e.inputs) for e in per_view.events()] == [2.0, 3.0, 4.0]
    assert [float(e.inputs) for e in recent.events()] == [1.0, 2.0, 3.0, 4.0]
    for view in (5, 6):
        per_view.add(view, event(view))
    assert [float(e.inputs) for e in per_view.events()] == [3.0, 4.0, 5.0, 6.0]  # size 4
    image = np.zeros((8, 8, 3), dtype=np.uint8)
    per_view.add(image, event(7))
    per_view.add(image, event(8))  # frames of the flight path have no index: each is kept
    assert [float(e.inputs) for e in per_view.events()] == [5.0, 6.0, 7.0, 8.0]
    copied = per_view.copy()
    per_view.add(9, event(9))
    assert len(copied.events()) == 4 and float(copied.events()[-1].inputs) == 8.0
    empty = _Replay(0, per_view=True)
    empty.add(1, event(1))
    assert len(empty) == 0


def test_restore_undoes_rounds_replay_included(detector, spaces) -> None:
    space = spaces[1]
    detector.reset(5)
    detector.prepare(space.views)
    for v in (0, 4, 8):
        detector.training_round(v, space.box(v))
    state = detector.snapshot()
    curves = []
    for _ in range(2):
        detector.restore(state)
        curve = []
        for v in (12, 12, 16):
            detector.training_round(v, space.box(v))
            curve.append(ap(detector, space))
        curves.append(curve)
    assert curves[0] == curves[1]


def test_reset_restores_the_base_model(detector, spaces) -> None:
    space = spaces[0]
    detector.reset(3)
    detector.prepare(space.views)
    base = ap(detector, space)
    train_orbit(detector, space, 10)
    detector.reset(3)
    detector.prepare(space.views)
    assert ap(detector, space) == base


def test_flight_path_trains_on_images_not_indices(detector, spaces) -> None:
    space = spaces[0]
    detector.reset(4)
    detector.prepare(space.views)
    before = ap(detector, space)
    for i in range(40):
        v = i % 30
        detector.training_round(space.views[v], space.box(v))
    assert ap(detector, space) > before + 0.3
    dets = detector.detect([space.views[0]], threshold=0.3)
    assert len(dets) == 1 and np.all(dets[0].scores >= 0.3)


def test_naive_mode_trains_the_whole_network(spaces) -> None:
    torch.set_num_threads(2)
    naive = CenterNetDetector(CenterNetConfig(mode="full"))
    space = spaces[0]
    naive.reset(5)
    naive.prepare(space.views)
    first = next(naive.backbone.parameters()).detach().clone()
    before = ap(naive, space)
    train_orbit(naive, space, 20)
    assert not torch.equal(first, next(naive.backbone.parameters()))
    assert ap(naive, space) > before + 0.2


@pytest.mark.parametrize(
    "box", [[np.nan, 1, 5, 5], [10, 10, 5, 20], [-50, -50, -10, -10], [0, 0, 500, 20]]
)
def test_malformed_boxes_are_rejected_and_nothing_is_trained(detector, spaces, box) -> None:
    space = spaces[0]
    detector.reset(6)
    detector.prepare(space.views)
    head = [p.detach().clone() for p in detector.head.parameters()]
    with pytest.raises(BoxError):
        detector.training_round(0, np.array(box, dtype=float))
    assert all(torch.equal(a, b) for a, b in zip(head, detector.head.parameters(), strict=True))


def test_unprepared_and_out_of_range_views_are_clear_errors() -> None:
    det = CenterNetDetector(CenterNetConfig(weights="random"))
    with pytest.raises(RuntimeError, match="prepare"):
        det.detect([0])
    det.prepare(np.zeros((3, 64, 64, 3), dtype=np.uint8))
    with pytest.raises(IndexError, match="view 5"):
        det.training_round(5, None)


def test_bad_weights_files_are_named(tmp_path) -> None:
    with pytest.raises(WeightsError, match="not found"):
        CenterNetDetector(CenterNetConfig(weights=str(tmp_path / "none.pt")))
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"garbage")
    with pytest.raises(WeightsError, match=r"junk\.pt"):
        CenterNetDetector(CenterNetConfig(weights=str(junk)))
    other = tmp_path / "other.pt"
    torch.save({"something": torch.zeros(3)}, other)
    with pytest.raises(WeightsError, match="not a Curiosity CenterNet checkpoint"):
        CenterNetDetector(CenterNetConfig(weights=str(other)))


@pytest.mark.parametrize(
    ("field", "value", "named"),
    [
        ("mode", "turbo", "mode"),
        ("replay_keep", "oldest", "replay_keep"),
        ("replay_size", -1, "replay_size"),
        ("lr", 0.0, "lr"),
        ("copies", 0, "copies"),
        ("box_views", -1, "box_views"),
    ],
)
def test_bad_configs_are_refused_by_name(field, value, named) -> None:
    with pytest.raises(ValueError, match=named):
        CenterNetConfig(**{field: value})

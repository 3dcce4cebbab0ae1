"""The fast (cached-feature) and naive CenterNet trainees, trained for real on rendered scenes."""

import numpy as np
import pytest
import torch

from sitl.scene import render_orbit, render_space
from sitl.world import SceneConfig
from trainee.boxes import BoxError
from trainee.detector import Detector
from trainee.fast import CenterNetConfig, CenterNetDetector
from trainee.metrics import average_precision
from trainee.weights import WeightsError

SEEDS = (101, 202, 303)  # evaluation-range seeds: never used in pretraining


@pytest.fixture(scope="module")
def spaces():
    return [render_space(SceneConfig(), s) for s in SEEDS]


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


def test_training_on_a_wrong_box_lowers_ap(detector, spaces) -> None:
    space = spaces[0]
    orbit = render_orbit(SceneConfig(), SEEDS[0])
    detector.reset(1)
    detector.prepare(space.views)
    train_orbit(detector, space, 30)
    trained = ap(detector, space)
    # Label an obstacle as the subject on every view where one is visible.
    wrong = [
        (v, orbit.object_boxes[v, k])
        for v in range(30)
        for k in range(1, len(orbit.scene.objects))
        if not np.isnan(orbit.object_boxes[v, k, 0])
        and orbit.object_boxes[v, k, 2] - orbit.object_boxes[v, k, 0] >= 6
    ][:30]
    assert len(wrong) >= 20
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
    assert after < 0.5 * before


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

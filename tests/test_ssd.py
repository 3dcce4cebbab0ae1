"""The SSD trainee must learn from a label, detect sanely and return to P_0 on reset.

Each gradient step through VGG16 costs about a second on a CPU, so one detector is shared by
the module and every test uses as few steps as can show its point.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from trainee.boxes import BoxError
from trainee.detector import Detections, Detector
from trainee.ssd import SSDConfig, SSDDetector, WeightsError

BOX = np.array([40.0, 30.0, 90.0, 80.0])


def _scene(size: int = 128) -> np.ndarray:
    image = np.full((size, size, 3), 90, dtype=np.uint8)
    image[30:80, 40:90] = (220, 40, 30)
    return image


@pytest.fixture(scope="module")
def detector() -> SSDDetector:
    torch.set_num_threads(2)
    torch.manual_seed(0)
    return SSDDetector(SSDConfig(augmented_copies=1))


def _snapshot(model: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


def _assert_state_equal(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> None:
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key


def test_is_a_detector(detector: SSDDetector) -> None:
    assert isinstance(detector, Detector)


@pytest.mark.slow
def test_loss_falls_and_detections_are_well_formed(detector: SSDDetector) -> None:
    detector.reset()
    image = _scene()
    detector.prepare(image[None])
    losses = [detector.training_round(0, BOX) for _ in range(6)]
    assert all(np.isfinite(losses))
    assert np.mean(losses[-2:]) < np.mean(losses[:2])

    views = [0, _scene(96), np.zeros((150, 110, 3), dtype=np.uint8)]
    results = detector.detect(views)
    assert len(results) == 3
    for result, view in zip(results, views, strict=True):
        height, width = (image if isinstance(view, int) else view).shape[:2]
        assert isinstance(result, Detections)
        assert result.boxes.shape == (len(result), 4) and result.boxes.dtype == np.float64
        assert result.scores.dtype == np.float64
        assert np.all((result.scores >= 0.0) & (result.scores <= 1.0))
        assert np.all(np.diff(result.scores) <= 0.0)
        assert np.all(result.boxes[:, 0::2] >= 0.0) and np.all(result.boxes[:, 0::2] <= width)
        assert np.all(result.boxes[:, 1::2] >= 0.0) and np.all(result.boxes[:, 1::2] <= height)
        assert np.all(result.boxes[:, 2:] >= result.boxes[:, :2])
    high = detector.detect([0], threshold=0.2)[0]
    assert np.all(high.scores >= 0.2)


@pytest.mark.slow
def test_reset_restores_initial_weights(detector: SSDDetector) -> None:
    detector.reset()
    initial = _snapshot(detector.model)
    detector.training_round(_scene(), BOX)
    trained = _snapshot(detector.model)
    assert any(not torch.equal(initial[k], trained[k]) for k in initial)
    detector.reset()
    _assert_state_equal(_snapshot(detector.model), initial)


@pytest.mark.slow
def test_negative_round_trains(detector: SSDDetector) -> None:
    # Stock torchvision gives an image without boxes zero loss; ours must still learn from it.
    detector.reset()
    before = _snapshot(detector.model)
    loss = detector.training_round(_scene(), None)
    assert np.isfinite(loss) and loss > 0.0
    after = _snapshot(detector.model)
    assert any(not torch.equal(before[k], after[k]) for k in before)


def test_malformed_box_raises(detector: SSDDetector) -> None:
    image = _scene()
    with pytest.raises(BoxError):
        detector.training_round(image, np.array([50.0, 50.0, 40.0, 60.0]))
    with pytest.raises(BoxError):
        detector.training_round(image, np.array([0.0, 0.0, np.nan, 10.0]))
    with pytest.raises(BoxError):
        detector.training_round(image, np.array([200.0, 200.0, 250.0, 250.0]))


@pytest.mark.slow
def test_bad_weights_raise_naming_the_file(tmp_path: Path, detector: SSDDetector) -> None:
    missing = tmp_path / "missing.pt"
    with pytest.raises(WeightsError, match=r"missing\.pt"):
        SSDDetector(SSDConfig(weights=str(missing)))

    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint")
    with pytest.raises(WeightsError, match=r"garbage\.pt"):
        SSDDetector(SSDConfig(weights=str(garbage)))

    not_a_state = tmp_path / "list.pt"
    torch.save([1, 2, 3], not_a_state)
    with pytest.raises(WeightsError, match=r"list\.pt"):
        SSDDetector(SSDConfig(weights=str(not_a_state)))

    wrong_keys = tmp_path / "wrong.pt"
    torch.save({"head.weight": torch.zeros(3)}, wrong_keys)
    with pytest.raises(WeightsError, match=r"wrong\.pt.*2-class"):
        SSDDetector(SSDConfig(weights=str(wrong_keys)))


@pytest.mark.slow
def test_weights_round_trip(tmp_path: Path, detector: SSDDetector) -> None:
    detector.reset()
    path = tmp_path / "base.pt"
    torch.save({"state_dict": detector.model.state_dict()}, path)
    loaded = SSDDetector(SSDConfig(weights=str(path), seed=1))
    _assert_state_equal(_snapshot(loaded.model), _snapshot(detector.model))

"""The cross-view consistency loss of pretraining and the batches it needs."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from trainee.pretrain import (
    PretrainConfig,
    PretrainData,
    _view_pairs,
    consistency_loss,
    pretrain,
)


def test_view_pairs_are_two_distinct_views_of_one_scene() -> None:
    scenes = np.repeat(np.arange(6), 30)
    idx = _view_pairs(np.random.default_rng(0), scenes, 4)
    pairs = idx.reshape(4, 2)
    assert len(set(scenes[pairs[:, 0]])) == 4  # four different scenes
    assert (scenes[pairs[:, 0]] == scenes[pairs[:, 1]]).all()
    assert (pairs[:, 0] != pairs[:, 1]).all()


def test_consistency_loss_by_hand() -> None:
    # Three unit vectors; 0 and 1 are one instance, 2 is alone (an anchor without a positive).
    e = torch.nn.functional.normalize(torch.tensor([[1.0, 0.0], [0.6, 0.8], [0.0, 1.0]]), dim=1)
    t = 0.5
    sims = (e @ e.t() / t).numpy()

    def term(i: int, j: int) -> float:
        others = [k for k in range(3) if k != i]
        return sims[i, j] - math.log(sum(math.exp(sims[i, k]) for k in others))

    expected = -(term(0, 1) + term(1, 0)) / 2
    got = float(consistency_loss(e, torch.tensor([7, 7, 9]), t))
    assert got == pytest.approx(expected, rel=1e-5)


def test_consistency_loss_prefers_aligned_instances_and_is_zero_without_pairs() -> None:
    points = torch.tensor([[1.0, 0.0], [1.0, 0.1], [0.0, 1.0], [0.1, 1.0]])
    a = torch.nn.functional.normalize(points)
    aligned = float(consistency_loss(a, torch.tensor([0, 0, 1, 1]), 0.1))
    crossed = float(consistency_loss(a, torch.tensor([0, 1, 0, 1]), 0.1))
    assert aligned < crossed
    assert float(consistency_loss(a, torch.tensor([0, 1, 2, 3]), 0.1)) == 0.0


def _toy_data(n_scenes: int = 4, views: int = 3) -> PretrainData:
    rng = np.random.default_rng(0)
    images = rng.integers(0, 255, (n_scenes * views, 64, 64, 3), dtype=np.uint8)
    boxes = [np.array([[8.0, 8.0, 30.0, 30.0], [36.0, 30.0, 60.0, 58.0]])] * len(images)
    scenes = np.repeat(np.arange(n_scenes), views)
    return PretrainData(
        images,
        boxes,
        kinds=[np.array([0, 1])] * len(images),
        colours=[np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])] * len(images),
        instances=[np.array([2 * s, 2 * s + 1]) for s in scenes],
        scenes=scenes,
    )


def test_pretraining_with_the_consistency_loss_takes_real_steps() -> None:
    torch.manual_seed(0)
    config = PretrainConfig(steps=3, batch_size=4, view_weight=1.0)
    _, _, summary = pretrain(_toy_data(), config)
    assert summary["steps"] == 3
    assert math.isfinite(summary["final_view_loss"]) and summary["final_view_loss"] > 0.0


def test_bad_pretraining_configs_are_refused() -> None:
    with pytest.raises(ValueError, match="pairs views"):
        PretrainConfig(batch_size=5, view_weight=0.5)
    with pytest.raises(ValueError, match="temperature"):
        PretrainConfig(temperature=0.0)
    with pytest.raises(ValueError, match="2 scenes per batch"):
        pretrain(_toy_data(n_scenes=1), PretrainConfig(steps=1, batch_size=4, view_weight=1.0))


def test_consistency_loss_needs_instances() -> None:
    data = _toy_data()
    bare = PretrainData(data.images, data.boxes, data.kinds, data.colours)
    with pytest.raises(ValueError, match="instances and scenes"):
        pretrain(bare, PretrainConfig(steps=1, batch_size=4, view_weight=1.0))

"""The size prior: what it reads, what it is fitted to, and how the fast trainee uses it."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from scenes.pretraining import PretrainDataConfig, add_size_prior
from scenes.scene import render_orbit
from scenes.world import SceneConfig
from tests.support.rendering import Rendered
from trainee.backbone import FEATURES, Backbone
from trainee.centernet import (
    Head,
    channels_last,
    decode,
    make_targets,
    to_tensor,
)
from trainee.fast import CenterNetConfig, CenterNetDetector
from trainee.size_prior import (
    SizePrior,
    SizePriorConfig,
    centre_samples,
    fit_size_prior,
    neighbourhoods,
)
from trainee.weights import BUILTIN, WeightsError, load_centernet, load_size_prior, save_centernet


def test_each_cell_reads_its_3x3_neighbourhood_only() -> None:
    torch.manual_seed(0)
    prior = SizePrior(hidden=8)
    features = torch.randn(1, 5, 6, FEATURES)
    before = prior(features)
    assert before.shape == (1, 5, 6, 4)
    poked = features.clone()
    poked[0, 2, 2] += 1.0  # one cell (row 2, column 2)
    changed = (prior(poked) - before).abs().amax(-1)[0] > 0
    rows, cols = np.nonzero(changed.numpy())
    assert set(zip(rows.tolist(), cols.tolist(), strict=True)) == {
        (r, c) for r in (1, 2, 3) for c in (1, 2, 3)
    }
    # Border cells see zeros beyond the edge: the corner's neighbourhood holds 4 real cells.
    corner = neighbourhoods(features)[0, 0, 0].view(FEATURES, 9)
    assert (corner.abs().sum(0) > 0).tolist() == [
        False, False, False, False, True, True, False, True, True,
    ]  # fmt: skip


def test_centre_samples_are_the_head_targets_at_object_centres() -> None:
    torch.manual_seed(0)
    backbone = Backbone().eval()
    images = np.random.default_rng(0).integers(0, 255, (2, 64, 64, 3), dtype=np.uint8)
    boxes = [np.array([[4.0, 6.0, 30.0, 20.0], [40.0, 40.0, 60.0, 63.0]]), np.zeros((0, 4))]
    inputs, targets = centre_samples(backbone, images, boxes)
    assert inputs.shape == (2, 9 * FEATURES) and targets.shape == (2, 4)
    with torch.no_grad():
        cells = neighbourhoods(channels_last(backbone(to_tensor(images))))
    _, reg, _ = make_targets(boxes, (8, 8))
    # The first box's centre (17, 13) is in cell (column 2, row 1); the second's in (6, 6).
    torch.testing.assert_close(inputs[0], cells[0, 1, 2])
    torch.testing.assert_close(targets[1], reg[0, 6, 6])
    assert targets[0, 0] == pytest.approx(np.log(26 / 8))


@pytest.fixture(scope="module")
def base() -> tuple[Backbone, Head]:
    backbone, head = Backbone(), Head()
    load_centernet(backbone, head)
    return backbone.eval(), head


def _samples(backbone: Backbone, seeds: range) -> tuple[torch.Tensor, torch.Tensor]:
    pairs = []
    for seed in seeds:
        orbit = render_orbit(SceneConfig(), seed)
        boxes = [b[~np.isnan(b[:, 0])] for b in orbit.object_boxes]
        pairs.append(centre_samples(backbone, orbit.space.views, boxes))
    return torch.cat([p[0] for p in pairs]), torch.cat([p[1] for p in pairs])


@pytest.mark.slow
def test_fitting_learns_sizes_that_hold_on_other_scenes(base) -> None:
    """Real gradient steps on the base backbone's features of four rendered scenes: the fitted
    prior sizes the objects of two other scenes better than a constant (the mean size) does."""
    torch.set_num_threads(2)
    inputs, targets = _samples(base[0], range(401, 405))
    other_inputs, other_targets = _samples(base[0], range(405, 407))
    prior, summary = fit_size_prior(inputs, targets, SizePriorConfig(steps=400, hidden=32))
    assert summary["l1_after"] < 0.6 * summary["l1_before"], summary
    with torch.no_grad():
        err = (prior.layers(other_inputs) - other_targets)[:, :2].abs().mean()
    constant = (other_targets[:, :2] - targets[:, :2].mean(0)).abs().mean()
    assert float(err) < 0.8 * float(constant), (float(err), float(constant))


def test_fitting_refuses_empty_or_mismatched_samples() -> None:
    with pytest.raises(ValueError, match="matching, non-empty"):
        fit_size_prior(torch.zeros(0, 9 * FEATURES), torch.zeros(0, 4), SizePriorConfig())
    with pytest.raises(ValueError, match="matching"):
        fit_size_prior(torch.zeros(3, 9 * FEATURES), torch.zeros(2, 4), SizePriorConfig())


@pytest.fixture(scope="module")
def space(rendered: Rendered):
    return rendered.space(SceneConfig(), 101)  # a scene of tests/test_trainee_fast.py too


@pytest.mark.slow
def test_held_sizes_come_from_the_prior_and_learnt_sizes_from_the_head(space) -> None:
    """Training does not depend on the prior, so two detectors, with and without it, train
    alike: the same scores always, the prior's boxes while sizes are held, and the same boxes
    once the replay holds boxes on ``box_views`` views."""
    dets = [
        CenterNetDetector(CenterNetConfig(size_prior=p, box_views=3, size_from_label=False))
        for p in (True, False)
    ]
    visible = [v for v in range(30) if space.box(v) is not None]
    for det in dets:
        det.reset(5)
        det.prepare(space.views)
    for i, view in enumerate(visible[:3]):
        for det in dets:
            det.training_round(view, space.box(view))
        with_prior, without = (det.detect(range(30)) for det in dets)
        for a, b in zip(with_prior, without, strict=True):
            np.testing.assert_array_equal(a.scores, b.scores)
        same = all(
            np.array_equal(a.boxes, b.boxes) for a, b in zip(with_prior, without, strict=True)
        )
        assert same == (i == 2), f"after {i + 1} boxed views"
    # Held: the boxes are the prior decoded at the head's peaks.
    det = dets[0]
    det.reset(5)
    det.prepare(space.views)
    det.training_round(visible[0], space.box(visible[0]))
    with torch.no_grad():
        features = channels_last(det.backbone(to_tensor(space.views[:4])))
        prior = det.size_prior(features)
        heat, _ = det.head(features)
    expected = decode(heat, prior, det.config.top_k, 0.0)
    for got, (boxes, scores) in zip(det.detect(range(4)), expected, strict=True):
        np.testing.assert_allclose(got.boxes, boxes, atol=1e-4)
        np.testing.assert_allclose(got.scores, scores, atol=1e-6)


def test_images_and_cached_views_get_the_same_prior_boxes(space) -> None:
    det = CenterNetDetector()
    det.reset(2)
    det.prepare(space.views)
    by_index = det.detect([3, 7])
    by_image = det.detect([space.views[3], space.views[7]])
    for a, b in zip(by_index, by_image, strict=True):
        np.testing.assert_allclose(a.boxes, b.boxes, atol=1e-3)


def test_a_file_without_a_prior_is_named_and_can_get_one(tmp_path, base) -> None:
    old = tmp_path / "old.pt"
    save_centernet(base[0], base[1], old, {"note": "before the prior"})
    with pytest.raises(WeightsError, match=r"old\.pt: no size prior.*size-prior-only"):
        CenterNetDetector(CenterNetConfig(weights=str(old)))
    assert CenterNetDetector(CenterNetConfig(weights=str(old), size_prior=False)).size_prior is None
    config = PretrainDataConfig(prior_scenes=2, size_prior=SizePriorConfig(steps=30, hidden=16))
    add_size_prior(config, old)
    backbone, head = Backbone(), Head()
    meta = load_centernet(backbone, head, old)
    assert meta["note"] == "before the prior" and meta["size_prior"]["samples"] > 100
    for a, b in zip(backbone.state_dict().values(), base[0].state_dict().values(), strict=True):
        assert torch.equal(a, b)
    assert load_size_prior(old).hidden == 16
    assert CenterNetDetector(CenterNetConfig(weights=str(old))).size_prior is not None


def test_a_malformed_prior_is_named(tmp_path, base) -> None:
    bad = tmp_path / "bad.pt"
    save_centernet(base[0], base[1], bad, {}, SizePrior(hidden=8))
    doc = torch.load(bad, weights_only=True)
    doc["size_prior"]["layers.2.weight"] = torch.zeros(3, 3)  # not 8 x 8
    torch.save(doc, bad)
    with pytest.raises(WeightsError, match=r"bad\.pt: size prior weights do not fit"):
        CenterNetDetector(CenterNetConfig(weights=str(bad)))


def test_the_shipped_weights_carry_a_prior() -> None:
    assert load_size_prior(BUILTIN).hidden == SizePriorConfig().hidden

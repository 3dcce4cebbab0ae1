"""The hand-written head gradients equal autograd's on the same loss."""

import numpy as np
import pytest
import torch

from trainee.centernet import Head, box_loss, focal_loss, make_targets
from trainee.head_grad import loss_and_grads


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_loss_and_gradients_match_autograd(seed: int) -> None:
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    head = Head()
    feats = torch.randn(5, 16, 16, 64)
    boxes = [
        np.array([[20.0, 30, 50, 60]]),
        np.zeros((0, 4)),
        np.array([[0.0, 0, 128, 40]]),
        np.array([[70.0, 70, 90, 100], [10.0, 90, 30, 120]]),
        np.zeros((0, 4)),
    ]
    rng.shuffle(boxes)
    heat_t, reg_t, mask_t = make_targets(boxes, (16, 16))
    heat, reg = head(feats)
    expected = focal_loss(heat, heat_t) + box_loss(reg, reg_t, mask_t)
    expected.backward()
    want = {n: p.grad.clone() for n, p in head.named_parameters()}
    head.zero_grad(set_to_none=True)
    got_loss = loss_and_grads(head, feats, heat_t, reg_t, mask_t)
    assert got_loss == pytest.approx(expected.item(), rel=1e-5)
    for name, param in head.named_parameters():
        torch.testing.assert_close(param.grad, want[name], rtol=1e-4, atol=1e-6, msg=name)


def test_negatives_only_batch_has_gradients_on_the_heatmap_alone() -> None:
    torch.manual_seed(3)
    head = Head()
    heat_t, reg_t, mask_t = make_targets([np.zeros((0, 4))] * 3, (16, 16))
    loss = loss_and_grads(head, torch.randn(3, 16, 16, 64), heat_t, reg_t, mask_t)
    assert loss > 0
    assert head.heatmap.weight.grad.abs().sum() > 0
    assert head.box.weight.grad.abs().sum() == 0
